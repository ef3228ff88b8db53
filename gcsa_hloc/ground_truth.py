"""Ground-truth relevance labels from matches and known poses (Sampson score, LaMAR/GCSA).

For each (query, candidate) pair with known poses, every match gets its squared Sampson error
eps^2 (pixels^2) under the true relative pose, F = K1^-T [t]x R K0^-1; the pair's score is
S = sum_i (tau^2 - min(eps_i^2, tau^2)) with tau^2 = 12, and it is relevant iff S >= 120
(about 10 inliers). Errors are computed for all matches of all pairs at once (flat arrays,
`geometry.sampson_errors_of_matches`).

Candidates are the top-N database images by global-descriptor similarity
(`gcsa_hloc.retrieval.topk_similar`):
- `train`: each map image against the map minus the images of its own subsession;
- `val`: the query_val sessions' images (rigs expanded to cameras) against the map;
- `main_from_model` (`--reference_sfm`, no Capture: hloc's COLMAP reference model, binary or
  text): every posed model image against the model minus its own neighbouring frames, i.e.
  the images of the same sequence (LaMAR subsession, else image folder) at most
  `exclude_frames` (10) frames apart, frames numbered by the last digits of the file stem.
  A whole-sequence rule would remove every candidate of single-folder datasets (Aachen's
  `db/`); a window keeps revisits of a place later in the same recording as positives.
  The `isolated` queries (the held-out place of `train_from_sfm`) lose their whole sequence
  where the model has more than one: a real query comes from another recording than the map.
Output `.npz` (reference layout plus names): `topk` (Q, N) int64 indices into `db_names`,
`labels` (Q, N) bool, `num_pos` (Q,), `query_names` (Q,), `db_names` (M,), `scores` (Q, N)
float32 Sampson scores, `similarity` (Q, N) float32 retrieval scores. `num_pos` counts the
relevant images among the N labelled candidates (the reference counts the whole database,
which would need every query matched against every database image). Beside it:
`<stem>-pairs.txt` (the labelled pairs), `<stem>-scores.txt` (`query db score num_matches` per
pair) and the matches file, except for the `mnn` matcher in one process without `--matches`,
whose matches stay in memory (`held_in_memory`). CPU knobs: `num_candidates` (N) and
`max_queries` (a deterministic random subset of the queries); the `mnn` matcher labels ~100x
faster than LightGlue.

The matcher runs on `device` (`--device`; default CUDA when available). Under torchrun the
matching of the candidate pairs is sharded over the ranks (`matching.main`, whose parts rank 0
merges into the matches file); then rank 0 alone scores and writes the labels: the Sampson
scoring reads every match once and is vectorised numpy over all pairs at once, far cheaper
than the matching, so sharding it would only add a merge of its own.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Collection, Mapping, Sequence

import numpy as np
import pycolmap
import torch

from . import logger
from .backends import resolve_device
from .capture import Capture, ImageRecord, check_sessions
from .distributed import barrier, init_distributed
from .errors import (UnknownNameError, UserError, as_flags, command, existing_dir, existing_file,
                     output_file, positive)
from .geometry import fov_overlap, invert_pose, sampson_errors_of_matches
from .io import (Held, atomic_path, atomic_paths, check_h5_output, list_h5_names,
                 read_global_descriptors, read_keypoints, read_matches_flat, read_model,
                 temporary_path, write_pairs)
from .matching import batch_size, match_pairs
from .matching import check_conf as check_matcher
from .matching import confs as matcher_confs
from .matching import main as match
from .matching import resolve as resolve_matcher
from .retrieval import (InvalidFn, combine_masks, name_mask, subsession_mask, subsession_of_name,
                        topk_similar)

TAU2 = 12.0  # squared Sampson error cap, pixels^2
MIN_SCORE = 120.0  # relevance threshold on S
VAL_SESSIONS = ("query_val_phone", "query_val_hololens")
EXCLUDE_FRAMES = 10  # reference-model labels: same-sequence candidates within this many frames


def match_sampson_errors(
    pairs: Sequence[tuple[str, str]],
    matches: Path | Held,
    keypoints: Mapping[str, tuple[np.ndarray, float]],
    cameras: Mapping[str, pycolmap.Camera],
    cam_to_world: Mapping[str, np.ndarray],
    min_match_score: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Squared Sampson errors of all matches of `pairs` in the hloc `matches` file under the
    known poses: flat pair index (T,), keypoint indices idx0, idx1 (T,) and eps^2 (T,) in
    pixels^2 (`geometry.sampson_errors_of_matches`). `keypoints` is `io.read_keypoints` output;
    `matches` may also be held in memory (`io.read_matches_flat`).
    """
    owner, idx0, idx1, _ = read_matches_flat(matches, pairs, min_match_score)
    eps2 = sampson_errors_of_matches(pairs, owner, idx0, idx1, keypoints, cameras, cam_to_world,
                                     "the matches" if isinstance(matches, Mapping) else matches)
    return owner, idx0, idx1, eps2


def sampson_score(eps2: np.ndarray, owner: np.ndarray, num_pairs: int, tau2: float = TAU2
                  ) -> np.ndarray:
    """Per-pair S = sum over its matches of tau^2 - min(eps^2, tau^2), shape (num_pairs,)."""
    return np.bincount(owner, weights=tau2 - np.minimum(eps2, tau2), minlength=num_pairs)


def score_pairs(
    pairs: Sequence[tuple[str, str]],
    features: Path,
    matches: Path | Held,
    cameras: Mapping[str, pycolmap.Camera],
    cam_to_world: Mapping[str, np.ndarray],
    tau2: float = TAU2,
) -> tuple[np.ndarray, np.ndarray]:
    """Sampson scores S (P,) and numbers of matches (P,) of pairs of posed images; `matches`: a
    file, or matches held in memory (`matching.match_pairs`)."""
    names = sorted({n for p in pairs for n in p})
    missing = [n for n in names if n not in cameras or cam_to_world.get(n) is None]
    if missing:
        raise UnknownNameError(
            f"{len(missing)} image(s) have no camera or pose, e.g. {missing[:3]}")
    keypoints = read_keypoints(features, names)
    owner, _, _, eps2 = match_sampson_errors(pairs, matches, keypoints, cameras, cam_to_world)
    return (sampson_score(eps2, owner, len(pairs), tau2),
            np.bincount(owner, minlength=len(pairs)))


def select_queries(
    capture: Capture, mode: str, map_session: str = "map",
    query_sessions: Sequence[str] = VAL_SESSIONS,
) -> tuple[list[ImageRecord], list[ImageRecord]]:
    """(queries, database) image records with known poses for `train` or `val` labels; a
    session that is unknown, has no ground truth or no posed image is refused."""
    if mode not in ("train", "val"):
        raise UserError(f"mode must be 'train' or 'val', got {mode!r}")
    check_sessions(capture, [map_session], "map_session")
    if mode == "val":
        check_sessions(capture, query_sessions, "query_sessions")
    db = [r for r in capture.session(map_session).images() if r.cam_to_world is not None]
    if not db:
        raise UserError(f"The map session {map_session} of {capture.root} has no image with a "
                        "known pose.")
    if mode == "train":
        return db, db
    queries = []
    for sid in query_sessions:
        session = capture.session(sid)
        if not session.ground_truth_available():
            raise UserError(f"Session {sid} of {capture.root} has no ground truth to label "
                            "validation queries.")
        posed = [r for r in session.query_images() if r.cam_to_world is not None]
        if not posed:
            raise UserError(f"Session {sid} of {capture.root} has no query image with a "
                            "known pose.")
        queries += posed
    return queries, db


def candidates(
    queries: Sequence[ImageRecord], db: Sequence[ImageRecord], global_descriptors: Path |
    Sequence[Path], num_candidates: int, exclude_own_subsession: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Top candidate indices (Q, N) into `db` and their similarities (Q, N), best first.

    Excluded: the query itself and, with `exclude_own_subsession`, the images of the query's
    subsession (see `candidates_by_name`).
    """
    qnames, dnames = [r.name for r in queries], [r.name for r in db]
    return candidates_by_name(qnames, dnames, global_descriptors, num_candidates,
                              subsession_mask(qnames, dnames) if exclude_own_subsession else None)


def candidates_by_name(
    qnames: Sequence[str], dnames: Sequence[str], global_descriptors: Path | Sequence[Path],
    num_candidates: int, invalid: InvalidFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top candidate indices (Q, N) into `dnames` and their similarities (Q, N), best first.

    Excluded: the query itself and the pairs flagged by `invalid` (a `retrieval` mask).
    N = min(num_candidates, fewest valid candidates of any query). Any hloc global descriptor
    file works (negative similarities are kept).
    """
    names = list(dict.fromkeys([*qnames, *dnames]))  # one read (and listing) of the files
    _, desc = read_global_descriptors(global_descriptors, names)
    row = {n: i for i, n in enumerate(names)}
    qdesc, ddesc = desc[[row[n] for n in qnames]], desc[[row[n] for n in dnames]]
    sim, idx = topk_similar(torch.from_numpy(qdesc), torch.from_numpy(ddesc), num_candidates,
                            invalid=combine_masks(name_mask(qnames, dnames), invalid),
                            min_score=None)
    k = int((idx >= 0).sum(1).min()) if len(idx) else 0
    if k < 1:
        raise UserError("Some query has no valid database candidate (every database image is "
                        "the query itself or excluded).")
    if k < num_candidates:
        logger.warning("Only %d candidates per query are valid (asked for %d).", k,
                       num_candidates)
    return idx[:, :k].numpy().astype(np.int64), sim[:, :k].numpy().astype(np.float32)


def label_pairs(
    query_names: Sequence[str], db_names: Sequence[str], topk: np.ndarray,
    similarity: np.ndarray, cameras: Mapping[str, pycolmap.Camera],
    cam_to_world: Mapping[str, np.ndarray], features: Path, output: Path,
    matcher: str | dict, matches: Path | None, tau2: float = TAU2, min_score: float = MIN_SCORE,
    device: str | torch.device | None = None,
) -> Path:
    """Match (on `device`) and Sampson-score the candidates `topk` (Q, N) of the queries;
    writes the `.npz` (layout in the module docstring) and its `-pairs.txt` / `-scores.txt`
    companions, all three or none (a matches file, where the matches are not held in memory,
    is appended to in place, item by item).
    Under torchrun every rank matches its share and rank 0 scores and writes; all return once
    the labels exist. The output paths are the caller's to check (`check_inputs`)."""
    output = Path(output)
    d = init_distributed(device)
    pairs = [(q, db_names[j]) for q, row in zip(query_names, topk) for j in row]
    stem = output.with_suffix("")
    held = held_in_memory(matcher, matches, d.world)
    matches = default_matches(output, matcher) if matches is None else Path(matches)
    absent = sorted({n for p in pairs for n in p} - set(list_h5_names(features)))
    if absent:
        raise UnknownNameError(f"{len(absent)} image(s) to label are not in the features file "
                               f"{features}, e.g. {absent[:3]}")
    if d.rank > 0:  # its share of the matching; rank 0 scores and writes the labels
        pairs_tmp = temporary_path(Path(f"{stem}-pairs.txt"))
        try:
            write_pairs(pairs_tmp, pairs)
            match(matcher, pairs_tmp, features, matches=matches, device=d.device)
        finally:
            pairs_tmp.unlink(missing_ok=True)
        barrier(d)
        return output
    with atomic_paths(output, f"{stem}-pairs.txt", f"{stem}-scores.txt") as (
            npz_tmp, pairs_tmp, scores_tmp):
        write_pairs(pairs_tmp, pairs)
        if held:
            found: Path | Held = match_pairs(matcher, pairs, features, d.device)
        else:
            found = match(matcher, pairs_tmp, features, matches=matches, device=d.device)
        scores, num_matches = score_pairs(pairs, features, found, cameras, cam_to_world, tau2)
        scores = scores.reshape(topk.shape).astype(np.float32)
        labels = scores >= min_score
        with open(npz_tmp, "wb") as fd:
            np.savez(
                fd, topk=topk, labels=labels, num_pos=labels.sum(1).astype(np.int64),
                query_names=np.array(list(query_names)), db_names=np.array(list(db_names)),
                scores=scores, similarity=similarity,
            )
        scores_tmp.write_text("".join(f"{a} {b} {s:.2f} {m}\n" for (a, b), s, m in
                                      zip(pairs, scores.ravel(), num_matches)))
    logger.info("%d of %d pairs relevant; %d of %d queries have a relevant candidate. -> %s",
                int(labels.sum()), labels.size, int(labels.any(1).sum()), len(query_names),
                output)
    barrier(d)
    return output


def held_in_memory(matcher: str | dict, matches: Path | None, world: int) -> bool:
    """Whether the labelling keeps its matches in memory rather than in a matches file: the
    mnn matcher (`matching.batch_size` > 1) in one process, no matches file given. Writing and
    reading back its tens of thousands of pairs costs about what matching them does, and they
    take seconds to redo; LightGlue's (hours at LaMAR scale) go to a file that an interrupted
    labelling resumes from, as do the shares of torchrun's ranks."""
    conf, theirs = resolve_matcher(matcher)
    return matches is None and world == 1 and not theirs and batch_size(conf["model"]) > 1


def default_matches(output: Path, matcher: str | dict) -> Path:
    """Where the matches of the labelled pairs go by default: `<stem>-<matcher output>.h5`."""
    if isinstance(matcher, str):
        name = matcher_confs[matcher]["output"] if matcher in matcher_confs else matcher
    else:
        name = matcher["output"]
    return Path(f"{Path(output).with_suffix('')}-{name}.h5")


def check_outputs(output: Path, features: Path, matches: Path | None,
                  inputs: Sequence[Path | None] = ()) -> None:
    """Refuse output paths that are folders, lie under a file, are inputs or lie inside an
    input folder (`inputs`: the inputs besides `features`), and a matches path that exists
    but is not an HDF5 file."""
    stem = Path(output).with_suffix("")
    for path in (output, f"{stem}-pairs.txt", f"{stem}-scores.txt"):
        output_file("output", path, [features, matches, *inputs])
    check_h5_output("matches", matches, [output, features, *inputs])


def check_inputs(global_descriptors: Path | Sequence[Path], features: Path, output: Path,
                 num_candidates: int, max_queries: int | None, matcher: str | dict,
                 matches: Path | None, source: Path | None = None) -> list[Path]:
    """The checks of `main` and `main_from_model` before any work, each input once (`source`:
    the scene or model folder, which no output may lie in); returns the descriptor files as
    a list."""
    if isinstance(global_descriptors, (str, Path)):
        global_descriptors = [global_descriptors]
    global_descriptors = [Path(p) for p in global_descriptors]
    positive("num_candidates", num_candidates)
    positive("max_queries", max_queries)
    check_matcher(matcher, "matcher")
    for path in global_descriptors:
        existing_file("global_descriptors", path)
    existing_file("features", features)
    check_outputs(output, features, default_matches(output, matcher) if matches is None
                  else matches, [*global_descriptors, source])
    return global_descriptors


def main(
    scene: Path,
    global_descriptors: Path | Sequence[Path],
    features: Path,
    output: Path,
    mode: str = "train",
    num_candidates: int = 100,
    max_queries: int | None = None,
    matcher: str | dict = "aliked+lightglue",
    matches: Path | None = None,
    seed: int = 0,
    map_session: str = "map",
    query_sessions: Sequence[str] = VAL_SESSIONS,
    tau2: float = TAU2,
    min_score: float = MIN_SCORE,
    device: str | torch.device | None = None,
) -> Path:
    """Label the top `num_candidates` retrieved map images of every query, matching on
    `device`; writes `output`. Arguments, files and sessions are checked once, before any
    matching."""
    output = Path(output)
    device = resolve_device(device)
    existing_dir("scene", scene)
    global_descriptors = check_inputs(global_descriptors, features, output, num_candidates,
                                      max_queries, matcher, matches, scene)
    queries, db = select_queries(Capture(scene), mode, map_session, query_sessions)
    if max_queries is not None and max_queries < len(queries):
        keep = np.sort(np.random.default_rng(seed).choice(len(queries), max_queries, replace=False))
        queries = [queries[i] for i in keep]
    if not queries:
        raise UserError(f"No queries with known poses for mode {mode!r} in {scene}.")
    logger.info("Labelling %d queries x %d candidates (%s, %d database images).", len(queries),
                num_candidates, mode, len(db))
    topk, similarity = candidates(queries, db, global_descriptors, num_candidates,
                                  exclude_own_subsession=mode == "train")
    records = {r.name: r for r in list(queries) + list(db)}
    return label_pairs(
        [q.name for q in queries], [r.name for r in db], topk, similarity,
        {n: r.camera for n, r in records.items()}, {n: r.cam_to_world for n, r in records.items()},
        features, output, matcher, matches, tau2, min_score, device)


# --------------------------------------------------------------------------- reference model


def sequence_of_name(name: str) -> str:
    """The recording an image name belongs to: its LaMAR subsession
    (`<session>/raw_data/<subsession>`, all cameras of a rig), else its folder (hloc datasets:
    `seq1/frame00012.png` -> `seq1`, `db/1234.jpg` -> `db`)."""
    parts = name.split("/")
    if len(parts) > 3 and parts[1] == "raw_data":
        return subsession_of_name(name)
    return "/".join(parts[:-1])


def frame_ranks(names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Sequence id (N,) and frame rank within the sequence (N,) of image names.

    The frame number is the last run of digits of the file stem (a timestamp or frame index;
    images with the same number, e.g. the cameras of a rig, share one frame); ranks are dense
    (0, 1, 2, ... over the distinct numbers of a sequence), so a gap in the numbering counts
    one frame. Names without digits are frames of their own, ordered by name.
    """
    sequences = [sequence_of_name(n) for n in names]
    _, seq = np.unique(np.array(sequences, dtype=str), return_inverse=True)
    seq = seq.reshape(-1)
    order = np.argsort(np.array(names, dtype=str), kind="stable")
    key = np.empty(len(names), np.int64)
    key[order] = np.arange(len(names)) - len(names)  # no digits: negative keys in name order
    for i, n in enumerate(names):
        digits = re.findall(r"\d+", Path(n).stem)
        if digits:
            key[i] = int(digits[-1][-18:])
    rows, inverse = np.unique(np.stack([seq, key], 1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    first = np.searchsorted(rows[:, 0], seq)  # first distinct frame of each image's sequence
    return seq.astype(np.int64), (inverse - first).astype(np.int64)


def neighbour_mask(query_names: Sequence[str], db_names: Sequence[str], max_frames: int,
                   isolated: Collection[str] = ()) -> InvalidFn:
    """Mask of pairs from the same sequence at most `max_frames` frames apart
    (`frame_ranks`): a training query must not learn from its own neighbouring frames. For the
    `isolated` queries, every pair of their own sequence."""
    names = sorted(set(query_names) | set(db_names))
    seq, rank = map(torch.from_numpy, frame_ranks(names))
    index = {n: i for i, n in enumerate(names)}
    q = torch.tensor([index[n] for n in query_names], dtype=torch.long)
    d = torch.tensor([index[n] for n in db_names], dtype=torch.long)
    q_seq, d_seq, q_rank, d_rank = seq[q], seq[d], rank[q], rank[d]
    whole = torch.tensor([n in isolated for n in query_names], dtype=torch.bool)
    return lambda qi, mi: ((q_seq[qi, None] == d_seq[None, mi])
                           & (((q_rank[qi, None] - d_rank[None, mi]).abs() <= max_frames)
                              | whole[qi, None]))


def model_queries(names: Sequence[str], max_queries: int | None, seed: int) -> list[str]:
    """The model images `main_from_model` labels as queries: all, or a deterministic random
    subset of `max_queries` (in name order)."""
    if max_queries is None or max_queries >= len(names):
        return list(names)
    keep = np.sort(np.random.default_rng(seed).choice(len(names), max_queries, replace=False))
    return [names[i] for i in keep]


def default_matcher(device: str | torch.device | None = None) -> str:
    """LightGlue on CUDA, the ~100x faster mutual-NN matcher on CPU (logged); `device` as
    `backends.resolve_device` takes it."""
    name = "aliked+lightglue" if resolve_device(device).type == "cuda" else "mnn"
    logger.info("Label matcher: %s (%s).", name, "CUDA" if name != "mnn" else "no CUDA")
    return name


def posed_model_images(reference_sfm: Path | pycolmap.Reconstruction
                       ) -> tuple[list[str], dict[str, pycolmap.Camera], dict[str, np.ndarray]]:
    """Names (sorted), cameras and camera-to-world poses of the posed images of a COLMAP
    model (binary or text, as hloc writes `reference_sfm` / `sfm_*`)."""
    rec = reference_sfm
    if not isinstance(rec, pycolmap.Reconstruction):
        rec = read_model(reference_sfm)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise UserError(f"The reference model {reference_sfm} has no posed image.")
    cameras = {im.name: rec.cameras[im.camera_id] for im in images}
    poses = {im.name: invert_pose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]))
             for im in images}
    return [im.name for im in images], cameras, poses


def main_from_model(
    reference_sfm: Path | pycolmap.Reconstruction,
    global_descriptors: Path | Sequence[Path],
    features: Path,
    output: Path,
    num_candidates: int = 100,
    max_queries: int | None = None,
    matcher: str | dict | None = None,
    matches: Path | None = None,
    seed: int = 0,
    exclude_frames: int = EXCLUDE_FRAMES,
    tau2: float = TAU2,
    min_score: float = MIN_SCORE,
    device: str | torch.device | None = None,
    isolated: Collection[str] = (),
) -> Path:
    """Database-database labels from an hloc reference model (no Capture): every posed image
    is a training query against the model's other images, minus its neighbouring frames
    (`neighbour_mask`, `exclude_frames`), and minus its whole sequence for the `isolated`
    images where the model has several sequences; matched on `device`; writes `output` in the
    layout of `main`. Arguments, files and the model are checked once, before any matching."""
    device = resolve_device(device)
    matcher = matcher or default_matcher(device)
    model_dir = None if isinstance(reference_sfm, pycolmap.Reconstruction) else reference_sfm
    existing_dir("reference_sfm", model_dir)
    global_descriptors = check_inputs(global_descriptors, features, output, num_candidates,
                                      max_queries, matcher, matches, model_dir)
    positive("exclude_frames", exclude_frames, zero=True)
    names, cameras, poses = posed_model_images(reference_sfm)
    queries = model_queries(names, max_queries, seed)
    if isolated and len(set(frame_ranks(names)[0])) < 2:
        logger.info("One sequence in the model: the isolated queries keep the other frames "
                    "of their recording (beyond %d) as candidates.", exclude_frames)
        isolated = ()
    logger.info("Labelling %d model images x %d candidates (%d database images, neighbouring "
                "frames within %d excluded; %d queries against other sequences only).",
                len(queries), num_candidates, len(names), exclude_frames, len(isolated))
    topk, similarity = candidates_by_name(queries, names, global_descriptors, num_candidates,
                                          neighbour_mask(queries, names, exclude_frames,
                                                         set(isolated)))
    return label_pairs(queries, names, topk, similarity, cameras, poses, features, output,
                       matcher, matches, tau2, min_score, device)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Sampson-score relevance labels (.npz).")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--scene", type=Path, help="LaMAR scene (folder holding sessions/)")
    source.add_argument("--reference_sfm", type=Path,
                        help="COLMAP model (hloc's reference_sfm / sfm_*): db-db labels")
    parser.add_argument("--global_descriptors", type=Path, nargs="+", required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--mode", choices=["train", "val"], default="train",
                        help="--scene only: map (train) or query_val (val) queries")
    parser.add_argument("--num_candidates", type=int, default=100)
    parser.add_argument("--max_queries", type=int)
    parser.add_argument("--matcher", choices=sorted(matcher_confs),
                        help="--scene: aliked+lightglue; --reference_sfm: LightGlue on CUDA, "
                             "else mnn")
    parser.add_argument("--matches", type=Path, help="existing matches of the labelled pairs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--exclude_frames", type=int,
                        help="--reference_sfm only: skip candidates of the same sequence within "
                             f"this many frames of the query (default {EXCLUDE_FRAMES})")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--query_sessions", nargs="+", default=list(VAL_SESSIONS))
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda if available)")
    args = parser.parse_args(argv)
    if args.reference_sfm is not None and args.mode != "train":
        parser.error("--mode val needs --scene (query_val sessions with ground truth)")
    if args.scene is not None and args.exclude_frames is not None:
        parser.error("--exclude_frames is for --reference_sfm: a scene's training queries "
                     "exclude their whole subsession instead")
    if args.exclude_frames is None:
        args.exclude_frames = EXCLUDE_FRAMES
    return args


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.ground_truth`; bad input exits with one line naming
    its flag. It parses; `main` / `main_from_model` check every input once, before any
    matching."""
    args = parse_args(argv)
    with as_flags(args):
        if args.reference_sfm is not None:
            return main_from_model(args.reference_sfm, args.global_descriptors, args.features,
                                   args.output, args.num_candidates, args.max_queries,
                                   args.matcher, args.matches, args.seed, args.exclude_frames,
                                   device=args.device)
        return main(args.scene, args.global_descriptors, args.features, args.output, args.mode,
                    args.num_candidates, args.max_queries, args.matcher or "aliked+lightglue",
                    args.matches, args.seed, args.map_session, args.query_sessions,
                    device=args.device)


def place_block(centres: np.ndarray, fraction: float, gap: float, seed: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(held, dropped) query masks of a place-disjoint split: `held` is a contiguous block of
    `fraction` of the camera centres (N, 3) along the map's main horizontal axis, its start
    drawn with `seed`; `dropped` the `gap` fraction on each side of it, so that no kept query
    sees the held-out place from next door."""
    xy = centres[:, :2] - centres[:, :2].mean(0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0] if len(xy) > 1 else np.array([1.0, 0.0])
    rank = np.empty(len(xy), int)
    rank[np.argsort(xy @ axis, kind="stable")] = np.arange(len(xy))
    count, margin = max(1, int(round(fraction * len(xy)))), int(round(gap * len(xy)))
    start = int(np.random.default_rng(seed).integers(0, len(xy) - count + 1))
    held = (rank >= start) & (rank < start + count)
    dropped = ~held & (rank >= start - margin) & (rank < start + count + margin)
    return held, dropped


def split_labels(labels: Path, fit: Path, select: Path, select_fraction: float, seed: int,
                 held: Collection[str] | None = None, dropped: Collection[str] = ()
                 ) -> tuple[Path, Path]:
    """Split a labels .npz by query into a training part and a model-selection part
    (`select_fraction` of the queries, drawn with `seed`). Given `held` query names (a place:
    `place_block`), the selected part is those queries, and those of `dropped` go to neither."""
    with np.load(labels) as data:
        arrays = {k: data[k] for k in data.files}
    names = [str(q) for q in arrays["query_names"]]
    num = len(names)
    if held is not None:
        chosen, dropped = np.isin(names, list(held)), np.isin(names, list(dropped))
    else:
        chosen, dropped = np.zeros(num, bool), np.zeros(num, bool)
        count = max(1, int(round(select_fraction * num)))
        chosen[np.random.default_rng(seed).choice(num, count, replace=False)] = True
    for path, rows in ((fit, ~chosen & ~dropped), (select, chosen)):
        part = {k: (v[rows] if k != "db_names" and len(v) == num else v) for k, v in arrays.items()}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fd:
                np.savez(fd, **part)
    return fit, select


def oracle_pairs(path: Path, labels: Mapping[str, np.ndarray], poses: Mapping[str, np.ndarray],
                 num: int) -> Path:
    """Pairs of each labelled query with its best candidates under the true poses.

    Candidates must overlap the query's field of view (LaMAR positional rule: 10 m sectors,
    |dz| <= 3 m), then rank by ground-truth Sampson score: what a perfect retrieval would give,
    so localizing with these pairs tests the localization alone. The view test matters where
    identical rooms repeat on other floors, whose matches can reach the Sampson threshold by
    chance.
    """
    db, topk = labels["db_names"], labels["topk"]
    q_pose = torch.from_numpy(np.stack([poses[str(q)] for q in labels["query_names"]]))
    db_pose = torch.from_numpy(np.stack([poses[str(n)] for n in db]))[topk]
    overlap = fov_overlap(q_pose[:, None].expand_as(db_pose), db_pose).numpy()
    score = np.where(overlap > 0, labels["scores"], -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")[:, :num]
    rows, cols = np.nonzero(np.isfinite(np.take_along_axis(score, order, 1)))
    queries = labels["query_names"].astype(str)
    write_pairs(path, zip(queries[rows], db[topk[rows, order[rows, cols]]].astype(str)))
    return path


if __name__ == "__main__":
    cli()
