"""Reader of LaMAR "Capture" scenes: sessions, sensors, rigs, trajectories, images, radios.

Follows shared/spec/lamar-capture.md. Every file is parsed lazily, once, when first needed, so
opening a real scene (about 100k lines per file) costs nothing until a session is used. Malformed
input raises `FormatError` naming file, line and what was expected; nothing is skipped silently.
Poses are camera-to-world 4x4 float64 arrays (T_w<-c), as LaMAR stores them.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pycolmap

from . import logger
from .errors import (
    FormatError, MissingInputError, UnknownNameError, command, existing_dir,
)
from .geometry import qvec_to_rotmat

CAMERA_SENSOR_TYPES = ("camera", "depth")
# Number of parameters of every camera model pycolmap knows (the COLMAP models of the spec).
CAMERA_MODEL_NUM_PARAMS = {
    name: len(pycolmap.Camera.create_from_model_name(0, name, 1.0, 2, 2).params)
    for name in pycolmap.CameraModelId.__members__
    if name != "INVALID"
}
DEFAULT_WIFI_FREQ_MHZ = 2400.0  # used for unknown (-1) WiFi frequencies and for all BT beacons


# ---------------------------------------------------------------------------------------------
# Line-level parsing
# ---------------------------------------------------------------------------------------------


def _data_lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, stripped line) of every line that is neither blank nor a `#` comment;
    FormatError naming file and line where the file is not UTF-8 text."""
    with open(path, "rb") as fd:
        for lineno, raw in enumerate(fd, 1):
            try:
                line = raw.decode("utf-8-sig" if lineno == 1 else "utf-8")
            except UnicodeDecodeError:
                line = "\0"
            if "\0" in line:
                raise FormatError(f"{path}:{lineno}: not a UTF-8 text file (binary data)")
            line = line.strip()
            if line and not line.startswith("#"):
                yield lineno, line


def _fields(line: str) -> list[str]:
    """Comma-separated fields with the spaces around them stripped."""
    return [f.strip() for f in line.split(",")]


def _as_numbers(
    rows: Sequence[Sequence[str]] | Sequence[str],
    linenos: Sequence[int],
    path: Path,
    dtype: type,
    what: str,
) -> np.ndarray:
    """Convert string fields to a numeric array at once; on failure name the first bad line."""
    try:
        values = np.asarray(rows, dtype=str).astype(dtype)
    except ValueError:
        for row, lineno in zip(rows, linenos):
            try:
                np.asarray(row, dtype=str).astype(dtype)
            except ValueError:
                raise FormatError(f"{path}:{lineno}: expected {what}, got {row!r}") from None
        raise
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values.reshape(len(values), -1)).all(1)
        if bad.any():
            i = int(np.argmax(bad))
            raise FormatError(f"{path}:{linenos[i]}: expected finite {what}, got {rows[i]!r}")
    return values


def subsession_of(device_id: str) -> str:
    """The subsession of a prefixed id `<subsession>/<id>` ("" for an unprefixed id)."""
    head, sep, _ = device_id.partition("/")
    return head if sep else ""


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


@dataclass
class Sensor:
    """One line of sensors.txt; `camera` is set for camera and depth sensors."""

    id: str
    name: str
    sensor_type: str
    params: list[str]
    camera: pycolmap.Camera | None = None


def camera_from_params(params: Sequence[str]) -> pycolmap.Camera:
    """pycolmap.Camera from LaMAR camera params `MODEL, width, height, p...` (COLMAP order).

    Raises ValueError describing what is wrong, so that callers can add file and line.
    """
    if len(params) < 3:
        raise ValueError(f"expected camera params 'MODEL, width, height, p...', got {list(params)}")
    model, width, height, *values = params
    if model not in CAMERA_MODEL_NUM_PARAMS:
        raise ValueError(
            f"unknown camera model {model!r}, expected one of {sorted(CAMERA_MODEL_NUM_PARAMS)}"
        )
    if not (width.isdigit() and height.isdigit()):
        raise ValueError(f"expected integer width and height, got {width!r}, {height!r}")
    if int(width) == 0 or int(height) == 0:
        raise ValueError(f"expected a width and height > 0, got {width}, {height}")
    expected = CAMERA_MODEL_NUM_PARAMS[model]
    if len(values) != expected:
        raise ValueError(f"expected {expected} parameters for model {model}, got {len(values)}")
    try:
        floats = [float(v) for v in values]
    except ValueError:
        raise ValueError(f"expected numeric camera parameters, got {values}") from None
    if not all(map(math.isfinite, floats)):
        raise ValueError(f"expected finite camera parameters, got {values}")
    camera = new_camera(model, int(width), int(height), floats)
    focal = [floats[i] for i in camera.focal_length_idxs()]
    if min(focal) <= 0:
        raise ValueError(f"expected focal lengths > 0, got {focal}")
    return camera


def new_camera(
    model: str, width: int, height: int, params: Sequence[float],
    camera_id: int = pycolmap.INVALID_CAMERA_ID,
) -> pycolmap.Camera:
    """pycolmap.Camera(model=..., width=..., height=..., params=...), ten times faster (this
    matters for per-frame phone sensors)."""
    camera = pycolmap.Camera.create_from_model_name(camera_id, model, 1.0, width, height)
    camera.params = params
    return camera


def read_sensors(path: Path) -> dict[str, Sensor]:
    """sensors.txt: `sensor_id, name, sensor_type, [params]+`; cameras become pycolmap.Camera."""
    sensors: dict[str, Sensor] = {}
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) < 3 or not fields[0] or not fields[2]:
            raise FormatError(
                f"{path}:{lineno}: expected 'sensor_id, name, sensor_type[, params]', got {line!r}"
            )
        sid, name, sensor_type, *params = fields
        if sid in sensors:
            raise FormatError(f"{path}:{lineno}: duplicate sensor id {sid!r}")
        camera = None
        if sensor_type in CAMERA_SENSOR_TYPES:
            try:
                camera = camera_from_params(params)
            except ValueError as e:
                raise FormatError(f"{path}:{lineno}: sensor {sid!r}: {e}") from None
        sensors[sid] = Sensor(sid, name, sensor_type, params, camera)
    return sensors


def read_rigs(path: Path, sensor_ids: set[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """rigs.txt: {rig_id: {sensor_id: T_rig<-cam 4x4}}; sensors checked against `sensor_ids`."""
    ids, sids, numbers, linenos = [], [], [], []
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) != 9 or not fields[0] or not fields[1]:
            raise FormatError(
                f"{path}:{lineno}: expected 'rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz' "
                f"(9 fields), got {len(fields)}"
            )
        if sensor_ids is not None:
            if fields[1] not in sensor_ids:
                raise FormatError(
                    f"{path}:{lineno}: rig sensor {fields[1]!r} is not in sensors.txt"
                )
            if fields[0] in sensor_ids:
                raise FormatError(f"{path}:{lineno}: rig id {fields[0]!r} is also a sensor id")
        ids.append(fields[0])
        sids.append(fields[1])
        numbers.append(fields[2:])
        linenos.append(lineno)
    if not linenos:
        return {}
    rigs: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    poses = _poses_from_numbers(
        _as_numbers(numbers, linenos, path, np.float64, "7 numbers qw, qx, qy, qz, tx, ty, tz"),
        linenos,
        path,
    )
    for rig_id, sid, pose, lineno in zip(ids, sids, poses, linenos):
        if sid in rigs[rig_id]:
            raise FormatError(f"{path}:{lineno}: sensor {sid!r} listed twice in rig {rig_id!r}")
        rigs[rig_id][sid] = pose
    return dict(rigs)


def _poses_from_numbers(numbers: np.ndarray, linenos: Sequence[int], path: Path) -> np.ndarray:
    """(N, 4, 4) poses from rows `qw, qx, qy, qz, tx, ty, tz` (quaternions normalised)."""
    norms = np.linalg.norm(numbers[:, :4], axis=1)
    if (norms < 1e-12).any():
        i = int(np.argmax(norms < 1e-12))
        raise FormatError(f"{path}:{linenos[i]}: expected a non-zero quaternion, got all zeros")
    poses = np.tile(np.eye(4), (len(numbers), 1, 1))
    poses[:, :3, :3] = qvec_to_rotmat(numbers[:, :4])
    poses[:, :3, 3] = numbers[:, 4:7]
    return poses


@dataclass
class Trajectories:
    """A trajectories file: T_w<-device per (timestamp, device_id) key, in file order."""

    path: Path
    timestamps: np.ndarray  # (N,) int64 microseconds
    device_ids: list[str]
    poses: np.ndarray  # (N, 4, 4) device-to-world
    covariances: np.ndarray | None  # (N, 6, 6), NaN for lines without; None if no line has one
    linenos: np.ndarray  # (N,) line numbers in `path`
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


def read_trajectories(path: Path, device_ids: set[str] | None = None) -> Trajectories:
    """trajectories.txt / proc/alignment_trajectories.txt: `ts, device_id, qw..tz[, 36 cov]`.

    With `device_ids`, every device must be one of them (the session's sensors and rigs).
    """
    timestamps, ids, numbers, linenos = [], [], [], []
    covariances: dict[int, list[str]] = {}
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        n = len(fields) - 2
        if n not in (7, 43):
            raise FormatError(
                f"{path}:{lineno}: expected 7 or 43 numbers after timestamp and device id, "
                f"got {max(n, 0)}"
            )
        if not fields[1]:
            raise FormatError(f"{path}:{lineno}: expected a device id, got an empty field")
        if device_ids is not None and fields[1] not in device_ids:
            raise FormatError(
                f"{path}:{lineno}: device {fields[1]!r} is neither a sensor (sensors.txt) "
                "nor a rig (rigs.txt)"
            )
        if n == 43:
            covariances[len(linenos)] = fields[9:]
        timestamps.append(fields[0])
        ids.append(fields[1])
        numbers.append(fields[2:9])
        linenos.append(lineno)
    if not linenos:
        return Trajectories(path, np.zeros(0, np.int64), [], np.zeros((0, 4, 4)), None,
                            np.zeros(0, np.int64))
    ts = _as_numbers(timestamps, linenos, path, np.int64, "an integer timestamp (microseconds)")
    poses = _poses_from_numbers(
        _as_numbers(numbers, linenos, path, np.float64, "numbers qw, qx, qy, qz, tx, ty, tz"),
        linenos,
        path,
    )
    cov = None
    if covariances:
        rows = list(covariances)
        cov = np.full((len(linenos), 36), np.nan)
        cov[rows] = _as_numbers(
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
    return Trajectories(path, ts, ids, poses, cov, np.asarray(linenos), index)


def read_images(
    path: Path, raw_dir: Path, camera_ids: set[str] | None = None, check_files: bool = True
) -> dict[tuple[int, str], str]:
    """images.txt: {(timestamp, sensor_id): image_path relative to `raw_dir`}.

    Sensors are checked against `camera_ids`; with `check_files` every file must exist.
    """
    rows, linenos = [], []
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) != 3 or not all(fields):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, image_path', got {line!r}"
            )
        if camera_ids is not None and fields[1] not in camera_ids:
            raise FormatError(
                f"{path}:{lineno}: sensor {fields[1]!r} is not a camera in sensors.txt"
            )
        rows.append(fields)
        linenos.append(lineno)
    if not rows:
        return {}
    ts = _as_numbers([r[0] for r in rows], linenos, path, np.int64, "an integer timestamp")
    images: dict[tuple[int, str], str] = {}
    first_line: dict[tuple[int, str], int] = {}
    for t, (_, sid, image_path), lineno in zip(ts.tolist(), rows, linenos):
        key = (t, sid)
        if key in images:
            raise FormatError(
                f"{path}:{lineno}: duplicate key {key} (first on line {first_line[key]})"
            )
        if check_files and not os.path.isfile(os.path.join(raw_dir, image_path)):
            raise MissingInputError(
                f"{path}:{lineno}: image file {raw_dir / image_path} does not exist"
            )
        images[key] = image_path
        first_line[key] = lineno
    return images


def read_queries(path: Path) -> list[tuple[int, str, int]]:
    """queries.txt: (timestamp, sensor_or_rig_id, line number) in file order."""
    rows, linenos = [], []
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) != 2 or not all(fields):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_or_rig_id', got {line!r}"
            )
        rows.append(fields)
        linenos.append(lineno)
    ts = _as_numbers([r[0] for r in rows], linenos, path, np.int64, "an integer timestamp")
    return [(t, r[1], n) for t, r, n in zip(ts.tolist(), rows, linenos)]


def read_subsessions(path: Path) -> list[str]:
    """proc/subsessions.txt: one subsession id per line."""
    ids = []
    for lineno, line in _data_lines(path):
        if "," in line or any(c.isspace() for c in line):
            raise FormatError(f"{path}:{lineno}: expected one subsession id, got {line!r}")
        ids.append(line)
    return ids


@dataclass
class RadioMeasurements:
    """Radio measurements, one row per (scan, transmitter), as equal-length numpy arrays.

    The optional columns (name, scan times) default to "" and -1 when not given.
    """

    subsession: np.ndarray  # str
    timestamp: np.ndarray  # int64 us, on the subsession's clock
    kind: np.ndarray  # str: "wifi" | "bt"
    source: np.ndarray  # str: MAC or "uuid:major:minor"
    rssi: np.ndarray  # float64 dBm
    freq_mhz: np.ndarray  # float64 (wifi kHz / 1000, -1 -> 2400; bt 2400)
    name: np.ndarray | None = None  # str: SSID or beacon name, may be empty
    scan_start_us: np.ndarray | None = None  # int64, -1 = unknown (always -1 for bt)
    scan_end_us: np.ndarray | None = None  # int64, -1 = unknown (always -1 for bt)

    def __post_init__(self):
        n = len(self.timestamp)
        if self.name is None:
            self.name = np.full(n, "", dtype=str)
        if self.scan_start_us is None:
            self.scan_start_us = np.full(n, -1, np.int64)
        if self.scan_end_us is None:
            self.scan_end_us = np.full(n, -1, np.int64)
        lengths = {f.name: len(getattr(self, f.name)) for f in dataclasses.fields(self)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"RadioMeasurements columns differ in length: {lengths}")

    def __len__(self) -> int:
        return len(self.timestamp)

    def subset(self, index: np.ndarray) -> RadioMeasurements:
        """The rows selected by a boolean mask or an index array."""
        columns = (f.name for f in dataclasses.fields(self))
        return RadioMeasurements(**{c: getattr(self, c)[index] for c in columns})

    @staticmethod
    def concatenate(parts: Sequence[RadioMeasurements]) -> RadioMeasurements:
        """Rows of all `parts`, in order."""
        if not parts:
            return _empty_radios()
        return RadioMeasurements(**{
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in dataclasses.fields(RadioMeasurements)
        })


def _empty_radios() -> RadioMeasurements:
    s = np.zeros(0, dtype=str)
    return RadioMeasurements(s, np.zeros(0, np.int64), s, s, np.zeros(0), np.zeros(0))


def _radios(
    path: Path,
    kind: str,
    rows: list[list[str]],
    linenos: list[int],
    rssi_col: int,
    freq_col: int | None = None,
    scan_cols: tuple[int, int] | None = None,
) -> RadioMeasurements:
    """RadioMeasurements from rows `ts, sensor_id, source, ...` split into fields; the name is
    the field after the RSSI."""
    if not rows:
        return _empty_radios()
    n = len(rows)

    def column(col: int, dtype: type, what: str) -> np.ndarray:
        return _as_numbers([r[col] for r in rows], linenos, path, dtype, what)

    freq = np.full(n, DEFAULT_WIFI_FREQ_MHZ)
    if freq_col is not None:
        khz = column(freq_col, np.int64, "an integer frequency in kHz or -1")
        freq = np.where(khz == -1, DEFAULT_WIFI_FREQ_MHZ, khz / 1000.0)
    scans = {}
    if scan_cols is not None:
        scans["scan_start_us"] = column(scan_cols[0], np.int64, "an integer scan start time")
        scans["scan_end_us"] = column(scan_cols[1], np.int64, "an integer scan end time")
    return RadioMeasurements(
        subsession=np.asarray([subsession_of(r[1]) for r in rows], dtype=str),
        timestamp=column(0, np.int64, "an integer timestamp (microseconds)"),
        kind=np.full(n, kind),
        source=np.asarray([r[2] for r in rows], dtype=str),
        rssi=column(rssi_col, np.float64, "RSSI in dBm"),
        freq_mhz=freq,
        name=np.asarray([r[rssi_col + 1] for r in rows], dtype=str),
        **scans,
    )


def _check_radio_sensor(path: Path, lineno: int, sensor_id: str,
                        subsessions: set[str] | None) -> None:
    """FormatError if a radio sensor id names no subsession of the session: its measurements
    would match no image. LaMAR allows radio sensors missing from sensors.txt, so the id is
    checked by its `<subsession>/` prefix only."""
    if subsessions is not None and subsession_of(sensor_id) not in subsessions:
        known = sorted(subsessions)
        raise FormatError(
            f"{path}:{lineno}: radio sensor {sensor_id!r} belongs to no subsession of the "
            f"session (expected '<subsession>/<id>' with a subsession of proc/subsessions.txt "
            f"or sensors.txt: {known[:3]}{' ...' if len(known) > 3 else ''})"
        )


def read_wifi(path: Path, subsessions: set[str] | None = None) -> RadioMeasurements:
    """wifi.txt: `ts, sensor_id, mac, freq_khz, rssi, name, scan_start_us, scan_end_us`.

    SSIDs may contain commas: a line with more than 8 fields has the 5 first and 2 last as
    columns and the rest as name. Lines may stop after the RSSI (name and scan times default).
    With `subsessions`, every sensor id must belong to one of them.
    """
    rows, linenos = [], []
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) < 5 or not all(fields[:5]):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, mac_addr, frequency_khz, "
                f"rssi_dbm[, name, scan_time_start_us, scan_time_end_us]', got {line!r}"
            )
        _check_radio_sensor(path, lineno, fields[1], subsessions)
        if len(fields) > 8:
            name = ",".join(line.split(",")[5:-2]).strip()
            fields = fields[:5] + [name] + fields[-2:]
        fields += ["", "-1", "-1"][len(fields) - 5:]
        rows.append(fields)
        linenos.append(lineno)
    return _radios(path, "wifi", rows, linenos, rssi_col=4, freq_col=3, scan_cols=(6, 7))


def read_bt(path: Path, subsessions: set[str] | None = None) -> RadioMeasurements:
    """bt.txt: `timestamp, sensor_id, id, rssi_dbm[, name]` (the name may contain commas).
    With `subsessions`, every sensor id must belong to one of them."""
    rows, linenos = [], []
    for lineno, line in _data_lines(path):
        fields = _fields(line)
        if len(fields) < 4 or not all(fields[:4]):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, id, rssi_dbm[, name]', "
                f"got {line!r}"
            )
        _check_radio_sensor(path, lineno, fields[1], subsessions)
        name = line.split(",", 4)[4].strip() if len(fields) > 4 else ""
        rows.append(fields[:4] + [name])
        linenos.append(lineno)
    return _radios(path, "bt", rows, linenos, rssi_col=3)


# ---------------------------------------------------------------------------------------------
# Sessions
# ---------------------------------------------------------------------------------------------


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
    def rigs(self) -> dict[str, dict[str, np.ndarray]]:
        """rigs.txt as {rig_id: {sensor_id: T_rig<-cam}} (empty if the file is absent)."""
        path = self._file("rigs.txt")
        return read_rigs(path, set(self.sensors)) if path.is_file() else {}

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
    parser = argparse.ArgumentParser(description="Check and summarise a LaMAR Capture scene.")
    parser.add_argument("--scene", type=Path, required=True, help="folder holding sessions/")
    parser.add_argument("--sessions", nargs="+", help="session ids (default: all)")
    args = parser.parse_args(argv)
    existing_dir("--scene", args.scene)
    main(args.scene, args.sessions)


if __name__ == "__main__":
    cli()
