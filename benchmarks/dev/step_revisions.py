"""The heavy steps of two code trees, side by side: a git revision (`--before`, checked out into
a temporary worktree) against the working tree, each step's CLI run as a user runs it (process
start included) on the same inputs of a main-job run, rounds of the two interleaved so that load
and the machine's drift hit both alike. Prints each step's median wall time before and after,
their ratio, and whether the outputs are the same (h5 files: every dataset; training: the
model's weights).

    python -m benchmarks.dev.step_revisions --outputs outputs --before HEAD [--rounds 3]
        [--steps features lightglue mnn training] [--images 48] [--lightglue_pairs 120]

`--outputs` is the folder of a `pipelines.lamar_localize` run with the default CPU confs (its
scene, features, query pairs, val labels, global descriptors and side information are read,
nothing there is written).
"""
from __future__ import annotations

import os

ENVIRON = dict(os.environ)  # for both trees: before gcsa_hloc sets up torch's allocator here

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from benchmarks.dev.sharded_steps import compare  # noqa: E402

from gcsa_hloc.io import read_pairs, write_pairs  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def one(run: Path, pattern: str) -> Path:
    """The single path of the run matching `pattern`."""
    found = sorted(run.glob(pattern))
    if len(found) != 1:
        sys.exit(f"error: {run} holds {len(found)} paths matching {pattern}, expected one")
    return found[0]


def step_argvs(run: Path, work: Path, images: int, lightglue_pairs: int) -> dict:
    """{step: (argv builder for an output folder, output file name)}."""
    features = one(run, "features/*/features.h5")
    scene = one(run, "scenes/*/sessions")
    names = sorted(p.relative_to(scene).as_posix() for p in (scene / "map").rglob("*.jpg"))
    image_list = work / "images.txt"
    image_list.write_text("".join(f"{n}\n" for n in names[:images]))
    write_pairs(work / "pairs-lg.txt",
                read_pairs(one(run, "pairs/query-gcsa-*/pairs-top10.txt"))[:lightglue_pairs])
    labels = one(run, "labels/train-mnn-*")
    return {
        "features": (lambda d: ["gcsa_hloc.features", "--image_dir", str(scene), "--image_list",
                                str(image_list), "--feature_path", str(d / "out.h5")], "out.h5"),
        "lightglue": (lambda d: ["gcsa_hloc.matching", "--pairs", str(work / "pairs-lg.txt"),
                                 "--features", str(features), "--matches", str(d / "out.h5")],
                      "out.h5"),
        "mnn": (lambda d: ["gcsa_hloc.matching", "--conf", "mnn", "--pairs",
                           str(one(run, "labels/val-mnn-*/labels-pairs.txt")), "--features",
                           str(features), "--matches", str(d / "out.h5")], "out.h5"),
        "training": (lambda d: ["gcsa_hloc.train", "--conf", "cpu",
                                "--train", str(labels / "labels-fit.npz"),
                                "--val", str(labels / "labels-select.npz"),
                                "--global_descriptors", str(one(run, "global/*/global-feats.h5")),
                                "--side_info", str(one(run, "side_info/*/side_info.h5")),
                                "--output", str(d / "train")], "train/gcsa.pt"),
    }


def timed_run(argv: list[str], tree: Path) -> float:
    """Wall seconds of `python -m <argv>` with the code of `tree`."""
    env = {**ENVIRON, "PYTHONPATH": str(tree)}
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", *argv], check=True, cwd=tree, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def same_outputs(a: Path, b: Path) -> str:
    """How two outputs of a step compare: h5 files dataset by dataset, checkpoints by weights."""
    if a.suffix != ".pt":
        return compare(a, b)
    wa = torch.load(a, map_location="cpu", weights_only=False)["model"]
    wb = torch.load(b, map_location="cpu", weights_only=False)["model"]
    return "same weights" if all(torch.equal(wa[k], wb[k]) for k in wa) else "weights differ"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, required=True, help="a main-job run folder")
    parser.add_argument("--before", required=True, help="git revision to compare against")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", nargs="+", default=["features", "lightglue", "mnn", "training"],
                        choices=["features", "lightglue", "mnn", "training"])
    parser.add_argument("--images", type=int, default=48)
    parser.add_argument("--lightglue_pairs", type=int, default=120)
    args = parser.parse_args()
    if not args.outputs.is_dir():
        sys.exit(f"error: --outputs {args.outputs} is not a folder of a main-job run")
    if subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet",
                       f"{args.before}^{{commit}}"], capture_output=True).returncode:
        sys.exit(f"error: --before {args.before} is not a commit of {REPO}")
    work = Path(tempfile.mkdtemp(prefix="bench-revisions-"))
    before = work / "before"
    try:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(before),
                        args.before], check=True)
        steps = step_argvs(args.outputs.resolve(), work, args.images, args.lightglue_pairs)
        print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; before = "
              f"{args.before}, after = the working tree; median of {args.rounds} interleaved rounds")
        print(f"{'step':<12}{'before':>10}{'after':>10}{'ratio':>8}  outputs")
        for name in args.steps:
            argv, output = steps[name]
            times: dict[str, list[float]] = {"before": [], "after": []}
            for r in range(args.rounds):
                for label, tree in (("before", before), ("after", REPO)):
                    out = work / f"{name}-{label}-{r}"
                    out.mkdir()
                    times[label].append(timed_run(argv(out), tree))
            t0, t1 = np.median(times["before"]), np.median(times["after"])
            same = same_outputs(work / f"{name}-before-0" / output, work / f"{name}-after-0" / output)
            print(f"{name:<12}{t0:9.1f}s{t1:9.1f}s{t0 / t1:7.2f}x  {same}")
    finally:  # the worktree and every output of the steps
        if before.exists():
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                            str(before)], check=True)
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
