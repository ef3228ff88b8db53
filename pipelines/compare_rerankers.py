"""The re-ranker comparison of the paper on a labelled split: GCSA variants against the rest.

Trains GCSA with each affinity set (visual only; + radio; + positional-db + radio), once more
with a learned projection W (stage 1, then stage 2 on top of it), and CSA, all with one
training conf on the map labels of a `pipelines.lamar_localize` run, then evaluates them with
every training-free re-ranker on the query_val labels (`gcsa_hloc.evaluate`: table, JSON, PNG).

    python -m pipelines.compare_rerankers --outputs outputs/synthetic-default-seed0

Inputs default to the files of that outputs folder (labels-fit/-select/-val, global
descriptors, side information); pass them explicitly where the folder holds several runs.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from gcsa_hloc import evaluate, logger, train

# table label -> (method, training conf overrides)
VARIANTS: dict[str, tuple[str, dict]] = {
    "csa": ("csa", {}),
    "gcsa visual": ("gcsa", {"affinities": []}),
    "gcsa +radio": ("gcsa", {"affinities": ["radio"]}),
    "gcsa +pos+radio": ("gcsa", {"affinities": ["positional-db", "radio"]}),
    "gcsa W+pos+radio": ("gcsa", {"affinities": ["positional-db", "radio"], "proj_dim": 256}),
}


def find_one(folder: Path, pattern: str) -> Path:
    """The single file of `folder` matching `pattern`; ValueError if there are none or several."""
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        raise ValueError(f"{folder} holds {len(found)} files {pattern} ({[p.name for p in found]}): "
                         "pass the file explicitly.")
    return found[0]


def main(
    outputs: Path,
    fit: Path | None = None,
    select: Path | None = None,
    val: Path | None = None,
    global_descriptors: Path | None = None,
    side_info: Path | None = None,
    train_conf: str = "cpu",
    variants: Sequence[str] | None = None,
) -> dict:
    """Train the variants (cached in outputs/compare/) and return evaluate.main's report."""
    outputs = Path(outputs)
    fit = fit or find_one(outputs, "labels-fit-*.npz")
    select = select or find_one(outputs, "labels-select-*.npz")
    val = val or find_one(outputs, "labels-val-*.npz")
    global_descriptors = global_descriptors or find_one(outputs, "global-*.h5")
    side_info = side_info or find_one(outputs, "side-info-*.h5")
    fitted = train.fit_to_labels(train.CONFS[train_conf], fit)
    unknown = sorted(set(variants or ()) - set(VARIANTS))
    if unknown:
        raise ValueError(f"Unknown variants {unknown}; choose from {sorted(VARIANTS)}.")
    checkpoints = {}
    for label in variants or VARIANTS:
        method, overrides = VARIANTS[label]
        conf = {**fitted, **overrides}
        out = outputs / "compare" / f"{train_conf}-{label.replace(' ', '_').replace('+', 'p')}"
        logger.info("Training %s into %s.", label, out)
        checkpoints[label] = train.main(conf, fit, [select], [global_descriptors], out,
                                        side_info=side_info, method=method)
        stage1 = out / "stage1" / "best.pt"  # absent where W is the identity
        if method == "gcsa" and stage1.exists():
            checkpoints[f"{label} (stage 1 only)"] = stage1
    return evaluate.main([val], [global_descriptors], outputs / "compare" / f"{train_conf}.json",
                         side_info=side_info, checkpoints=checkpoints)


def cli(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outputs", type=Path, required=True,
                        help="outputs folder of one scene of pipelines.lamar_localize")
    parser.add_argument("--fit", type=Path, help="training labels (default: labels-fit-*.npz)")
    parser.add_argument("--select", type=Path, help="checkpoint-selection labels (labels-select-*)")
    parser.add_argument("--val", type=Path, help="evaluation labels (default: labels-val-*.npz)")
    parser.add_argument("--global_descriptors", type=Path)
    parser.add_argument("--side_info", type=Path)
    parser.add_argument("--train_conf", default="cpu", choices=sorted(train.CONFS))
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS))
    args = parser.parse_args(argv)
    try:
        return main(args.outputs, args.fit, args.select, args.val, args.global_descriptors,
                    args.side_info, args.train_conf, args.variants)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from e


if __name__ == "__main__":
    cli()
