"""COLMAP model folders as hloc reads them: a whole reconstruction (pycolmap), or only the image
names of images.bin / images.txt (as hloc's `pairs_from_retrieval --db_model`)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import FormatError, MissingInputError, UserError, existing_dir
from .files import text_lines

if TYPE_CHECKING:
    import pycolmap


def read_model(path: Path | str, what: str = "Reference model") -> pycolmap.Reconstruction:
    """A pycolmap.Reconstruction read from a COLMAP model folder (binary or text):
    MissingInputError, UserError for a file, FormatError naming the folder if no model is there
    or its files are not readable."""
    import pycolmap  # here: most readers and writers need no COLMAP

    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{what} {path} does not exist.")
    if not path.is_dir():
        raise UserError(f"{what} {path} is not a folder (a COLMAP model is a folder holding "
                        "cameras, images and points3D .bin or .txt files).")
    try:
        return pycolmap.Reconstruction(path)
    except (ValueError, RuntimeError, MemoryError) as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise FormatError(f"{what} {path} is not a readable COLMAP model: {reason}") from None


def read_model_image_names(path: Path | str, what: str = "Reference model") -> list[str]:
    """Image names of a COLMAP model folder from its images.bin (or images.txt) alone, as
    hloc's `pairs_from_retrieval --db_model` reads them: the other files may be absent.
    User errors name the folder or file."""
    path = Path(path)
    existing_dir(what, path)
    if (path / "images.bin").is_file():
        return _image_names_bin(path / "images.bin", what)
    if (path / "images.txt").is_file():
        return _image_names_txt(path / "images.txt", what)
    raise MissingInputError(f"{what}: {path} holds neither images.bin nor images.txt "
                            "(a COLMAP model folder).")


def _image_names_txt(path: Path, what: str) -> list[str]:
    """Names in a COLMAP images.txt, read as COLMAP reads it: a non-blank, non-comment line
    "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", then its 2D points line, blank when the
    image has none (a model without points)."""
    names, points_line = [], False
    for lineno, line in text_lines(path):
        if points_line:
            points_line = False
        elif line.strip() and not line.startswith("#"):
            fields = line.split(maxsplit=9)
            if len(fields) < 10:
                raise FormatError(f"{what}: {path}:{lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY "
                                  f"TZ CAMERA_ID NAME', got {line.rstrip()!r}")
            names.append(fields[9].strip())
            points_line = True
    return names


def _image_names_bin(path: Path, what: str) -> list[str]:
    """Names in a COLMAP images.bin: per image id (i4), pose (7 f8), camera id (i4), the
    name (NUL-terminated), the 2D point count (u8) and that many (x f8, y f8, point id i8)."""
    data = path.read_bytes()
    names, at = [], 8
    try:
        count = int(np.frombuffer(data, "<u8", 1)[0])
        for _ in range(count):
            at += 64
            end = data.index(b"\0", at)
            names.append(data[at:end].decode())
            num_points = int(np.frombuffer(data, "<u8", 1, end + 1)[0])
            at = end + 9 + 24 * num_points
    except (ValueError, UnicodeDecodeError):
        raise FormatError(f"{what}: {path} is truncated or not a COLMAP images.bin "
                          f"(read {len(names)} image names).") from None
    if at != len(data):
        raise FormatError(f"{what}: {path} is not a COLMAP images.bin ({len(data) - at} bytes "
                          f"after its {len(names)} images).")
    return names
