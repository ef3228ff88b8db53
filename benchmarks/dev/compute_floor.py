"""The first command's cold run against the floor of its own network steps: ALIKED on every
image and LightGlue on every matched pair. The floor is what the run itself measured inside
those networks (`results-timings.json`'s `network_seconds`: each forward's wall time, an item
run one per thread counted at 1 / threads), so floor and run share the machine's state; the
ratio of the run's steps to it, and of everything else (scene, labels, training, I/O,
localization, pictures, the networks' per-item overhead) to it. `--sample` also times the
networks apart on a sample of the run's images and of its map and top-10 query pairs (the
sampled floor moves by ~20 % with this VM's state), and says why LightGlue costs what it costs:
its share of time in matrix products, and the rate of a product of its shape against a large
one (how near this CPU's arithmetic peak it already runs).

    python -m benchmarks.dev.compute_floor --outputs outputs [--sample] [--scene_dir DIR]
        [--num_images 48] [--num_pairs 80]

`--outputs` is the folder of a finished cold `pipelines.lamar_localize` run (its step times
from its `results-timings.json`; with `--sample`, its image and LightGlue pair counts from its
features, pairs and matches files). Nothing is written. Run on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from benchmarks.dev.item_threads import pair_inputs, run_inputs
from benchmarks.dev.step_revisions import one

from gcsa_hloc import features
from gcsa_hloc.io import list_h5_names, read_pairs
from gcsa_hloc.threads import spread_items

MAP_PAIRS, QUERY_PAIRS = "map-*/pairs.txt", "query-*/pairs-top10.txt"  # what LightGlue matched
NETWORK_STEPS = {"local features": "ALIKED", "map matching": "LightGlue (map)",
                 "query matching": "LightGlue (query)"}
GOAL = 1.3  # the cold run's steps within this factor of the floor (issue 30)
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


def run_counts(outputs: Path) -> tuple[int, int, int]:
    """(images in the run's features file, map pairs and query pairs in its LightGlue matches
    file): a pair is matched once whatever its order or how many pairs files name it."""
    features, lightglue = (one(outputs, p) for p in ("features/*/features.h5",
                                                     "matches/*lightglue*/matches.h5"))
    map_pairs = {frozenset(p) for p in read_pairs(one(outputs, f"pairs/{MAP_PAIRS}"))}
    n_pairs = len(list_h5_names(lightglue))
    return len(list_h5_names(features)), len(map_pairs), n_pairs - len(map_pairs)


def run_ratio(outputs: Path) -> None:
    """Print the run's steps against the network arithmetic it measured itself."""
    timings = one(outputs, "results/*/results-timings.json")
    recorded = json.loads(timings.read_text())
    seconds, network = recorded["seconds"], recorded.get("network_seconds", {})
    floor, total = sum(network.values()), sum(seconds.values())
    if not floor:
        raise SystemExit(f"error: {timings} records no network seconds (an older run)")
    rest = total - floor
    print(f"The run's steps ({timings}): {total:.1f} s = {total / floor:.2f}x its own network "
          f"arithmetic ({floor:.1f} s; goal {GOAL}x); everything else {rest:.1f} s = "
          f"{rest / floor:.2f}x (goal {GOAL - 1:.1f}x, {(GOAL - 1) * floor:.1f} s):")
    for step in NETWORK_STEPS:
        print(f"  {step:<22} {seconds.get(step, 0.0):6.1f} s, of which network "
              f"{network.get(step, 0.0):6.1f} s, per-item overhead "
              f"{seconds.get(step, 0.0) - network.get(step, 0.0):5.1f} s")
    for step, value in sorted(seconds.items(), key=lambda kv: -kv[1]):
        if step not in NETWORK_STEPS:
            print(f"  {step:<22} {value:6.1f} s")


def sampled_floor(outputs: Path, num_images: int, num_pairs: int,
                  scene_dir: Path | None = None) -> None:
    """Time the networks apart on samples of the run's items, and their arithmetic rate."""
    n_images, n_map, n_query = run_counts(outputs)
    conf, extractor, images, matcher, map_inputs = run_inputs(
        outputs, num_images, num_pairs, pair_files=[MAP_PAIRS], scene_dir=scene_dir)
    query_inputs = pair_inputs(outputs, num_pairs, pair_files=[QUERY_PAIRS])

    def extract(image: np.ndarray) -> dict:
        return features.extract_image(extractor, image, conf)

    def match(pair: tuple[dict, dict]) -> tuple:
        return matcher(*pair)

    threads = torch.get_num_threads()
    per_item = {"local features": seconds_per_item(extract, images),
                "map matching": seconds_per_item(match, map_inputs),
                "query matching": seconds_per_item(match, query_inputs)}
    counts = {"local features": n_images, "map matching": n_map, "query matching": n_query}
    floor = {k: counts[k] * per_item[k] for k in counts}
    print(f"Sampled apart: {n_images} images, {n_map} + {n_query} LightGlue map + query pairs; "
          f"{threads} torch threads, one item per thread, best of 2 rounds over {len(images)} "
          f"images / {len(map_inputs)} + {len(query_inputs)} pairs")
    for step, net in NETWORK_STEPS.items():
        print(f"  {net:<20} {per_item[step]:.4f} s per item x {counts[step]:5d} -> "
              f"{floor[step]:6.1f} s")
    print(f"  sampled floor: both networks {sum(floor.values()):6.1f} s")
    torch.set_num_threads(1)
    share = product_share(match, map_inputs[:20])
    dim = matcher.model.conf.descriptor_dim
    kpts = int(np.median([len(f["keypoints"]) for pair in map_inputs for f in pair]))
    small, large = gflops(kpts, dim, 2 * dim, 2000), gflops(2048, 2048, 2048, 5)
    print(f"LightGlue, 1 thread: {100 * share:.0f} % of its time in matrix products; a "
          f"({kpts} x {dim}) x ({dim} x {2 * dim}) product runs at {small:.0f} GFLOP/s, "
          f"{small / large:.2f}x a 2048^3 product's {large:.0f} GFLOP/s")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--sample", action="store_true",
                        help="also time the networks apart on a sample of the run's items")
    parser.add_argument("--scene_dir", type=Path,
                        help="the run's --scene_dir, where it did not generate its scene")
    parser.add_argument("--num_images", type=int, default=48)
    parser.add_argument("--num_pairs", type=int, default=80)
    args = parser.parse_args()
    if min(args.num_images, args.num_pairs) < 2:
        parser.error("--num_images and --num_pairs must be >= 2")
    run_ratio(args.outputs)
    if args.sample:
        sampled_floor(args.outputs, args.num_images, args.num_pairs, args.scene_dir)
