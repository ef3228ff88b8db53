"""Localize LaMAR queries with GCSA-re-ranked retrieval, end to end (the main job).

Without `--scene_dir` it generates (once, cached) the synthetic default scene and runs on it;
with `--scene_dir` it runs on a real LaMAR scene (e.g. datasets/lamar/CAB). Steps, each an
hloc-style module talking through hloc/LaMAR files cached in `--outputs`:
features + global descriptors -> side information -> map-map pairs (top 100 ∩ frustums, 20 m)
-> matching -> triangulation with the known map poses -> ground-truth labels + two-stage training
(unless `--checkpoint`) -> per re-ranker: query pairs (top `--num_candidates` re-ranked), matching,
pycolmap localization with the top 1 and top 10 -> recall table, JSON, LaMAR poses, PNG.

Every output file name carries a hash of its step's conf and of the confs of the steps it
depends on, so a re-run with the same arguments recomputes nothing and changing one step's conf
recomputes only what depends on it.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pycolmap
import torch

from gcsa_hloc import (
    features,
    global_features,
    ground_truth,
    localize,
    logger,
    matching,
    pairs_from_gcsa,
    side_info,
    synthetic,
    train,
)
from gcsa_hloc.capture import Capture, reconstruction_from_images
from gcsa_hloc.evaluate import load_labels, pose_errors, pose_recall, retrieval_metrics
from gcsa_hloc.geometry import fov_overlap
from gcsa_hloc.io import FormatError, atomic_path, pairs_to_retrieval, read_pairs, write_pairs
from gcsa_hloc.rerank import LEARNED, RERANKERS
from pipelines import report



def conf_hash(*parts: Any) -> str:
    """Short stable hash of JSON-able confs (and of the hashes of upstream steps)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:8]


class Timer:
    """Wall time per pipeline step, printed as a summary at the end."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start

    def summary(self) -> str:
        total = sum(self.times.values())
        rows = [f"  {k:<28}{v:8.1f} s" for k, v in self.times.items()]
        return "\n".join(["Time per step:", *rows, f"  {'total':<28}{total:8.1f} s"])


def device_of(session_id: str) -> str:
    """LaMAR device name of a query session (hololens sessions are rig queries)."""
    return "hololens" if "hololens" in session_id else "phone"


def prepare_scene(args: argparse.Namespace) -> Path:
    """The scene root: `--scene_dir`, or the synthetic scene of `--preset`, generated once."""
    if args.scene_dir is not None:
        root = Path(args.scene_dir)
        Capture(root)  # raises a FormatError if this is not a LaMAR scene
        return root
    root = args.outputs / "scenes" / f"synthetic-{args.preset}-seed{args.seed}"
    if (root / "sessions").is_dir():
        logger.info("Using the cached synthetic scene %s.", root)
        return root
    logger.info("Generating the synthetic %s scene into %s.", args.preset, root)
    return synthetic.generate(root, preset=args.preset, seed=args.seed)


def select_query_sessions(capture: Capture, requested: Sequence[str] | None) -> list[str]:
    """The requested query sessions, or every query_val session of the scene."""
    if requested:
        missing = [s for s in requested if s not in capture.session_ids]
        if missing:
            raise FormatError(
                f"Query session(s) {missing} are not in {capture.root}/sessions "
                f"(found {capture.session_ids})."
            )
        return list(requested)
    found = [s for s in capture.session_ids if s.startswith("query_val")]
    if not found:
        raise FormatError(f"{capture.root} has no query_val_* session; pass --queries.")
    return found


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene_dir", type=Path, help="LaMAR scene root (holds sessions/)")
    parser.add_argument("--queries", nargs="+", help="query sessions (default: query_val_*)")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--preset", default="default", choices=sorted(synthetic.PRESETS),
                        help="synthetic scene when no --scene_dir is given")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reranker", nargs="+", default=["gcsa"],
                        help=f"one or several of {sorted(RERANKERS)}, or all")
    parser.add_argument("--checkpoint", type=Path, help="GCSA checkpoint (skips training)")
    parser.add_argument("--csa_checkpoint", type=Path, help="CSA checkpoint (skips its training)")
    parser.add_argument("--local_features", default=features.DEFAULT_CONF)
    parser.add_argument("--max_keypoints", type=int, help="override the local feature conf's")
    parser.add_argument("--global_features", default=global_features.DEFAULT_CONF)
    parser.add_argument("--matcher", default=matching.DEFAULT_CONF)
    parser.add_argument("--label_matcher", default="mnn",
                        help="matcher of the ground-truth labelling (LightGlue is exact but slow)")
    parser.add_argument("--train_conf", default="cpu", choices=sorted(train.CONFS))
    parser.add_argument("--num_candidates", type=int, default=100)
    parser.add_argument("--num_pairs_map", type=int, default=5)
    parser.add_argument("--num_loc", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--num_label_candidates", type=int, default=64,
                        help="labelled candidates per training query (>= the train conf's K1)")
    parser.add_argument("--max_train_queries", type=int, default=None,
                        help="subsample the map images used as training queries")
    parser.add_argument("--per_camera", action="store_true",
                        help="localize rig (HoloLens) queries camera by camera instead of as rigs (LaMAR)")
    parser.add_argument("--oracle", action="store_true",
                        help="also localize with pairs from the true poses (checks localization)")
    parser.add_argument("--json", type=Path, help="results JSON (default: in the outputs folder)")
    return parser.parse_args(argv)


def resolve_rerankers(names: Sequence[str]) -> list[str]:
    """The re-rankers to run, `all` expanded, unknown names rejected."""
    if "all" in names:
        return list(RERANKERS)
    unknown = [n for n in names if n not in RERANKERS]
    if unknown:
        raise SystemExit(f"error: unknown re-ranker(s) {unknown}; choose from {sorted(RERANKERS)} or all")
    return list(dict.fromkeys(names))


def split_labels(labels: Path, train_out: Path, val_out: Path, val_fraction: float, seed: int) -> None:
    """Split a training .npz by query into a training and a model-selection part."""
    with np.load(labels) as data:
        arrays = {k: data[k] for k in data.files}
    num = len(arrays["query_names"])
    val = np.zeros(num, bool)
    val[np.random.default_rng(seed).choice(num, max(1, int(round(val_fraction * num))), replace=False)] = True
    for path, rows in ((train_out, ~val), (val_out, val)):
        part = {k: (v[rows] if k not in ("db_names",) and len(v) == num else v) for k, v in arrays.items()}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fd:
                np.savez(fd, **part)


def ranked_labels(pairs: Path, labels: dict, num: int) -> tuple[np.ndarray, np.ndarray]:
    """Relevance (Q, num) of each labelled query's ranked list in a pairs file, and num_pos."""
    retrieval = pairs_to_retrieval(read_pairs(pairs))
    db_index = {n: i for i, n in enumerate(labels["db_names"])}
    rel = np.zeros((len(labels["query_names"]), num), bool)
    for qi, q in enumerate(labels["query_names"]):
        known = dict(zip(labels["topk"][qi].tolist(), labels["labels"][qi].tolist()))
        ranked = [db_index[n] for n in retrieval.get(str(q), [])][:num]
        rel[qi, : len(ranked)] = [known.get(j, False) for j in ranked]
    return rel, labels["num_pos"]


def oracle_pairs(path: Path, labels: dict, poses: dict[str, np.ndarray], num: int) -> Path:
    """Pairs of each labelled query with its best candidates under the true poses.

    Candidates must overlap the query's field of view (LaMAR positional rule: 10 m sectors,
    |dz| <= 3 m), then rank by ground-truth Sampson score: what a perfect retrieval would give,
    so localizing with these pairs tests the localization alone. The view test matters where
    identical rooms repeat on other floors, whose matches can reach the Sampson threshold by
    chance.
    """
    db = labels["db_names"]
    q_pose = torch.from_numpy(np.stack([poses[str(q)] for q in labels["query_names"]]))
    db_pose = torch.from_numpy(np.stack([poses[str(n)] for n in db]))[labels["topk"]]
    overlap = fov_overlap(q_pose[:, None].expand_as(db_pose), db_pose).numpy()
    score = np.where(overlap > 0, labels["scores"], -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")[:, :num]
    write_pairs(path, [(str(q), str(db[labels["topk"][i, j]]))
                       for i, q in enumerate(labels["query_names"]) for j in order[i]
                       if np.isfinite(score[i, j])])
    return path


def main(argv: Sequence[str] | None = None) -> dict:
    """Run the whole pipeline; returns the results dict written to the JSON file.

    Bad input (not a LaMAR scene, a malformed file, a checkpoint for other descriptors, ...)
    ends in SystemExit with the message, so the CLI exits non-zero without a traceback."""
    args = parse_args(argv)
    try:
        return run(args)
    except (ValueError, FileNotFoundError) as e:  # FormatError is a ValueError
        logger.debug("Pipeline stopped by bad input.", exc_info=True)
        raise SystemExit(f"error: {e}") from e


def run(args: argparse.Namespace) -> dict:
    """The pipeline steps for parsed arguments (see the module docstring)."""
    rerankers = resolve_rerankers(args.reranker)
    pycolmap.logging.minloglevel = 1  # COLMAP's per-image INFO lines drown the progress bars
    timer = Timer()
    with timer("scene"):
        scene = prepare_scene(args)
    capture = Capture(scene)
    query_sessions = select_query_sessions(capture, args.queries)
    with timer("read capture"):
        map_images = [r for r in capture.session(args.map_session).images() if r.cam_to_world is not None]
        queries = {sid: capture.session(sid).query_images() for sid in query_sessions}
    if not map_images:
        raise SystemExit(f"error: the session {args.map_session} of {scene} has no image with a known pose.")
    out = Path(args.outputs) / scene.name
    out.mkdir(parents=True, exist_ok=True)
    image_dir = scene / "sessions"
    map_names = [r.name for r in map_images]
    query_names = sorted(r.name for recs in queries.values() for r in recs)
    evaluated = [sid for sid in query_sessions if capture.session(sid).ground_truth_available()]
    for sid in sorted(set(query_sessions) - set(evaluated)):
        logger.warning("Session %s has no ground truth: its poses are written, not evaluated.", sid)

    # 1. local and global features of map and queries
    local_conf = features.confs.get(args.local_features, args.local_features)
    if args.max_keypoints is not None:
        if not isinstance(local_conf, dict):
            raise SystemExit("error: --max_keypoints applies to our own local feature confs only")
        local_conf = {**local_conf, "model": {**local_conf["model"], "max_num_keypoints": args.max_keypoints}}
    key_local = conf_hash(local_conf)
    feats = out / f"features-{key_local}.h5"
    with timer("local features"):
        features.main(local_conf, image_dir, image_list=map_names + query_names, feature_path=feats)
    global_conf = global_features.confs.get(args.global_features, args.global_features)
    key_global = conf_hash(global_conf, key_local, args.map_session)
    global_path = out / f"global-{key_global}.h5"
    with timer("global descriptors"):
        global_features.main(global_conf, feats, image_list=map_names + query_names, global_path=global_path,
                             fit_list=map_names, fit_prefix=None, image_dir=image_dir)
    descriptor_conf = {"local": local_conf, "global": global_conf}

    # 2. side information (database poses, radio descriptors with a past-only window for queries)
    key_side = conf_hash("side", args.map_session, query_sessions)
    side_path = out / f"side-info-{key_side}.h5"
    with timer("side information"):
        if not side_path.exists():
            side_info.main(scene, side_path, sessions=[args.map_session, *query_sessions])

    # 3. map: pairs (top 100 by similarity whose frustums intersect), matching, triangulation
    match_conf = matching.confs.get(args.matcher, args.matcher)
    key_match = conf_hash(match_conf, key_local)
    matches = out / f"matches-{key_match}.h5"
    key_map = conf_hash("map", key_global, args.num_pairs_map)
    pairs_map = out / f"pairs-map-{key_map}.txt"
    with timer("map pairs"):
        if not pairs_map.exists():
            pairs_from_gcsa.main(global_path, pairs_map, args.num_pairs_map, query_list=map_names,
                                 db_list=map_names, reranker="none", num_candidates=100,
                                 side_info=side_path, conf={"frustum_filter": True})
    with timer("map matching"):
        matching.main(match_conf, pairs_map, feats, matches=matches)
    sfm_dir = out / f"sfm-{conf_hash(key_map, key_match)}"
    with timer("triangulation"):
        if not (sfm_dir / "points3D.bin").exists():
            localize.triangulate(sfm_dir, reconstruction_from_images(map_images), image_dir, pairs_map, feats, matches)
    reconstruction = pycolmap.Reconstruction(sfm_dir)

    # 4. labels and training of the learned re-rankers
    label_conf = dict(matcher=args.label_matcher, num_train=args.num_label_candidates,
                      max_train_queries=args.max_train_queries, num_val=args.num_candidates)
    key_labels = conf_hash(label_conf, key_global)
    label_kw = dict(matcher=args.label_matcher, map_session=args.map_session, seed=args.seed)
    labels_val = None
    if evaluated:
        labels_val = out / f"labels-val-{key_labels}.npz"
        with timer("labels (val)"):
            if not labels_val.exists():
                ground_truth.main(scene, global_path, feats, labels_val, mode="val",
                                  num_candidates=args.num_candidates, query_sessions=evaluated, **label_kw)
    checkpoints = {"gcsa": args.checkpoint, "csa": args.csa_checkpoint}
    needs_training = [m for m in LEARNED if m in rerankers and checkpoints[m] is None]
    if needs_training:
        labels_all = out / f"labels-train-{key_labels}.npz"
        with timer("labels (train)"):
            if not labels_all.exists():
                ground_truth.main(scene, global_path, feats, labels_all, mode="train",
                                  num_candidates=args.num_label_candidates,
                                  max_queries=args.max_train_queries, **label_kw)
        labels_fit, labels_sel = out / f"labels-fit-{key_labels}.npz", out / f"labels-select-{key_labels}.npz"
        if not labels_sel.exists():
            split_labels(labels_all, labels_fit, labels_sel, 0.15, args.seed)
        train_conf = train.fit_to_labels(train.CONFS[args.train_conf], labels_fit)
        for method in needs_training:
            with timer(f"training ({method})"):
                checkpoints[method] = train.main(
                    train_conf, labels_fit, [labels_sel], [global_path],
                    out / f"train-{method}-{conf_hash(train_conf, key_labels, key_side)}",
                    side_info=side_path, method=method, descriptor_conf=descriptor_conf)

    # 5. per re-ranker: ranked candidates, then matching of the top num_loc, localization
    num_loc = sorted(set(args.num_loc))
    loc_queries = localize.queries_from_capture(capture, query_sessions)
    ranked = {}
    for name in rerankers:
        key = conf_hash(name, key_global, key_side, args.num_candidates,
                        str(checkpoints.get(name)) if name in LEARNED else None)
        ranked[name] = out / f"pairs-query-{name}-{key}.txt"
        with timer(f"re-ranking ({name})"):
            if not ranked[name].exists():
                pairs_from_gcsa.main(global_path, ranked[name], args.num_candidates, query_list=query_names,
                                     db_list=map_names, reranker=name, num_candidates=args.num_candidates,
                                     checkpoint=checkpoints.get(name), side_info=side_path)
    labels = load_labels(labels_val) if labels_val is not None else None
    if args.oracle and labels is not None:
        poses = {r.name: r.cam_to_world for r in map_images}
        poses.update({r.name: r.cam_to_world for sid in evaluated for r in queries[sid]})
        ranked["oracle"] = oracle_pairs(out / f"pairs-query-oracle-{key_labels}.txt", labels, poses,
                                        max(num_loc))
    loc_pairs = {}
    for name, path in ranked.items():
        retrieval = pairs_to_retrieval(read_pairs(path))
        for k in num_loc:
            loc_pairs[name, k] = path.with_name(f"{path.stem}-top{k}.txt")
            write_pairs(loc_pairs[name, k], [(q, r) for q, rs in retrieval.items() for r in rs[:k]])
    all_pairs = out / f"pairs-query-union-{conf_hash(sorted(str(p) for p in loc_pairs.values()))}.txt"
    write_pairs(all_pairs, sorted({p for f in loc_pairs.values() for p in read_pairs(f)}))
    with timer("query matching"):
        matching.main(match_conf, all_pairs, feats, matches=matches)

    results: dict[str, Any] = {"scene": str(scene), "rerankers": {}}
    errors: dict[str, dict] = {}
    for (name, k), pairs in loc_pairs.items():
        key_loc = conf_hash(key_match, sfm_dir.name, args.per_camera)
        res_path = pairs.with_name(f"results-{pairs.stem.removeprefix('pairs-query-')}-{key_loc}.txt")
        with timer("localization"):
            if not res_path.exists():
                res = localize.localize(reconstruction, loc_queries, pairs_to_retrieval(read_pairs(pairs)),
                                        feats, matches, rig=not args.per_camera)
                localize.write_results(res_path, res)
                for sid in query_sessions:
                    sq = [q for q in loc_queries if q.name.startswith(sid + "/")]
                    localize.write_lamar_poses(res_path.with_name(f"{res_path.stem}-{scene.name}_{sid}.txt"),
                                               localize.lamar_poses(res, sq))
        estimates = localize.read_results(res_path)
        entry = results["rerankers"].setdefault(name, {"localization": {}, "retrieval": None})
        for sid in evaluated:
            device = device_of(sid)
            gt = {r.name: r.cam_to_world for r in queries[sid]}
            rot, trans = pose_errors(estimates, gt)
            recall = pose_recall(rot, trans)
            loc = entry["localization"].setdefault(device, {"num_queries": len(gt)})
            loc[f"top{k}"] = {th: 100 * recall[f"({deg:g}deg, {m:g}m)"] for th, (deg, m) in report.THRESHOLDS.items()}
            errors.setdefault(name, {}).setdefault(device, {})[f"top{k}"] = (rot, trans)
        if labels is not None and name != "oracle" and entry["retrieval"] is None:
            rel, num_pos = ranked_labels(ranked[name], labels, args.num_candidates)
            metrics = retrieval_metrics(rel, num_pos)
            entry["retrieval"] = {"map@10": 100 * metrics["mAP@10"], "recall@10": 100 * metrics["Recall@10"]}
    json_path = args.json or out / "results.json"
    report.write_json(json_path, results)
    if errors:
        report.plot_recall_curves(json_path.with_suffix(".png"), errors)
    print(report.format_table(results))
    print(timer.summary())
    logger.info("Results in %s.", json_path)
    return results


if __name__ == "__main__":
    main()
