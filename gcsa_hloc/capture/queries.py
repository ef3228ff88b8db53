"""queries.txt (`timestamp, sensor_or_rig_id`) and proc/subsessions.txt (one id a line)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import FormatError
from .text import as_numbers, data_lines, fields, write_rows


def read_queries(path: Path) -> list[tuple[int, str, int]]:
    """queries.txt: (timestamp, sensor_or_rig_id, line number) in file order."""
    rows, linenos = [], []
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) != 2 or not all(row):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_or_rig_id', got {line!r}"
            )
        rows.append(row)
        linenos.append(lineno)
    ts = as_numbers([r[0] for r in rows], linenos, path, np.int64, "an integer timestamp")
    return [(t, r[1], n) for t, r, n in zip(ts.tolist(), rows, linenos)]


def write_queries(path: Path, keys: Iterable[tuple[int, str]]) -> None:
    """queries.txt of (timestamp, sensor_or_rig_id) keys, in their order, without header."""
    write_rows(path, None, keys)


def read_subsessions(path: Path) -> list[str]:
    """proc/subsessions.txt: one subsession id per line."""
    ids = []
    for lineno, line in data_lines(path):
        if "," in line or any(c.isspace() for c in line):
            raise FormatError(f"{path}:{lineno}: expected one subsession id, got {line!r}")
        ids.append(line)
    return ids


def write_subsessions(path: Path, ids: Iterable[str]) -> None:
    """proc/subsessions.txt of subsession ids, in their order, without header."""
    write_rows(path, None, [(i,) for i in ids])
