"""sensors.txt: `sensor_id, name, sensor_type, [params]+`; cameras as pycolmap.Camera."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import pycolmap

from ..errors import FormatError
from .text import data_lines, fields, format_number, write_rows

CAMERA_SENSOR_TYPES = ("camera", "depth")
# Number of parameters of every camera model pycolmap knows (the COLMAP models of the spec).
CAMERA_MODEL_NUM_PARAMS = {
    name: len(pycolmap.Camera.create_from_model_name(0, name, 1.0, 2, 2).params)
    for name in pycolmap.CameraModelId.__members__
    if name != "INVALID"
}
SENSORS_HEADER = "sensor_id, name, sensor_type, [sensor_params]+"


@dataclass
class Sensor:
    """One line of sensors.txt; `camera` is set for camera and depth sensors."""

    id: str
    name: str
    sensor_type: str
    params: list[str]  # as written in the file
    camera: pycolmap.Camera | None = None

    @classmethod
    def from_values(cls, sensor_id: str, name: str, sensor_type: str, params: Sequence = ()
                    ) -> Sensor:
        """A sensor from typed params (formatted as the writer writes them); camera and depth
        sensors get their camera as the reader builds it (ValueError if the params are bad)."""
        params = [format_number(p) for p in params]
        camera = camera_from_params(params) if sensor_type in CAMERA_SENSOR_TYPES else None
        return cls(sensor_id, name, sensor_type, params, camera)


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
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) < 3 or not row[0] or not row[2]:
            raise FormatError(
                f"{path}:{lineno}: expected 'sensor_id, name, sensor_type[, params]', got {line!r}"
            )
        sid, name, sensor_type, *params = row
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


def write_sensors(path: Path, sensors: Mapping[str, Sensor]) -> None:
    """sensors.txt of {sensor_id: Sensor}, in the mapping's order; the params as stored."""
    write_rows(path, SENSORS_HEADER,
               [(s.id, s.name, s.sensor_type, *s.params) for s in sensors.values()])
