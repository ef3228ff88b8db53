"""hloc's results files: one query pose per line, `name qw qx qy qz tx ty tz` (cam_from_world).

Read and written as camera-to-world 4x4 poses, converted with `geometry`'s pose algebra.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .. import logger
from ..errors import FormatError
from ..geometry import invert_pose, pose_matrix, pose_to_qvec_tvec
from .files import atomic_path, text_lines


def write_results(path: Path, results: Mapping[str, dict]) -> None:
    """hloc results file: `name qw qx qy qz tx ty tz` (cam_from_world), sorted by name."""
    lines = []
    for name in sorted(results):
        q, t = pose_to_qvec_tvec(invert_pose(results[name]["cam_to_world"]))
        lines.append(" ".join([name] + [f"{x:.10g}" for x in (*q, *t)]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + ("\n" if lines else ""))


def read_results(path: Path) -> dict[str, np.ndarray]:
    """{name: cam_to_world} from an hloc results file (`name qw qx qy qz tx ty tz`,
    cam_from_world); FormatError naming file:line. A file without any pose (no query was
    localized, or emptied) is read as such, with a warning; so is a name on several lines
    (hloc's localize_sfm writes basenames, which rig cameras share): the last pose is kept."""
    poses = {}
    repeated = []
    for lineno, line in text_lines(path):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 8:
            raise FormatError(f"{path}:{lineno}: expected a name and 7 numbers, "
                              f"got {line.rstrip()!r}")
        try:
            numbers = np.array(tokens[1:], float)
        except ValueError:
            numbers = np.array([np.nan])
        if not np.isfinite(numbers).all() or not np.linalg.norm(numbers[:4]) > 0:
            raise FormatError(f"{path}:{lineno}: expected a non-zero quaternion and a "
                              f"translation, 7 finite numbers, got {line.rstrip()!r}")
        if tokens[0] in poses:
            repeated.append(f"{tokens[0]} (line {lineno})")
        poses[tokens[0]] = invert_pose(pose_matrix(numbers[:4] / np.linalg.norm(numbers[:4]),
                                                   numbers[4:]))
    if repeated:
        logger.warning("The results file %s repeats %d name(s), e.g. %s: only the last pose of "
                       "each is read.", path, len(repeated), repeated[:3])
    if not poses:
        logger.warning("The results file %s holds no pose: no query of it counts as localized.",
                       path)
    return poses
