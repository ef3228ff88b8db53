"""The least time the first command's two network steps can take on this machine at today's
confs: ALIKED on every image and LightGlue on every matched pair, at their measured cost per
item run one item per thread (as features.py and matching.py run them), against a 4-minute
budget for the whole cold run. And why they cost what they cost: LightGlue's share
of time in matrix products, and the rate of a product of LightGlue's shape against a large one
(how near this CPU's arithmetic peak it already runs).

    python -m benchmarks.dev.compute_floor --outputs outputs [--scene_dir DIR] [--num_images 48]
        [--num_pairs 80]

`--outputs` is the folder of a finished `pipelines.lamar_localize` run: its image and
LightGlue pair counts are read from its features and matches files, and a sample of its images
and of its map and top-10 query pairs is timed (nothing is written). Run on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from benchmarks.dev.item_threads import run_inputs
from benchmarks.dev.step_revisions import one

from gcsa_hloc import features, matching
from gcsa_hloc.io import list_h5_names
from gcsa_hloc.threads import spread_items

MATCHED_PAIRS = ("map-*/pairs.txt", "query-*/pairs-top10.txt")  # what LightGlue matched
BUDGET = 240.0  # seconds: the goal for the whole cold run, scene generation included
# Self-time of these ops is "matrix products": LightGlue's linear layers and attention.
PRODUCTS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm",
            "aten::_scaled_dot_product_flash_attention_for_cpu")


def seconds_per_item(fn: Callable, items: list, rounds: int = 2) -> float:
    """Wall seconds per item with one item per torch thread (`spread_items`), best round."""
    list(spread_items(fn, items[:2], "cpu"))  # warm-up
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        list(spread_items(fn, items, "cpu"))
        best = min(best, (time.perf_counter() - start) / len(items))
    return best


def product_share(fn: Callable, items: list) -> float:
    """Share of the self CPU time of `fn` over `items` (1 thread) spent in matrix products."""
    from torch.profiler import profile

    with profile() as prof:
        for item in items:
            fn(item)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    return sum(e.self_cpu_time_total for e in events if e.key in PRODUCTS) / max(total, 1)


def gflops(m: int, k: int, n: int, repeat: int, rounds: int = 3) -> float:
    """GFLOP/s of an (m, k) x (k, n) float32 product on one thread, best of `rounds`."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    a @ b
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeat):
            a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * m * k * n * repeat / best / 1e9


def run_counts(outputs: Path) -> tuple[int, int]:
    """(images in the run's features file, pairs in its LightGlue matches file)."""
    features, lightglue = (one(outputs, p) for p in ("features/*/features.h5",
                                                     "matches/*lightglue*/matches.h5"))
    return len(list_h5_names(features)), len(list_h5_names(lightglue))


def main(outputs: Path, num_images: int, num_pairs: int, scene_dir: Path | None = None) -> None:
    n_images, n_pairs = run_counts(outputs)
    conf, extractor, images, matcher, inputs = run_inputs(outputs, num_images, num_pairs,
                                                          pair_files=MATCHED_PAIRS,
                                                          scene_dir=scene_dir)

    def extract(image: np.ndarray) -> dict:
        return features.extract_image(extractor, image, conf)

    def match(pair: tuple[dict, dict]) -> tuple:
        return matcher(*pair)

    threads = torch.get_num_threads()
    s_image, s_pair = seconds_per_item(extract, images), seconds_per_item(match, inputs)
    torch.set_num_threads(1)
    share = product_share(match, inputs[:20])
    dim = matcher.model.conf.descriptor_dim
    kpts = int(np.median([len(f["keypoints"]) for pair in inputs for f in pair]))
    small, large = gflops(kpts, dim, 2 * dim, 2000), gflops(2048, 2048, 2048, 5)
    floor = n_images * s_image + n_pairs * s_pair
    print(f"{outputs}: {n_images} images, {n_pairs} LightGlue pairs; {threads} torch threads, "
          f"one item per thread, best of 2 rounds over {len(images)} images / {len(inputs)} pairs")
    print(f"  {features.DEFAULT_CONF:<22} {s_image:.4f} s per image -> {n_images * s_image:6.1f} s")
    print(f"  {matching.DEFAULT_CONF:<22} {s_pair:.4f} s per pair  -> {n_pairs * s_pair:6.1f} s")
    print(f"  both network steps     {floor:6.1f} s = {floor / BUDGET:.2f}x the {BUDGET:.0f} s "
          "budget of the whole cold run")
    print(f"LightGlue, 1 thread: {100 * share:.0f} % of its time in matrix products; a "
          f"({kpts} x {dim}) x ({dim} x {2 * dim}) product runs at {small:.0f} GFLOP/s, "
          f"{small / large:.2f}x a 2048^3 product's {large:.0f} GFLOP/s")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--scene_dir", type=Path,
                        help="the run's --scene_dir, where it did not generate its scene")
    parser.add_argument("--num_images", type=int, default=48)
    parser.add_argument("--num_pairs", type=int, default=80)
    args = parser.parse_args()
    if min(args.num_images, args.num_pairs) < 2:
        parser.error("--num_images and --num_pairs must be >= 2")
    main(args.outputs, args.num_images, args.num_pairs, args.scene_dir)
