"""Spread of the main job's numbers over runs with different seeds: mean, range and the 95 %
interval of the mean per cell.

Each `pipelines.lamar_localize --seed S` run generates its own synthetic scene (the scene seed)
and seeds its labels and RANSAC with S, so the spread over seeds says how much a headline number
depends on the draw of the scene. One command runs the main job once per seed, into the same
`--outputs` (what does not depend on the seed is shared), and prints the table:

    python -m pipelines.seed_spread --seeds 0 1 2 3 4 [-- FLAGS OF pipelines.lamar_localize]

or once per training seed on one scene (`--train_seeds`: everything but the training and what
follows it is shared), which says how much a number depends on the draw of the training:

    python -m pipelines.seed_spread --train_seeds 0 1 2 3 4 [-- FLAGS OF pipelines.lamar_localize]

or reads the results.json of runs made before:

    python -m pipelines.seed_spread outputs/results/synthetic-default-seed{0,1,2}/results.json

Both print, per re-ranker and device, `mean ±t [min, max]` of top-1 / top-10 recall at both pose
thresholds, of mAP@10 and of R@10 (±t: half the 95 % Student t interval of the mean over the
runs), and the same for each re-ranker's difference to `none` run by run (rows `<name> - none`,
paired by run); then the 95 % prediction interval of each cell, where one more run of the same
kind (another seed, or the same command on another machine) is expected to land, and with
`--compare RUN.json ...` the cells of other runs outside it. With `--baseline RESULTS.json ...`
(the runs of another conf, e.g. the training before a change, over its own seeds) it also prints
each cell's mean minus the baseline's mean with Welch's 95 % t interval, the cells more than
`--margin` points below the baseline's mean, and how often an equally good conf would have none
(with 5 runs a side a few points of shortfall are chance). `--output` writes the table as JSON
(with `--seeds` by default into `--outputs`) and beside it a PNG of every cell's mean and
intervals.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from gcsa_hloc import logger, report
from gcsa_hloc.errors import (FormatError, UserError, command, existing_file, finite_float,
                              output_file, positive)
from gcsa_hloc.evaluate import POSE_THRESHOLDS
from gcsa_hloc.intervals import (difference_interval, lowest_difference_if_equal,
                                 prediction_interval, seed_interval)
from pipelines import lamar_localize

# cell label -> (top-k, threshold name) of the results' localization entries
CELLS = {f"{top} {report.pose_label(*POSE_THRESHOLDS[th])}": (top, th)
         for top, th in (("top1", "5deg_1m"), ("top10", "5deg_1m"), ("top1", "1deg_10cm"),
                         ("top10", "1deg_10cm"))}
RETRIEVAL_CELLS = {"mAP@10": "map@10", "R@10": "recall@10"}  # cell label -> retrieval key
MINUS_NONE = " - none"  # suffix of the rows of differences to `none`


def read_results(path: Path) -> dict:
    """A results.json of `pipelines.lamar_localize`; FormatError naming it otherwise."""
    existing_file("results", path)
    results = report.read_json(path)
    if results is None or not isinstance(results.get("rerankers"), dict):
        raise FormatError(f"{path} is not the results.json of a lamar_localize run.")
    return results


def cell_values(results: dict) -> dict[tuple[str, str, str], float]:
    """{(re-ranker, device, cell): value} of one run: the CELLS, mAP@10 and R@10 in percent,
    and each other re-ranker's difference to `none` as re-ranker `<name> - none`."""
    out = {}
    for name, entry in results["rerankers"].items():
        for device, loc in entry["localization"].items():
            for cell, (top, th) in CELLS.items():
                if top in loc:
                    out[(name, device, cell)] = loc[top][th]
        for device, retrieval in (entry.get("retrieval") or {}).items():
            for cell, key in RETRIEVAL_CELLS.items():
                if key in retrieval:
                    out[(name, device, cell)] = retrieval[key]
    differences = {(name + MINUS_NONE, device, cell): value - out[("none", device, cell)]
                   for (name, device, cell), value in out.items()
                   if name != "none" and ("none", device, cell) in out}
    return {**out, **differences}


def spread(paths: Sequence[Path]) -> dict[str, dict[str, dict[str, dict]]]:
    """{re-ranker: {device: {cell: {mean, min, max, std, ci95, predict95}}}} over the runs of
    `paths` (ci95: the 95 % t interval of the mean; predict95: the 95 % prediction interval of
    one more run, cut to the values a percentage or a difference of two can take), for the
    cells that every run has (runs with more re-rankers add none)."""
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
        lowest = -100.0 if name.endswith(MINUS_NONE) else 0.0
        out.setdefault(name, {}).setdefault(device, {})[cell] = {
            "mean": float(values.mean()), "min": float(values.min()), "max": float(values.max()),
            "std": float(values.std(ddof=1)), "ci95": seed_interval(values).bounds,
            "predict95": np.clip(prediction_interval(values).bounds, lowest, 100.0).tolist()}
    return out


def check_baseline(paths: Sequence[Path], baseline: Sequence[Path]) -> None:
    """Refuse a `--baseline` of fewer than two runs, or one that is a run of the spread itself
    (its files are read where they are used)."""
    if not baseline:
        return
    if len(baseline) < 2:
        raise UserError("--baseline: give at least two results.json files (one per seed).")
    shared = sorted(set(map(Path, paths)) & set(map(Path, baseline)))
    if shared:
        raise UserError(f"--baseline: {shared[0]} is also one of the runs of the spread.")


def baseline_cells(table: dict) -> Iterator[tuple[str, str, str, dict]]:
    """(re-ranker, device, cell, statistics) of every cell with a baseline (`add_baseline`),
    the re-rankers' own cells only, not their differences to `none`."""
    for name, devices in table.items():
        for device, cells in devices.items():
            for cell, stats in cells.items():
                if "difference" in stats and not name.endswith(MINUS_NONE):
                    yield name, device, cell, stats


def add_baseline(table: dict, paths: Sequence[Path], baseline: Sequence[Path]) -> np.ndarray:
    """Add to each cell of `table` (the spread of `paths`) that the runs of `baseline` share
    the baseline's mean and `difference`: mean - baseline mean with Welch's 95 % t interval
    (`difference_ci95`), the two sets of runs independent (their own seeds). Returns draws of
    the lowest difference over the re-rankers' cells (not those to `none`) were both confs
    equally good (`intervals.lowest_difference_if_equal`)."""
    check_baseline(paths, baseline)
    runs, base = ([cell_values(read_results(Path(p))) for p in ps] for ps in (paths, baseline))
    for name, devices in table.items():
        for device, cells in devices.items():
            for cell, stats in cells.items():
                key = (name, device, cell)
                if all(key in run for run in base):
                    diff = difference_interval([run[key] for run in runs],
                                               [run[key] for run in base])
                    stats.update(baseline_mean=float(np.mean([run[key] for run in base])),
                                 difference=diff.value, difference_ci95=diff.bounds)
    compared = [(name, device, cell) for name, device, cell, _ in baseline_cells(table)]
    if not compared:
        raise UserError(f"--baseline: its runs share no cell with {[str(p) for p in paths]}.")
    return lowest_difference_if_equal([[run[k] for k in compared] for run in runs],
                                      [[run[k] for k in compared] for run in base])


def below_baseline(table: dict, margin: float) -> tuple[int, list[tuple[str, str, str, dict]]]:
    """How many cells of the re-rankers (not their differences to `none`) have a baseline, and
    those whose mean is more than `margin` points below the baseline's mean."""
    cells = list(baseline_cells(table))
    return len(cells), [c for c in cells if c[3]["difference"] < -margin]


def format_baseline(table: dict, baseline: Sequence[Path], margin: float, lowest: np.ndarray
                    ) -> str:
    """The table of each cell's mean minus the baseline's ±Welch t, the cells more than
    `margin` below the baseline's mean, and how often an equally good conf would pass that
    (`lowest`: draws of its lowest difference, `add_baseline`)."""
    compared, below = below_baseline(table, margin)
    lines = [f"Mean minus the mean of the baseline's {len(baseline)} runs "
             f"({', '.join(map(str, baseline))}) ±t: half Welch's 95 % t interval:",
             _cell_table(table, lambda stats, sign: report.with_interval(
                 stats["difference"], stats["difference_ci95"], True)
                 if "difference" in stats else "-"),
             f"{compared - len(below)} of {compared} cells at least the baseline's mean "
             f"- {margin:g}" + (", below it:" if below else ".")]
    lines += [f"  {name:<13} {device:<10} {cell:<14} {stats['mean']:6.1f} against "
              f"{stats['baseline_mean']:.1f}" for name, device, cell, stats in below]
    lines.append(format_chance(*pass_chance(lowest, margin), margin))
    return "\n".join(lines)


def pass_chance(lowest: np.ndarray, margin: float) -> tuple[float, float]:
    """From draws of an equally good conf's lowest difference over the cells
    (`intervals.lowest_difference_if_equal`): the probability that no cell is below -`margin`,
    and the margin it meets with probability 0.95."""
    return float(np.mean(lowest >= -margin)), float(np.quantile(-lowest, 0.95))


def format_chance(probability: float, margin95: float, margin: float,
                  bound: str = "the baseline's mean - ", again: str = "its mean - ") -> str:
    """The line saying how often an equally good conf passes (`pass_chance`), the bound of a
    cell written as `bound` + margin (`again` the second time)."""
    return (f"An equally good conf (the same means; these runs' spreads and correlations, "
            f"normal) has every cell at least {bound}{margin:g} with probability "
            f"{probability:.2f}, and at least {again}{margin95:.1f} with probability 0.95.")


def format_spread(table: dict) -> str:
    """One line per re-ranker and device: `mean ±t [min, max]` per cell (±t: half the 95 % t
    interval of the mean); differences to `none` signed."""
    return _cell_table(table, spread_cell)


def format_prediction(table: dict) -> str:
    """One line per re-ranker and device: the 95 % prediction interval `[low, high]` of each
    cell; differences to `none` signed."""
    return _cell_table(table, lambda stats, sign: prediction_cell(stats["predict95"], sign))


def _cell_table(table: dict, cell_text: Callable[[dict, bool], str]) -> str:
    """The table of `spread`, one line per re-ranker and device, each cell as `cell_text`
    writes its statistics (signed in the rows of differences)."""
    cells = [*CELLS, *RETRIEVAL_CELLS]
    columns = [report.Column("re-ranker", 13, "<"), report.Column("device", 10, "<"),
               *(report.Column(c, len(c) + 2) for c in cells)]
    rows = [[name, device, *(cell_text(v, name.endswith(MINUS_NONE)) if v else "-"
                             for v in (values.get(c) for c in cells))]
            for name, devices in table.items() for device, values in devices.items()]
    return report.format_table(report.fit_widths(columns, rows), rows)


def prediction_cell(bounds: Sequence[float], sign: bool = False) -> str:
    """`[low, high]` of a prediction interval, signed for differences."""
    return f"[{report.format_number(bounds[0], sign)}, {report.format_number(bounds[1], sign)}]"


def spread_cell(stats: dict, sign: bool = False) -> str:
    """`mean ±t [min, max]` of one cell's statistics."""
    mean = report.with_interval(stats["mean"], stats["ci95"], sign)
    return f"{mean} [{stats['min']:.1f}, {stats['max']:.1f}]"


def outside_prediction(table: dict, values: dict[tuple[str, str, str], float]
                       ) -> tuple[int, list[tuple[str, str, str, float, list[float]]]]:
    """How many cells of one run (`cell_values`) `table` has, and those of them outside their
    95 % prediction interval: (re-ranker, device, cell, value, [low, high])."""
    compared, outside = 0, []
    for (name, device, cell), value in values.items():
        stats = table.get(name, {}).get(device, {}).get(cell)
        if stats is not None:
            compared += 1
            low, high = stats["predict95"]
            if not low <= value <= high:
                outside.append((name, device, cell, value, stats["predict95"]))
    return compared, outside


def format_comparison(path: Path, compared: int, outside: Sequence[tuple]) -> str:
    """One line for a compared run, then one per cell outside its prediction interval."""
    lines = [f"{path}: {compared - len(outside)} of {compared} cells inside their 95 % "
             "prediction interval" + (", outside:" if outside else ".")]
    lines += [f"  {name:<13} {device:<10} {cell:<14} {value:6.1f} not in "
              f"{prediction_cell(bounds, name.endswith(MINUS_NONE))}"
              for name, device, cell, value, bounds in outside]
    return "\n".join(lines)


def check_output(output: Path | None, inputs: Sequence[Path | str | None]) -> Path | None:
    """Refuse an `--output` (or the picture beside it) that is a folder or an input, or whose
    picture would replace the JSON itself; the picture's path."""
    if output is None:
        return None
    picture = Path(output).with_suffix(".png")
    if picture == Path(output):
        raise UserError(f"--output: {output} would be overwritten by its picture; give the "
                        "JSON's path (e.g. spread.json), the picture goes beside it as .png.")
    output_file("--output", output, inputs)
    output_file("--output", picture, inputs)
    return picture


def main(paths: Sequence[Path], output: Path | None = None, compare: Sequence[Path] = (),
         baseline: Sequence[Path] = (), margin: float = 1.0) -> dict:
    """Print the spread table of the runs, for each run of `compare` (e.g. the same command on
    another machine) the cells outside their prediction interval, and with `baseline` (the runs
    of another conf) each cell's difference to its mean; write the table as JSON to `output`
    if given."""
    picture = check_output(output, [*paths, *compare, *baseline])
    others = [cell_values(read_results(Path(p))) for p in compare]
    table = spread([Path(p) for p in paths])
    lowest = add_baseline(table, paths, baseline) if baseline else None
    print(f"Mean ±t [min, max] over {len(paths)} runs ({', '.join(map(str, paths))}); ±t: half "
          "the 95 % t interval of the mean:")
    print(format_spread(table))
    print("95 % prediction interval of one more run (another seed, or another machine's "
          "kernels): [low, high]:")
    print(format_prediction(table))
    for path, values in zip(compare, others):
        print(format_comparison(path, *outside_prediction(table, values)))
    if lowest is not None:
        print(format_baseline(table, baseline, margin, lowest))
    if output is not None:
        report.write_json(output, table)
        report.plot_spread(picture, table, [*CELLS, *RETRIEVAL_CELLS])
        logger.info("Wrote the spread to %s and its picture to %s.", output, picture)
    return table


def seed_json(args: argparse.Namespace, seed: int, flag: str = "--seed") -> Path:
    """The results.json of the run of `seed`: `--json` with `{seed}` filled in, or the main
    job's default (with `--scene_dir`, one scene for every seed, a `<scene>-seed<S>` folder;
    for `--train_seed`, a `train-seed<S>` folder in the scene's results)."""
    if args.json is not None:
        return Path(str(args.json).replace("{seed}", str(seed)))
    if flag == "--train_seed":
        scene = (Path(args.scene_dir).name if args.scene_dir is not None
                 else f"synthetic-{args.preset}-seed{args.seed}")
        return args.outputs / "results" / scene / f"train-seed{seed}" / "results.json"
    scene = (f"{Path(args.scene_dir).name}-seed{seed}" if args.scene_dir is not None
             else f"synthetic-{args.preset}-seed{seed}")
    return args.outputs / "results" / scene / "results.json"


def check_seeds(seeds: Sequence[int], main_argv: Sequence[str], flag: str = "--seed"
                ) -> argparse.Namespace:
    """Refuse seeds and main job flags that cannot give one run per seed; the parsed flags."""
    for seed in seeds:
        positive(f"{flag}s", seed, zero=True)
    if len(set(seeds)) < 2 or len(set(seeds)) < len(seeds):
        raise UserError(f"{flag}s: give at least two different seeds, got {list(seeds)}.")
    if any(a == flag or a.startswith(f"{flag}=") for a in main_argv):
        raise UserError(f"{flag}: {flag}s sets it; leave it out of the main job's flags.")
    args = lamar_localize.parse_args(main_argv)
    if args.json is not None and "{seed}" not in str(args.json):
        raise UserError(f"--json: every seed would write {args.json}; put {{seed}} in it.")
    return args


def run_seeds(seeds: Sequence[int], main_argv: Sequence[str], output: Path | None = None,
              flag: str = "--seed", compare: Sequence[Path] = (), baseline: Sequence[Path] = (),
              margin: float = 1.0) -> dict:
    """Run the main job once per seed of `flag` (`--seed`: scene, labels and RANSAC, or
    `--train_seed`) with the flags `main_argv` (in this process, into the same outputs), then
    print and write the spread of their results.json (and compare the runs of `compare`, and
    the spread with the runs of `baseline`)."""
    args = check_seeds(seeds, main_argv, flag)
    if output is None:
        scene = (Path(args.scene_dir).name if args.scene_dir is not None
                 else f"synthetic-{args.preset}")
        if flag == "--train_seed" and args.scene_dir is None:
            scene += f"-seed{args.seed}"
        seeds_text = "-".join(map(str, seeds))
        output = args.outputs / "results" / f"spread-{scene}-{flag[2:]}s{seeds_text}.json"
    paths = [seed_json(args, s, flag) for s in seeds]
    check_output(output, [args.scene_dir, *paths, *compare, *baseline])
    check_baseline(paths, baseline)
    for path in [*compare, *baseline]:
        read_results(Path(path))  # before the first run
    for seed, path in zip(seeds, paths):
        logger.info("Main job with %s %d into %s.", flag, seed, path)
        lamar_localize.main([*main_argv, flag, str(seed), "--json", str(path)])
    return main(paths, output, compare, baseline, margin)


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m pipelines.seed_spread RESULTS.json ...` or `--seeds S ...
    [-- MAIN JOB FLAGS]`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    split = argv.index("--") if "--" in argv else len(argv)
    own, main_argv = argv[:split], argv[split + 1:]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, nargs="*", help="results.json of each run")
    parser.add_argument("--seeds", type=int, nargs="+",
                        help="run the main job once per seed (its flags after --)")
    parser.add_argument("--train_seeds", type=int, nargs="+",
                        help="run the main job once per training seed (its flags after --)")
    parser.add_argument("--output", type=Path, help="the spread as JSON")
    parser.add_argument("--compare", type=Path, nargs="+", default=[],
                        help="results.json of other runs (e.g. on another machine): print their "
                        "cells outside the 95 %% prediction intervals")
    parser.add_argument("--baseline", type=Path, nargs="+", default=[],
                        help="results.json of the runs of another conf (e.g. the training before "
                        "a change, its own seeds): print each cell's mean minus theirs with "
                        "Welch's 95 %% interval")
    parser.add_argument("--margin", type=finite_float, default=1.0,
                        help="with --baseline, list the cells whose mean is more than this many "
                        "points below the baseline's (default 1)")
    args = parser.parse_args(own)
    positive("--margin", args.margin, zero=True)
    if args.seeds is not None and args.train_seeds is not None:
        parser.error("give either --seeds or --train_seeds")
    if args.train_seeds is not None:
        if args.results:
            parser.error("give either results.json files or --train_seeds, not both")
        return run_seeds(args.train_seeds, main_argv, args.output, "--train_seed", args.compare,
                         args.baseline, args.margin)
    if args.seeds is None:
        if main_argv:
            parser.error("flags after -- are the main job's: give them with --seeds")
        if not args.results:
            parser.error("give the results.json of each run, or --seeds")
        return main(args.results, args.output, args.compare, args.baseline, args.margin)
    if args.results:
        parser.error("give either results.json files or --seeds, not both")
    return run_seeds(args.seeds, main_argv, args.output, compare=args.compare,
                     baseline=args.baseline, margin=args.margin)


if __name__ == "__main__":
    cli()
