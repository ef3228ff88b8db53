"""Side information per image (pose, camera, heading, radio descriptor) in one HDF5 file.

Layout (hloc style, one group per image name, `/` making nested groups):
  <name>/cam_to_world (4, 4) float64   where the pose is known (map GT; queries only on request)
  <name>/heading      ()     float64   yaw of the viewing direction, ccw from +x (with the pose)
  <name>/intrinsics   (4,)   float64   fx, fy, cx, cy (COLMAP pixels), with image_size (2,) int64
  <name>/radio        (V,)   float32   LaMAR radio descriptor, metres, 500 = not observed
  group attrs: camera_model, camera_params, session, subsession, timestamp (where known)
  root attrs:  radio_vocabulary (V,) "wifi:<mac>" / "bt:<uuid:major:minor>", delta_max, window_s

Radio descriptor (GCSA paper, LaMAR): delta = min(10^((27.55 - 20 log10 f_MHz + |rssi|) / 20),
500) per source over the vocabulary of all WiFi MACs and BT ids of the sessions written. WiFi:
the scan (one timestamp) of the image's subsession closest in time within the window; BT: per
beacon the closest measurement within the window; query images use measurements at or before
their timestamp only.

`python -m gcsa_hloc.side_info --scene_dir DIR --output side_info.h5` writes it from a LaMAR
capture; `--db_model MODEL` adds (or alone writes) database poses from a COLMAP model.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import pycolmap
import torch
from torch import Tensor

from . import logger
from .capture import Capture, ImageRecord, RadioMeasurements
from .errors import (
    FormatError, UnknownNameError, UserError, command, existing_dir, finite_float, output_file,
    positive,
)
from .geometry import camera_heading, invert_pose
from .io import opened_h5, read_model, write_h5

DELTA_MAX = 500.0  # metres; radio sources not observed
QUERY_POSES = ("none", "prior", "gt")
WINDOW_S = 10.0  # seconds of radio measurements around an image (before it, for queries)


@dataclass
class SideInfo:
    """Side information of `names` as torch tensors with aligned rows (NaN where unknown)."""

    names: list[str]
    cam_to_world: Tensor  # (N, 4, 4) float64, as stored: the FoV radius and 3 m cuts are exact
    has_pose: Tensor  # (N,) bool
    heading: Tensor  # (N,) float64, radians ccw from +x
    has_heading: Tensor  # (N,) bool
    radio: Tensor  # (N, V) float32, DELTA_MAX = not observed
    has_radio: Tensor  # (N,) bool: at least one source observed
    intrinsics: Tensor  # (N, 4) float64 fx, fy, cx, cy (COLMAP pixels)
    image_size: Tensor  # (N, 2) float64 w, h
    vocabulary: list[str]

    def rows(self, names: Sequence[str]) -> Tensor:
        """Row indices of `names`; UnknownNameError (a KeyError) naming the missing ones."""
        lookup = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in lookup]
        if missing:
            raise UnknownNameError(
                f"{len(missing)} image(s) lack side information, e.g. {missing[:3]}")
        return torch.tensor([lookup[n] for n in names], dtype=torch.long)


def radio_distance(rssi_dbm: np.ndarray, freq_mhz: np.ndarray) -> np.ndarray:
    """Approximate distance (m) to a transmitter, min(10^((27.55 - 20 log10 f + |s|)/20), 500)."""
    exponent = (27.55 - 20 * np.log10(freq_mhz) + np.abs(rssi_dbm)) / 20
    return np.minimum(10.0 ** np.minimum(exponent, 10.0), DELTA_MAX)


def radio_vocabulary(radios: Sequence[RadioMeasurements]) -> list[str]:
    """Sorted `kind:source` ids of every WiFi and BT transmitter in `radios`."""
    keys = [np.char.add(np.char.add(r.kind.astype(str), ":"), r.source.astype(str)) for r in radios if len(r)]
    return sorted(set(np.concatenate(keys).tolist())) if keys else []


def _closest(
    keys: np.ndarray, times: np.ndarray, query_keys: np.ndarray, query_times: np.ndarray,
    past_only: np.ndarray, window_us: int,
) -> np.ndarray:
    """Index of the entry (keys, times) with the same key as each query that is closest in
    time (earlier or equal only where `past_only`; the earlier one on ties), -1 if none is
    within the window. One binary search over codes rank(key) * span + time within the key."""
    best = np.full(len(query_keys), -1)
    if len(keys) == 0 or len(query_keys) == 0:
        return best
    uniq, rank = np.unique(keys, return_inverse=True)
    q_rank = np.minimum(np.searchsorted(uniq, query_keys), len(uniq) - 1)
    q_known = uniq[q_rank] == query_keys
    t_min = np.full(len(uniq), np.iinfo(np.int64).max)
    np.minimum.at(t_min, rank, times)
    rel = times - t_min[rank]
    span = int(rel.max()) + 2 * window_us + 3
    if span * len(uniq) >= 2**62:
        raise UserError(f"Radio timestamps span {rel.max()} us within one source: not microseconds?")
    code = rank * span + rel + window_us + 1
    q_rel = np.clip(query_times - t_min[q_rank], -window_us - 1, span - window_us - 2)
    q_code = q_rank * span + q_rel + window_us + 1
    order = np.argsort(code, kind="stable")
    right = np.searchsorted(code[order], q_code, side="right")
    best_dt = np.full(len(query_keys), np.iinfo(np.int64).max)
    for cand, allowed in ((right - 1, q_known), (right, q_known & ~past_only)):
        c = order[np.clip(cand, 0, len(order) - 1)]
        dt = np.abs(times[c] - query_times)
        ok = allowed & (cand >= 0) & (cand < len(order)) & (rank[c] == q_rank) & (dt <= window_us)
        better = ok & (dt < best_dt)
        best = np.where(better, c, best)
        best_dt = np.where(better, dt, best_dt)
    return best


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start, start + count) for every (start, count)."""
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + within


def radio_descriptors(
    records: Sequence[ImageRecord], past_only: np.ndarray, radios: RadioMeasurements,
    vocabulary: Sequence[str], window_s: float = WINDOW_S,
) -> np.ndarray:
    """Radio descriptors (N, V) float32 of images from the radios of their own subsessions."""
    n, vocab = len(records), np.asarray(vocabulary, dtype=str)
    desc = np.full((n, len(vocab)), DELTA_MAX, np.float32)
    if n == 0 or len(radios) == 0 or len(vocab) == 0:
        return desc
    window_us = int(round(window_s * 1e6))
    subs = np.unique(np.concatenate([radios.subsession.astype(str), [r.subsession for r in records]]))
    img_sub = np.searchsorted(subs, np.asarray([r.subsession for r in records], dtype=str))
    img_t = np.asarray([r.timestamp for r in records], np.int64)
    past_only = np.asarray(past_only, bool)
    key = np.char.add(np.char.add(radios.kind.astype(str), ":"), radios.source.astype(str))
    col = np.searchsorted(vocab, key)
    known = (col < len(vocab)) & (vocab[np.minimum(col, len(vocab) - 1)] == key)
    rad_sub = np.searchsorted(subs, radios.subsession.astype(str))
    delta = radio_distance(radios.rssi, radios.freq_mhz).astype(np.float32)

    # WiFi: one scan (subsession, timestamp) per image, then all of that scan's rows.
    wifi = np.flatnonzero((radios.kind == "wifi") & known)
    if len(wifi):
        scans, scan_of_row = np.unique(
            np.stack([rad_sub[wifi], radios.timestamp[wifi]], 1), axis=0, return_inverse=True
        )
        chosen = _closest(scans[:, 0], scans[:, 1], img_sub, img_t, past_only, window_us)
        has = chosen >= 0
        # pair every image with the rows of its scan: rows sorted by scan, expanded by ranges
        order = np.argsort(scan_of_row.ravel(), kind="stable")
        sorted_scan = scan_of_row.ravel()[order]
        starts = np.searchsorted(sorted_scan, chosen[has], side="left")
        counts = np.searchsorted(sorted_scan, chosen[has], side="right") - starts
        img_idx = np.repeat(np.flatnonzero(has), counts)
        rows = wifi[order[_ranges(starts, counts)]]
        np.minimum.at(desc, (img_idx, col[rows]), delta[rows])

    # BT: per (image, beacon of its subsession), the closest measurement in time.
    bt = np.flatnonzero((radios.kind == "bt") & known)
    if len(bt):
        beacon_key = rad_sub[bt].astype(np.int64) * len(vocab) + col[bt]
        beacons = np.unique(beacon_key)
        b_sub = beacons // len(vocab)
        # candidate pairs: images x beacons of the same subsession
        img_order = np.argsort(img_sub, kind="stable")
        b_lo = np.searchsorted(b_sub, img_sub[img_order], side="left")
        b_hi = np.searchsorted(b_sub, img_sub[img_order], side="right")
        counts = b_hi - b_lo
        pair_img = np.repeat(img_order, counts)
        pair_beacon = beacons[_ranges(b_lo, counts)]
        found = _closest(
            beacon_key, radios.timestamp[bt], pair_beacon, img_t[pair_img],
            past_only[pair_img], window_us,
        )
        ok = found >= 0
        rows = bt[found[ok]]
        np.minimum.at(desc, (pair_img[ok], col[rows]), delta[rows])
    return desc


def write_side_info(path: Path | str, entries: dict[str, dict], vocabulary: list[str],
                    window_s: float) -> Path:
    """Write a side-information file (layout above) atomically: `entries` maps an image name
    to its datasets (numpy arrays) and group attributes (other values; None is left out), e.g.
    `{**pose_entry(T), "radio": desc, "session": ...}`; `vocabulary` names the radio columns."""
    return write_h5(path, lambda fd: _fill_groups(fd, entries, vocabulary, window_s))


def _fill_groups(fd: h5py.File, entries: dict[str, dict], vocabulary: list[str],
                 window_s: float) -> None:
    fd.attrs["radio_vocabulary"] = np.asarray(vocabulary, dtype=h5py.string_dtype())
    fd.attrs["delta_max"] = DELTA_MAX
    fd.attrs["window_s"] = window_s
    for name in sorted(entries):
        grp = fd.create_group(name)
        for key, value in entries[name].items():
            if isinstance(value, np.ndarray):
                grp.create_dataset(key, data=value)
            elif value is not None:
                grp.attrs[key] = value


def _camera_entry(camera: pycolmap.Camera) -> dict:
    K = np.asarray(camera.calibration_matrix(), np.float64)
    return {
        "intrinsics": np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64),
        "image_size": np.array([camera.width, camera.height], np.int64),
        "camera_model": camera.model.name,
        "camera_params": np.asarray(camera.params, np.float64),
    }


def pose_entry(cam_to_world: np.ndarray | None) -> dict:
    """The pose datasets of an image entry: cam_to_world and its heading (none if unknown)."""
    if cam_to_world is None:
        return {}
    T = np.asarray(cam_to_world, np.float64)
    return {"cam_to_world": T, "heading": np.asarray(float(camera_heading(torch.from_numpy(T))))}


def main(
    scene_dir: Path | None,
    output: Path,
    sessions: Sequence[str] | None = None,
    db_model: Path | None = None,
    window_s: float = WINDOW_S,
    query_poses: str = "none",
    shuffle_query_radio: int | None = None,
) -> Path:
    """Write the side-information file of a LaMAR capture and/or a COLMAP database model.

    Capture: map (non-query) sessions give every image with its ground-truth pose; query
    sessions give their queries.txt images, radio from past measurements only, and a pose only
    if `query_poses` is "prior" (trajectories.txt, e.g. a known prior in the world frame) or
    "gt" (oracle, validation ground truth). `db_model` adds or replaces database poses.
    `shuffle_query_radio` (a seed) is a negative control: the query images' radio descriptors
    are permuted among them, so radio says nothing about where a query is.
    """
    if scene_dir is None and db_model is None:
        raise UserError("Give a LaMAR scene (--scene_dir) and/or a COLMAP model (--db_model).")
    if query_poses not in QUERY_POSES:
        raise UnknownNameError(f"--query_poses must be one of {QUERY_POSES}, got {query_poses!r}.")
    existing_dir("--scene_dir", scene_dir)
    existing_dir("--db_model", db_model)
    positive("--window_s", window_s, zero=True)
    output_file("--output", output, [scene_dir, db_model])
    positive("--shuffle_query_radio", shuffle_query_radio, zero=True)
    entries: dict[str, dict] = {}
    vocabulary: list[str] = []
    loaded = []
    if scene_dir is not None:
        capture = Capture(Path(scene_dir))
        session_ids = list(sessions) if sessions else capture.session_ids
        loaded = [capture.session(sid) for sid in session_ids]  # unknown names before any work
    rec = read_model(db_model, "--db_model") if db_model is not None else None
    if loaded:
        vocabulary = radio_vocabulary([s.radios() for s in loaded])
        if not vocabulary:
            logger.warning("The sessions %s have no WiFi or Bluetooth measurement: the side "
                           "information holds no radio descriptors.", session_ids)
        for session in loaded:
            is_query = session.is_query
            records = session.query_images() if is_query else session.images()
            past = np.full(len(records), is_query)
            radio = radio_descriptors(records, past, session.radios(), vocabulary, window_s)
            for r, desc in zip(records, radio):
                pose = r.cam_to_world
                if is_query:
                    pose = {"none": None, "prior": r.prior_cam_to_world, "gt": r.cam_to_world}[query_poses]
                entries[r.name] = {
                    **_camera_entry(r.camera), **pose_entry(pose), "radio": desc,
                    "session": r.session, "subsession": r.subsession, "timestamp": r.timestamp,
                }
            logger.info(
                "Side info of session %s: %d images (%s), %d with radio.", session.id,
                len(records), "queries" if is_query else "database", int((radio < DELTA_MAX).any(1).sum()),
            )
    if rec is not None:
        for image in rec.images.values():
            if not image.has_pose:
                continue
            T = invert_pose(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
            entry = entries.setdefault(image.name, {})
            entry.update(_camera_entry(rec.cameras[image.camera_id]))
            entry.update(pose_entry(T))
        logger.info("Side info: %d database poses from %s.", rec.num_reg_images(), db_model)
    if shuffle_query_radio is not None:
        shuffle_radio(entries, [r.name for s in loaded if s.is_query for r in s.query_images()],
                      shuffle_query_radio)
    write_side_info(output, entries, vocabulary, window_s)
    logger.info("Wrote side information of %d images (%d radio sources) to %s.",
                len(entries), len(vocabulary), output)
    return Path(output)


def _dataset(group: h5py.Group, path: Path, name: str, key: str, shape: tuple[int, ...]
             ) -> np.ndarray | None:
    """Dataset `key` of the group of image `name` (None if absent); FormatError naming the
    file and the image if it is not a dataset of `shape` of finite numbers."""
    item = group.get(key)
    if item is None:
        return None
    value = item[()] if isinstance(item, h5py.Dataset) else None
    if value is None or np.shape(value) != shape:
        raise FormatError(f"{path}: '{key}' of image {name} must be a dataset of shape {shape}, "
                          f"got {np.shape(value) if value is not None else 'a group'}.")
    if np.asarray(value).dtype.kind not in "iuf" or not np.isfinite(value).all():
        raise FormatError(f"{path}: '{key}' of image {name} must be finite numbers, got "
                          f"{np.asarray(value).tolist()} (leave out what is not known).")
    return value


def load_side_info(path: Path | str, names: Sequence[str]) -> SideInfo:
    """Read the side information of `names` (rows in that order) from a side-info file.

    UnknownNameError naming the file and the images it lacks, FormatError naming file and
    image for a malformed entry (wrong shape, intrinsics without image size, focal lengths or
    image sizes that are not > 0); absent fields become NaN / not-known.
    """
    path = Path(path)
    n = len(names)
    with opened_h5(path) as fd:
        missing = [name for name in names if not isinstance(fd.get(name), h5py.Group)]
        if missing:
            raise UnknownNameError(
                f"The side information file {path} lacks {len(missing)} image(s) needed here, "
                f"e.g. {missing[:3]}"
            )
        vocabulary = [v.decode() if isinstance(v, bytes) else str(v)
                      for v in fd.attrs.get("radio_vocabulary", [])]
        pose = np.full((n, 4, 4), np.nan, np.float64)
        heading = np.full(n, np.nan, np.float64)
        radio = np.full((n, len(vocabulary)), DELTA_MAX, np.float32)
        intrinsics = np.full((n, 4), np.nan, np.float64)
        size = np.full((n, 2), np.nan, np.float64)
        for i, name in enumerate(names):
            grp = fd[name]
            T = _dataset(grp, path, name, "cam_to_world", (4, 4))
            if T is not None:
                pose[i] = T
            h = _dataset(grp, path, name, "heading", ())
            if h is not None:
                heading[i] = h
            r = _dataset(grp, path, name, "radio", (len(vocabulary),))
            if r is not None:
                radio[i] = r
            K = _dataset(grp, path, name, "intrinsics", (4,))
            if K is not None:
                wh = _dataset(grp, path, name, "image_size", (2,))
                valid = wh is not None and np.isfinite(K).all() and (K[:2] > 0).all()
                if not (valid and (wh > 0).all()):
                    raise FormatError(
                        f"{path}: image {name} has intrinsics {K.tolist()} and image size "
                        f"{None if wh is None else wh.tolist()}: expected focal lengths and a "
                        "size > 0."
                    )
                intrinsics[i], size[i] = K, wh
    has_pose = np.isfinite(pose).all((1, 2))
    return SideInfo(
        names=list(names),
        cam_to_world=torch.from_numpy(pose),
        has_pose=torch.from_numpy(has_pose),
        heading=torch.from_numpy(heading),
        has_heading=torch.from_numpy(np.isfinite(heading)),
        radio=torch.from_numpy(radio),
        has_radio=torch.from_numpy((radio < DELTA_MAX).any(1)),
        intrinsics=torch.from_numpy(intrinsics),
        image_size=torch.from_numpy(size),
        vocabulary=vocabulary,
    )


def shuffle_radio(entries: dict[str, dict], names: Sequence[str], seed: int) -> None:
    """Permute the radio descriptors of the images `names` among them (seeded), in place."""
    order = np.random.default_rng(seed).permutation(len(names))
    radios = [entries[names[i]]["radio"] for i in order]
    for name, radio in zip(names, radios):
        entries[name]["radio"] = radio
    logger.warning("Negative control: the radio of %d query images permuted among them.",
                   len(names))


@command
def cli(argv: Sequence[str] | None = None) -> None:
    """Command line entry point; bad input exits non-zero with one message, no output file."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene_dir", type=Path, help="LaMAR scene root (holds sessions/)")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--sessions", nargs="+", help="session ids (default: all)")
    parser.add_argument("--db_model", type=Path, help="COLMAP model with database poses")
    parser.add_argument("--window_s", type=finite_float, default=WINDOW_S)
    parser.add_argument("--query_poses", choices=QUERY_POSES, default="none")
    parser.add_argument("--shuffle_query_radio", type=int, metavar="SEED",
                        help="negative control: permute the query images' radio among them")
    args = parser.parse_args(argv)
    main(args.scene_dir, args.output, args.sessions, args.db_model, args.window_s, args.query_poses,
         args.shuffle_query_radio)


if __name__ == "__main__":
    cli()
