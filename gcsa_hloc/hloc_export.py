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
unless `overwrite`, and a folder that is not an export (or holds the scene) is never replaced.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

import pycolmap

from . import logger
from .capture import Capture, check_sessions
from .errors import UserError, as_flags, command, existing_dir, output_dir
from .io import atomic_path, write_results
from .triangulation import reconstruction_from_images

QUERY_LIST = "queries/queries_with_intrinsics.txt"
QUERY_GT = "queries/queries_gt.txt"
REFERENCE = "reference_model"
IMAGES = "images"


def query_line(name: str, camera: pycolmap.Camera) -> str:
    """One hloc query-list line `name MODEL W H params...` (COLMAP pixel convention)."""
    params = " ".join(f"{p:.10g}" for p in camera.params)
    return f"{name} {camera.model_name} {camera.width} {camera.height} {params}"


def check_output(flag: str, output: Path, scene: Path) -> None:
    """Refuse an output that is a file, holds the scene, or is a non-empty folder other than an
    export (the export replaces its folder as a whole)."""
    output = Path(output)
    output_dir(flag, output, [scene])
    if output.resolve() in (Path(scene).resolve(), *Path(scene).resolve().parents):
        raise UserError(f"{flag}: {output} holds the scene {scene}; writing it would replace it.")
    if output.is_dir() and any(output.iterdir()) and not (output / REFERENCE).is_dir():
        raise UserError(f"{flag}: {output} is a folder that is not an hloc export (no "
                        f"{REFERENCE}/); it would be replaced as a whole. Give a new folder.")


def main(
    scene: Path,
    output: Path,
    map_session: str = "map",
    query_sessions: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the hloc layout of `scene` (module docstring) into `output`; returns `output`.
    Each input is checked once, before anything is written: unknown sessions
    (UnknownNameError) and an output that must not be replaced (`check_output`) also where
    the export exists and is kept; sessions without ground truth or posed images."""
    output = Path(output)
    existing_dir("scene", scene)
    check_output("output", output, scene)
    capture = Capture(Path(scene))
    check_sessions(capture, [map_session], "map_session")
    if query_sessions is None:
        query_sessions = [s for s in capture.session_ids if s.startswith("query_val")]
    check_sessions(capture, query_sessions, "query_sessions")
    if (output / REFERENCE / "images.bin").exists() and (output / QUERY_GT).exists() \
            and not overwrite:
        logger.info("hloc export %s exists; nothing to do.", output)
        return output
    no_gt = [s for s in query_sessions if not capture.session(s).ground_truth_available()]
    if no_gt:
        raise UserError(f"Query session(s) {no_gt} of {scene} have no ground truth to export.")
    db = [r for r in capture.session(map_session).images() if r.cam_to_world is not None]
    if not db:
        raise UserError(f"The session {map_session} of {scene} has no image with a known pose.")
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


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.hloc_export`; bad input exits with one error line
    naming its flag. It parses; `main` checks every input once."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, required=True, help="LaMAR scene (holds sessions/)")
    parser.add_argument("--output", type=Path, required=True, help="hloc dataset folder")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--query_sessions", nargs="+", help="default: every query_val* session")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    with as_flags(args):
        return main(args.scene, args.output, args.map_session, args.query_sessions,
                    args.overwrite)


if __name__ == "__main__":
    cli()
