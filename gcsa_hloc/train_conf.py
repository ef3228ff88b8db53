"""Training confs: hloc-style flat dicts, a user's conf merged over `default_conf`.

A training conf is one flat dict everywhere: the named `CONFS`, one CLI flag per entry
(`--K1`, `--epochs`, ...), what the training code reads (`conf["K1"]`), the `train_conf` of a
checkpoint and the key of the pipeline's training step. `check_conf` merges a conf over
`default_conf` and validates it, once, in `train.main`.
"""
from __future__ import annotations

import argparse
import copy
import json
from typing import Any

from .affinity import AFFINITIES, check_names
from .affinity import check_conf as check_affinity_conf
from .errors import UserError, about, finite_float, positive

# the paper's LaMAR conf; its order is the order of the entries of every merged conf
default_conf: dict[str, Any] = dict(
    affinities=["positional-db", "radio"],
    affinity_conf={},  # overrides of affinity.DEFAULT_CONF (FoV radius, ...); LaMAR defaults
    # stage 1: W alone
    K1=255, proj_dim=512, input_dropout1=0.2, weight_decay1=0.0, epochs1=10,
    # stage 2: GNN with W frozen
    K=127, L=127, output_dim=512, num_heads=8, num_layers=1,
    input_dropout=0.7, attn_dropout=0.7, radio_dropout=0.7, weight_decay=1e-4, epochs=10,
    query_radio_dropout=0.0,  # ours: P(a training query loses all its radio), 0 in the paper
    ensemble=1,  # ours: members of stage 2 (shared input, own Wbar and layers, mean scores)
    # both stages
    lr=1e-4, lr_decay=0.9, batch_size=32, num_bins=20, self_positive=True, amp=True, seed=0,
    val_batch_size=256,
    # ours: the final model of a stage is the mean of the weights of its last `average_epochs`
    # epochs (at most all of them; 0: the epoch of best validation mAP@10, the paper's rule)
    average_epochs=0,
    # CSA baseline (--method csa): CSA's temperature and loss weight
    csa_temperature=2.0, csa_alpha=0.5,
)
CONFS: dict[str, dict[str, Any]] = {
    "lamar": default_conf,
    "msls": {
        **default_conf, "affinities": ["positional-db", "heading"],
        "affinity_conf": {"radius": 50.0, "max_dz": None}, "K": 319, "L": 127,
        "output_dim": 768, "num_heads": 12, "input_dropout": 0.2, "attn_dropout": 0.2,
        "radio_dropout": 0.0, "weight_decay": 0.0, "epochs": 5,
    },
    # The synthetic default on 2 CPU cores. W is the identity (proj_dim None: no stage 1): on a
    # map of a few hundred images a learned W memorises the map and, frozen, costs stage 2 its
    # accuracy (docs/training-stability.md); stage 2 is regularised harder (weight decay 0.05).
    "cpu": {
        **default_conf, "proj_dim": None, "K1": 64, "epochs1": 6,
        "K": 63, "L": 63, "output_dim": 128, "num_heads": 4,
        "input_dropout": 0.2, "attn_dropout": 0.2, "radio_dropout": 0.3, "weight_decay": 0.05,
        "query_radio_dropout": 0.15, "epochs": 14, "lr": 1e-3, "amp": False,
        # an ensemble of 4, each member the mean of its epochs 12-14: retraining gives a model
        # of the same quality (docs/training-stability.md)
        "average_epochs": 3, "ensemble": 4,
    },
    # maps of under ~100 images (the tiny preset: 27 training queries) on the CPU: the cpu conf
    # with small batches and enough epochs to converge, still seconds
    "small": {
        **default_conf, "proj_dim": None, "K1": 64, "epochs1": 6,
        "K": 15, "L": 15, "output_dim": 64, "num_heads": 4,
        "input_dropout": 0.2, "attn_dropout": 0.2, "radio_dropout": 0.3, "weight_decay": 0.05,
        "query_radio_dropout": 0.15, "epochs": 40, "batch_size": 8, "lr": 1e-3, "amp": False,
        "average_epochs": 5, "ensemble": 3,
    },
    "tiny": {  # tests and smoke runs on the tiny synthetic preset: seconds, not minutes
        **default_conf, "K1": 15, "proj_dim": 64, "epochs1": 2,
        "K": 15, "L": 15, "output_dim": 32, "num_heads": 2,
        "input_dropout": 0.1, "attn_dropout": 0.1, "radio_dropout": 0.3, "weight_decay": 1e-4,
        "query_radio_dropout": 0.15, "epochs": 3, "lr": 1e-3, "amp": False,
    },
}

# the cpu conf as it was before the ensemble: one model, the epoch of best validation mAP@10 of
# 12; the baseline that the ensemble's accuracy is measured against
CONFS["cpu_single"] = {**CONFS["cpu"], "epochs": 12, "average_epochs": 0, "ensemble": 1}

COUNTS = ("K1", "K", "L", "output_dim", "num_heads", "epochs", "epochs1", "batch_size", "ensemble",
          "val_batch_size", "num_bins", "lr", "lr_decay")
DROPOUTS = ("input_dropout1", "input_dropout", "attn_dropout", "radio_dropout",
            "query_radio_dropout")


def check_conf(conf: dict[str, Any]) -> dict[str, Any]:
    """`conf` merged over `default_conf` and validated, as a fresh dict: the conf training reads
    and checkpoints store (a UserError names the flag of an entry that cannot train)."""
    unknown = sorted(set(conf) - set(default_conf))
    if unknown:
        raise UserError(f"The training conf has the unknown entries {unknown}: its entries are "
                        "those of train_conf.default_conf.")
    conf = copy.deepcopy({**default_conf, **conf})
    for key in COUNTS:
        positive(f"--{key}", conf[key])
    positive("--proj_dim", conf["proj_dim"])
    positive("--num_layers", conf["num_layers"], zero=True)
    positive("--average_epochs", conf["average_epochs"], zero=True)
    positive("--weight_decay", conf["weight_decay"], zero=True)
    positive("--weight_decay1", conf["weight_decay1"], zero=True)
    for key in DROPOUTS:
        if not 0 <= conf[key] < 1:
            raise UserError(f"--{key} must be in [0, 1), not {conf[key]}.")
    if conf["L"] > conf["K"]:
        raise UserError(f"--L ({conf['L']}) must be <= --K ({conf['K']}).")
    if conf["output_dim"] % conf["num_heads"]:
        raise UserError(f"--output_dim ({conf['output_dim']}) must be divisible by --num_heads "
                        f"({conf['num_heads']}).")
    with about("--affinities"):
        check_names(conf["affinities"])
    with about("--affinity_conf"):
        check_affinity_conf(conf["affinity_conf"])
    conf["affinities"] = list(conf["affinities"])
    return conf


def _parse_value(text: str, like: Any) -> Any:
    if isinstance(like, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
        return text.lower() in ("true", "1")
    return type(like)(text)


def _json_dict(text: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON dict, got {text!r}")
    return value


def add_conf_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per conf entry, each overriding the named conf (`--conf`) when given."""
    parser.add_argument("--affinities", nargs="*", choices=AFFINITIES, default=None,
                        help="side affinities (none = visual only); default from --conf")
    parser.add_argument("--affinity_conf", type=_json_dict, default=None,
                        help='JSON overrides of affinity.DEFAULT_CONF, e.g. \'{"radius": 50}\'')
    for key, value in default_conf.items():
        if key not in ("affinities", "affinity_conf"):
            kind = finite_float if isinstance(value, float) else (
                lambda t, v=value: _parse_value(t, v))
            parser.add_argument(f"--{key}", type=kind, default=None,
                                help=f"conf entry (lamar: {value})")


def conf_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The named conf (`args.conf`) with every flag that was given applied on top (flat)."""
    conf = copy.deepcopy(CONFS[args.conf])
    for key in conf:
        value = getattr(args, key, None)
        if value is not None:
            conf[key] = list(value) if key == "affinities" else value
    return conf
