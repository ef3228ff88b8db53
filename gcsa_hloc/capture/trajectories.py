"""trajectories.txt and proc/alignment_trajectories.txt:
`timestamp, device_id, qw, qx, qy, qz, tx, ty, tz[, 36 covariance numbers]` (T_w<-device)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import FormatError
from ..geometry import pose_to_qvec_tvec, qvec_to_rotmat
from .text import as_numbers, data_lines, fields, poses_from_numbers, write_rows

TRAJECTORIES_HEADER = "timestamp, device_id, qw, qx, qy, qz, tx, ty, tz"


@dataclass
class Trajectories:
    """A trajectories file: T_w<-device per (timestamp, device_id) key, in file order."""

    path: Path | None  # None for trajectories built in memory (`from_rows`)
    timestamps: np.ndarray  # (N,) int64 microseconds
    device_ids: list[str]
    poses: np.ndarray  # (N, 4, 4) device-to-world
    qvecs: np.ndarray  # (N, 4) quaternions as written (poses hold them normalised)
    covariances: np.ndarray | None  # (N, 6, 6), NaN for lines without; None if no line has one
    linenos: np.ndarray  # (N,) line numbers in `path` (as `write_trajectories` numbers them)
    index: dict[tuple[int, str], int] = field(repr=False, default_factory=dict)

    def __len__(self) -> int:
        return len(self.device_ids)

    def __contains__(self, key: tuple[int, str]) -> bool:
        return key in self.index

    def __getitem__(self, key: tuple[int, str]) -> np.ndarray:
        return self.poses[self.index[key]]

    def keys(self) -> list[tuple[int, str]]:
        """All (timestamp, device_id) keys in file order."""
        return list(self.index)

    @classmethod
    def from_rows(cls, rows: Iterable[tuple[int, str, np.ndarray]],
                  covariances: np.ndarray | None = None) -> Trajectories:
        """Trajectories of rows (timestamp, device_id, T_w<-device 4x4), in the given order;
        ValueError for a duplicate key."""
        rows = list(rows)
        qt = [pose_to_qvec_tvec(T) for _, _, T in rows]
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        for pose, (_, _, T) in zip(poses, rows):
            pose[:3] = np.asarray(T, np.float64)[:3]
        index: dict[tuple[int, str], int] = {}
        for i, (ts, device, _) in enumerate(rows):
            if (int(ts), device) in index:
                raise ValueError(f"duplicate trajectory key {(int(ts), device)}")
            index[(int(ts), device)] = i
        return cls(
            path=None,
            timestamps=np.asarray([ts for ts, _, _ in rows], np.int64),
            device_ids=[device for _, device, _ in rows],
            poses=poses,
            qvecs=np.asarray([q for q, _ in qt], np.float64).reshape(-1, 4),
            covariances=None if covariances is None else np.asarray(covariances, np.float64),
            linenos=np.arange(2, len(rows) + 2),
            index=index,
        )


def read_trajectories(path: Path, device_ids: set[str] | None = None) -> Trajectories:
    """trajectories.txt / proc/alignment_trajectories.txt: `ts, device_id, qw..tz[, 36 cov]`.

    With `device_ids`, every device must be one of them (the session's sensors and rigs).
    """
    timestamps, ids, numbers, linenos = [], [], [], []
    covariances: dict[int, list[str]] = {}
    for lineno, line in data_lines(path):
        row = fields(line)
        n = len(row) - 2
        if n not in (7, 43):
            raise FormatError(
                f"{path}:{lineno}: expected 7 or 43 numbers after timestamp and device id, "
                f"got {max(n, 0)}"
            )
        if not row[1]:
            raise FormatError(f"{path}:{lineno}: expected a device id, got an empty field")
        if device_ids is not None and row[1] not in device_ids:
            raise FormatError(
                f"{path}:{lineno}: device {row[1]!r} is neither a sensor (sensors.txt) "
                "nor a rig (rigs.txt)"
            )
        if n == 43:
            covariances[len(linenos)] = row[9:]
        timestamps.append(row[0])
        ids.append(row[1])
        numbers.append(row[2:9])
        linenos.append(lineno)
    if not linenos:
        return Trajectories(path, np.zeros(0, np.int64), [], np.zeros((0, 4, 4)),
                            np.zeros((0, 4)), None, np.zeros(0, np.int64))
    ts = as_numbers(timestamps, linenos, path, np.int64, "an integer timestamp (microseconds)")
    values = as_numbers(numbers, linenos, path, np.float64, "numbers qw, qx, qy, qz, tx, ty, tz")
    poses = poses_from_numbers(values, linenos, path)
    cov = None
    if covariances:
        rows = list(covariances)
        cov = np.full((len(linenos), 36), np.nan)
        cov[rows] = as_numbers(
            list(covariances.values()), [linenos[i] for i in rows], path, np.float64,
            "36 covariance numbers",
        )
        cov = cov.reshape(-1, 6, 6)
    index: dict[tuple[int, str], int] = {}
    for i, key in enumerate(zip(ts.tolist(), ids)):
        if key in index:
            raise FormatError(
                f"{path}:{linenos[i]}: duplicate key {key} (first on line {linenos[index[key]]})"
            )
        index[key] = i
    return Trajectories(path, ts, ids, poses, values[:, :4], cov, np.asarray(linenos), index)


def write_trajectories(path: Path, trajectories: Trajectories) -> None:
    """A trajectories file of `trajectories`, in their order; the quaternions as kept in
    `qvecs` (so that a file read and written again is the same), covariances where known.

    ValueError if `poses` were changed without their `qvecs` (build with `from_rows`)."""
    t = trajectories
    if len(t) and not np.allclose(qvec_to_rotmat(t.qvecs), t.poses[:, :3, :3], atol=1e-6):
        raise ValueError("Trajectories.poses differ from their quaternions (qvecs): build "
                         "changed trajectories with Trajectories.from_rows")
    cov = None if t.covariances is None else t.covariances.reshape(len(t), 36)
    rows = []
    for i in range(len(t)):
        row = [t.timestamps[i], t.device_ids[i], *t.qvecs[i], *t.poses[i, :3, 3]]
        if cov is not None and not np.isnan(cov[i]).all():
            row += list(cov[i])
        rows.append(row)
    header = TRAJECTORIES_HEADER + (", *covar" if cov is not None else "")
    write_rows(path, header, rows)
