"""Checks of a training's inputs before the first model is built.

Labels, hloc h5 files, the output folder, the device and a stage-1 checkpoint are refused with
a user error naming the flag, file or image; the pipelines check their files with the same
functions before their first step.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from . import logger
from .affinity import NEEDS
from .errors import UnknownNameError, UserError, about, existing_file, output_dir
from .io import h5_items, opened_h5
from .labels import load_labels


def read_labels(path: Path | str, flag: str | None = None) -> dict[str, np.ndarray]:
    """`labels.load_labels`, its user errors naming `flag`."""
    existing_file(flag or "labels", path)
    with about(flag):
        return load_labels(path)


def check_descriptor_conf(ckpt: dict, path: Path, descriptor_conf: dict) -> None:
    """Refuse a stage-1 checkpoint trained on other global descriptors than the data's."""
    found = ckpt.get("descriptor_conf")
    if ckpt["input_dim"] != descriptor_conf["dim"] or found not in (None, descriptor_conf):
        raise UserError(
            f"Checkpoint {path} was trained on descriptors {found or {'dim': ckpt['input_dim']}}, "
            f"the data are {descriptor_conf}: train on the same global descriptor conf."
        )


def labelled_images(labels: Sequence[dict[str, np.ndarray]]) -> list[str]:
    """Every query and database image of some ground-truth label sets, sorted."""
    return np.unique(np.concatenate([np.union1d(g["query_names"], g["db_names"])
                                     for g in labels])).tolist()


def check_h5_images(flag: str, paths: Sequence[Path], names: Sequence[str],
                    dataset: str | None = None, of: str = "the labels") -> None:
    """Refuse h5 files (hloc's layout, one group per image) that lack an image of `names`
    (or its `dataset`), naming the flag, the files and the first missing images."""
    items: dict[str, set[str]] = {}
    for path in paths:
        existing_file(flag, path)
        with about(flag), opened_h5(path) as fd:
            items.update(h5_items(fd))
    missing = [n for n in names if n not in items or (dataset and dataset not in items[n])]
    if missing:
        raise UnknownNameError(
            f"{flag}: {', '.join(map(str, paths))} lacks {f'the {dataset} of ' if dataset else ''}"
            f"{len(missing)} image(s) of {of}, e.g. {missing[:3]}: do both come from the same "
            "image list?")


def check_output(output: Path, method: str, inputs: dict[str, Sequence[Path | None]]) -> None:
    """Refuse an --output that is a file or whose checkpoints would replace an input."""
    output_dir("--output", output)
    written = [output / f"{method}.pt", *(output / s for s in ("stage1", "stage2", "csa"))]
    for flag, paths in inputs.items():
        for path in [p for p in paths if p is not None]:
            p = Path(path).resolve()
            if any(p == w.resolve() or w.resolve() in p.parents for w in written):
                raise UserError(f"--output: training into {output} would replace the input "
                                f"{flag} {path}; pass another --output.")


def absent_side_information(affinities: Sequence[str], side, path: Path) -> list[str]:
    """The affinities whose side information (pose, radio, heading) no image has, each kind
    dropped with one warning: an affinity of constants cannot help (a scene without WiFi/BT
    then trains on positions alone)."""
    dropped = [a for a in affinities if not bool(getattr(side, f"has_{NEEDS[a][0]}").any())]
    for need in sorted({NEEDS[a][0] for a in dropped}):
        what = "radio (WiFi/BT) measurement" if need == "radio" else need
        logger.warning("%s has no %s for any labelled image: training without the affinities %s.",
                       path, what, [a for a in dropped if NEEDS[a][0] == need])
    return dropped
