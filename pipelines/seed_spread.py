"""Spread of the main job's numbers over runs with different seeds: mean and range per cell.

Each `pipelines.lamar_localize --seed S` run generates its own synthetic scene (the scene seed)
and seeds its labels, training and RANSAC with S, so the spread over seeds says how much a
headline number depends on the draw of the scene and of the training:

    python -m pipelines.seed_spread outputs/results/synthetic-default-seed{0,1,2}/results.json

prints, per re-ranker and device, `mean [min, max]` of top-1 / top-10 recall at (5°, 1 m) and
of mAP@10, and writes the same as JSON with `--output`.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from gcsa_hloc import logger, report
from gcsa_hloc.errors import FormatError, UserError, command, existing_file, output_file
from gcsa_hloc.evaluate import POSE_THRESHOLDS

# cell label -> (top-k, threshold name) of the results' localization entries
CELLS = {f"{top} {report.pose_label(*POSE_THRESHOLDS[th])}": (top, th)
         for top, th in (("top1", "5deg_1m"), ("top10", "5deg_1m"), ("top1", "1deg_10cm"))}


def read_results(path: Path) -> dict:
    """A results.json of `pipelines.lamar_localize`; FormatError naming it otherwise."""
    existing_file("results", path)
    results = report.read_json(path)
    if results is None or not isinstance(results.get("rerankers"), dict):
        raise FormatError(f"{path} is not the results.json of a lamar_localize run.")
    return results


def cell_values(results: dict) -> dict[tuple[str, str, str], float]:
    """{(re-ranker, device, cell): value} of one run: the CELLS and mAP@10, in percent."""
    out = {}
    for name, entry in results["rerankers"].items():
        for device, loc in entry["localization"].items():
            for cell, (top, th) in CELLS.items():
                if top in loc:
                    out[(name, device, cell)] = loc[top][th]
            retrieval = (entry.get("retrieval") or {}).get(device)
            if retrieval is not None:
                out[(name, device, "mAP@10")] = retrieval["map@10"]
    return out


def spread(paths: Sequence[Path]) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """{re-ranker: {device: {cell: {mean, min, max}}}} over the runs of `paths`, for the cells
    that every run has (runs with more re-rankers add none)."""
    if len(paths) < 2:
        raise UserError("Give at least two results.json files (one per seed).")
    runs = [cell_values(read_results(p)) for p in paths]
    keys = [k for k in runs[0] if all(k in run for run in runs[1:])]
    if not keys:
        raise UserError(f"The runs {[str(p) for p in paths]} have no re-ranker and device in "
                        "common.")
    out: dict = {}
    for name, device, cell in keys:
        values = np.array([run[(name, device, cell)] for run in runs])
        out.setdefault(name, {}).setdefault(device, {})[cell] = {
            "mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}
    return out


def format_spread(table: dict) -> str:
    """One line per re-ranker and device: `mean [min, max]` per cell."""
    cells = [*CELLS, "mAP@10"]
    columns = [report.Column("re-ranker", 13, "<"), report.Column("device", 10, "<"),
               *(report.Column(c, 22) for c in cells)]
    rows = [[name, device, *(f"{v['mean']:.1f} [{v['min']:.1f}, {v['max']:.1f}]" if v else "-"
                             for v in (values.get(c) for c in cells))]
            for name, devices in table.items() for device, values in devices.items()]
    return report.format_table(columns, rows)


def main(paths: Sequence[Path], output: Path | None = None) -> dict:
    """Print the spread table of the runs; write it as JSON to `output` if given."""
    output_file("--output", output, list(paths))
    table = spread([Path(p) for p in paths])
    print(f"Mean [min, max] over {len(paths)} runs ({', '.join(map(str, paths))}):")
    print(format_spread(table))
    if output is not None:
        report.write_json(output, table)
        logger.info("Wrote the spread to %s.", output)
    return table


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m pipelines.seed_spread RESULTS.json ...`."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, nargs="+", help="results.json of each run")
    parser.add_argument("--output", type=Path, help="the spread as JSON")
    args = parser.parse_args(argv)
    return main(args.results, args.output)


if __name__ == "__main__":
    cli()
