"""Chunked top-k retrieval by global-descriptor similarity, with pair filters.

`topk_similar` never holds more than one (query chunk x database chunk) block of scores, so a
1M-image database runs in bounded memory (hloc's `pairs_from_retrieval` materialises the whole
Q x M matrix). Invalid pairs (self-matches, negative scores, a caller's mask such as same
subsession or disjoint frustums) are removed before the top-k; ties are broken by the lower
database index, so results do not depend on the chunking.
"""
from __future__ import annotations

import collections.abc
from pathlib import Path
from typing import Callable, Iterable, Sequence

import torch
from torch import Tensor

from .errors import MissingInputError, UnknownNameError, UserError
from .geometry import frustum_vertices, frustums_intersect
from .io import read_image_list

# invalid(query_rows (Qc,), db_rows (Mc,)) -> bool (Qc, Mc), True where a pair must be dropped.
InvalidFn = Callable[[Tensor, Tensor], Tensor]


def _sort_by_key(scores: Tensor, indices: Tensor) -> tuple[Tensor, Tensor]:
    """Sort rows by descending score, ties by ascending index (two stable sorts)."""
    order = torch.sort(indices, dim=1, stable=True).indices
    scores, indices = scores.gather(1, order), indices.gather(1, order)
    order = torch.sort(scores, dim=1, descending=True, stable=True).indices
    return scores.gather(1, order), indices.gather(1, order)


def _block_topk(
    scores: Tensor, k: int, exclude: Tensor | None, min_score: float | None
) -> tuple[Tensor, Tensor]:
    """Top k of each row of a score block by (score desc, column asc), without column
    `exclude[row]` (-1: none) and scores below `min_score`; -inf pads short rows.

    Only the top k + 2 are fetched (a spare for the excluded column, one more to see ties at
    the cut) and masked, never the whole block (boolean passes over a block are slow on CPU).
    Rows whose cut value ties with columns not fetched are redone exactly, one by one (rare).
    """
    fetch = min(k + 2, scores.shape[1])
    raw, indices = torch.topk(scores, fetch, dim=1)
    values = raw
    if exclude is not None:
        values = values.masked_fill(indices == exclude[:, None], -torch.inf)
    if min_score is not None:
        values = values.masked_fill(values < min_score, -torch.inf)
    values, indices = _sort_by_key(values, indices)
    values, indices = values[:, :k].contiguous(), indices[:, :k].contiguous()
    if fetch < scores.shape[1]:
        cut = values[:, -1]
        for row in torch.nonzero((raw[:, -1] == cut) & torch.isfinite(cut)).flatten().tolist():
            ties = torch.nonzero(scores[row] == cut[row]).flatten()
            if exclude is not None:
                ties = ties[ties != exclude[row]]
            keep = values[row] > cut[row]
            indices[row] = torch.cat([indices[row][keep], ties[: k - int(keep.sum())]])
    return values, indices


def topk_similar(
    query: Tensor,
    db: Tensor,
    k: int,
    invalid: InvalidFn | Tensor | None = None,
    chunk_size: int = 1024,
    db_chunk_size: int = 16384,
    min_score: float | None = 0.0,
    exclude: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Top-k database rows by dot product for each query row: (scores (Q, k'), indices (Q, k')).

    k' = min(k, M). Removed before the top-k: scores < `min_score` (hloc: 0), the database row
    `exclude[q]` of each query (e.g. its self-match, -1 for none: cheap) and pairs flagged by
    `invalid` (a (Q, M) bool tensor or a callable on row/column index vectors, applied to whole
    blocks). Rows with fewer valid pairs are padded with score -inf and index -1 at the end.
    Descending score, ties by ascending database index, whatever the chunking. Memory: one
    (chunk_size x db_chunk_size) block of scores at a time.
    """
    if query.dim() != 2 or db.dim() != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(
            f"Descriptors must be (Q, D) and (M, D) with the same D, got {tuple(query.shape)} "
            f"and {tuple(db.shape)}."
        )
    num_q, num_db = query.shape[0], db.shape[0]
    k = min(k, num_db)
    out_scores = torch.full((num_q, k), -torch.inf, dtype=torch.float32)
    out_indices = torch.full((num_q, k), -1, dtype=torch.long)
    if k <= 0 or num_q == 0:
        return out_scores, out_indices
    if isinstance(invalid, Tensor) and invalid.shape != (num_q, num_db):
        raise ValueError(f"The invalid mask must be {(num_q, num_db)}, got {tuple(invalid.shape)}.")
    for q0 in range(0, num_q, chunk_size):
        q1 = min(q0 + chunk_size, num_q)
        q = query[q0:q1].float()
        best_s = torch.empty(q1 - q0, 0)
        best_i = torch.empty(q1 - q0, 0, dtype=torch.long)
        for m0 in range(0, num_db, db_chunk_size):
            m1 = min(m0 + db_chunk_size, num_db)
            scores = q @ db[m0:m1].float().T
            if isinstance(invalid, Tensor):
                scores.masked_fill_(invalid[q0:q1, m0:m1].to(torch.bool), -torch.inf)
            elif invalid is not None:
                scores.masked_fill_(invalid(torch.arange(q0, q1), torch.arange(m0, m1)), -torch.inf)
            ex = None if exclude is None else exclude[q0:q1] - m0
            s, i = _block_topk(scores, min(k, m1 - m0), ex, min_score)
            best_s, best_i = _sort_by_key(torch.cat([best_s, s], 1), torch.cat([best_i, i + m0], 1))
            best_s, best_i = best_s[:, :k], best_i[:, :k]
        best_i[~torch.isfinite(best_s)] = -1
        out_scores[q0:q1], out_indices[q0:q1] = best_s, best_i
    return out_scores, out_indices


def drop_pairs(
    scores: Tensor, indices: Tensor, invalid: InvalidFn, chunk_size: int = 256
) -> tuple[Tensor, Tensor]:
    """Remove the pairs flagged by `invalid` from top-k lists (Q, k), keeping the order of
    the others; removed entries become -inf / -1 at the end of their row."""
    scores, indices = scores.clone(), indices.clone()
    for q0 in range(0, len(indices), chunk_size):
        rows = torch.arange(q0, min(q0 + chunk_size, len(indices)))
        idx = indices[rows]
        cols = torch.unique(idx[idx >= 0])
        if len(cols) == 0:
            continue
        drop = invalid(rows, cols).gather(1, torch.searchsorted(cols, idx.clamp(min=0)))
        drop &= idx >= 0
        s = scores[rows].masked_fill(drop, -torch.inf)
        keep_order = torch.sort(drop.to(torch.int8), dim=1, stable=True).indices
        scores[rows], indices[rows] = s.gather(1, keep_order), idx.masked_fill(drop, -1).gather(1, keep_order)
    return scores, indices


def self_match_index(query_names: Sequence[str], db_names: Sequence[str]) -> Tensor:
    """For each query, the database index with the same name (-1 if none): hloc's self-pairs,
    for `topk_similar(exclude=...)`."""
    lookup = {n: i for i, n in enumerate(db_names)}
    return torch.tensor([lookup.get(n, -1) for n in query_names], dtype=torch.long)


def name_mask(query_names: Sequence[str], db_names: Sequence[str]) -> InvalidFn:
    """Mask of self-matches: query and database image with the same name."""
    ids = {n: i for i, n in enumerate(sorted(set(query_names) | set(db_names)))}
    q_ids = torch.tensor([ids[n] for n in query_names], dtype=torch.long)
    db_ids = torch.tensor([ids[n] for n in db_names], dtype=torch.long)
    return lambda qi, mi: q_ids[qi, None] == db_ids[None, mi]


def subsession_of_name(name: str) -> str:
    """Capture subsession of a LaMAR image name `<session>/raw_data/<subsession>/...`
    (the session itself for other names)."""
    parts = name.split("/")
    return "/".join(parts[:3]) if len(parts) > 3 and parts[1] == "raw_data" else parts[0]


def subsession_mask(query_names: Sequence[str], db_names: Sequence[str]) -> InvalidFn:
    """Mask of pairs from the same capture subsession (training: a map image against the rest
    of the map minus its own recording)."""
    return name_mask(
        [subsession_of_name(n) for n in query_names], [subsession_of_name(n) for n in db_names]
    )


def frustum_mask(
    query_vertices: Tensor | None, db_vertices: Tensor | None, chunk: int = 4096
) -> InvalidFn:
    """Mask of pairs whose viewing pyramids (`geometry.frustum_vertices`, NaN rows where the
    pose is unknown) do not intersect; pairs with an unknown pose are kept."""
    def invalid(qi: Tensor, mi: Tensor) -> Tensor:
        drop = torch.zeros(len(qi), len(mi), dtype=torch.bool)
        if query_vertices is None or db_vertices is None:
            return drop
        vq, vd = query_vertices[qi], db_vertices[mi]
        kq = torch.nonzero(torch.isfinite(vq).flatten(1).all(1)).flatten()
        kd = torch.nonzero(torch.isfinite(vd).flatten(1).all(1)).flatten()
        for j0 in range(0, len(kd), chunk):
            cols = kd[j0 : j0 + chunk]
            drop[kq[:, None], cols[None]] = ~frustums_intersect(vq[kq], vd[cols])
        return drop

    return invalid


def pose_frustums(side, rows: Tensor, max_depth: float = 20.0) -> Tensor:
    """Pyramid vertices (len(rows), 5, 3) of side-information rows (NaN where no pose or no
    camera is known)."""
    return frustum_vertices(
        side.cam_to_world[rows].double(), side.intrinsics[rows].double(),
        side.image_size[rows].double(), max_depth,
    )


def combine_masks(*masks: InvalidFn | None) -> InvalidFn | None:
    """One mask dropping a pair when any of `masks` drops it."""
    masks = [m for m in masks if m is not None]
    if not masks:
        return None

    def invalid(qi: Tensor, mi: Tensor) -> Tensor:
        drop = masks[0](qi, mi)
        for m in masks[1:]:
            drop = drop | m(qi, mi)
        return drop

    return invalid


def parse_names(
    prefix: str | Sequence[str] | None,
    names: Path | Iterable[str] | None,
    names_all: Sequence[str],
    what: str = "",
) -> list[str]:
    """hloc's `parse_names`: a prefix (str or sequence of str) beats a list; a list is a Path
    (or str) to an image list file, a glob allowed in its name, or an iterable of names.

    With `what` (e.g. "query"), errors name the flags `--<what>_prefix` / `--<what>_list`."""
    prefix_flag, list_flag = (f"--{what}_prefix: ", f"--{what}_list: ") if what else ("", "")
    if prefix is not None:
        prefix = prefix if isinstance(prefix, str) else tuple(prefix)
        selected = [n for n in names_all if n.startswith(prefix)]
        if not selected:
            shown = prefix if isinstance(prefix, str) else " ".join(prefix)
            raise UnknownNameError(
                f"{prefix_flag}Could not find any image with the prefix `{shown}`.")
        return selected
    if names is None:
        return list(names_all)
    if isinstance(names, (str, Path)):
        path = Path(names)
        files = sorted(path.parent.glob(path.name))
        if not files:
            raise MissingInputError(f"{list_flag}Image list {path} does not exist.")
        for f in files:
            if not f.is_file():
                raise UserError(f"{list_flag}Image list {f} is not a file.")
        return [n for f in files for n in read_image_list(f)]
    if isinstance(names, collections.abc.Iterable):
        return list(names)
    raise UserError(f"Unknown type of image list: {type(names).__name__}.")
