"""End to end: the hloc-style example pipeline on the tiny scene exported to hloc's layout."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from gcsa_hloc import features, hloc_export, pairs_from_gcsa
from gcsa_hloc.capture import Capture
from gcsa_hloc.environment import numeric_environment
from gcsa_hloc.evaluate import POSE_THRESHOLDS, match_names, pose_errors
from gcsa_hloc.io import pairs_to_retrieval, read_pairs, read_results
from gcsa_hloc.model import read_checkpoint
from pipelines import hloc_example

from helpers import shared_features  # noqa: E402


@pytest.fixture(scope="module")
def run(tiny_scene, tmp_path_factory):
    """The pipeline with both pair generations (mnn matching, small training conf); the local
    features come from the session's shared file (same conf), as an hloc rerun would find them."""
    root = tmp_path_factory.mktemp("hloc-example")
    dataset = hloc_export.main(tiny_scene, root / "dataset")
    cap = Capture(tiny_scene)
    names = [r.name for s in cap.session_ids for r in cap.session(s).images()]
    shared = shared_features(tmp_path_factory, tiny_scene, names)
    outputs = root / "outputs"
    outputs.mkdir()
    shutil.copy(shared, outputs / f"{features.confs[features.DEFAULT_CONF]['output']}.h5")
    report = hloc_example.cli(
        ["--dataset", str(dataset), "--outputs", str(outputs), "--reranker", "none", "gcsa",
         "--matcher", "mnn", "--train_conf", "small", "--num_loc", "1", "10"])
    return dataset, outputs, report


def overall(report: dict, reranker: str, k: int, threshold: str = "5deg_1m") -> float:
    """Recall over all query sessions together."""
    sessions = report[reranker][k].values()
    return sum(s[threshold] * s["num_queries"] for s in sessions) / sum(
        s["num_queries"] for s in sessions)


# Lowest top-1 (5 deg, 1 m) recall each pair generation must reach on the 15 tiny queries:
# both give 60.0 % (gcsa trained with the `small` conf, converged, training seed 0), and 40.0 %
# (6 of 15) leaves three queries for another machine's draw. Lists of the right images in a
# wrong order (the re-ranking reversed) fall below it.
TOP1_FLOOR = {"none": 40.0, "gcsa": 40.0}


def test_localizes(run):
    """Measured on the tiny scene (15 queries): top-10 (5 deg, 1 m) recall 60-73 % with either
    pair generation, top-1 see TOP1_FLOOR; top-10 (1 deg, 10 cm) 60-67 %. A broken map,
    matching or localization gives ~0."""
    dataset, outputs, report = run
    assert set(report) == {"none", "gcsa"}
    for reranker in ("none", "gcsa"):
        assert set(report[reranker]) == {1, 10}
        assert set(report[reranker][10]) == {"query_val_hololens", "query_val_phone"}
        assert overall(report, reranker, 10) >= 60.0, report[reranker]
        assert overall(report, reranker, 1) >= TOP1_FLOOR[reranker], report[reranker]
        assert overall(report, reranker, 10, "1deg_10cm") >= 40.0, report[reranker]
        # every estimate is one query's, however it is named (hloc's localize_sfm writes
        # camera/basename where hloc is installed, ours the full name)
        results = read_results(outputs / f"results-{reranker}10.txt")
        gt_names = list(read_results(dataset / hloc_export.QUERY_GT))
        assert len(match_names(results, gt_names, "results")) == len(results) > 0


def test_pairs_and_checkpoint(run, tmp_path):
    dataset, outputs, _ = run
    none = pairs_to_retrieval(read_pairs(outputs / "pairs-query-none10.txt"))
    gcsa = pairs_to_retrieval(read_pairs(outputs / "pairs-query-gcsa10.txt"))
    gt = read_results(dataset / hloc_export.QUERY_GT)
    assert set(none) == set(gcsa) == set(gt)
    assert all(len(v) == 10 for v in none.values())
    top1 = pairs_to_retrieval(read_pairs(outputs / "pairs-query-gcsa10-top1.txt"))
    assert top1 == {q: v[:1] for q, v in gcsa.items()}
    ckpt = list((outputs / "gcsa").glob("train/gcsa-*/gcsa.pt"))
    assert len(ckpt) == 1
    # GCSA reorders the retrieval's top K (the checkpoint's K): each list holds only images of
    # the plain retrieval's top max(K, 10), and some lists are reordered
    wide = max(read_checkpoint(ckpt[0])["K"], 10)
    retrieved = pairs_to_retrieval(read_pairs(pairs_from_gcsa.main(
        outputs / "global-feats-vlad.h5", tmp_path / "none-wide.txt", wide, query_prefix="query",
        db_model=dataset / "reference_model", reranker="none")))
    outside = {q: sorted(set(gcsa[q]) - set(retrieved[q])) for q in gcsa}
    assert not any(outside.values()), outside
    assert sum(gcsa[q] != none[q] for q in gcsa) > 0
    ckpt = read_checkpoint(ckpt[0])
    assert ckpt["affinity"] == ["positional-db"]  # no radio, no compass
    heldout = ckpt["heldout"]  # the gain on a place held out from training, with its interval
    assert heldout["split"] == "place" and heldout["queries"] > 0
    low, high = heldout["gain_ci95"]
    assert low <= heldout["gain"] <= high
    assert heldout["gain"] == pytest.approx(heldout["map10_gcsa"] - heldout["map10_none"])
    # Without radio GCSA does not help the export's queries (60.0 % top 1 with and without);
    # the held-out place, queried against the other recordings only, must not claim it does,
    # so that every re-ranking with this checkpoint warns (`report_heldout`).
    assert low <= 0.0, heldout


def test_results_json_is_what_seed_spread_reads(run, tmp_path):
    """results.json holds the recall table in the main job's layout and the held-out place's
    mAP@10; seed_spread over two runs gives their values and the held-out gain."""
    from pipelines import seed_spread

    dataset, outputs, report = run
    results = json.loads((outputs / "results.json").read_text())
    assert set(results["rerankers"]) == {"none", "gcsa"}
    assert results["environment"] == numeric_environment()  # this process's
    for reranker in ("none", "gcsa"):
        loc = results["rerankers"][reranker]["localization"]
        assert set(loc) == set(report[reranker][1])
        for session in loc:
            for k in (1, 10):
                assert loc[session][f"top{k}"] == {
                    th: report[reranker][k][session][th] for th in POSE_THRESHOLDS}
                for th, (low, high) in loc[session][f"top{k}_ci95"].items():
                    assert low <= loc[session][f"top{k}"][th] <= high
                    assert high - low > 0 or loc[session][f"top{k}"][th] in (0.0, 100.0)
    heldout = read_checkpoint(next((outputs / "gcsa").glob("train/gcsa-*/gcsa.pt")))["heldout"]
    assert results["rerankers"]["gcsa"]["retrieval"]["heldout"]["map@10"] == heldout["map10_gcsa"]
    shutil.copy(outputs / "results.json", tmp_path / "again.json")
    table = seed_spread.main([outputs / "results.json", tmp_path / "again.json"])
    top1 = next(cell for cell, key in seed_spread.CELLS.items() if key == ("top1", "5deg_1m"))
    phone = table["gcsa"]["query_val_phone"][top1]
    assert phone["mean"] == phone["min"] == report["gcsa"][1]["query_val_phone"]["5deg_1m"]
    gain = table["gcsa - none"]["heldout"]["mAP@10"]
    assert gain["mean"] == pytest.approx(heldout["gain"]) and gain["std"] == 0


def test_a_rig_frames_cameras_are_one_bootstrap_unit():
    rig = "query_val_hololens/raw_data/hl_0/images"
    names = [f"{rig}/hetlf/1.jpg", f"{rig}/hetrf/1.jpg", f"{rig}/hetlf/2.jpg",
             "query_val_phone/raw_data/ios_0/images/1.jpg", "query/day/nexus4/IMG_1.jpg"]
    units = hloc_example.frame_units(names)
    assert units[0] == units[1] and len(set(units)) == 4


def test_heldout_gain_is_logged_and_warned_about(caplog):
    from gcsa_hloc.rerank.learned import report_heldout

    entry = {"map10_none": 20.0, "map10_gcsa": 30.0, "queries": 12}
    with caplog.at_level("INFO", logger="gcsa_hloc"):
        report_heldout(Path("a.pt"), {**entry, "gain": 10.0, "gain_ci95": [2.0, 18.0]})
        report_heldout(Path("b.pt"), {**entry, "gain": 10.0, "gain_ci95": [-1.0, 18.0]})
        report_heldout(Path("c.pt"), {**entry, "gain": -3.0, "gain_ci95": [-9.0, -1.0]})
        report_heldout(Path("d.pt"), None)
    levels = [(r.levelname, r.getMessage().split(":")[0]) for r in caplog.records]
    assert levels == [("INFO", "Checkpoint a.pt"), ("WARNING", "Checkpoint b.pt"),
                      ("WARNING", "Checkpoint c.pt")]
    assert "+10.0 [-1.0, +18.0]" in caplog.records[1].getMessage()


def test_bad_dataset_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match="^error: .*hloc's layout"):
        hloc_example.cli(["--dataset", str(tmp_path), "--outputs", str(tmp_path / "o")])


def test_affinities_follow_the_side_information(tiny_scene, tmp_path):
    """positional-db from the model alone; radio only from a capture's radio; heading only
    where query images (outside the model) have one."""
    from gcsa_hloc import side_info
    from gcsa_hloc.ground_truth import posed_model_images
    from pipelines.train_from_sfm import choose_conf, supported_affinities

    model = hloc_export.main(tiny_scene, tmp_path / "dataset") / hloc_export.REFERENCE
    names, _, _ = posed_model_images(model)
    poses_only = side_info.main(None, tmp_path / "a.h5", db_model=model)
    assert supported_affinities(poses_only, names) == ["positional-db"]
    radio = side_info.main(tiny_scene, tmp_path / "b.h5")
    assert supported_affinities(radio, names) == ["positional-db", "radio"]
    compass = side_info.main(tiny_scene, tmp_path / "c.h5", query_poses="gt")
    assert supported_affinities(compass, names) == ["positional-db", "radio", "heading"]
    assert (choose_conf(48, False), choose_conf(360, False), choose_conf(48, True)) == (
        "tiny", "cpu", "lamar")


def readme_block(heading: str) -> str:
    """The first ```python block under a `## heading` of the README."""
    text = (Path(__file__).parents[1] / "README.md").read_text()
    section = text.split(f"## {heading}\n", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_readme_drop_in_runs_as_written(run, tmp_path, monkeypatch):
    """The README's hloc script, executed as it is printed, on the tiny export: the paths it
    names lead to this module's dataset and a copy of its outputs (features, descriptors)."""
    dataset, outputs, _ = run
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets/hloc-synth").symlink_to(dataset)
    copy = tmp_path / "outputs/hloc-synth"
    copy.mkdir(parents=True)
    for name in ("feats-aliked-n16-k512.h5", "global-feats-vlad.h5", "global-feats-vlad-vocab.npz"):
        shutil.copy(outputs / name, copy / name)
    monkeypatch.chdir(tmp_path)
    exec(compile(readme_block("Drop-in for an hloc script"), "README.md", "exec"), {})
    gt = read_results(dataset / hloc_export.QUERY_GT)
    # hloc's localize_sfm writes camera/basename, ours the full name: mapped one to one
    est = match_names(read_results(copy / "results-gcsa10.txt"), list(gt), "results")
    assert len(est) == len(gt)
    rot, trans = pose_errors(est, gt)
    assert np.mean((rot < 5) & (trans < 1)) >= 0.5, (rot, trans)  # 15 queries, top-10 pairs
    assert read_checkpoint(next(copy.glob("gcsa/train/gcsa-*/gcsa.pt")))["affinity"] == [
        "positional-db"]
