"""images.txt: `timestamp, sensor_id, image_path` (relative to the session's raw_data/)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import FormatError, MissingInputError
from .text import as_numbers, data_lines, fields, write_rows

IMAGES_HEADER = "timestamp, sensor_id, image_path"


def read_images(
    path: Path, raw_dir: Path, camera_ids: set[str] | None = None, check_files: bool = True
) -> dict[tuple[int, str], str]:
    """images.txt: {(timestamp, sensor_id): image_path relative to `raw_dir`}.

    Sensors are checked against `camera_ids`; with `check_files` every file must exist.
    """
    rows, linenos = [], []
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) != 3 or not all(row):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, image_path', got {line!r}"
            )
        if camera_ids is not None and row[1] not in camera_ids:
            raise FormatError(
                f"{path}:{lineno}: sensor {row[1]!r} is not a camera in sensors.txt"
            )
        rows.append(row)
        linenos.append(lineno)
    if not rows:
        return {}
    ts = as_numbers([r[0] for r in rows], linenos, path, np.int64, "an integer timestamp")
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


def write_images(path: Path, images: Mapping[tuple[int, str], str]) -> None:
    """images.txt of {(timestamp, sensor_id): image_path}, in the mapping's order."""
    write_rows(path, IMAGES_HEADER, [(ts, sid, p) for (ts, sid), p in images.items()])
