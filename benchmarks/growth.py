"""How the main job's cost grows with the scene: a cold run on the tiny, default and large
presets and on a 4-floor scene of another seed, the seconds per item of every step (per image,
pair or query; the pictures per run, a fixed set), the exponent of the total in the number of
images, and each step's cost per item on the large scene against the default one.

    python -m benchmarks.growth --outputs growth [--scenes tiny default large floors4]

Each scene runs `python -m pipelines.lamar_localize --reranker none gcsa` cold into a folder of
its own under `--outputs` (the 4-floor scene is generated first, `python -m gcsa_hloc.synthetic
--preset default --seed 1 --floors 4`, and that time is its scene step). A folder that holds a
finished run is read, not run again: delete it to time it anew. Run on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from benchmarks.dev.step_revisions import one

from gcsa_hloc.io import list_h5_names, read_pairs
from gcsa_hloc.report import write_json

# name: (flags of the main job, flags of gcsa_hloc.synthetic for a scene made first, or None)
SCENES = {
    "tiny": (["--preset", "tiny"], None),
    "default": (["--preset", "default"], None),
    "large": (["--preset", "large"], None),
    "floors4": (["--seed", "1"], ["--preset", "default", "--seed", "1", "--floors", "4"]),
}
RERANKERS = ("none", "gcsa")
# step (as the main job's timer names it): what one item of its work is
UNITS = {
    "process start": "run", "scene": "image", "read capture": "image", "local features": "image",
    "global descriptors": "image", "side information": "image", "map pairs": "map image",
    "map matching": "map pair", "triangulation": "map pair", "labels (val)": "labelled pair",
    "labels (train)": "labelled pair", "training (gcsa)": "training query",
    "re-ranking (none)": "query", "re-ranking (gcsa)": "query", "query matching": "query pair",
    "localization": "query", "pictures": "run",  # a fixed set of examples and maps
}
FLAT = 1.3  # per-item costs from default to large must stay within this factor


def run_scene(name: str, folder: Path) -> tuple[dict[str, float], float]:
    """Step seconds and the wall time (process starts included) of a cold run of `name` in
    `folder`, or those a finished run there recorded."""
    record = folder / "growth.json"
    if record.exists():
        saved = json.loads(record.read_text())
        return saved["seconds"], saved["wall"]
    flags, generate = SCENES[name]
    extra, start = {}, time.perf_counter()
    if generate is not None:
        scene = folder / "scene" / "synth-seed1-floors4"
        run_module(["gcsa_hloc.synthetic", "--output", str(scene), *generate])
        extra = {"scene": time.perf_counter() - start}
        flags = [*flags, "--scene_dir", str(scene)]
    run_module(["pipelines.lamar_localize", "--reranker", *RERANKERS, "--outputs", str(folder),
                *flags])
    wall = time.perf_counter() - start
    seconds = json.loads(one(folder, "results/*/results-timings.json").read_text())["seconds"]
    seconds = {k: v + extra.get(k, 0.0) for k, v in {"scene": 0.0, **seconds}.items()}
    write_json(record, {"seconds": seconds, "wall": wall})
    return seconds, wall


def run_module(argv: list[str]) -> None:
    """`python -m argv`; a failure ends the benchmark in one line (the run printed why)."""
    if subprocess.run([sys.executable, "-m", *argv]).returncode:
        sys.exit(f"error: python -m {' '.join(argv)} failed")


def pair_count(*files: Path) -> int:
    """Distinct pairs over pairs files, in either order (as the matching step counts them)."""
    return len({frozenset(pair) for f in files for pair in read_pairs(f)})


def item_counts(folder: Path) -> dict[str, int]:
    """Items of each unit in a finished run: images, map images and pairs, labelled pairs,
    training queries, queries and the query pairs matched."""
    images = len(list_h5_names(one(folder, "features/*/features.h5")))
    map_pairs = one(folder, "pairs/map-*/pairs.txt")
    query_pairs = [one(folder, f"pairs/query-{r}-*/pairs-top10.txt") for r in RERANKERS]
    queries = len({q for q, _ in read_pairs(query_pairs[0])})
    with np.load(one(folder, "labels/train-*/labels-fit.npz")) as fit:
        training = len(fit["query_names"])
    return {
        "run": 1, "image": images, "map image": len({a for a, _ in read_pairs(map_pairs)}),
        "map pair": pair_count(map_pairs), "training query": training, "query": queries,
        "query pair": pair_count(*query_pairs),
        "labelled pair": {mode: pair_count(one(folder, f"labels/{mode}-*/labels-pairs.txt"))
                          for mode in ("val", "train")},
    }


def per_item(seconds: dict[str, float], counts: dict) -> dict[str, float]:
    """Seconds per item of each timed step (localization: per query and localization run)."""
    out = {}
    for step, s in seconds.items():
        unit = UNITS.get(step)
        if unit is None:
            continue
        n = counts[unit]
        if unit == "labelled pair":
            n = n["val" if "val" in step else "train"]
        if step == "localization":
            n *= 2 * len(RERANKERS)  # top 1 and top 10 of each re-ranker
        out[step] = s / max(n, 1)
    return out


def exponent(images: list[int], totals: list[float]) -> float:
    """Least-squares slope of log(total) in log(images)."""
    x, y = np.log(images), np.log(totals)
    return float(np.polyfit(x, y, 1)[0])


def main(outputs: Path, names: list[str]) -> None:
    rows, counts, totals, walls = {}, {}, {}, {}
    for name in names:
        folder = outputs / name
        seconds, walls[name] = run_scene(name, folder)
        counts[name] = item_counts(folder)
        rows[name] = per_item(seconds, counts[name])
        totals[name] = sum(seconds.values())
    print(f"{'step':<20}{'per':<16}" + "".join(f"{n:>12}" for n in names)
          + ("   large/default" if {"large", "default"} <= set(names) else ""))
    for step, unit in UNITS.items():
        if not any(step in rows[n] for n in names):
            continue
        cells = "".join(f"{1000 * rows[n][step]:>10.2f}ms" if step in rows[n] else f"{'-':>12}"
                        for n in names)
        ratio = ""
        if {"large", "default"} <= set(names) and step in rows["large"]:
            r = rows["large"][step] / rows["default"][step]
            ratio = f"   {r:5.2f}x{'  (grows)' if r > FLAT else ''}"
        print(f"{step:<20}{unit:<16}{cells}{ratio}")
    images = [counts[n]["image"] for n in names]
    print(f"{'images':<36}" + "".join(f"{i:>12}" for i in images))
    print(f"{'steps total':<36}" + "".join(f"{totals[n]:>11.1f}s" for n in names))
    print(f"{'wall (process starts included)':<36}" + "".join(f"{walls[n]:>11.1f}s" for n in names))
    if len(names) > 1:
        print(f"total ~ images^{exponent(images, [totals[n] for n in names]):.2f} over "
              f"{', '.join(names)}")
        if {"large", "default"} <= set(names):
            scale = counts["large"]["image"] / counts["default"]["image"]
            print(f"default -> large: {scale:.2f}x the images, "
                  f"{totals['large'] / totals['default']:.2f}x the steps' time")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, default=Path("growth"))
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    args = parser.parse_args()
    main(args.outputs, args.scenes)
