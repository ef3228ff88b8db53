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

`--device` (default: CUDA when available) is where the learned re-rankers (csa, gcsa) run
their network (their option "device"); retrieval stays on the CPU, in bounded-memory chunks.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterable, Sequence

import torch
from tqdm import tqdm

from . import logger
from .backends import resolve_device
from .errors import (
    UnknownNameError, UserError, command, existing_dir, existing_file, finite_float, is_number,
    output_file, positive,
)
from .io import (atomic_paths, list_h5_names, read_global_descriptors, read_model_image_names,
                 write_pairs)
from .rerank import RERANKERS, Reranker, get_reranker
from .retrieval import (
    combine_masks, drop_pairs, frustum_mask, parse_names, pose_frustums,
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


def _check_conf(conf: dict | None) -> dict:
    """DEFAULT_CONF updated with `conf`; UnknownNameError / UserError naming a bad entry."""
    unknown = sorted(set(conf or {}) - set(DEFAULT_CONF))
    if unknown:
        raise UnknownNameError(f"Unknown option(s) {unknown} of pairs_from_gcsa; options: "
                               f"{sorted(DEFAULT_CONF)}.")
    conf = {**DEFAULT_CONF, **(conf or {})}
    for key in ("batch_size", "chunk_size", "db_chunk_size"):
        if not is_number(conf[key], integer=True):
            raise UserError(f"--{key} must be an integer, not {conf[key]!r}.")
        positive(f"--{key}", conf[key])
    depth = conf["frustum_max_depth"]
    if not (is_number(depth) and depth > 0):
        raise UserError(f"--frustum_max_depth must be a finite number > 0, not {depth!r}.")
    return conf


def _reranker_conf(reranker: str, conf: dict, device: str | torch.device | None) -> dict:
    """The re-ranker's options with the step's device for a re-ranker that runs a network
    (one with a "device" option); UserError if --reranker_conf names another device."""
    if "device" not in getattr(RERANKERS.get(reranker), "default_conf", {}):
        return conf
    if device is None and conf.get("device") is not None:
        return conf  # --reranker_conf's own choice
    dev = str(resolve_device(device))
    if conf.get("device") not in (None, dev):
        raise UserError(f"--device {dev} and the re-ranker option 'device' "
                        f"{conf['device']!r} (--reranker_conf) disagree: give one of them.")
    return {**conf, "device": dev}


def _check_paths(descriptors: Path, db_descriptors: list[Path] | None, side_info: Path | None,
                 checkpoint: Path | None, db_model: Path | None, image_lists: Sequence,
                 output: Path, scores: Path | None) -> None:
    """Inputs exist and are files (a folder for --db_model); outputs are writable files that
    replace no input (nor each other) and lie outside --db_model."""
    existing_file("--descriptors", descriptors)
    for path in db_descriptors or []:
        existing_file("--db_descriptors", path)
    existing_file("--side_info", side_info)
    existing_file("--checkpoint", checkpoint)
    existing_dir("--db_model", db_model)
    inputs = [descriptors, *(db_descriptors or []), side_info, checkpoint, db_model,
              *(p for p in image_lists if isinstance(p, (str, Path)))]
    output_file("--output", output, inputs)
    if scores is not None:
        output_file("--scores", scores, inputs)
        if Path(scores).resolve() == Path(output).resolve():
            raise UserError(f"--scores: {scores} is also --output; give the scores another path.")


def _listed(path: Path, listed: dict[Path, list[str]]) -> list[str]:
    """`list_h5_names` of a descriptor file, listed once per call and kept in `listed`."""
    if path not in listed:
        listed[path] = list_h5_names(path)
    return listed[path]


def _check_names(names: Sequence[str], paths: list[Path], listed: dict[Path, list[str]],
                 flag: str) -> None:
    """UnknownNameError naming `flag` and the files if some of `names` are in none of them."""
    available = {n for p in paths for n in listed[p]}
    missing = [n for n in names if n not in available]
    if missing:
        raise UnknownNameError(
            f"{flag}: {len(missing)} image(s) are not in the global descriptors "
            f"{', '.join(map(str, paths))}, e.g. {missing[:3]}"
        )


def _db_names(db_model, db_prefix, db_list, db_paths: list[Path], listed: dict[Path, list[str]]
              ) -> list[str]:
    """Database names: all images of a COLMAP model, else hloc's parse_names over the files."""
    available = [n for p in db_paths for n in _listed(p, listed)]
    if db_model is not None:
        names = read_model_image_names(db_model, "--db_model")
        _check_names(names, db_paths, listed, "--db_model")
        return names
    names = parse_names(db_prefix, db_list, list(dict.fromkeys(available)), "db")
    _check_names(names, db_paths, listed, "--db_list")
    return names


def _load_side(
    side_info: Path | None, reranker: Reranker, frustum: bool, query_names: list[str],
    db_names: list[str],
) -> tuple[SideInfo | None, torch.Tensor, torch.Tensor]:
    """Side info of the images the re-ranker (and the frustum filter) reads; rows of queries
    and database images in it (0 where not read). Side information missing for every
    database image (e.g. a scene without radio) is warned about once: its affinities are
    then empty (all zero) and the re-ranker works on the others."""
    zeros_q = torch.zeros(len(query_names), dtype=torch.long)
    zeros_db = torch.zeros(len(db_names), dtype=torch.long)
    if not reranker.needs and not frustum:
        return None, zeros_q, zeros_db
    what = f"re-ranker {reranker.name}" if reranker.needs else "the frustum filter"
    if side_info is None:
        raise UserError(f"{what} needs side information: pass --side_info (gcsa_hloc.side_info).")
    with_queries = frustum or reranker.needs_query_side
    names = sorted(set(db_names) | (set(query_names) if with_queries else set()))
    side = load_side_info(side_info, names)
    db_rows = side.rows(db_names)
    q_rows = side.rows(query_names) if with_queries else zeros_q
    present = {"pose": side.has_pose, "radio": side.has_radio, "heading": side.has_heading}
    absent = [need for need in reranker.needs if not bool(present[need][db_rows].any())]
    if absent:
        rest = [need for need in reranker.needs if need not in absent]
        logger.warning(
            "The side information %s has no %s for any database image: re-ranker %s runs "
            "without it (all-zero affinities)%s.", side_info, " or ".join(absent), reranker.name,
            f", from the {' and '.join(rest)} only" if rest else "",
        )
    if frustum and not bool(side.has_pose[db_rows].any()):
        raise UserError(f"The frustum filter needs database poses; {side_info} has none.")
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
    device: str | torch.device | None = None,
) -> Path:
    """Write the pairs file `output`: per query (sorted), its top `num_matched` database images
    after re-ranking the top `num_candidates` retrieved ones; optionally their `scores`. A
    learned re-ranker runs on `device` (default: CUDA when available).

    Counts, options and paths are checked before anything is read, image names before any
    descriptor is; `output` and `scores` appear together or not at all."""
    conf = _check_conf(conf)
    resolve_device(device)
    positive("--num_matched", num_matched)
    positive("--num_candidates", num_candidates)
    descriptors = Path(descriptors)
    db_given = None if db_descriptors is None else _as_paths(db_descriptors)
    db_paths = db_given or [descriptors]
    _check_paths(descriptors, db_given, side_info, checkpoint, db_model, [query_list, db_list],
                 Path(output), None if scores is None else Path(scores))
    model = get_reranker(reranker, _reranker_conf(reranker, conf["reranker"], device),
                         checkpoint)

    listed: dict[Path, list[str]] = {}  # each file's names, listed once
    db_names = sorted(set(_db_names(db_model, db_prefix, db_list, db_paths, listed)))
    query_names = sorted(set(parse_names(query_prefix, query_list, _listed(descriptors, listed),
                                         "query")))
    _check_names(query_names, [descriptors], listed, "--query_list")
    if not db_names:
        raise UserError(
            f"The database is empty: no image selected from {[str(p) for p in db_paths]}.")
    if num_matched > len(db_names):
        logger.warning("num_matched=%d exceeds the database size %d: capped.", num_matched, len(db_names))
        num_matched = len(db_names)
    num = num_matched if model.keeps_order else min(max(num_candidates, num_matched), len(db_names))
    _, db_desc = read_global_descriptors(db_paths, db_names, listed=listed)
    _, q_desc = read_global_descriptors(descriptors, query_names, listed=listed)
    if len(query_names) and q_desc.shape[1] != db_desc.shape[1]:
        raise UserError(
            f"Query descriptors in {descriptors} are {q_desc.shape[1]}-D, database descriptors "
            f"in {[str(p) for p in db_paths]} are {db_desc.shape[1]}-D."
        )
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
    for b0 in tqdm(batches, desc=f"re-ranking ({reranker})", disable=model.keeps_order):
        rows = slice(b0, b0 + conf["batch_size"])
        cand, valid = idx[rows], idx[rows] >= 0
        safe = cand.clamp(min=0)
        cand_desc = torch.where(valid[..., None], db_t[safe], 0.0)
        index = torch.cat([q_rows[rows, None], db_rows[safe]], 1)
        order, new_scores = model.rerank(q_t[rows], cand_desc, side, index)
        if model.keeps_order:  # the retrieval's similarities, bit for bit (hloc's scores)
            new_scores = sim[rows]
        ranked = cand.gather(1, order)
        for i, (q, r, s) in enumerate(zip(query_names[rows], ranked.tolist(), new_scores.tolist())):
            kept = [(db_names[j], sc) for j, sc in zip(r, s) if j >= 0][:num_matched]
            pairs += [(q, n) for n, _ in kept]
            pair_scores += [sc for _, sc in kept]
    if not query_names:
        logger.warning("No query image selected: writing an empty pairs file.")
    with atomic_paths(output, *([scores] if scores is not None else [])) as tmps:
        write_pairs(tmps[0], pairs)
        if scores is not None:
            tmps[1].write_text("".join(f"{q} {r} {s:.6f}\n" for (q, r), s in zip(pairs, pair_scores)))
    logger.info("Wrote %d pairs to %s.", len(pairs), output)
    return Path(output)


def _json_object(text: str) -> dict:
    """argparse type of --reranker_conf: a JSON object."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object such as '{{\"k\": 3}}', got {text!r}")
    return value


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
    parser.add_argument("--frustum_max_depth", type=finite_float, default=DEFAULT_CONF["frustum_max_depth"])
    parser.add_argument("--frustum_after_topk", action="store_true",
                        help="filter the top num_matched (GCSA paper) instead of filtering first (LaMAR)")
    parser.add_argument("--exclude_same_subsession", action="store_true")
    parser.add_argument("--reranker_conf", type=_json_object, default={},
                        help='re-ranker options as JSON, e.g. \'{"k": 3}\'')
    parser.add_argument("--device", help="where csa/gcsa run: cpu, cuda or cuda:N (default: "
                                         "cuda if available)")
    return parser.parse_args(argv)


@command
def cli(argv: Sequence[str] | None = None) -> None:
    """Command line entry point; bad input exits non-zero with one message, no output file."""
    args = parse_args(argv)
    conf = dict(
        batch_size=args.batch_size, frustum_filter=args.frustum_filter,
        frustum_max_depth=args.frustum_max_depth, frustum_before_topk=not args.frustum_after_topk,
        exclude_same_subsession=args.exclude_same_subsession, reranker=args.reranker_conf,
    )
    main(
        args.descriptors, args.output, args.num_matched, args.query_prefix, args.query_list,
        args.db_prefix, args.db_list, args.db_model, args.db_descriptors,
        reranker=args.reranker, num_candidates=args.num_candidates,
        checkpoint=args.checkpoint, side_info=args.side_info, conf=conf, scores=args.scores,
        device=args.device,
    )


if __name__ == "__main__":
    cli()
