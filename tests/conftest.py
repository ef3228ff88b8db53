"""Shared fixtures: one tiny synthetic LaMAR scene, and one full pipeline run on it, per test
session."""
import importlib
from pathlib import Path
from types import SimpleNamespace

import pytest

importlib.import_module("gcsa_hloc")  # before the tests load torch: its allocator's huge pages

from helpers import PIPELINE_ARGS


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """Root of a generated tiny synthetic scene (contains `sessions/`)."""
    from gcsa_hloc import synthetic

    root = tmp_path_factory.mktemp("scene") / "SYNTH"
    synthetic.generate(root, preset="tiny", seed=0)
    return root


@pytest.fixture(scope="session")
def tiny_run(tiny_scene, tmp_path_factory) -> tuple[Path, Path, dict]:
    """(scene, outputs, results) of the main job with every re-ranker and the oracle."""
    from pipelines import lamar_localize

    out = tmp_path_factory.mktemp("outputs")
    results = lamar_localize.main(
        ["--scene_dir", str(tiny_scene), "--outputs", str(out), "--reranker", "all", "--oracle",
         *PIPELINE_ARGS])
    return tiny_scene, out, results


@pytest.fixture(scope="session")
def good(tiny_run) -> SimpleNamespace:
    """Paths of good inputs of every kind, taken from the tiny run (read them, never write
    them): the scene, its sessions, hloc files, labels, checkpoints and the results JSON."""
    scene, out, results = tiny_run
    step = {k: out / v for k, v in results["steps"].items()}
    pairs = {p.name.split("-")[1]: p for p in (out / "pairs").glob("query-*")}
    return SimpleNamespace(
        scene=scene, sessions=scene / "sessions", outputs=out, results=results,
        results_json=out / "results" / scene.name / "results.json",
        map_session="map",
        query_sessions=sorted(p.name for p in (scene / "sessions").glob("query_val_*")),
        features=step["features"] / "features.h5", global_feats=step["global"] / "global-feats.h5",
        side_info=step["side_info"] / "side_info.h5", matches=step["matches"] / "matches.h5",
        model=step["sfm"] / "model", map_pairs=next((out / "pairs").glob("map-*")) / "pairs.txt",
        labels_val=step["labels_val"] / "labels.npz",
        labels_train=step["labels_train"] / "labels.npz",
        checkpoint=next((out / "train").glob("gcsa-*")) / "gcsa.pt",
        csa_checkpoint=next((out / "train").glob("csa-*")) / "csa.pt",
        query_pairs=pairs["none"] / "pairs.txt", gcsa_pairs=pairs["gcsa"] / "pairs.txt",
        localization=next((out / "localization").glob("query-none-top1-*")) / "results.txt",
    )
