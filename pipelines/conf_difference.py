"""How much a conf's runs differ from a baseline conf's runs on several scenes together.

`pipelines.seed_spread --baseline` sets one scene's runs of a conf (e.g. 5 training seeds)
against another conf's runs on the same scene. With 5 runs a side each cell's difference carries
a few points of chance, and a criterion such as "every cell at least the baseline's mean - 1"
fails for an equally good conf more often than it passes. The mean over S scenes of those
differences has about 1/sqrt(S) of that chance and rests on no single scene:

    python -m pipelines.conf_difference \\
        --runs A/train-seed{0,1,2,3,4}/results.json --baseline A0/{0,1,2,3,4}/results.json \\
        --runs B/train-seed{0,1,2,3,4}/results.json --baseline B0/{0,1,2,3,4}/results.json

Each `--runs` is paired with the `--baseline` in the same place (one pair per scene). For
every cell of the re-rankers (top-1 / top-10 at both thresholds, mAP@10 and R@10 per device;
not their differences to `none`) it prints each scene's mean minus the baseline's mean, the
mean of those over the scenes with Welch's 95 % t interval, the cells more than `--margin`
points below zero, and how often an equally good conf would have none (a normal model with
every set's covariance over its runs). `--output` writes it all as JSON.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from gcsa_hloc import logger, report
from gcsa_hloc.errors import UserError, command, finite_float, output_file, positive
from gcsa_hloc.intervals import lowest_mean_difference_if_equal, mean_difference_interval
from pipelines.seed_spread import (CELLS, MINUS_NONE, RETRIEVAL_CELLS, cell_values,
                                   format_chance, pass_chance, read_results)

Key = tuple[str, str, str]  # (re-ranker, device, cell)


def check_groups(runs: Sequence[Sequence[Path]], baselines: Sequence[Sequence[Path]]) -> None:
    """Refuse unpaired --runs and --baseline, a set of fewer than two runs, or a file in two
    sets."""
    if len(runs) != len(baselines):
        raise UserError(f"Give one --baseline per --runs (one pair per scene), got {len(runs)} "
                        f"--runs and {len(baselines)} --baseline.")
    seen: set[Path] = set()
    for pair in zip(runs, baselines):
        for flag, paths in zip(("--runs", "--baseline"), pair):
            if len(paths) < 2:
                raise UserError(f"{flag}: give at least two results.json files (one per seed), "
                                f"got {[str(p) for p in paths]}.")
            twice = sorted(seen & set(map(Path, paths)))
            if twice:
                raise UserError(f"{flag}: {twice[0]} is also a run of another set.")
            seen |= set(map(Path, paths))


def shared_cells(sets: Sequence[Sequence[dict[Key, float]]]) -> list[Key]:
    """The re-rankers' own cells (not their differences to `none`) that every run of every set
    has, by re-ranker and device in the first run's order, cells in the tables' order."""
    first = sets[0][0]
    names = dict.fromkeys(k[0] for k in first if not k[0].endswith(MINUS_NONE))
    devices = dict.fromkeys(k[1] for k in first)
    return [(n, d, c) for n in names for d in devices for c in [*CELLS, *RETRIEVAL_CELLS]
            if all((n, d, c) in run for runs in sets for run in runs)]


def difference(runs: Sequence[Sequence[Path]], baselines: Sequence[Sequence[Path]],
               margin: float = 1.0) -> dict:
    """Per shared cell, each scene's mean minus its baseline's mean and their mean over the
    scenes with Welch's 95 % t interval; the cells more than `margin` below zero; and, were the
    confs equally good, the probability that none is and the margin met with probability 0.95."""
    check_groups(runs, baselines)
    sets = [[cell_values(read_results(Path(p))) for p in paths]
            for pair in zip(runs, baselines) for paths in pair]
    keys = shared_cells(sets)
    if not keys:
        raise UserError("The runs and baselines share no re-ranker and device.")
    values = [np.array([[run[k] for k in keys] for run in s]) for s in sets]
    groups = list(zip(values[::2], values[1::2]))
    cells: dict = {}
    for i, (name, device, cell) in enumerate(keys):
        iv = mean_difference_interval([(a[:, i], b[:, i]) for a, b in groups])
        cells.setdefault(name, {}).setdefault(device, {})[cell] = {
            "per_scene": [float(a[:, i].mean() - b[:, i].mean()) for a, b in groups],
            "mean": iv.value, "ci95": iv.bounds}
    probability, margin95 = pass_chance(lowest_mean_difference_if_equal(groups), margin)
    below = [[name, device, cell] for name, device, cell in keys
             if cells[name][device][cell]["mean"] < -margin]
    return {"scenes": [{"runs": [str(p) for p in r], "baseline": [str(p) for p in b]}
                       for r, b in zip(runs, baselines)],
            "margin": margin, "cells": cells, "below": below,
            "pass_probability_if_equal": probability, "margin95_if_equal": margin95}


def format_difference(result: dict) -> str:
    """One line per cell: each scene's difference, their mean ±t (half Welch's 95 % t
    interval); then the cells below the margin and the chance line."""
    scenes = len(result["scenes"])
    columns = [report.Column("re-ranker", 13, "<"), report.Column("device", 10, "<"),
               report.Column("cell", 14, "<"),
               *(report.Column(f"scene {s + 1}", 9) for s in range(scenes)),
               report.Column("mean ±t", 12)]
    rows = [[name, device, cell, *(report.format_number(d, True) for d in stats["per_scene"]),
             report.with_interval(stats["mean"], stats["ci95"], True)]
            for name, devices in result["cells"].items() for device, per in devices.items()
            for cell, stats in per.items()]
    margin = result["margin"]
    lines = [f"Mean minus the baseline's mean, per scene and over the {scenes} scenes (±t: half "
             "Welch's 95 % t interval):",
             *(f"  scene {s + 1}: {len(g['runs'])} runs ({g['runs'][0]}, ...) against "
               f"{len(g['baseline'])} ({g['baseline'][0]}, ...)"
               for s, g in enumerate(result["scenes"])),
             report.format_table(report.fit_widths(columns, rows), rows),
             f"{len(rows) - len(result['below'])} of {len(rows)} cells' mean over the scenes at "
             f"least -{margin:g}" + (", below it: " + "; ".join(" ".join(c) for c in
                                                               result["below"])
                                    if result["below"] else "."),
             format_chance(result["pass_probability_if_equal"], result["margin95_if_equal"],
                           margin, "-", "-")]
    return "\n".join(lines)


def main(runs: Sequence[Sequence[Path]], baselines: Sequence[Sequence[Path]],
         margin: float = 1.0, output: Path | None = None) -> dict:
    """Print the difference of `runs` from `baselines` (one pair per scene) and write it as
    JSON to `output` if given."""
    if output is not None:
        output_file("--output", output, [p for paths in [*runs, *baselines] for p in paths])
    result = difference(runs, baselines, margin)
    print(format_difference(result))
    if output is not None:
        report.write_json(output, result)
        logger.info("Wrote the difference to %s.", output)
    return result


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m pipelines.conf_difference --runs ... --baseline ... ...`."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, nargs="+", action="append", required=True,
                        help="results.json of one scene's runs of the conf (once per scene)")
    parser.add_argument("--baseline", type=Path, nargs="+", action="append", required=True,
                        help="results.json of the same scene's runs of the baseline conf "
                        "(once per scene, in the order of --runs)")
    parser.add_argument("--margin", type=finite_float, default=1.0,
                        help="list the cells whose mean difference is below -margin (default 1)")
    parser.add_argument("--output", type=Path, help="the difference as JSON")
    args = parser.parse_args(argv)
    positive("--margin", args.margin, zero=True)
    return main(args.runs, args.baseline, args.margin, args.output)


if __name__ == "__main__":
    cli()
