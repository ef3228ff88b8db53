"""FoV sector overlap on 127 x 127 blocks: our exact batched torch version against shapely.

References (shapely is a benchmark extra, `pip install shapely`):
- "shapely fine": sectors as polygons with 2048 arc points (polygon error ~1e-7), intersected
  pair by pair: the accuracy reference;
- "shapely 16": the reference implementation's recipe (16-point polygons, pair by pair, no
  early-out defect here), for its time and its own approximation error.
Cameras: 127 per block in a 30 m x 30 m area (LaMAR-like r = 10 m, 90 degrees, no height cut)
plus near-coincident apexes and exactly facing / back-to-back pairs. Prints time per block and
the max absolute error of each method against "shapely fine", measured in one run, at each
torch thread count, idle and with a busy second process (`--loads`: its threads). Ours is timed
on one block at a time and, as the re-ranker calls it, on a batch of 32 blocks (per block).

    python -m benchmarks.fov_overlap [--blocks 2] [--threads 1 2] [--loads 0 2]
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch
from benchmarks.cpu_load import busy, load_label

from gcsa_hloc.affinity import positional_db
from gcsa_hloc.geometry import fov_overlap

N, R, BATCH = 127, 10.0, 32


def sector_polygon(x: float, y: float, heading: float, points: int):
    from shapely.geometry import Polygon

    t = np.linspace(heading - math.pi / 4, heading + math.pi / 4, points)
    return Polygon([(x, y), *zip(x + R * np.cos(t), y + R * np.sin(t))])


def shapely_block(xy: np.ndarray, heading: np.ndarray, points: int) -> np.ndarray:
    polys = [sector_polygon(*xy[i], heading[i], points) for i in range(len(xy))]
    area = math.pi / 4 * R * R
    out = np.eye(len(xy))
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            out[i, j] = out[j, i] = polys[i].intersection(polys[j]).area / area
    return out


def block(seed: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 30, (N, 2))
    yaw = rng.uniform(-math.pi, math.pi, N)
    xy[1:10] = xy[0] + rng.uniform(-1e-3, 1e-3, (9, 2))  # near-coincident apexes
    xy[10], yaw[10] = xy[11] + [10.0, 0.0], yaw[11] + math.pi  # facing at exactly r
    yaw[12], yaw[13], xy[13] = 0.0, math.pi, xy[12] - [1.0, 0.0]  # back to back
    T = torch.eye(4, dtype=torch.float64).repeat(N, 1, 1)
    f = torch.tensor(np.stack([np.cos(yaw), np.sin(yaw), np.zeros(N)], 1))
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(f)
    right = torch.linalg.cross(f, up)
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = right, torch.linalg.cross(f, right), f
    T[:, :2, 3] = torch.tensor(xy)
    return T, xy, yaw


def main(blocks: int = 2, threads: tuple[int, ...] = (1, 2), loads: tuple[int, ...] = (0, 2)) -> None:
    has = torch.ones(1, N, dtype=torch.bool)
    cases = [block(b) for b in range(blocks)]
    fine = [shapely_block(xy, yaw, 2048) for _, xy, yaw in cases]  # the accuracy reference
    for b, ref in enumerate(fine):
        print(f"block {b}: {100 * float((ref[np.triu_indices(N, 1)] > 0).mean()):.0f}% of the pairs overlap")
    ours = {
        "ours (positional-db)": lambda T: positional_db(T[None], has, {"max_dz": None})[0].double().numpy(),
        "ours float64, N x N": lambda T: fov_overlap(T[:, None], T[None], R, math.pi / 2, None).numpy(),
    }
    batch = torch.stack([block(b)[0] for b in range(BATCH)])
    has_batch = torch.ones(BATCH, N, dtype=torch.bool)
    batched = positional_db(batch, has_batch, {"max_dz": None})
    assert all(torch.equal(batched[b], positional_db(T[None], has, {"max_dz": None})[0])
               for b, (T, _, _) in enumerate(cases)), "a block's overlap depends on its batch"
    err = {name: max(float(np.abs(f(T) - ref).max()) for (T, _, _), ref in zip(cases, fine))
           for name, f in ours.items()}
    err["shapely 16"] = max(float(np.abs(shapely_block(xy, yaw, 16) - ref).max())
                            for (_, xy, yaw), ref in zip(cases, fine))
    print(f"{blocks} blocks of {N} x {N} cameras, CPU ({os.cpu_count()} cores); max |error| vs shapely "
          f"with 2048 arc points: " + ", ".join(f"{k} {v:.1e}" for k, v in err.items()))
    print("ms per block (median; ours repeated 5x per block); shapely 16 = the reference's recipe, "
          "pair by pair over the same pairs")
    for load in loads:
        with busy(load):
            for n in threads:
                torch.set_num_threads(n)
                positional_db(block(99)[0][None], has)  # warm-up
                t = {name: [] for name in [*ours, "shapely 16"]}
                for _ in range(5):
                    start = time.perf_counter()
                    positional_db(batch, has_batch, {"max_dz": None})
                    t.setdefault(f"ours (positional-db, batch of {BATCH})", []).append(
                        (time.perf_counter() - start) / BATCH)
                for T, xy, yaw in cases:
                    for _ in range(5):
                        for name, f in ours.items():
                            start = time.perf_counter()
                            f(T)
                            t[name].append(time.perf_counter() - start)
                    start = time.perf_counter()
                    shapely_block(xy, yaw, 16)
                    t["shapely 16"].append(time.perf_counter() - start)
                ref = np.median(t["shapely 16"])
                row = ", ".join(f"{name} {1000 * np.median(ts):6.2f} ({ref / np.median(ts):5.1f}x faster)"
                                for name, ts in t.items() if name != "shapely 16")
                print(f"  {n} threads, {load_label(load):<24} shapely 16 {1000 * ref:6.1f}; {row}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--blocks", type=int, default=2)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    parser.add_argument("--loads", type=int, nargs="+", default=[0, 2],
                        help="threads of a busy second process (0: idle)")
    args = parser.parse_args()
    main(args.blocks, tuple(args.threads), tuple(args.loads))
