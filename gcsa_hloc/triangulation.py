"""Triangulate a map with known poses (pycolmap 4.x), hloc's `triangulation` step.

A COLMAP database holds the keypoints (+0.5, COLMAP's pixel convention) of every reference
image with features, in a pair or not (as hloc imports them: a map image that no pair reaches
keeps its keypoints as 2D points without 3D points, which query matches index), and, per
map-map pair,
the matches and a two-view geometry with config CALIBRATED whose inliers are the matches with
a Sampson error (`geometry.sampson_errors_of_matches`) under `max_error` x keypoint
uncertainty for the known poses (hloc's UNDEFINED config gives 0 points on pycolmap 4.2.1);
then `pycolmap.triangulate_points` with the poses fixed. Two-view tracks are kept (COLMAP
drops them by default), which matters for sparse maps. The queries are localized against the
result by `localize`.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import re
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np
import pycolmap

from . import logger
from .capture import Capture, ImageRecord, check_sessions, new_camera
from .errors import (UnknownNameError, UserError, command, existing_dir, existing_file,
                     finite_float, output_dir, positive)
from .geometry import invert_pose, sampson_errors_of_matches
from .io import (atomic_path, list_h5_names, read_keypoints, read_matches_flat, read_model,
                 read_pairs, unique_pairs)

MAX_ERROR = 4.0  # a match is an inlier under this many keypoint uncertainties of Sampson error


def reconstruction_from_images(records: Sequence[ImageRecord]) -> pycolmap.Reconstruction:
    """A pycolmap.Reconstruction of posed images (no points), e.g. for hloc triangulation.

    Cameras with identical model, size and parameters are shared; image ids follow `records`.
    """
    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    for image_id, r in enumerate(records, 1):
        if r.cam_to_world is None:
            raise UserError(f"Image {r.name} has no known pose (cam_to_world is None).")
        cam = r.camera
        key = (cam.model_name, cam.width, cam.height, tuple(np.asarray(cam.params).tolist()))
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(
                new_camera(cam.model_name, cam.width, cam.height, cam.params, camera_ids[key])
            )
        image = pycolmap.Image(name=r.name, camera_id=camera_ids[key], image_id=image_id)
        cam_from_world = pycolmap.Rigid3d(invert_pose(r.cam_to_world)[:3, :4])
        rec.add_image_with_trivial_frame(image, cam_from_world)
    return rec


def quiet_colmap() -> None:
    """Silence COLMAP's per-image INFO lines, which drown the progress bars."""
    pycolmap.logging.minloglevel = 1


def load_model(reference: pycolmap.Reconstruction | Path) -> pycolmap.Reconstruction:
    """A COLMAP model: `reference` itself, or read from its folder (`io.read_model`: user
    errors naming the folder)."""
    if isinstance(reference, pycolmap.Reconstruction):
        return reference
    return read_model(reference)


def check_sfm_dir(flag: str, path: Path, inputs: Sequence[Path] = ()) -> None:
    """Refuse an output model folder that is a file, holds one of `inputs`, or is an existing
    non-empty folder that is not a triangulation output: it is replaced as a whole; or that
    is or lies inside an input folder of `inputs` (a scene)."""
    path = Path(path)
    output_dir(flag, path, inputs)
    for other in inputs:
        if other is not None and path.resolve() in (Path(other).resolve(),
                                                    *Path(other).resolve().parents):
            raise UserError(f"{flag}: {path} holds the input {other}; writing it would "
                            "replace it.")
    if path.is_dir() and any(path.iterdir()) and not (path / "database.db").exists():
        raise UserError(f"{flag}: {path} is a folder that is not a triangulation output "
                        "(no database.db); it would be replaced as a whole. Give a new folder.")


@contextlib.contextmanager
def colmap_writes(path: Path) -> Iterator[None]:
    """pycolmap reports a write that the disk refuses as a RuntimeError (SQLite's "disk I/O
    error"): make it the OSError it is, naming `path`, so that it ends in one line."""
    try:
        yield
    except RuntimeError as err:
        text = str(err).strip()
        if not re.search(r"I/O error|disk|write|space", text, re.IGNORECASE):
            raise
        raise OSError(errno.EIO, f"COLMAP could not write (is the disk full?): "
                      f"{text.splitlines()[0] if text else 'RuntimeError'}", str(path)) from err


def _write_database(
    path: Path, rec: pycolmap.Reconstruction, keypoints: Mapping[str, tuple[np.ndarray, float]],
    pairs: Sequence[tuple[str, str]], owner: np.ndarray, idx0: np.ndarray, idx1: np.ndarray,
    inliers: np.ndarray,
) -> None:
    """COLMAP database of the model's rigs/cameras/frames/images (ids kept), keypoints +0.5,
    matches and CALIBRATED two-view geometries holding the verified matches."""
    name_to_id = {im.name: im.image_id for im in rec.images.values()}
    with pycolmap.Database.open(path) as db:
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for camera in rec.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in rec.images.values():
            db.write_image(image, use_image_id=True)
            kp = keypoints.get(image.name, (np.zeros((0, 2)), 1.0))[0]
            db.write_keypoints(image.image_id, (kp + 0.5).astype(np.float32))
        bounds = np.searchsorted(owner, np.arange(len(pairs) + 1))
        for i, (a, b) in enumerate(pairs):
            s, e = bounds[i], bounds[i + 1]
            m = np.stack([idx0[s:e], idx1[s:e]], 1)
            ok = inliers[s:e]
            ia, ib = name_to_id[a], name_to_id[b]
            if ia > ib:
                ia, ib, m = ib, ia, m[:, ::-1]
            m = np.ascontiguousarray(m, np.uint32)
            db.write_matches(ia, ib, m)
            db.write_two_view_geometry(ia, ib, pycolmap.TwoViewGeometry(
                config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                inlier_matches=np.ascontiguousarray(m[ok])))


def triangulate(
    sfm_dir: Path,
    reference: pycolmap.Reconstruction | Path,
    image_dir: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    max_error: float = MAX_ERROR,
    min_match_score: float | None = None,
    options: dict | None = None,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """Triangulate the matches of map-map `pairs` with the reference poses fixed.

    `reference` holds the posed images (e.g. `reconstruction_from_images`); the result
    (database.db and the model) is written to `sfm_dir` as a whole or not at all. A match is
    an inlier if its Sampson error is below `max_error` x the larger keypoint uncertainty of
    the pair. `options` override fields of pycolmap.IncrementalPipelineOptions. COLMAP's
    triangulation RANSAC is seeded with `seed` (its default, -1, draws a new seed every run).
    """
    sfm_dir = Path(sfm_dir)
    check_sfm_dir("sfm_dir", sfm_dir, [pairs, features, matches])
    rec = load_model(reference)
    images = {im.name: im for im in rec.images.values()}
    pair_list = unique_pairs(read_pairs(pairs))
    unknown = sorted({n for p in pair_list for n in p} - set(images))
    if unknown:
        raise UnknownNameError(f"{len(unknown)} image(s) of {pairs} are not in the reference "
                               f"model, e.g. {unknown[:3]}")
    pair_list = [p for p in pair_list if p[0] != p[1]]
    names = sorted({n for p in pair_list for n in p})
    # Every reference image with features gets its keypoints, in a pair or not: the model's
    # 2D points are then the features' keypoints, which query matches index (hloc's layout).
    described = sorted(set(images) & set(list_h5_names(features)) | set(names))
    keypoints = read_keypoints(features, described)
    cameras = {n: rec.cameras[images[n].camera_id] for n in names}
    cam_to_world = {n: invert_pose(np.vstack([images[n].cam_from_world().matrix(), [0, 0, 0, 1]]))
                    for n in names}
    owner, idx0, idx1, _ = read_matches_flat(matches, pair_list, min_match_score)
    eps2 = sampson_errors_of_matches(pair_list, owner, idx0, idx1, keypoints, cameras,
                                     cam_to_world, matches)
    unc = np.array([max(keypoints[a][1], keypoints[b][1]) for a, b in pair_list])
    inliers = eps2 <= (max_error * unc[owner]) ** 2
    logger.info("Geometric verification: %d of %d matches of %d pairs are inliers.",
                int(inliers.sum()), len(inliers), len(pair_list))
    opts = pycolmap.IncrementalPipelineOptions()
    opts.triangulation.ignore_two_view_tracks = False
    opts.random_seed = opts.triangulation.random_seed = seed
    for key, value in (options or {}).items():
        setattr(opts, key, value)
    with atomic_path(sfm_dir) as tmp, colmap_writes(sfm_dir):
        tmp.mkdir()
        _write_database(tmp / "database.db", rec, keypoints, pair_list, owner, idx0, idx1,
                        inliers)
        result = pycolmap.triangulate_points(pycolmap.Reconstruction(rec), tmp / "database.db",
                                             Path(image_dir), tmp, options=opts)
    logger.info("Triangulated %d points in %s.", result.num_points3D(), sfm_dir)
    return result


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of the triangulation command line (also `python -m gcsa_hloc.localize
    triangulate`)."""
    parser.add_argument("--scene", type=Path, required=True, help="folder holding sessions/")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--sfm_dir", type=Path, required=True)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--max_error", type=finite_float, default=MAX_ERROR)
    return parser


def run(args: argparse.Namespace) -> pycolmap.Reconstruction:
    """Triangulate the map session of a LaMAR scene from parsed `add_arguments` flags; flags,
    paths and the session are checked before any work."""
    inputs = [args.pairs, args.features, args.matches]
    for flag, path in zip(("--pairs", "--features", "--matches"), inputs):
        existing_file(flag, path)
    positive("--max_error", args.max_error)
    existing_dir("--scene", args.scene)
    check_sfm_dir("--sfm_dir", args.sfm_dir, [*inputs, args.scene])
    cap = Capture(args.scene)
    check_sessions(cap, [args.map_session], "--map_session")
    records = [r for r in cap.session(args.map_session).images() if r.cam_to_world is not None]
    if not records:
        raise UserError(f"--map_session: the session {args.map_session} of {args.scene} has "
                        "no image with a known pose.")
    return triangulate(args.sfm_dir, reconstruction_from_images(records), cap.sessions_dir,
                       args.pairs, args.features, args.matches, args.max_error)


@command
def cli(argv: Sequence[str] | None = None) -> pycolmap.Reconstruction:
    """Entry point of `python -m gcsa_hloc.triangulation`; bad input exits with one error line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    return run(add_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    cli()
