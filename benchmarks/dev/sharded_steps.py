"""The heavy steps on two cores: one process on 2 torch threads against 2 torchrun processes on
1 thread each (`torchrun --nproc_per_node 2`), side by side on the same images and pairs.

Times the step CLIs as a user runs them (process start and model build included): local
features, LightGlue matching and the batched mutual-NN matching of the labels, and says whether
the merged outputs equal the one-process files (the max difference is printed, and the share
of identical matches: features and LightGlue run one item per thread in either, so they
should be identical; the batched mutual-NN may differ in the last float bits between thread
counts).

    python -m benchmarks.dev.sharded_steps [--scene DIR] [--images 96] [--lightglue_pairs 150]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from gcsa_hloc import synthetic
from gcsa_hloc.capture import Capture
from gcsa_hloc.io import write_pairs


def run(argv: list[str], processes: int) -> float:
    """Wall seconds of `python -m <argv>` in one process, or under torchrun with `processes`."""
    launcher = [sys.executable, "-m"]
    if processes > 1:
        launcher += ["torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", "-m"]
    start = time.perf_counter()
    subprocess.run(launcher + argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def datasets(fd: h5py.File) -> list[str]:
    """Paths of every dataset in an h5 file, sorted."""
    names: list[str] = []
    fd.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def compare(a: Path, b: Path) -> str:
    """How far two hloc h5 files are apart: same items, max |difference|, identical matches."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names_a, names_b = datasets(fa), datasets(fb)
        if names_a != names_b:
            return f"different items ({len(names_a)} vs {len(names_b)} datasets)"
        diff, same, total = 0.0, 0, 0
        for name in names_a:
            value, other = fa[name][()], fb[name][()]
            if name.endswith("matches0"):
                same, total = same + int((value == other).sum()), total + value.size
            elif value.dtype.kind == "f":
                diff = max(diff, float(np.abs(value.astype(np.float64) - other).max(initial=0)))
            elif not np.array_equal(value, other):
                return f"{name} differs"
    matches = f", {100 * same / total:.1f}% of matches identical" if total else ""
    return f"max |diff| {diff:.1e}{matches}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, help="LaMAR scene (default: generate the default preset)")
    parser.add_argument("--images", type=int, default=96, help="map images to extract and match")
    parser.add_argument("--lightglue_pairs", type=int, default=150)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-sharded-"))
    scene = args.scene or work / "scene"
    if args.scene is None:
        synthetic.generate(scene, preset="default", seed=0)
    names = sorted(r.name for r in Capture(scene).session("map").images())[: args.images]
    image_list = work / "images.txt"
    image_list.write_text("".join(f"{n}\n" for n in names))
    all_pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    near = [(a, b) for i, a in enumerate(names) for b in names[i + 1: i + 4]][: args.lightglue_pairs]
    write_pairs(work / "pairs-lg.txt", near)
    write_pairs(work / "pairs-mnn.txt", all_pairs)
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {len(names)} images, "
          f"{len(near)} LightGlue pairs, {len(all_pairs)} mutual-NN pairs")
    print(f"{'step':<22}{'1 proc x 2 threads':>20}{'2 procs x 1 thread':>20}{'speed-up':>10}  outputs")
    for p in (1, 2):
        (work / str(p)).mkdir()
    steps = {
        "local features": lambda d: ["gcsa_hloc.features", "--image_dir", str(scene / "sessions"),
                                     "--image_list", str(image_list),
                                     "--feature_path", str(d / "features.h5")],
        "LightGlue matching": lambda d: ["gcsa_hloc.matching", "--pairs", str(work / "pairs-lg.txt"),
                                         "--features", str(work / "1" / "features.h5"),
                                         "--matches", str(d / "matches-lg.h5")],
        "mutual-NN matching": lambda d: ["gcsa_hloc.matching", "--conf", "mnn",
                                         "--pairs", str(work / "pairs-mnn.txt"),
                                         "--features", str(work / "1" / "features.h5"),
                                         "--matches", str(d / "matches-mnn.h5")],
    }
    outputs = {"local features": "features.h5", "LightGlue matching": "matches-lg.h5",
               "mutual-NN matching": "matches-mnn.h5"}
    for step, argv in steps.items():
        t1 = run(argv(work / "1"), 1)
        t2 = run(argv(work / "2"), 2)
        same = compare(work / "1" / outputs[step], work / "2" / outputs[step])
        print(f"{step:<22}{t1:18.1f} s{t2:18.1f} s{t1 / t2:9.2f}x  {same}")


if __name__ == "__main__":
    main()
