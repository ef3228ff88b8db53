"""rigs.txt: `rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz` (T_rig<-sensor)."""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..geometry import pose_to_qvec_tvec, qvec_to_rotmat
from .text import as_numbers, data_lines, fields, poses_from_numbers, write_rows

RIGS_HEADER = "rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz"


class Rigs(Mapping[str, dict[str, np.ndarray]]):
    """rigs.txt as {rig_id: {sensor_id: T_rig<-sensor 4x4}}, in file order; `qvecs` keeps the
    quaternions as written (the poses hold them normalised), so that a file read and written
    again is the same."""

    def __init__(self, poses: dict[str, dict[str, np.ndarray]],
                 qvecs: dict[str, dict[str, np.ndarray]]):
        self.poses, self.qvecs = poses, qvecs

    def __getitem__(self, rig_id: str) -> dict[str, np.ndarray]:
        return self.poses[rig_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self.poses)

    def __len__(self) -> int:
        return len(self.poses)

    def __repr__(self) -> str:
        members = {r: list(m) for r, m in self.poses.items()}
        return f"Rigs({members})"

    @classmethod
    def from_poses(cls, poses: Mapping[str, Mapping[str, np.ndarray]]) -> Rigs:
        """Rigs of {rig_id: {sensor_id: T_rig<-sensor}}, in the mappings' order."""
        return cls(
            {r: {s: np.asarray(T, np.float64) for s, T in m.items()} for r, m in poses.items()},
            {r: {s: pose_to_qvec_tvec(T)[0] for s, T in m.items()} for r, m in poses.items()},
        )


def read_rigs(path: Path, sensor_ids: set[str] | None = None) -> Rigs:
    """rigs.txt: {rig_id: {sensor_id: T_rig<-cam 4x4}}; sensors checked against `sensor_ids`."""
    ids, sids, numbers, linenos = [], [], [], []
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) != 9 or not row[0] or not row[1]:
            raise FormatError(
                f"{path}:{lineno}: expected 'rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz' "
                f"(9 fields), got {len(row)}"
            )
        if sensor_ids is not None:
            if row[1] not in sensor_ids:
                raise FormatError(
                    f"{path}:{lineno}: rig sensor {row[1]!r} is not in sensors.txt"
                )
            if row[0] in sensor_ids:
                raise FormatError(f"{path}:{lineno}: rig id {row[0]!r} is also a sensor id")
        ids.append(row[0])
        sids.append(row[1])
        numbers.append(row[2:])
        linenos.append(lineno)
    if not linenos:
        return Rigs({}, {})
    rigs: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    qvecs: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    values = as_numbers(numbers, linenos, path, np.float64, "7 numbers qw, qx, qy, qz, tx, ty, tz")
    poses = poses_from_numbers(values, linenos, path)
    for rig_id, sid, pose, q, lineno in zip(ids, sids, poses, values[:, :4], linenos):
        if sid in rigs[rig_id]:
            raise FormatError(f"{path}:{lineno}: sensor {sid!r} listed twice in rig {rig_id!r}")
        rigs[rig_id][sid] = pose
        qvecs[rig_id][sid] = q
    return Rigs(dict(rigs), dict(qvecs))


def write_rigs(path: Path, rigs: Rigs) -> None:
    """rigs.txt of `rigs`, rig by rig in their order, the quaternions as kept in `qvecs`.

    ValueError if a pose was changed without its quaternion (build with `Rigs.from_poses`)."""
    rows = []
    for rig_id, members in rigs.items():
        for sid, T in members.items():
            q = rigs.qvecs[rig_id][sid]
            if not np.allclose(qvec_to_rotmat(q), T[:3, :3], atol=1e-6):
                raise ValueError(f"rig {rig_id!r}: the pose of {sid!r} differs from its "
                                 "quaternion: build changed rigs with Rigs.from_poses")
            rows.append((rig_id, sid, *q, *T[:3, 3]))
    write_rows(path, RIGS_HEADER, rows)
