"""hloc's step modules, as they are where hloc is installed and ours under their names otherwise.

An hloc script imports `extract_features, match_features, triangulation, localize_sfm,
pairs_from_retrieval` from here instead of from `hloc` and runs unchanged with or without hloc:
each name has hloc's `main(...)` (same positional arguments) and, for the first two, `confs`.
`HLOC` says which ones run. hloc's own triangulation is called with
`estimate_two_view_geometries=True`: on pycolmap 4.x its default verification leaves the
two-view geometries UNDEFINED and triangulates 0 points. hloc's own localize_sfm is called with
`prepend_camera_name=True`: by default it writes basenames, which the cameras of a rig share
(HoloLens hetlf/326479217.jpg and hetrf/326479217.jpg), so the results could not tell them
apart; camera/basename can (`gcsa_hloc.evaluate.match_names` maps them to full names).
"""
from __future__ import annotations

from functools import partial
from types import SimpleNamespace

from . import features, localize, matching, pairs_from_gcsa
from .triangulation import triangulate

try:
    from hloc import (extract_features, localize_sfm as _hloc_localize_sfm, match_features,
                      pairs_from_retrieval, triangulation as _hloc_triangulation)

    HLOC = True
    triangulation = SimpleNamespace(
        main=partial(_hloc_triangulation.main, estimate_two_view_geometries=True))
    localize_sfm = SimpleNamespace(
        main=partial(_hloc_localize_sfm.main, prepend_camera_name=True))
except ImportError:
    HLOC = False
    extract_features = SimpleNamespace(main=features.main, confs=features.confs)
    match_features = SimpleNamespace(main=matching.main, confs=matching.confs)
    triangulation = SimpleNamespace(main=triangulate)  # verifies with the known poses
    localize_sfm = SimpleNamespace(main=localize.main)
    pairs_from_retrieval = SimpleNamespace(main=partial(pairs_from_gcsa.main, reranker="none"))

__all__ = ["HLOC", "extract_features", "localize_sfm", "match_features", "pairs_from_retrieval",
           "triangulation"]
