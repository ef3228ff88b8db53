"""Judge a speed lever by seed means (issue 17's statistics): for every cell of a re-ranker, the
5-seed mean of the lever's runs against the 95 % t interval of today's runs on the same seeds,
and the paired difference lever - today (seed by seed) with its t interval.

    python -m benchmarks.dev.lever_table --today OUT/res/base-seed{0..4}.json \
        --lever OUT/res/lgfast-seed{0..4}.json [--reranker gcsa]

The results.json files are `pipelines.seed_spread --json .../NAME-seed{seed}.json` runs; both
lists in the same seed order. A lever passes where its mean lies inside today's interval in
every cell.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from gcsa_hloc import report
from gcsa_hloc.errors import UserError, command
from gcsa_hloc.intervals import seed_interval
from pipelines.seed_spread import CELLS, RETRIEVAL_CELLS, cell_values, read_results


def lever_rows(today: Sequence[Path], lever: Sequence[Path], reranker: str) -> list[list[str]]:
    """One row per device and cell of `reranker`: today's mean [interval], the lever's mean,
    whether it is inside, and the paired difference ±t."""
    if len(today) != len(lever) or len(today) < 2:
        raise UserError("give the same number (>= 2) of runs for --today and --lever")
    runs = [[cell_values(read_results(p)) for p in paths] for paths in (today, lever)]
    rows = []
    keys = [k for k in runs[0][0] if k[0] == reranker and all(k in r for rs in runs for r in rs)]
    if not keys:  # else every cell of nothing would pass
        raise UserError(f"--reranker: {reranker} is in no cell that all the runs share")
    order = {c: i for i, c in enumerate([*CELLS, *RETRIEVAL_CELLS])}
    for _, device, cell in sorted(keys, key=lambda k: (k[1], order[k[2]])):
        base, new = (np.array([r[(reranker, device, cell)] for r in rs]) for rs in runs)
        now, diff = seed_interval(base), seed_interval(new - base)
        inside = now.bounds[0] <= new.mean() <= now.bounds[1]
        rows.append([device, cell, report.with_interval(now.value, now.bounds),
                     f"[{now.bounds[0]:.1f}, {now.bounds[1]:.1f}]", f"{new.mean():.1f}",
                     "yes" if inside else "NO", report.with_interval(diff.value, diff.bounds, True)])
    return rows


def main(today: Sequence[Path], lever: Sequence[Path], reranker: str) -> bool:
    """Print the table; whether the lever's mean is inside today's interval in every cell."""
    rows = lever_rows(today, lever, reranker)
    columns = [report.Column(c, len(c) + 2, "<" if i < 2 else ">") for i, c in enumerate(
        ("device", "cell", "today ±t", "today 95 %", "lever", "inside", "lever - today ±t"))]
    print(f"{reranker}: {len(today)} runs each, paired by seed")
    print(report.format_table(report.fit_widths(columns, rows), rows))
    return all(row[5] == "yes" for row in rows)


@command
def cli(argv: Sequence[str] | None = None) -> bool:
    """Entry point; bad input (a missing or foreign results.json) ends in one `error:` line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--today", type=Path, nargs="+", required=True)
    parser.add_argument("--lever", type=Path, nargs="+", required=True)
    parser.add_argument("--reranker", default="gcsa")
    args = parser.parse_args(argv)
    passed = main(args.today, args.lever, args.reranker)
    print("the lever's mean is inside today's interval in every cell" if passed
          else "the lever's mean leaves today's interval in some cell")
    return passed


if __name__ == "__main__":
    cli()
