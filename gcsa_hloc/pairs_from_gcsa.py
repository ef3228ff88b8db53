"""Drop-in for hloc's `pairs_from_retrieval`: retrieval pairs re-ranked with side information.

Same arguments and flags as hloc (`descriptors, output, num_matched, query_prefix, query_list,
db_prefix, db_list, db_model, db_descriptors`), plus the re-ranker: `--reranker
{none,aqe,alpha_qe,superglobal,csa,gcsa,radio_filter}`, `--num_candidates` (candidates given to
the re-ranker), `--checkpoint` (csa/gcsa), `--side_info` (gcsa_hloc.side_info file) and
`--scores` (a second output, `query db score` per line, in the order of the pairs file).

With `--reranker none` each query gets the list hloc gives, in the same order: self-pairs and
negative scores dropped, descending dot product. Unlike hloc, queries are written in sorted
name order, the similarity is computed in bounded-memory chunks (1M-image databases), and a
`num_matched` larger than the database warns and is capped instead of crashing.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterable, Sequence

import pycolmap
import torch
from tqdm import tqdm

from . import logger
from .io import FormatError, atomic_path, list_h5_names, read_global_descriptors, write_pairs
from .rerank import RERANKERS, Reranker, get_reranker
from .retrieval import (
    check_descriptors, combine_masks, drop_pairs, frustum_mask, parse_names, pose_frustums,
    self_match_index, subsession_mask, topk_similar,
)
from .side_info import SideInfo, load_side_info

DEFAULT_CONF = dict(
    batch_size=32,  # queries per re-ranking batch
    chunk_size=1024,  # queries per similarity block
    db_chunk_size=16384,  # database images per similarity block
    frustum_filter=False,  # drop pairs whose 3D frustums do not intersect (both poses known)
    frustum_max_depth=20.0,  # metres (LaMAR)
    frustum_before_topk=True,  # LaMAR: filter, then top-k; False: top-k, then filter (GCSA paper)
    exclude_same_subsession=False,  # drop pairs from the same capture subsession
    reranker={},  # options of the re-ranker, e.g. {"k": 3} for aqe
)


def _as_paths(paths: Path | str | Sequence[Path | str]) -> list[Path]:
    return [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]


def _listed(path: Path, listed: dict[Path, list[str]]) -> list[str]:
    """`list_h5_names` of a descriptor file, listed once per call and kept in `listed`."""
    if path not in listed:
        if not path.exists():
            raise FileNotFoundError(f"Global descriptor file {path} does not exist.")
        listed[path] = list_h5_names(path)
    return listed[path]


def _db_names(db_model, db_prefix, db_list, db_paths: list[Path], listed: dict[Path, list[str]]
              ) -> list[str]:
    """Database names: all images of a COLMAP model, else hloc's parse_names over the files."""
    if db_model is not None:
        if not Path(db_model).exists():
            raise FileNotFoundError(f"COLMAP model {db_model} does not exist.")
        return [image.name for image in pycolmap.Reconstruction(str(db_model)).images.values()]
    available = [n for p in db_paths for n in _listed(p, listed)]
    return parse_names(db_prefix, db_list, list(dict.fromkeys(available)))


def _load_side(
    side_info: Path | None, reranker: Reranker, frustum: bool, query_names: list[str],
    db_names: list[str],
) -> tuple[SideInfo | None, torch.Tensor, torch.Tensor]:
    """Side info of the images the re-ranker (and the frustum filter) reads; rows of queries
    and database images in it (0 where not read)."""
    zeros_q, zeros_db = torch.zeros(len(query_names), dtype=torch.long), torch.zeros(len(db_names), dtype=torch.long)
    if not reranker.needs and not frustum:
        return None, zeros_q, zeros_db
    what = f"re-ranker {reranker.name}" if reranker.needs else "the frustum filter"
    if side_info is None:
        raise ValueError(f"{what} needs side information: pass --side_info (gcsa_hloc.side_info).")
    with_queries = frustum or reranker.needs_query_side
    names = sorted(set(db_names) | (set(query_names) if with_queries else set()))
    side = load_side_info(side_info, names)
    db_rows = side.rows(db_names)
    q_rows = side.rows(query_names) if with_queries else zeros_q
    present = {"pose": side.has_pose, "radio": side.has_radio, "heading": side.has_heading}
    for need in reranker.needs:
        if not bool(present[need][db_rows].any()):
            raise ValueError(
                f"The side information {side_info} has no {need} for any database image, "
                f"which re-ranker {reranker.name} needs (affinities "
                f"{getattr(reranker, 'affinity', [])}): write it with the matching sources."
            )
    if frustum and not bool(side.has_pose[db_rows].any()):
        raise ValueError(f"The frustum filter needs database poses; {side_info} has none.")
    return side, q_rows, db_rows


def main(
    descriptors: Path,
    output: Path,
    num_matched: int,
    query_prefix: str | Sequence[str] | None = None,
    query_list: Path | Iterable[str] | None = None,
    db_prefix: str | Sequence[str] | None = None,
    db_list: Path | Iterable[str] | None = None,
    db_model: Path | None = None,
    db_descriptors: Path | Sequence[Path] | None = None,
    *,
    reranker: str = "gcsa",
    num_candidates: int = 100,
    checkpoint: Path | None = None,
    side_info: Path | None = None,
    conf: dict | None = None,
    scores: Path | None = None,
) -> Path:
    """Write the pairs file `output`: per query (sorted), its top `num_matched` database images
    after re-ranking the top `num_candidates` retrieved ones; optionally their `scores`."""
    conf = {**DEFAULT_CONF, **(conf or {})}
    if num_matched < 1:
        raise ValueError(f"num_matched must be positive, got {num_matched}.")
    descriptors = Path(descriptors)
    db_paths = _as_paths(db_descriptors if db_descriptors is not None else descriptors)
    if not descriptors.exists():
        raise FileNotFoundError(f"Global descriptor file {descriptors} does not exist.")
    model = get_reranker(reranker, conf["reranker"], checkpoint)

    listed: dict[Path, list[str]] = {}  # each file's names, listed once
    db_names = sorted(set(_db_names(db_model, db_prefix, db_list, db_paths, listed)))
    query_names = sorted(set(parse_names(query_prefix, query_list, _listed(descriptors, listed))))
    if not db_names:
        raise ValueError(f"The database is empty: no image selected from {[str(p) for p in db_paths]}.")
    _, db_desc = read_global_descriptors(db_paths, db_names, listed=listed)
    _, q_desc = read_global_descriptors(descriptors, query_names, listed=listed)
    check_descriptors(db_names, db_desc, "database")
    check_descriptors(query_names, q_desc, "query")
    if len(query_names) and q_desc.shape[1] != db_desc.shape[1]:
        raise ValueError(
            f"Query descriptors in {descriptors} are {q_desc.shape[1]}-D, database descriptors "
            f"in {[str(p) for p in db_paths]} are {db_desc.shape[1]}-D."
        )
    if num_matched > len(db_names):
        logger.warning("num_matched=%d exceeds the database size %d: capped.", num_matched, len(db_names))
        num_matched = len(db_names)
    num = num_matched if reranker == "none" else min(max(num_candidates, num_matched), len(db_names))
    model.check(db_desc.shape[1], num)
    side, q_rows, db_rows = _load_side(
        side_info, model, conf["frustum_filter"], query_names, db_names
    )

    masks = []
    if conf["exclude_same_subsession"]:
        masks.append(subsession_mask(query_names, db_names))
    frustum = None
    if conf["frustum_filter"]:
        depth = conf["frustum_max_depth"]
        frustum = frustum_mask(pose_frustums(side, q_rows, depth), pose_frustums(side, db_rows, depth))
        if conf["frustum_before_topk"]:
            masks.append(frustum)
    q_t, db_t = torch.from_numpy(q_desc), torch.from_numpy(db_desc)
    logger.info("Retrieving %d candidates for %d queries among %d images.", num, len(query_names), len(db_names))
    sim, idx = topk_similar(
        q_t, db_t, num, combine_masks(*masks), conf["chunk_size"], conf["db_chunk_size"], 0.0,
        exclude=self_match_index(query_names, db_names),
    )
    if frustum is not None and not conf["frustum_before_topk"]:
        sim, idx = drop_pairs(sim, idx, frustum)
    pairs, pair_scores = [], []
    batches = range(0, len(query_names), conf["batch_size"])
    for b0 in tqdm(batches, desc=f"re-ranking ({reranker})", disable=reranker == "none"):
        rows = slice(b0, b0 + conf["batch_size"])
        cand, valid = idx[rows], idx[rows] >= 0
        if reranker == "none":
            order, new_scores = torch.arange(cand.shape[1]).expand_as(cand), sim[rows]
        else:
            safe = cand.clamp(min=0)
            cand_desc = torch.where(valid[..., None], db_t[safe], 0.0)
            index = torch.cat([q_rows[rows, None], db_rows[safe]], 1)
            order, new_scores = model.rerank(q_t[rows], cand_desc, side, index)
        ranked = cand.gather(1, order)
        for i, (q, r, s) in enumerate(zip(query_names[rows], ranked.tolist(), new_scores.tolist())):
            kept = [(db_names[j], sc) for j, sc in zip(r, s) if j >= 0][:num_matched]
            pairs += [(q, n) for n, _ in kept]
            pair_scores += [sc for _, sc in kept]
    if not query_names:
        logger.warning("No query image selected: writing an empty pairs file.")
    write_pairs(output, pairs)
    if scores is not None:
        with atomic_path(scores) as tmp:
            tmp.write_text("".join(f"{q} {r} {s:.6f}\n" for (q, r), s in zip(pairs, pair_scores)))
    logger.info("Wrote %d pairs to %s.", len(pairs), output)
    return Path(output)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--descriptors", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_matched", type=int, required=True)
    parser.add_argument("--query_prefix", type=str, nargs="+")
    parser.add_argument("--query_list", type=Path)
    parser.add_argument("--db_prefix", type=str, nargs="+")
    parser.add_argument("--db_list", type=Path)
    parser.add_argument("--db_model", type=Path)
    parser.add_argument("--db_descriptors", type=Path, nargs="+")
    parser.add_argument("--reranker", choices=sorted(RERANKERS), default="gcsa")
    parser.add_argument("--num_candidates", type=int, default=100)
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--side_info", type=Path)
    parser.add_argument("--scores", type=Path, help="also write `query db score` lines here")
    parser.add_argument("--batch_size", type=int, default=DEFAULT_CONF["batch_size"])
    parser.add_argument("--frustum_filter", action="store_true")
    parser.add_argument("--frustum_max_depth", type=float, default=DEFAULT_CONF["frustum_max_depth"])
    parser.add_argument("--frustum_after_topk", action="store_true",
                        help="filter the top num_matched (GCSA paper) instead of filtering first (LaMAR)")
    parser.add_argument("--exclude_same_subsession", action="store_true")
    parser.add_argument("--reranker_conf", type=json.loads, default={},
                        help='re-ranker options as JSON, e.g. \'{"k": 3}\'')
    return parser.parse_args(argv)


def cli(argv: Sequence[str] | None = None) -> None:
    """Command line entry point; bad input exits non-zero with one message, no output file."""
    args = parse_args(argv)
    conf = dict(
        batch_size=args.batch_size, frustum_filter=args.frustum_filter,
        frustum_max_depth=args.frustum_max_depth, frustum_before_topk=not args.frustum_after_topk,
        exclude_same_subsession=args.exclude_same_subsession, reranker=args.reranker_conf,
    )
    try:
        main(
            args.descriptors, args.output, args.num_matched, args.query_prefix, args.query_list,
            args.db_prefix, args.db_list, args.db_model, args.db_descriptors,
            reranker=args.reranker, num_candidates=args.num_candidates,
            checkpoint=args.checkpoint, side_info=args.side_info, conf=conf, scores=args.scores,
        )
    except (ValueError, KeyError, FileNotFoundError, FormatError) as err:
        raise SystemExit(f"error: {err.args[0] if err.args else err}") from err


if __name__ == "__main__":
    cli()
