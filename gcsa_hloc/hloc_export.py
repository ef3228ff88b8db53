"""Export a LaMAR Capture (e.g. a synthetic scene) to hloc's dataset layout.

So hloc's own scripts (and `pipelines/hloc_example.py`) run on it as on Aachen or Cambridge:
```
<output>/
  images/<name>                          symlinks to the scene's images; <name> is our image
                                         name, e.g. map/raw_data/<subsession>/images/x.jpg
  queries/queries_with_intrinsics.txt    `name MODEL W H params...` per query image (rigs
                                         expanded to their cameras), hloc's parse_image_lists
  reference_model/                       COLMAP model (binary) of the posed map images:
                                         cameras + images, no points (hloc's `sfm_empty`)
  queries/queries_gt.txt                 query ground truth in hloc's results format
                                         `name qw qx qy qz tx ty tz` (cam_from_world)
```
Database images are the map session's (names start with `<map_session>/`, hloc's `db_prefix`),
queries those of the query sessions with ground truth (default: every `query_val*` session).
The export is written to a temporary folder and renamed on success; an existing export is kept
unless `overwrite`.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

import pycolmap

from . import logger
from .capture import Capture, reconstruction_from_images
from .io import FormatError, atomic_path
from .localize import write_results

QUERY_LIST = "queries/queries_with_intrinsics.txt"
QUERY_GT = "queries/queries_gt.txt"
REFERENCE = "reference_model"
IMAGES = "images"


def query_line(name: str, camera: pycolmap.Camera) -> str:
    """One hloc query-list line `name MODEL W H params...` (COLMAP pixel convention)."""
    params = " ".join(f"{p:.10g}" for p in camera.params)
    return f"{name} {camera.model_name} {camera.width} {camera.height} {params}"


def main(
    scene: Path,
    output: Path,
    map_session: str = "map",
    query_sessions: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the hloc layout of `scene` (module docstring) into `output`; returns `output`."""
    output = Path(output)
    if (output / REFERENCE / "images.bin").exists() and (output / QUERY_GT).exists() \
            and not overwrite:
        logger.info("hloc export %s exists; nothing to do.", output)
        return output
    capture = Capture(Path(scene))
    if map_session not in capture.session_ids:
        raise FormatError(f"{scene} has no session {map_session!r} (found {capture.session_ids}).")
    if query_sessions is None:
        query_sessions = [s for s in capture.session_ids if s.startswith("query_val")]
    missing = [s for s in query_sessions if s not in capture.session_ids]
    if missing:
        raise FormatError(f"{scene} has no session(s) {missing} (found {capture.session_ids}).")
    no_gt = [s for s in query_sessions if not capture.session(s).ground_truth_available()]
    if no_gt:
        raise FormatError(f"Query session(s) {no_gt} have no ground truth to export.")
    db = [r for r in capture.session(map_session).images() if r.cam_to_world is not None]
    if not db:
        raise FormatError(f"The session {map_session} of {scene} has no image with a known pose.")
    queries = [r for s in query_sessions for r in capture.session(s).query_images()
               if r.cam_to_world is not None]
    with atomic_path(output) as tmp:
        for r in db + queries:
            link = tmp / IMAGES / r.name
            link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(r.path.resolve(), link)
        (tmp / REFERENCE).mkdir()
        reconstruction_from_images(db).write(tmp / REFERENCE)
        (tmp / QUERY_LIST).parent.mkdir(parents=True, exist_ok=True)
        (tmp / QUERY_LIST).write_text("".join(query_line(r.name, r.camera) + "\n"
                                              for r in queries))
        write_results(tmp / QUERY_GT, {r.name: {"cam_to_world": r.cam_to_world} for r in queries})
    logger.info("Exported %d database and %d query images of %s (sessions %s) to hloc's layout "
                "in %s.", len(db), len(queries), scene, list(query_sessions), output)
    return output


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, required=True, help="LaMAR scene (holds sessions/)")
    parser.add_argument("--output", type=Path, required=True, help="hloc dataset folder")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--query_sessions", nargs="+", help="default: every query_val* session")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    try:
        main(args.scene, args.output, args.map_session, args.query_sessions, args.overwrite)
    except (ValueError, KeyError, FileNotFoundError) as err:  # FormatError is a ValueError
        raise SystemExit(f"error: {err.args[0] if err.args else err}") from err
