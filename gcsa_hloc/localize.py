"""Localize queries from 2D-3D matches against a triangulated map (pycolmap 4.x).

(a) The map: `triangulation.triangulate` (known poses fixed); `python -m gcsa_hloc.localize
    triangulate` runs its command line.
(b) `localize`: each query keypoint is linked to the 3D points of the db keypoints it matches
    in its retrieved images, never twice to the same point (a db keypoint without a 3D point,
    or beyond the 2D points a model holds for its image, links nothing); then
    `pycolmap.estimate_and_refine_absolute_pose` with RANSAC threshold = multiplier x keypoint
    uncertainty (LaMAR: 3.0 single image, 1.0 rig). Rig queries (HoloLens) go per camera, or
    with `rig=True` as one generalised absolute pose per rig frame. A failed query gets no
    pose (no fallback to a retrieved image's pose). With `covisibility_clustering` (hloc's),
    each cluster of retrieved images linked by common 3D points is localized on its own and
    the pose with the most inliers is kept (with `cluster_by_rank`: the first cluster, in the
    order of its best-ranked image, that gives a pose).
(c) Poses go to hloc's results format (`name qw qx qy qz tx ty tz`, cam_from_world; the name
    is the full image name, since LaMAR basenames repeat across cameras) and optionally to
    LaMAR's trajectories format (`timestamp, device_id, qw, .., tz`, camera/rig-to-world,
    keyed (ts, camera) for single cameras and (ts, rig) for rigs).
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger, triangulation
from .capture import Capture, Trajectories, camera_from_params, check_sessions, write_trajectories
from .errors import (FormatError, UnknownNameError, UserError, as_flags, command, existing_dir,
                     existing_file, finite_float, output_file, positive)
from .geometry import invert_pose
from .io import (keypoint_counts, pairs_to_retrieval, read_keypoints, read_matches_flat,
                 read_pairs, text_lines, write_results)

MULTIPLIER_SINGLE = 3.0  # LaMAR pnp_error_multiplier, single images
MULTIPLIER_RIG = 1.0  # LaMAR pnp_error_multiplier, rigs


@dataclass
class Query:
    """A query image with its camera and, when it belongs to a rig frame, the rig."""

    name: str
    camera: pycolmap.Camera
    timestamp: int | None = None  # LaMAR key, for the LaMAR poses file
    device_id: str | None = None  # LaMAR trajectory id: the camera id, or the rig id
    rig_from_cam: np.ndarray | None = None  # T_rig<-cam 4x4 when device_id is a rig


def queries_from_capture(capture: Capture, session_ids: Sequence[str]) -> list[Query]:
    """Queries (queries.txt keys, rigs expanded to cameras) of LaMAR sessions;
    UnknownNameError naming the scene and its sessions for an unknown session id."""
    check_sessions(capture, session_ids, "query_sessions")
    out = []
    for sid in session_ids:
        session = capture.session(sid)
        for r in session.query_images():
            rig = session.rigs.get(r.key_id)
            out.append(Query(r.name, r.camera, r.timestamp, r.key_id,
                             None if rig is None else rig[r.sensor_id]))
    return out


def read_queries_with_intrinsics(path: Path) -> list[Query]:
    """hloc's query list `name MODEL W H p...`; FormatError naming file:line, also for a list
    without any query."""
    out = []
    for lineno, line in text_lines(path):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        try:
            camera = camera_from_params(tokens[1:])
        except ValueError as e:
            raise FormatError(f"{path}:{lineno}: query {tokens[0]}: {e}") from None
        out.append(Query(tokens[0], camera))
    if not out:
        raise FormatError(f"{path}: no query (expected lines 'name MODEL W H params...').")
    return out


def point3D_ids(image: pycolmap.Image, num_keypoints: int = 0) -> np.ndarray:
    """3D point id (int64, -1 if none) of every 2D point of a model image, padded with -1 to
    `num_keypoints`: a model may hold fewer 2D points than the features file has keypoints
    (none at all for an image in no triangulated pair), and those keypoints have no 3D point."""
    ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
    return np.pad(ids, (0, max(0, num_keypoints - len(ids))), constant_values=-1)


def _pose_options(max_error: float, seed: int) -> tuple[pycolmap.AbsolutePoseEstimationOptions,
                                                        pycolmap.AbsolutePoseRefinementOptions]:
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = max_error
    est.ransac.random_seed = seed
    return est, pycolmap.AbsolutePoseRefinementOptions()


def _to_matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    return np.vstack([rigid.matrix(), [0, 0, 0, 1]])


def covisibility_clusters(observed: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Groups of images linked, directly or through others, by a common 3D point (hloc's
    covisibility clustering): `observed` holds the 3D point ids of each image (-1: none, as
    `point3D_ids`); a group holds image indices, ascending; the largest group comes first and,
    at equal size, the one holding the earlier image."""
    image = np.repeat(np.arange(len(observed)), [len(o) for o in observed])
    points = np.concatenate([np.zeros(0, np.int64), *observed]).astype(np.int64)
    image = image[points >= 0]
    _, point = np.unique(points[points >= 0], return_inverse=True)
    label = np.arange(len(observed))
    while True:  # each image takes the smallest label of the images one common point away
        point_label = np.full(point.max(initial=-1) + 1, len(observed))
        np.minimum.at(point_label, point, label[image])
        new = label.copy()
        np.minimum.at(new, image, point_label[point])
        if (new == label).all():
            break
        label = new
    heads, sizes = np.unique(label, return_counts=True)  # label: the group's earliest image
    return [np.flatnonzero(label == h) for h in heads[np.lexsort((heads, -sizes))]]


def _correspondences(
    rec: pycolmap.Reconstruction, observed: Mapping[str, np.ndarray], qnames: list[str],
    keypoints: Mapping[str, tuple[np.ndarray, float]], pairs: list[tuple[str, str]],
    matches: Path,
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{query: (2D points (m, 2) in COLMAP pixels, 3D points (m, 3), map image (m,))} from the
    matches of the (query, map image) pairs; `observed` maps the map images to their 3D point
    ids, and the map image of a link is its index there. Each (query keypoint, 3D point) link
    is kept once (the images that share a 3D point are covisible: one cluster)."""
    owner, iq, idb, _ = read_matches_flat(matches, pairs)
    ids = list(observed.values())
    sizes = np.array([len(x) for x in ids], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    dindex = {d: i for i, d in enumerate(observed)}
    qindex = {q: i for i, q in enumerate(qnames)}
    pair_query = np.array([qindex[q] for q, _ in pairs], np.int64).reshape(-1)
    pair_db = np.array([dindex[d] for _, d in pairs], np.int64).reshape(-1)
    pair_offset, pair_size = offsets[pair_db], sizes[pair_db]
    qsize = np.array([len(keypoints[q][0]) for q in qnames], np.int64)
    bad = (idb >= pair_size[owner]) | (iq >= qsize[pair_query[owner]])
    if bad.any():
        q, d = pairs[owner[int(np.argmax(bad))]]
        raise FormatError(f"Matches of ({q}, {d}) in {matches} reference keypoints beyond those "
                          "of the features file or the model (do they come from other features?).")
    all_ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    pid = all_ids[pair_offset[owner] + idb]
    qidx = pair_query[owner]
    keep = pid >= 0
    order = np.argsort(qidx[keep], kind="stable")
    qk, iqk, pidk = qidx[keep][order], iq[keep][order], pid[keep][order]
    dbk = pair_db[owner][keep][order]
    bounds = np.searchsorted(qk, np.arange(len(qnames) + 1))
    point_ids = np.array(sorted(rec.points3D), np.int64)
    xyz = np.array([rec.points3D[i].xyz for i in point_ids.tolist()]).reshape(-1, 3)
    corr = {}
    for i, q in enumerate(qnames):
        span = slice(bounds[i], bounds[i + 1])
        links, first = np.unique(np.stack([iqk[span], pidk[span]], 1), axis=0,
                                 return_index=True)
        corr[q] = (keypoints[q][0][links[:, 0]] + 0.5,
                   xyz[np.searchsorted(point_ids, links[:, 1])], dbk[span][first])
    return corr


def _map_groups(observed: Sequence[np.ndarray], retrieved: Sequence[Sequence[int]],
                clustering: bool, by_rank: bool = False) -> list[np.ndarray]:
    """The sets of map images (indices into `observed`) to localize a query against, from its
    cameras' ranked lists `retrieved` (one list for a single image): all of them together, or
    each covisibility cluster on its own, largest first, or `by_rank`: for rank r = 1, 2, ...
    the clusters holding the rank-r image of some camera, together (each set once)."""
    depth = max(map(len, retrieved), default=0)
    levels = [[ids[r] for ids in retrieved if r < len(ids)] for r in range(depth)]
    ranked = np.array(list(dict.fromkeys(d for level in levels for d in level)), np.int64)
    if not clustering:
        return [ranked]
    clusters = covisibility_clusters([observed[i] for i in ranked])
    if not by_rank:
        return [ranked[c] for c in clusters]
    cluster_of = {int(ranked[i]): c for c, members in enumerate(clusters) for i in members}
    chosen = dict.fromkeys(tuple(sorted({cluster_of[d] for d in level})) for level in levels)
    return [ranked[np.concatenate([clusters[c] for c in ids])] for ids in chosen]


def _in_group(links: tuple[np.ndarray, np.ndarray, np.ndarray], group: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """The 2D and 3D points of the links that come from the map images of `group`."""
    keep = np.isin(links[2], group)
    return links[0][keep], links[1][keep]


def _absolute_pose(p2d: np.ndarray, p3d: np.ndarray, camera: pycolmap.Camera, max_error: float,
                   seed: int) -> dict | None:
    """Camera pose (cam_to_world, num_inliers, num_matches) from 2D-3D matches, or None."""
    if len(p2d) < 4:
        return None
    est, ref = _pose_options(max_error, seed)
    ret = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera, est, ref)
    if ret is None:
        return None
    return {"cam_to_world": invert_pose(_to_matrix(ret["cam_from_world"])),
            "num_inliers": int(ret["num_inliers"]), "num_matches": len(p2d)}


def _rig_pose(links: Sequence[tuple[np.ndarray, np.ndarray]], members: Sequence[Query],
              max_error: float, seed: int) -> dict | None:
    """Rig pose (rig_to_world, num_inliers, num_matches) of a rig frame from the 2D-3D matches
    of each of its cameras (generalised absolute pose), or None."""
    p2d = np.concatenate([p for p, _ in links])
    if len(p2d) < 4:
        return None
    p3d = np.concatenate([x for _, x in links])
    cam_idx = np.concatenate([np.full(len(p), i) for i, (p, _) in enumerate(links)])
    ransac = pycolmap.RANSACOptions(max_error=max_error)
    ransac.random_seed = seed
    ret = pycolmap.estimate_and_refine_generalized_absolute_pose(
        p2d, p3d, cam_idx.tolist(),
        [pycolmap.Rigid3d(invert_pose(m.rig_from_cam)[:3, :4]) for m in members],
        [m.camera for m in members], ransac, pycolmap.AbsolutePoseRefinementOptions())
    if ret is None:
        return None
    return {"rig_to_world": invert_pose(_to_matrix(ret["rig_from_world"])),
            "num_inliers": int(ret["num_inliers"]), "num_matches": len(p2d)}


def _best_pose(groups: Sequence[np.ndarray], estimate: Callable[[np.ndarray], dict | None],
               first: bool = False) -> tuple[int, dict] | None:
    """(group index, pose) of the pose with the most inliers over the groups of map images,
    the earlier group at a tie, or with `first` of the first group that gives a pose; None if
    no group gives a pose."""
    best = None
    for i, group in enumerate(groups):
        ret = estimate(group)
        if ret is not None and (best is None or ret["num_inliers"] > best[1]["num_inliers"]):
            best = (i, ret)
            if first:
                break
    return best


def localize(
    reconstruction: pycolmap.Reconstruction,
    queries: Sequence[Query],
    retrieval: Mapping[str, Sequence[str]],
    features: Path,
    matches: Path,
    multiplier: float | None = None,
    rig: bool = False,
    seed: int = 0,
    covisibility_clustering: bool = False,
    cluster_by_rank: bool = False,
) -> dict[str, dict]:
    """Poses of the queries: {name: {cam_to_world (4, 4), num_inliers, num_matches}}.

    Only localized queries appear. `retrieval` maps a query to its retrieved map images (those
    absent from the model are dropped, but not all of them); a query without retrieved images
    is not localized; a retrieval query without a camera in `queries` is an error. With `rig`,
    the cameras of one
    rig frame (same device_id and timestamp) are localized together (generalised absolute
    pose) and every camera of the frame gets the rig pose composed with its calibration;
    other queries go one by one. RANSAC threshold: `multiplier` (default 3.0 single, 1.0 rig)
    x the query keypoints' uncertainty. With `covisibility_clustering` (hloc's), the retrieved
    images of a query (of a rig frame: of all its cameras) are split into covisibility
    clusters, each is localized on its own and the pose with the most inliers is kept, so
    that a look-alike place among the retrieved images cannot lend its support to a pose; the
    results then also say which cluster won (`cluster`, 0 = largest) of `num_clusters`.
    With `cluster_by_rank` the clusters are tried in the order of their best-ranked retrieved
    image and the first that gives a pose is kept: the re-ranker's rank 1 picks the place, the
    other retrieved images of that place add their support (top k then does not settle in a
    larger look-alike place that top 1 avoided).
    """
    by_name = {q.name: q for q in queries}
    unknown = sorted(set(retrieval) - set(by_name))
    if unknown:
        raise UnknownNameError(f"{len(unknown)} retrieval query image(s) have no known camera "
                               f"(not in the query list), e.g. {unknown[:3]}")
    model_images = {im.name: im for im in reconstruction.images.values()}
    qnames = [q.name for q in queries if retrieval.get(q.name)]
    pairs, dropped = [], []
    for q in qnames:
        dbs = [d for d in retrieval[q] if d in model_images]
        dropped += [d for d in retrieval[q] if d not in model_images]
        pairs += [(q, d) for d in dbs]
    if dropped and not pairs:
        raise UnknownNameError(f"None of the {len(dropped)} retrieved image(s) is in the "
                               f"reference model, e.g. {dropped[:3]}: pairs and model do not "
                               "belong together.")
    if dropped:
        logger.warning("%d retrieved image(s) are not in the model and were dropped, e.g. %s.",
                       len(dropped), dropped[:3])
    keypoints = read_keypoints(features, qnames)
    map_names = sorted({d for _, d in pairs})
    counts = keypoint_counts(features, map_names)
    observed = {d: point3D_ids(model_images[d], counts.get(d, 0)) for d in map_names}
    corr = _correspondences(reconstruction, observed, qnames, keypoints, pairs, matches)
    dindex = {d: i for i, d in enumerate(observed)}
    retrieved: dict[str, list[int]] = defaultdict(list)
    for q, d in pairs:
        retrieved[q].append(dindex[d])
    observed_list = list(observed.values())
    results: dict[str, dict] = {}
    won: dict[str, tuple[int, int]] = {}  # name: (winning cluster, number of clusters)
    frames: dict[tuple, list[Query]] = defaultdict(list)
    singles = []
    for q in qnames:
        if rig and by_name[q].rig_from_cam is not None:
            frames[(by_name[q].device_id, by_name[q].timestamp)].append(by_name[q])
        else:
            singles.append(q)
    for q in tqdm(singles, desc="localize", smoothing=0.1, disable=not singles):
        groups = _map_groups(observed_list, [retrieved[q]], covisibility_clustering,
                             cluster_by_rank)
        error = (multiplier or MULTIPLIER_SINGLE) * keypoints[q][1]
        best = _best_pose(groups, lambda g: _absolute_pose(*_in_group(corr[q], g),
                                                           by_name[q].camera, error, seed),
                          cluster_by_rank)
        if best is not None:
            results[q], won[q] = best[1], (best[0], len(groups))
    # every camera of a rig frame gets the rig pose, also those not retrieved / not matched
    members_of: dict[tuple, list[Query]] = defaultdict(list)
    for q in queries:
        if q.rig_from_cam is not None:
            members_of[(q.device_id, q.timestamp)].append(q)
    for key, members in tqdm(frames.items(), desc="localize rigs", smoothing=0.1,
                             disable=not frames):
        groups = _map_groups(observed_list, [retrieved[m.name] for m in members],
                             covisibility_clustering, cluster_by_rank)
        error = (multiplier or MULTIPLIER_RIG) * max(keypoints[m.name][1] for m in members)
        best = _best_pose(groups, lambda g: _rig_pose([_in_group(corr[m.name], g)
                                                       for m in members], members, error, seed),
                          cluster_by_rank)
        if best is None:
            continue
        for q in members_of[key]:
            results[q.name] = {"cam_to_world": best[1]["rig_to_world"] @ q.rig_from_cam,
                               "num_inliers": best[1]["num_inliers"],
                               "num_matches": best[1]["num_matches"]}
            won[q.name] = (best[0], len(groups))
    if covisibility_clustering:
        for name, (cluster, num_clusters) in won.items():
            results[name].update(cluster=cluster, num_clusters=num_clusters)
        logger.info("Covisibility clustering: %.1f clusters per localized query image, %d of "
                    "%d took their pose from a cluster other than the %s.",
                    np.mean([n for _, n in won.values()]) if won else 0.0,
                    sum(c > 0 for c, _ in won.values()), len(won),
                    "best-ranked" if cluster_by_rank else "largest")
    return results


def lamar_poses(results: Mapping[str, dict], queries: Sequence[Query]
                ) -> dict[tuple[int, str], np.ndarray]:
    """{(timestamp, device_id): device-to-world} for LaMAR: cameras as they are, rigs from the
    rig pose (rig mode) or from the camera with the most inliers (per-camera mode)."""
    best: dict[tuple[int, str], tuple[int, np.ndarray]] = {}
    for q in queries:
        if q.name not in results:
            continue
        if q.timestamp is None or q.device_id is None:
            raise UserError(f"Query {q.name} has no LaMAR timestamp/device id (LaMAR poses "
                            "need the queries of a LaMAR scene).")
        res = results[q.name]
        pose = res["cam_to_world"]
        if q.rig_from_cam is not None:
            pose = pose @ invert_pose(q.rig_from_cam)
        key = (q.timestamp, q.device_id)
        if key not in best or res["num_inliers"] > best[key][0]:
            best[key] = (res["num_inliers"], pose)
    return {k: v[1] for k, v in best.items()}


def write_lamar_poses(path: Path, poses: Mapping[tuple[int, str], np.ndarray]) -> None:
    """LaMAR trajectories file `timestamp, device_id, qw, qx, qy, qz, tx, ty, tz`, sorted by key,
    written by capture's trajectories writer."""
    write_trajectories(path, Trajectories.from_rows((*key, poses[key]) for key in sorted(poses)))


def write_session_poses(prefix: Path, results: Mapping[str, dict], queries: Sequence[Query]
                        ) -> list[Path]:
    """LaMAR poses files `<prefix>_<session>.txt`, one per query session (the first part of
    the query names), as LaMAR's submissions are split."""
    sessions = sorted({q.name.split("/", 1)[0] for q in queries})
    paths = []
    for sid in sessions:
        mine = [q for q in queries if q.name.startswith(sid + "/")]
        paths.append(prefix.with_name(f"{prefix.name}_{sid}.txt"))
        write_lamar_poses(paths[-1], lamar_poses(results, mine))
    return paths


def main(
    reference_sfm: Path | pycolmap.Reconstruction,
    queries: Path | Sequence[Query] | None,
    retrieval: Path,
    features: Path,
    matches: Path,
    results: Path,
    ransac_multiplier: float | None = None,
    rig: bool = False,
    lamar_output: Path | None = None,
    seed: int = 0,
    covisibility_clustering: bool = False,
    cluster_by_rank: bool = False,
    scene: Path | None = None,
    query_sessions: Sequence[str] = (),
) -> Path:
    """Localize the queries against a triangulated model and write hloc results (+ LaMAR).

    `queries` is an hloc query list with intrinsics, `Query` objects, or None for the queries
    of the LaMAR `query_sessions` of `scene` (`queries_from_capture`); `retrieval` an hloc
    pairs file (query, map image). Every input is checked once, before any pose is estimated
    or any file written. `covisibility_clustering`, `cluster_by_rank`: see `localize`.
    """
    if (queries is None) == (scene is None) or (scene is not None and not query_sessions):
        raise UserError("Give the queries (an hloc query list or Query objects), or a LaMAR "
                        "scene with its query_sessions.")
    model_dir = None if isinstance(reference_sfm, pycolmap.Reconstruction) else reference_sfm
    query_list = queries if isinstance(queries, (str, Path)) else None
    positive("ransac_multiplier", ransac_multiplier)
    existing_dir("reference_sfm", model_dir)
    existing_file("queries", query_list)
    existing_dir("scene", scene)
    for flag, path in (("retrieval", retrieval), ("features", features), ("matches", matches)):
        existing_file(flag, path)
    inputs = [retrieval, features, matches, query_list, model_dir, scene]
    output_file("results", results, inputs)
    output_file("lamar_output", lamar_output, inputs + [results])
    if scene is not None:
        queries = queries_from_capture(Capture(scene), query_sessions)
    rec = triangulation.load_model(reference_sfm)
    if not rec.num_images():
        raise UserError(f"The reference model {reference_sfm} has no image.")
    if query_list is not None:
        queries = read_queries_with_intrinsics(Path(query_list))
    if lamar_output is not None and any(q.timestamp is None for q in queries):
        raise UserError("LaMAR poses (lamar_output) need the queries of a LaMAR scene, not a "
                        "query list.")
    retrieval_dict = pairs_to_retrieval(read_pairs(retrieval))
    res = localize(rec, queries, retrieval_dict, features, matches, ransac_multiplier, rig, seed,
                   covisibility_clustering, cluster_by_rank)
    lamar = None if lamar_output is None else lamar_poses(res, queries)
    write_results(results, res)
    if lamar is not None:
        write_lamar_poses(lamar_output, lamar)
    logger.info("Localized %d of %d query images -> %s", len(res), len(queries), results)
    return Path(results)


def parser() -> argparse.ArgumentParser:
    """The command line of `python -m gcsa_hloc.localize` (subcommands triangulate, localize)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    triangulation.add_arguments(sub.add_parser("triangulate",
                                                help="triangulate the map of a LaMAR scene"))
    loc = sub.add_parser("localize", help="localize queries against a triangulated map")
    loc.add_argument("--reference_sfm", type=Path, required=True)
    loc.add_argument("--queries", type=Path, help="hloc query list with intrinsics")
    loc.add_argument("--scene", type=Path, help="LaMAR scene, with --query_sessions")
    loc.add_argument("--query_sessions", nargs="+")
    loc.add_argument("--retrieval", type=Path, required=True)
    loc.add_argument("--features", type=Path, required=True)
    loc.add_argument("--matches", type=Path, required=True)
    loc.add_argument("--results", type=Path, required=True)
    loc.add_argument("--lamar_output", type=Path)
    loc.add_argument("--ransac_multiplier", type=finite_float)
    loc.add_argument("--rig", action="store_true", help="generalised absolute pose per rig")
    loc.add_argument("--covisibility_clustering", action="store_true",
                     help="localize each covisibility cluster of the retrieved images on its "
                     "own and keep the pose with the most inliers (hloc's)")
    loc.add_argument("--cluster_by_rank", action="store_true",
                     help="with --covisibility_clustering: keep the pose of the first cluster, "
                     "by the rank of its best retrieved image, that gives one")
    return parser


@command
def cli(argv: Sequence[str] | None = None) -> Path | pycolmap.Reconstruction:
    """Entry point of `python -m gcsa_hloc.localize`; bad input exits with one error line
    naming its flag. It parses; `main` (or `triangulation.run`) checks every input once,
    before any work."""
    p = parser()
    args = p.parse_args(argv)
    if args.command == "triangulate":
        return triangulation.run(args)
    if (args.queries is None) == (args.scene is None):
        p.error("give either --queries or --scene with --query_sessions")
    if args.scene is not None and not args.query_sessions:
        p.error("--scene needs --query_sessions")
    if args.lamar_output is not None and args.queries is not None:
        p.error("--lamar_output needs --scene (LaMAR timestamps and devices)")
    with as_flags(args):
        return main(args.reference_sfm, args.queries, args.retrieval, args.features,
                    args.matches, args.results, args.ransac_multiplier, args.rig,
                    args.lamar_output, covisibility_clustering=args.covisibility_clustering,
                    cluster_by_rank=args.cluster_by_rank, scene=args.scene,
                    query_sessions=args.query_sessions or ())


if __name__ == "__main__":
    cli()
