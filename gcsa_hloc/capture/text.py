"""The text layer shared by every LaMAR Capture file: comma-separated lines, `#` comments,
numbers parsed a column at a time (errors naming file and line) and formatted deterministically.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..errors import FormatError
from ..geometry import qvec_to_rotmat
from ..io import atomic_path


def data_lines(path: Path) -> Iterator[tuple[int, str]]:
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


def fields(line: str) -> list[str]:
    """Comma-separated fields with the spaces around them stripped."""
    return [f.strip() for f in line.split(",")]


def as_numbers(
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


def poses_from_numbers(numbers: np.ndarray, linenos: Sequence[int], path: Path) -> np.ndarray:
    """(N, 4, 4) poses from rows `qw, qx, qy, qz, tx, ty, tz` (quaternions normalised)."""
    norms = np.linalg.norm(numbers[:, :4], axis=1)
    if (norms < 1e-12).any():
        i = int(np.argmax(norms < 1e-12))
        raise FormatError(f"{path}:{linenos[i]}: expected a non-zero quaternion, got all zeros")
    poses = np.tile(np.eye(4), (len(numbers), 1, 1))
    poses[:, :3, :3] = qvec_to_rotmat(numbers[:, :4])
    poses[:, :3, 3] = numbers[:, 4:7]
    return poses


def subsession_of(device_id: str) -> str:
    """The subsession of a prefixed id `<subsession>/<id>` ("" for an unprefixed id)."""
    head, sep, _ = device_id.partition("/")
    return head if sep else ""


def format_number(x) -> str:
    """Deterministic formatting of a field: integers without '.0', floats with 10 significant
    digits ("-0" written "0"), strings as they are."""
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, str):
        return x
    s = format(float(x), ".10g")
    return "0" if s == "-0" else s


def write_rows(path: Path, header: str | None, rows: Iterable[Sequence]) -> None:
    """A comma-separated text file: `# header` (if any), then one line per row, atomically."""
    lines = ([f"# {header}"] if header else []) + [
        ", ".join(format_number(v) for v in row) for row in rows
    ]
    with atomic_path(path) as tmp:
        tmp.write_text("".join(s + "\n" for s in lines), encoding="utf-8")
