"""Per-query GCSA re-ranking time on CPU: visual only, +radio, +positional+radio.

LaMAR settings: K = L = 127, D = 4096 (NetVLAD) projected to D0 = 512, Dbar = 512, 8 heads,
1 layer, batches of 32 queries. The timed call is the whole re-ranker (`get_reranker("gcsa")`
from a checkpoint): side affinities from the side information plus the network. Side info is
synthetic: a 3-floor 60 m x 40 m building, each query's candidates spread around a few spots
(random headings, 300 radio sources, ~30 observed per image). `--worst_case` puts every
candidate within 2 r on one floor (every FoV pair evaluated exactly). Timings of the three
variants are interleaved in one run, at each torch thread count, idle and with a busy second
process (`--loads`: its threads); the reference pays 15x (TITAN V). A variant's ratio is the
median over the rounds of its time divided by visual-only's in the same round: a load that
changes between rounds changes both alike.

    python -m benchmarks.rerank_speed [--batches 12] [--worst_case] [--threads 1 2] [--loads 0 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from benchmarks.cpu_load import busy, load_label

from gcsa_hloc.affinity import positional_db, radio_affinity
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.rerank import get_reranker
from gcsa_hloc.side_info import DELTA_MAX, SideInfo

K = L = 127
D, D0, DBAR, HEADS, B = 4096, 512, 512, 8, 32
VARIANTS = {"visual": [], "+radio": ["radio"], "+positional+radio": ["positional-db", "radio"]}


def synthetic_side(num_images: int, worst_case: bool, gen: torch.Generator) -> SideInfo:
    """Poses, headings and radio descriptors of `num_images` synthetic images."""
    if worst_case:
        xy = torch.rand(num_images, 2, generator=gen) * 12.0
        z = torch.full((num_images,), 1.5)
    else:
        spots = torch.rand(num_images // 20 + 1, 2, generator=gen) * torch.tensor([60.0, 40.0])
        xy = spots[torch.arange(num_images) // 20] + 4 * torch.randn(num_images, 2, generator=gen)
        z = 1.5 + 3.5 * torch.randint(0, 3, (num_images,), generator=gen)
    yaw = torch.rand(num_images, generator=gen) * 2 * torch.pi
    T = torch.eye(4).repeat(num_images, 1, 1)
    f = torch.stack([yaw.cos(), yaw.sin(), torch.zeros_like(yaw)], -1)  # forward (camera z)
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(f)
    x = torch.linalg.cross(f, up)
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, torch.linalg.cross(f, x), f
    T[:, :2, 3], T[:, 2, 3] = xy, z
    V = 300
    radio = torch.full((num_images, V), DELTA_MAX)
    seen = torch.rand(num_images, V, generator=gen) < 0.1
    radio[seen] = (torch.rand(int(seen.sum()), generator=gen) * 80 + 1)
    return SideInfo(
        names=[f"db/{i}" for i in range(num_images)], cam_to_world=T,
        has_pose=torch.ones(num_images, dtype=torch.bool), heading=yaw,
        has_heading=torch.ones(num_images, dtype=torch.bool), radio=radio,
        has_radio=seen.any(1), intrinsics=torch.tensor([300.0, 300.0, 160.0, 120.0]).expand(num_images, 4),
        image_size=torch.tensor([320.0, 240.0]).expand(num_images, 2), vocabulary=[str(v) for v in range(V)],
    )


def time_steps(steps: dict, batches: int) -> dict[str, list[float]]:
    """Seconds per call of each step, interleaved so that load changes hit every step alike."""
    times = {label: [] for label in steps}
    with torch.no_grad():
        for step in steps.values():  # warm-up
            step()
        for _ in range(batches):
            for label, step in steps.items():
                start = time.perf_counter()
                step()
                times[label].append(time.perf_counter() - start)
    return times


def main(batches: int = 12, worst_case: bool = False, threads: tuple[int, ...] = (1, 2),
         loads: tuple[int, ...] = (0, 2)) -> dict[tuple[int, int], dict[str, float]]:
    gen = torch.Generator().manual_seed(0)
    n_img = B * (K + 1)
    side = synthetic_side(n_img, worst_case, gen)
    index = torch.arange(n_img).reshape(B, K + 1)  # query + K candidates per row
    desc = torch.nn.functional.normalize(torch.randn(B, K + 1, D, generator=gen), dim=-1)
    rerankers = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, aff in VARIANTS.items():
            aff_dim = sum(L if a.endswith("-db") else L + 1 for a in aff)
            torch.manual_seed(0)
            model = GCSA(D, D0, DBAR, K, L, 1, HEADS, aff_dim)
            path = Path(tmp) / f"{label}.pt"
            save_checkpoint(path, model, aff)
            rerankers[label] = get_reranker("gcsa", {"device": "cpu"}, path)
    pose, has = side.cam_to_world[index[:, 1:]], side.has_pose[index[:, 1:]]
    steps = {
        **{label: (lambda r=r: r(desc[:, 0], desc[:, 1:], side, index)) for label, r in rerankers.items()},
        "positional-db alone": lambda: positional_db(pose, has),
        "radio alone": lambda: radio_affinity(side.radio[index], side.has_radio[index]),
    }
    d = torch.cdist(pose[..., :2, 3], pose[..., :2, 3])
    dz = (pose[..., 2, 3, None] - pose[..., None, 2, 3]).abs()
    frac = float(((d <= 20) & (dz <= 3)).float().mean())
    print(f"CPU ({os.cpu_count()} cores), torch {torch.__version__}; batch {B}, K=L={K}, "
          f"D={D}->{D0}, Dbar={DBAR}, {HEADS} heads, {batches} batches; "
          f"{'worst-case' if worst_case else 'clustered'} poses: {100 * frac:.0f}% of the FoV pairs "
          "within 2r and 3 m height. Per query: median (best) ms; ratio: median of each "
          "round's time / visual's.")
    ratios = {}
    for load in loads:
        with busy(load):
            for n in threads:
                torch.set_num_threads(n)
                times = time_steps(steps, batches)
                median = {k: statistics.median(v) for k, v in times.items()}
                ratios[load, n] = {k: statistics.median(t / v for t, v in zip(ts, times["visual"]))
                                    for k, ts in times.items()}
                print(f"{n} torch threads, {load_label(load)}:")
                for label, ts in times.items():
                    ratio = (f"  {ratios[load, n][label]:4.2f}x visual"
                             if label in VARIANTS else "")
                    print(f"  {label:<20} {1000 * median[label] / B:7.2f} "
                          f"({1000 * min(ts) / B:7.2f}){ratio}")
    return ratios


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=12)
    parser.add_argument("--worst_case", action="store_true")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    parser.add_argument("--loads", type=int, nargs="+", default=[0, 2],
                        help="threads of a busy second process (0: idle)")
    args = parser.parse_args()
    main(args.batches, args.worst_case, tuple(args.threads), tuple(args.loads))
