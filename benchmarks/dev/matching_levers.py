"""LightGlue's speed levers on real pairs of a main-job run: adaptive depth and width, keypoint
caps. For each variant, seconds per pair and how its matches compare with the default conf's
(share of the default's matches kept, matches per pair), interleaved pair by pair in one run
so that load hits every variant alike.

    python -m benchmarks.dev.matching_levers --outputs outputs [--num_pairs 80] [--threads 2]

`--outputs` is the folder of a `pipelines.lamar_localize` run (its features and its map-map
and query pairs are read, nothing is written). Matches that change move the recall of a full
run by an amount only a full run measures: these are the per-pair costs behind that choice.
"""
from __future__ import annotations

import argparse
import random
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from gcsa_hloc import matching
from gcsa_hloc.io import read_pairs

VARIANTS = {  # name: (model conf overrides, keypoint cap)
    "default (depth 0.95, width 0.99)": ({}, None),
    "depth 0.9": ({"depth_confidence": 0.9}, None),
    "width 0.95": ({"width_confidence": 0.95}, None),
    "no adaptivity (-1, -1)": ({"depth_confidence": -1, "width_confidence": -1}, None),
    "cap 384 keypoints": ({}, 384),
    "cap 256 keypoints": ({}, 256),
}


def capped(f: dict, cap: int | None, scores: np.ndarray) -> tuple[dict, np.ndarray]:
    """The `cap` best-scoring keypoints of features `f` (all if None) and their indices."""
    keep = np.arange(len(scores)) if cap is None or len(scores) <= cap else np.sort(
        np.argsort(-scores, kind="stable")[:cap])
    idx = torch.from_numpy(keep)
    return {"keypoints": f["keypoints"][idx], "descriptors": f["descriptors"][idx],
            "image_size": f["image_size"]}, keep


def main(outputs: Path, num_pairs: int, threads: int, seed: int = 0) -> None:
    torch.set_num_threads(threads)
    feats = sorted((outputs / "features").glob("*/features.h5"))
    pairs = [p for f in sorted((outputs / "pairs").glob("*/pairs.txt")) for p in read_pairs(f)]
    if not pairs:
        raise SystemExit(f"error: --outputs {outputs} holds no pairs/*/pairs.txt: give the "
                         "folder of a finished lamar_localize run.")
    if len(feats) != 1:
        raise SystemExit(f"error: --outputs {outputs} holds {len(feats)} features/*/features.h5 "
                         "files: give the folder of a run with one local feature conf.")
    feats = feats[0]
    pairs = random.Random(seed).sample(sorted(set(pairs)), min(num_pairs, len(set(pairs))))
    base = matching.confs[matching.DEFAULT_CONF]["model"]
    matchers = {name: (matching.LightGlueMatcher({**base, **over}, torch.device("cpu")), cap)
                for name, (over, cap) in VARIANTS.items()}
    times = {name: [] for name in VARIANTS}
    kept = {name: [] for name in VARIANTS}
    count = {name: [] for name in VARIANTS}
    with matching.FeatureCache([feats]) as cache, h5py.File(feats, "r") as h5:
        for a, b in pairs:
            fa, fb = cache.get(a), cache.get(b)
            sa, sb = h5[a]["keypoint_scores"][()], h5[b]["keypoint_scores"][()]
            reference = None
            for name, (matcher, cap) in matchers.items():
                (ca, ia), (cb, ib) = capped(fa, cap, sa), capped(fb, cap, sb)
                start = time.perf_counter()
                m, _ = matcher(ca, cb)
                times[name].append(time.perf_counter() - start)
                found = {(int(ia[i]), int(ib[j])) for i, j in enumerate(m) if j >= 0}
                reference = found if reference is None else reference
                kept[name].append(len(found & reference) / max(1, len(reference)))
                count[name].append(len(found))
    ref = np.median(times[next(iter(VARIANTS))])
    print(f"{len(pairs)} pairs of {outputs} (map and query pairs), {threads} torch threads; "
          "median s/pair, ratio to the default, share of the default's matches kept, matches/pair")
    for name in VARIANTS:
        t = np.median(times[name])
        print(f"  {name:<34} {t:6.3f} s  {t / ref:5.2f}x  kept {100 * np.mean(kept[name]):5.1f} %"
              f"  {np.mean(count[name]):6.1f} matches")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--num_pairs", type=int, default=80)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.num_pairs < 1 or args.threads < 1:
        parser.error("--num_pairs and --threads must be >= 1")
    main(args.outputs, args.num_pairs, args.threads)
