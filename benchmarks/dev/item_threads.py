"""Networks run item by item on the CPU: each image / pair split over all torch threads (before)
against one item per thread (`gcsa_hloc.threads.spread_items`, what features.py and matching.py
do now), on the images and pairs of a main-job run, rounds of the two interleaved so that load
hits both alike; and whether the outputs equal a 1-thread run's, bit for bit.

    python -m benchmarks.dev.item_threads --outputs outputs [--num_images 48] [--num_pairs 80]

`--outputs` is the folder of a `pipelines.lamar_localize` run (its scene images, features and
pairs are read, nothing is written). Run on an otherwise idle machine: the ratio is the point.
"""
from __future__ import annotations

import argparse
import random
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from gcsa_hloc import features, matching
from gcsa_hloc.io import read_pairs
from gcsa_hloc.threads import spread_items

ROUNDS = 3


def timed(fn: Callable[[], list]) -> tuple[float, list]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def same(a: Sequence, b: Sequence) -> bool:
    """Outputs of two runs equal, bit for bit (dicts or tuples of arrays per item)."""
    def arrays(x):
        return list(x.values()) if isinstance(x, dict) else list(x)
    return all(np.array_equal(np.asarray(u), np.asarray(v)) for x, y in zip(a, b)
               for u, v in zip(arrays(x), arrays(y)))


def compare(what: str, fn: Callable, items: list, threads: int) -> None:
    """Print s/item of both ways over ROUNDS interleaved rounds, and the check against 1 thread."""
    torch.set_num_threads(1)
    reference = [fn(item) for item in items]
    torch.set_num_threads(threads)
    fn(items[0])  # warm-up
    before, after = [], []
    for _ in range(ROUNDS):
        t, split = timed(lambda: [fn(item) for item in items])
        before.append(t / len(items))
        t, spread = timed(lambda: list(spread_items(fn, items, "cpu")))
        after.append(t / len(items))
    b, a = np.median(before), np.median(after)
    print(f"  {what:<22} {b:7.4f} s  {a:7.4f} s  {b / a:5.2f}x   "
          f"split equals 1 thread: {same(split, reference)}, one per thread: "
          f"{same(spread, reference)}")


def pair_inputs(outputs: Path, num_pairs: int, seed: int = 0,
                pair_files: Sequence[str] = ("*/pairs.txt",)) -> list[tuple[dict, dict]]:
    """The features of `num_pairs` pairs of the `pair_files` (globs in `outputs/pairs`) of the
    run in `outputs`, sampled; SystemExit with one line if it has no features file or pairs."""
    feats = sorted((outputs / "features").glob("*/features.h5"))
    pairs = sorted({p for pattern in pair_files for f in sorted((outputs / "pairs").glob(pattern))
                    for p in read_pairs(f)})
    if len(feats) != 1 or not pairs:
        raise SystemExit(f"error: --outputs {outputs} is not the folder of one finished "
                         f"lamar_localize run (one features file, pairs {list(pair_files)}).")
    pairs = random.Random(seed).sample(pairs, min(num_pairs, len(pairs)))
    with matching.FeatureCache(feats) as cache:
        return [(cache.get(a), cache.get(b)) for a, b in pairs]


def run_inputs(outputs: Path, num_images: int, num_pairs: int, seed: int = 0,
               pair_files: Sequence[str] = ("*/pairs.txt",), scene_dir: Path | None = None
               ) -> tuple[dict, torch.nn.Module, list, matching.LightGlueMatcher, list]:
    """The default local feature conf, its extractor and `num_images` decoded images, the
    default LightGlue matcher and the features of `num_pairs` pairs of the `pair_files`
    (`pair_inputs`), sampled from the run in `outputs` (on `scene_dir`, or on the scene it
    generated); SystemExit with one line if `outputs` is not one finished run."""
    inputs = pair_inputs(outputs, num_pairs, seed, pair_files)
    scenes = [scene_dir / "sessions"] if scene_dir else sorted(
        (outputs / "scenes").glob("*/sessions"))
    if len(scenes) != 1:
        raise SystemExit(f"error: --outputs {outputs} is not the folder of one lamar_localize "
                         "run on a synthetic scene (give its --scene_dir).")
    image_dir = scenes[0]
    names = sorted(str(p.relative_to(image_dir)) for p in image_dir.rglob("*.jpg"))
    if not names:
        raise SystemExit(f"error: --outputs {outputs}: its scene {image_dir} holds no image.")
    names = random.Random(seed).sample(names, min(num_images, len(names)))
    conf = features.confs[features.DEFAULT_CONF]
    extractor = features.build_extractor(conf["model"], torch.device("cpu"))
    images = [features.read_image(image_dir / n, n) for n in names]
    matcher = matching.LightGlueMatcher(matching.confs[matching.DEFAULT_CONF]["model"],
                                        torch.device("cpu"))
    return conf, extractor, images, matcher, inputs


def main(outputs: Path, num_images: int, num_pairs: int, threads: int, seed: int = 0) -> None:
    conf, extractor, images, matcher, inputs = run_inputs(outputs, num_images, num_pairs, seed)
    print(f"{len(images)} images and {len(inputs)} pairs of {outputs}, {threads} torch threads, "
          f"median of {ROUNDS} interleaved rounds; s/item with each item on all threads "
          "(before), one item per thread (after), ratio:")
    compare(f"{features.DEFAULT_CONF} features", lambda im: features.extract_image(
        extractor, im, conf), images, threads)
    compare("LightGlue matching", lambda f: matcher(*f), inputs, threads)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--num_images", type=int, default=48)
    parser.add_argument("--num_pairs", type=int, default=80)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if min(args.num_images, args.num_pairs, args.threads) < 1:
        parser.error("--num_images, --num_pairs and --threads must be >= 1")
    main(args.outputs, args.num_images, args.num_pairs, args.threads)
