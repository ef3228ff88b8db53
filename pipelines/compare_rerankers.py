"""The re-ranker comparison of the paper on a labelled split: GCSA variants against the rest.

Trains GCSA with each affinity set (visual only; + radio; + positional-db + radio), once more
with a learned projection W (stage 1, then stage 2 on top of it), and CSA, all with one
training conf on the map labels of a `pipelines.lamar_localize` run, then evaluates them with
every training-free re-ranker on the query_val labels (`gcsa_hloc.evaluate`: table, JSON, PNG).

    python -m pipelines.compare_rerankers --results outputs/results/synthetic-default-seed0/results.json

The inputs default to the step folders that run recorded in its results.json (labels-fit /
-select of its map labels, its val labels, global descriptors and side information); the
trained variants and the report go to `compare/` beside the results.json.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from gcsa_hloc import evaluate, logger, report, train, train_inputs
from gcsa_hloc.errors import (FormatError, UnknownNameError, UserError, command, existing_dir,
                              existing_file, output_dir, output_file, positive)
from gcsa_hloc.train_conf import CONFS as TRAIN_CONFS

# table label -> (method, training conf overrides)
VARIANTS: dict[str, tuple[str, dict]] = {
    "csa": ("csa", {}),
    "gcsa visual": ("gcsa", {"affinities": []}),
    "gcsa +radio": ("gcsa", {"affinities": ["radio"]}),
    "gcsa +pos+radio": ("gcsa", {"affinities": ["positional-db", "radio"]}),
    "gcsa W+pos+radio": ("gcsa", {"affinities": ["positional-db", "radio"], "proj_dim": 256}),
}


INPUTS = ("fit", "select", "val", "global_descriptors", "side_info")


def run_inputs(results: Path, outputs: Path | None = None) -> dict[str, Path]:
    """The labels, descriptors and side info of a lamar_localize run, from its results.json
    (step folders relative to the run's outputs root, by default three levels above it)."""
    results = Path(results)
    existing_file("--results", results)
    existing_dir("--outputs", outputs)
    steps = (report.read_json(results) or {}).get("steps")
    if not isinstance(steps, dict) or not all(isinstance(v, str) for v in steps.values()):
        raise FormatError(f"--results: {results} is not the results.json of a lamar_localize "
                          "run (no 'steps' entry of step folders; emptied or truncated?).")
    missing = sorted({"labels_train", "labels_val", "global", "side_info"} - set(steps))
    if missing:
        raise UserError(f"--results: the run of {results} has no {missing} step: run it with a "
                        "learned re-ranker (gcsa or csa) on query sessions with ground truth.")
    root = Path(outputs) if outputs is not None else results.parents[2]
    return {"fit": root / steps["labels_train"] / "labels-fit.npz",
            "select": root / steps["labels_train"] / "labels-select.npz",
            "val": root / steps["labels_val"] / "labels.npz",
            "global_descriptors": root / steps["global"] / "global-feats.h5",
            "side_info": root / steps["side_info"] / "side_info.h5"}


def check_inputs(found: dict[str, Path]) -> None:
    """Refuse inputs that training or evaluation would fail on, before the first training:
    labels that do not load, descriptors or side info lacking a labelled image."""
    labels = [train_inputs.read_labels(found[k], f"--{k}") for k in ("fit", "select", "val")]
    names = train_inputs.labelled_images(labels)
    train_inputs.check_h5_images("--global_descriptors", [found["global_descriptors"]], names,
                          "global_descriptor")
    train_inputs.check_h5_images("--side_info", [found["side_info"]], names)


def main(
    results: Path,
    outputs: Path | None = None,
    train_conf: str = "cpu",
    variants: Sequence[str] | None = None,
    train_seed: int = 0,
    **inputs: Path | None,
) -> dict:
    """Train the variants (cached in compare/ beside `results`) and return evaluate.main's
    report; `inputs` (fit, select, val, global_descriptors, side_info) override the run's."""
    if train_conf not in TRAIN_CONFS:
        raise UnknownNameError(f"--train_conf: unknown conf {train_conf!r}; choose from "
                               f"{sorted(TRAIN_CONFS)}.")
    unknown = sorted(set(variants or ()) - set(VARIANTS))
    if unknown:
        raise UnknownNameError(f"--variants: unknown {unknown}; choose from {sorted(VARIANTS)}.")
    found = run_inputs(results, outputs)
    found.update({k: Path(v) for k, v in inputs.items() if v is not None})
    check_inputs(found)
    fit, select, val = found["fit"], found["select"], found["val"]
    global_descriptors, side_info = found["global_descriptors"], found["side_info"]
    fitted = train.fit_to_labels({**TRAIN_CONFS[train_conf], "seed": train_seed}, fit, "--fit")
    compare = Path(results).parent / "compare"
    seed = f"-seed{train_seed}" if train_seed else ""
    summary = compare / f"{train_conf}{seed}.json"
    output_dir("--results", compare)
    for path in (summary, summary.with_suffix(".png")):  # written last: refused before training
        output_file("--results", path, [results, *found.values()])
    checkpoints = {}
    for label in variants or VARIANTS:
        method, overrides = VARIANTS[label]
        conf = {**fitted, **overrides}
        out = compare / f"{train_conf}-{label.replace(' ', '_').replace('+', 'p')}{seed}"
        logger.info("Training %s into %s.", label, out)
        checkpoints[label] = train.main(conf, fit, [select], [global_descriptors], out,
                                        side_info=side_info, method=method)
        stage1 = out / "stage1" / "best.pt"  # absent where W is the identity
        if method == "gcsa" and stage1.exists():
            checkpoints[f"{label} (stage 1 only)"] = stage1
    return evaluate.main([val], [global_descriptors], summary, side_info=side_info,
                         checkpoints=checkpoints)


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m pipelines.compare_rerankers`."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, required=True,
                        help="results.json of a pipelines.lamar_localize run")
    parser.add_argument("--outputs", type=Path,
                        help="that run's --outputs (default: three levels above --results)")
    parser.add_argument("--fit", type=Path, help="training labels (default: the run's)")
    parser.add_argument("--select", type=Path, help="checkpoint-selection labels")
    parser.add_argument("--val", type=Path, help="evaluation labels")
    parser.add_argument("--global_descriptors", type=Path)
    parser.add_argument("--side_info", type=Path)
    parser.add_argument("--train_conf", default="cpu", choices=sorted(TRAIN_CONFS))
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS))
    parser.add_argument("--train_seed", type=int, default=0,
                        help="seed of every variant's training")
    args = parser.parse_args(argv)
    positive("--train_seed", args.train_seed, zero=True)
    return main(args.results, args.outputs, args.train_conf, args.variants, args.train_seed,
                **{k: getattr(args, k) for k in INPUTS})


if __name__ == "__main__":
    cli()
