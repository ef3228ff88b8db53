"""The labels data model shared by training and evaluation.

A ground-truth .npz of `gcsa_hloc.ground_truth` (topk, labels, num_pos, query_names, db_names)
is read by `load_labels`; `load_table` turns labelled splits into a `Table` of every image's
descriptors (and side information) and one `Split` per file, rows of that table.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .errors import MissingInputError, UnknownNameError
from .errors import FormatError
from .io import list_h5_names, read_global_descriptors, read_npz
from .side_info import load_side_info

LABEL_KEYS = ("topk", "labels", "query_names", "db_names")


def load_labels(path: Path | str) -> dict[str, np.ndarray]:
    """Read and check a ground-truth .npz (topk, labels, num_pos, query_names, db_names);
    user errors naming the file."""
    path = Path(path)
    out = read_npz(path, "ground-truth file")
    missing = [k for k in LABEL_KEYS if k not in out]
    if missing:
        raise FormatError(f"Ground-truth file {path} lacks the arrays {missing}.")
    topk, labels = out["topk"], out["labels"]
    q, m = len(out["query_names"]), len(out["db_names"])
    if topk.dtype.kind not in "iu" or labels.dtype.kind not in "biu":
        raise FormatError(f"{path}: topk ({topk.dtype}) and labels ({labels.dtype}) must be "
                          "integer / boolean arrays.")
    if topk.ndim != 2 or labels.shape != topk.shape or len(topk) != q:
        raise FormatError(
            f"{path}: topk {topk.shape} and labels {labels.shape} must both be (Q, N) with "
            f"Q = {q} query names."
        )
    if topk.size and (topk.min() < 0 or topk.max() >= m):
        raise FormatError(f"{path}: topk holds indices outside [0, {m}) of db_names.")
    out["labels"] = labels.astype(bool)
    out["topk"] = topk.astype(np.int64)
    if "num_pos" not in out:
        out["num_pos"] = out["labels"].sum(1)
    elif out["num_pos"].shape != (q,):
        raise FormatError(f"{path}: num_pos has shape {out['num_pos'].shape}, expected ({q},).")
    out["query_names"] = out["query_names"].astype(str)
    out["db_names"] = out["db_names"].astype(str)
    return out


@dataclass
class Split:
    """A labelled split as rows of a `Table`: queries, their candidates in initial order."""

    path: str
    query: torch.Tensor       # (Q,) long
    candidates: torch.Tensor  # (Q, N) long
    labels: torch.Tensor      # (Q, N) bool
    num_pos: torch.Tensor     # (Q,) long, relevant images in the whole database

    @staticmethod
    def concat(splits: Sequence["Split"]) -> "Split":
        """All queries of `splits` in one split, candidates cut to the shortest list."""
        n = min(s.candidates.shape[1] for s in splits)
        return Split(
            " + ".join(s.path for s in splits),
            torch.cat([s.query for s in splits]),
            torch.cat([s.candidates[:, :n] for s in splits]),
            torch.cat([s.labels[:, :n] for s in splits]),
            torch.cat([s.num_pos for s in splits]),
        )


@dataclass
class Table:
    """Every image of some splits: names (sorted), descriptors (M, D), side information."""

    names: list[str]
    desc: torch.Tensor
    side: Any = None  # gcsa_hloc.side_info.SideInfo, rows aligned with names


def _to_device(side: Any, device: torch.device | str) -> Any:
    changes = {
        f.name: getattr(side, f.name).to(device)
        for f in dataclasses.fields(side)
        if isinstance(getattr(side, f.name), torch.Tensor)
    }
    return dataclasses.replace(side, **changes)


def load_table(
    gt_paths: Sequence[Path | str],
    global_descriptors: Sequence[Path | str],
    side_info: Path | str | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Table, list[Split]]:
    """Load labelled splits with the descriptors (and side info) of all their images.

    Raises an UnknownNameError (a ValueError) naming the ground-truth file if it names images
    that the descriptor files lack.
    """
    gts = [load_labels(p) for p in gt_paths]
    if isinstance(global_descriptors, (str, Path)):
        global_descriptors = [global_descriptors]
    available = set()
    for p in global_descriptors:
        if not Path(p).exists():
            raise MissingInputError(f"Global descriptor file {p} does not exist.")
        available.update(list_h5_names(p))
    for path, gt in zip(gt_paths, gts):
        used = np.union1d(gt["query_names"], gt["db_names"])
        missing = used[~np.isin(used, list(available))]
        if len(missing):
            raise UnknownNameError(
                f"The labels {path} name {len(missing)} image(s) missing from the global "
                f"descriptors {[str(p) for p in global_descriptors]}, e.g. {missing[:3].tolist()}:"
                " labels and descriptors come from different image lists."
            )
    names = np.unique(np.concatenate([np.union1d(g["query_names"], g["db_names"]) for g in gts]))
    _, desc = read_global_descriptors(global_descriptors, names.tolist())
    side = None
    if side_info is not None:
        side = _to_device(load_side_info(Path(side_info), names.tolist()), device)
    splits = []
    for path, gt in zip(gt_paths, gts):
        db_rows = np.searchsorted(names, gt["db_names"])
        splits.append(Split(
            str(path),
            torch.from_numpy(np.searchsorted(names, gt["query_names"])).to(device),
            torch.from_numpy(db_rows[gt["topk"]]).to(device),
            torch.from_numpy(gt["labels"]).to(device),
            torch.from_numpy(gt["num_pos"].astype(np.int64)).to(device),
        ))
    table = Table(names.tolist(), torch.from_numpy(desc).to(device), side)
    return table, splits
