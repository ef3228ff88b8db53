"""LaMAR sessions and scenes: each file of a session parsed lazily, once, when first needed, so
opening a real scene (about 100k lines per file) costs nothing until a session is used. Images
get their camera and poses (camera-to-world 4x4, T_w<-c, as LaMAR stores them), rigs composed.
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from .. import logger
from ..errors import FormatError, MissingInputError, UnknownNameError, command, existing_dir
from .images import read_images
from .queries import read_queries, read_subsessions
from .radios import RadioMeasurements, read_bt, read_wifi
from .rigs import Rigs, read_rigs
from .sensors import Sensor, read_sensors
from .text import subsession_of
from .trajectories import Trajectories, read_trajectories


@dataclass
class ImageRecord:
    """One image of a session with its camera and poses (camera-to-world 4x4)."""

    name: str  # "<session>/raw_data/<image_path>", relative to <scene>/sessions
    path: Path  # absolute path of the image file
    session: str
    subsession: str  # text before the first "/" of the sensor id ("" if none)
    timestamp: int  # microseconds
    sensor_id: str  # camera id as in images.txt
    key_id: str  # trajectory/query device id: rig id or camera id
    camera: pycolmap.Camera  # shared by the images of one sensor: copy before modifying
    cam_to_world: np.ndarray | None  # from the session's ground truth (None if unknown)
    prior_cam_to_world: np.ndarray | None  # from trajectories.txt odometry, query sessions only


class Session:
    """One LaMAR session folder; each file is parsed on first use and cached."""

    def __init__(self, root: Path, session_id: str | None = None):
        self.root = Path(root)
        self.id = session_id or self.root.name
        self.is_rig = "hololens" in self.id

    def __repr__(self) -> str:
        return f"Session({self.id!r}, root={str(self.root)!r})"

    def _file(self, name: str) -> Path:
        return self.root / name

    @cached_property
    def raw_dir(self) -> Path:
        """Folder the image paths of images.txt are relative to."""
        return self.root / "raw_data"

    @property
    def is_query(self) -> bool:
        """Whether the session has a queries.txt (its trajectories.txt is then odometry)."""
        return self._file("queries.txt").is_file()

    @property
    def ground_truth_source(self) -> str | None:
        """Which file holds ground truth: map sessions trajectories.txt, query_val sessions
        proc/alignment_trajectories.txt, test query sessions none."""
        if self._file("proc/alignment_trajectories.txt").is_file():
            return "proc/alignment_trajectories.txt"
        if not self.is_query:
            return "trajectories.txt"
        return None

    def ground_truth_available(self) -> bool:
        """Whether poses of this session's images are known (map or query_val)."""
        return self.ground_truth_source is not None

    @cached_property
    def sensors(self) -> dict[str, Sensor]:
        """sensors.txt (required)."""
        path = self._file("sensors.txt")
        if not path.is_file():
            raise FormatError(f"{path} is missing: every LaMAR session needs a sensors.txt")
        return read_sensors(path)

    @cached_property
    def rigs(self) -> Rigs:
        """rigs.txt as {rig_id: {sensor_id: T_rig<-cam}} (empty if the file is absent)."""
        path = self._file("rigs.txt")
        return read_rigs(path, set(self.sensors)) if path.is_file() else Rigs({}, {})

    @cached_property
    def _rigs_of_sensor(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = defaultdict(list)
        for rig_id, members in self.rigs.items():
            for sid in members:
                out[sid].append(rig_id)
        return dict(out)

    def _read_trajectories(self, name: str) -> Trajectories | None:
        path = self._file(name)
        if not path.is_file():
            return None
        return read_trajectories(path, set(self.sensors) | set(self.rigs))

    @cached_property
    def trajectories(self) -> Trajectories | None:
        """trajectories.txt: ground truth for map sessions, odometry for query sessions."""
        return self._read_trajectories("trajectories.txt")

    @cached_property
    def alignment(self) -> Trajectories | None:
        """proc/alignment_trajectories.txt: ground truth of query_val sessions (else None)."""
        return self._read_trajectories("proc/alignment_trajectories.txt")

    @property
    def ground_truth(self) -> Trajectories | None:
        """The trajectories that hold this session's ground truth, if any."""
        source = self.ground_truth_source
        if source is None:
            return None
        return self.alignment if source.startswith("proc/") else self.trajectories

    @cached_property
    def image_paths(self) -> dict[tuple[int, str], str]:
        """images.txt: {(timestamp, camera_id): path relative to raw_data/}; files must exist."""
        path = self._file("images.txt")
        if not path.is_file():
            raise FormatError(f"{path} is missing: every LaMAR session needs an images.txt")
        cameras = {sid for sid, s in self.sensors.items() if s.camera is not None}
        return read_images(path, self.raw_dir, cameras)

    @cached_property
    def queries(self) -> list[tuple[int, str]]:
        """queries.txt keys (timestamp, camera or rig id); each must be in trajectories.txt."""
        path = self._file("queries.txt")
        if not path.is_file():
            return []
        traj = self.trajectories
        keys, seen = [], set()
        for ts, device, lineno in read_queries(path):
            key = (ts, device)
            if traj is None or key not in traj:
                raise FormatError(
                    f"{path}:{lineno}: query key {key} is not in "
                    f"{self._file('trajectories.txt')}"
                )
            if key in seen:
                raise FormatError(f"{path}:{lineno}: duplicate query key {key}")
            if not self._cameras_at(ts, device):
                raise FormatError(
                    f"{path}:{lineno}: query key {key} has no image in {self._file('images.txt')}"
                )
            seen.add(key)
            keys.append(key)
        return keys

    @cached_property
    def subsessions(self) -> list[str]:
        """proc/subsessions.txt (empty if absent)."""
        path = self._file("proc/subsessions.txt")
        return read_subsessions(path) if path.is_file() else []

    def known_subsessions(self) -> set[str]:
        """Subsessions of proc/subsessions.txt and of the sensor and rig ids ("" for ids
        without a `<subsession>/` prefix)."""
        ids = [*self.sensors, *self.rigs]
        return set(self.subsessions) | {subsession_of(i) for i in ids}

    def _cameras_at(self, ts: int, device: str) -> list[str]:
        """Cameras with an image at `ts` for a camera or rig id (a rig may be partial)."""
        if device in self.rigs:
            return sorted(c for c in self.rigs[device] if (ts, c) in self.image_paths)
        return [device] if (ts, device) in self.image_paths else []

    def _camera_poses(
        self, traj: Trajectories | None, keys: list[tuple[int, str]]
    ) -> tuple[list[str | None], np.ndarray]:
        """Trajectory device id and T_w<-cam (N, 4, 4), NaN where unknown, of camera keys.

        A camera without its own trajectory entry takes the pose of a rig holding it at that
        timestamp composed with the rig calibration: T_w<-cam = T_w<-rig @ T_rig<-cam.
        """
        rows = np.full(len(keys), -1)
        rig_from_cam = np.tile(np.eye(4), (len(keys), 1, 1))
        device: list[str | None] = [None] * len(keys)
        if traj is None:
            return device, np.full((len(keys), 4, 4), np.nan)
        for i, (ts, cam) in enumerate(keys):
            row = traj.index.get((ts, cam))
            if row is not None:
                rows[i], device[i] = row, cam
                continue
            rigs = [r for r in self._rigs_of_sensor.get(cam, []) if (ts, r) in traj.index]
            if len(rigs) > 1:
                raise FormatError(
                    f"{traj.path}: camera {cam!r} at {ts} is in several rigs with a pose: {rigs}"
                )
            if rigs:
                rows[i], device[i] = traj.index[(ts, rigs[0])], rigs[0]
                rig_from_cam[i] = self.rigs[rigs[0]][cam]
        poses = np.full((len(keys), 4, 4), np.nan)
        known = rows >= 0
        poses[known] = traj.poses[rows[known]] @ rig_from_cam[known]
        return device, poses

    @cached_property
    def _records(self) -> dict[tuple[int, str], ImageRecord]:
        """One record per images.txt key, in name order."""
        keys = sorted(self.image_paths, key=lambda k: self.image_paths[k])
        gt_device, gt = self._camera_poses(self.ground_truth, keys)
        prior_traj = self.trajectories if self.is_query else None
        prior_device, prior = self._camera_poses(prior_traj, keys)
        if self.ground_truth_source and keys:
            missing = int(np.isnan(gt[:, 0, 0]).sum())
            if missing:
                logger.warning(
                    "%d of %d images of session %s have no pose in %s.",
                    missing, len(keys), self.id, self.ground_truth_source,
                )
        records = {}
        for i, (ts, cam) in enumerate(keys):
            image_path = self.image_paths[(ts, cam)]
            records[(ts, cam)] = ImageRecord(
                name=f"{self.id}/raw_data/{image_path}",
                path=self.raw_dir / image_path,
                session=self.id,
                subsession=subsession_of(cam),
                timestamp=ts,
                sensor_id=cam,
                key_id=gt_device[i] or prior_device[i] or cam,
                camera=self.sensors[cam].camera,
                cam_to_world=None if np.isnan(gt[i, 0, 0]) else gt[i],
                prior_cam_to_world=None if np.isnan(prior[i, 0, 0]) else prior[i],
            )
        return records

    def images(self) -> list[ImageRecord]:
        """All images of the session, sorted by name."""
        return list(self._records.values())

    def query_ground_truth(self) -> dict[tuple[int, str], np.ndarray]:
        """Device-to-world ground truth of the queries.txt keys (camera or rig), as LaMAR
        evaluates them; empty without ground truth."""
        gt = self.ground_truth
        return {} if gt is None else {key: gt[key] for key in self.queries if key in gt}

    def query_images(self) -> list[ImageRecord]:
        """Images of the queries.txt keys, rigs expanded to their cameras at that timestamp."""
        records = [
            self._records[(ts, cam)] for ts, device in self.queries
            for cam in self._cameras_at(ts, device)
        ]
        return sorted(records, key=lambda r: r.name)

    @cached_property
    def _radios(self) -> RadioMeasurements:
        parts, subsessions = [], self.known_subsessions()
        for name, reader in (("wifi.txt", read_wifi), ("bt.txt", read_bt)):
            if self._file(name).is_file():
                parts.append(reader(self._file(name), subsessions))
        radios = RadioMeasurements.concatenate(parts)
        order = np.lexsort((radios.timestamp, radios.subsession))
        return radios.subset(order)

    def radios(self, subsession: str | None = None) -> RadioMeasurements:
        """WiFi and BT measurements (sorted by subsession, then timestamp), optionally of one
        subsession only."""
        if subsession is None:
            return self._radios
        return self._radios.subset(self._radios.subsession == subsession)


class Capture:
    """A LaMAR scene root holding `sessions/<session_id>/`; sessions are opened lazily."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.sessions_dir = self.root / "sessions"
        if not self.root.exists():
            raise MissingInputError(f"LaMAR scene {self.root} does not exist.")
        if not self.sessions_dir.is_dir():
            raise FormatError(
                f"{self.root} is not a LaMAR scene: it has no sessions/ folder "
                "(expected <scene>/sessions/<session_id>/sensors.txt, ...)"
            )
        self.session_ids: list[str] = sorted(
            p.name for p in self.sessions_dir.iterdir() if p.is_dir()
        )
        self._sessions: dict[str, Session] = {}

    def __repr__(self) -> str:
        return f"Capture({str(self.root)!r}, sessions={self.session_ids})"

    def session(self, sid: str) -> Session:
        """The session `sid`; UnknownNameError (a KeyError) naming the available ones if it
        does not exist."""
        if sid not in self.session_ids:
            raise UnknownNameError(
                f"No session {sid!r} in {self.sessions_dir}; available: {self.session_ids}")
        if sid not in self._sessions:
            self._sessions[sid] = Session(self.sessions_dir / sid, sid)
        return self._sessions[sid]


def check_sessions(capture: Capture, session_ids: Sequence[str], flag: str) -> None:
    """UnknownNameError naming `flag`, the scene and its sessions if one of `session_ids` is
    not a session of `capture`."""
    unknown = [s for s in session_ids if s not in capture.session_ids]
    if unknown:
        raise UnknownNameError(f"{flag}: the scene {capture.root} has no session(s) {unknown}; "
                               f"its sessions: {capture.session_ids}.")


def main(scene: Path, sessions: Sequence[str] | None = None) -> dict[str, dict[str, int]]:
    """Parse every file of the given sessions of a scene (all by default) and log a summary."""
    capture = Capture(scene)
    selected = [capture.session(sid) for sid in sessions or capture.session_ids]  # names first
    summary = {}
    for s in selected:
        sid = s.id
        images = s.images()
        summary[sid] = {
            "images": len(images),
            "posed": sum(r.cam_to_world is not None for r in images),
            "queries": len(s.query_images()),
            "rigs": len(s.rigs),
            "radio_rows": len(s.radios()),
            "subsessions": len(s.subsessions),
        }
        logger.info("Session %s (ground truth: %s): %s", sid, s.ground_truth_source, summary[sid])
    return summary


@command
def cli(argv: Sequence[str] | None = None) -> None:
    """Command line entry point: `python -m gcsa_hloc.capture --scene DIR [--sessions ...]`."""
    parser = argparse.ArgumentParser(prog="python -m gcsa_hloc.capture", description="Check and summarise a LaMAR Capture scene.")
    parser.add_argument("--scene", type=Path, required=True, help="folder holding sessions/")
    parser.add_argument("--sessions", nargs="+", help="session ids (default: all)")
    args = parser.parse_args(argv)
    existing_dir("--scene", args.scene)
    main(args.scene, args.sessions)

