"""End to end: pipelines.lamar_localize on the tiny synthetic scene, every re-ranker."""
import json
import logging
import os
import shutil
import stat
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from gcsa_hloc import synthetic
from gcsa_hloc.capture import Capture
from gcsa_hloc.evaluate import POSE_THRESHOLDS
from gcsa_hloc.io import find_pair, list_h5_names, pairs_to_retrieval, read_global_descriptors, read_pairs
from gcsa_hloc.labels import load_labels
from gcsa_hloc.report import localization_table
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.rerank import RERANKERS
from pipelines import compare_rerankers, lamar_localize

from helpers import PIPELINE_ARGS

ARGS = PIPELINE_ARGS


@pytest.fixture(scope="module")
def run(tiny_run):
    return tiny_run


def report_dir(out, scene):
    return out / "results" / scene.name


def test_step_times_are_written_beside_the_results(run):
    """results-timings.json holds the wall seconds of every step that ran, as printed, and
    the seconds of network arithmetic in the steps that ran ALIKED or LightGlue, within them."""
    scene, out, _ = run
    timings = json.loads((report_dir(out, scene) / "results-timings.json").read_text())
    seconds, network = timings["seconds"], timings["network_seconds"]
    for step in ("scene", "local features", "map matching", "labels (train)", "training (gcsa)",
                 "re-ranking (gcsa)", "query matching", "localization", "pictures"):
        assert seconds[step] > 0, step
    assert seconds["training (csa)"] > 0  # every re-ranker's own steps
    assert set(network) == {"local features", "map matching", "query matching"}
    for step, value in network.items():
        assert 0 < value <= seconds[step], step
    assert timings["environment"]["torch"] == torch.__version__
    assert timings["environment"]["torch_cpu_kernels"] == torch.backends.cpu.get_cpu_capability()


def test_json_schema(run):
    scene, out, results = run
    on_disk = json.loads((report_dir(out, scene) / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(results))
    assert isinstance(on_disk["scene"], str)
    assert set(on_disk["rerankers"]) == set(RERANKERS) | {"oracle"}
    for name, entry in on_disk["rerankers"].items():
        assert set(entry["localization"]) == {"phone", "hololens"}
        for loc in entry["localization"].values():
            assert isinstance(loc["num_queries"], int) and loc["num_queries"] > 0
            for top in ("top1", "top10"):
                assert set(loc[top]) == {"1deg_10cm", "5deg_1m"}
                assert all(0 <= v <= 100 for v in loc[top].values())
                assert loc[top]["1deg_10cm"] <= loc[top]["5deg_1m"]
                assert set(loc[f"{top}_ci95"]) == set(loc[top])
                for th, (low, high) in loc[f"{top}_ci95"].items():
                    assert 0 <= low <= loc[top][th] <= high <= 100, (name, top, th)
        if name != "oracle":  # per device and pooled
            retrieval = entry["retrieval"]
            assert set(retrieval) == {"phone", "hololens", "all"}
            for metrics in retrieval.values():
                assert set(metrics) == {"num_queries", "map@10", "recall@10", "map@10_ci95",
                                        "recall@10_ci95"}
                assert 0 <= metrics["map@10"] <= 100 and 0 <= metrics["recall@10"] <= 100
                for key in ("map@10", "recall@10"):
                    low, high = metrics[f"{key}_ci95"]
                    assert 0 <= low <= metrics[key] <= high <= 100, (name, key)
            assert retrieval["all"]["num_queries"] == (retrieval["phone"]["num_queries"]
                                                       + retrieval["hololens"]["num_queries"])
            assert min(r["map@10"] for r in retrieval.values()) <= retrieval["all"]["map@10"]
            assert retrieval["all"]["map@10"] <= max(r["map@10"] for r in retrieval.values())
        if name == "none":
            assert "minus_none" not in entry
            continue
        none = on_disk["rerankers"]["none"]
        for device, diff in entry["minus_none"].items():  # paired: this re-ranker - none
            for top in ("top1", "top10") if device != "all" else ():
                for th, cell in diff[top].items():
                    assert cell["value"] == pytest.approx(
                        entry["localization"][device][top][th]
                        - none["localization"][device][top][th])
                    assert cell["ci95"][0] <= cell["value"] <= cell["ci95"][1]
            for key in ("map@10", "recall@10") if name != "oracle" else ():
                assert diff[key]["value"] == pytest.approx(
                    entry["retrieval"][device][key] - none["retrieval"][device][key])
                assert diff[key]["ci95"][0] <= diff[key]["value"] <= diff[key]["ci95"][1]
        assert set(entry["minus_none"]) == ({"phone", "hololens"} if name == "oracle"
                                            else {"phone", "hololens", "all"})
    assert (report_dir(out, scene) / "results.png").stat().st_size > 0
    # every step in its own folder with its configuration; LaMAR submission poses per session
    for step in on_disk["steps"].values():
        assert json.loads((out / step / "configuration.json").read_text())["key"] in step
    poses = out / on_disk["rerankers"]["gcsa"]["poses"]["top1"]
    assert (poses / "poses_query_val_hololens.txt").exists()


def test_pose_recall_counted_as_lamar_counts_it(run):
    """HoloLens: one pose per queries.txt key and rig camera of rigs.txt (also cameras without
    an image); with --recall_per_image one per query image, from the same localization."""
    scene, out, results = run
    session = Capture(scene).session("query_val_hololens")
    cameras = sum(len(session.rigs[rig]) for _, rig in session.queries)
    images = len(session.query_images())
    assert images < cameras  # the tiny scene has partial rig frames
    per_image = lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(out),
                                     "--reranker", "none", "gcsa", "--recall_per_image",
                                     "--no_pictures", "--json", str(out / "per-image.json"),
                                     *ARGS])
    assert results["pose_counting"] == "lamar"
    assert per_image["pose_counting"] == "per query image"
    for name in ("none", "gcsa"):
        lamar = results["rerankers"][name]["localization"]
        mine = per_image["rerankers"][name]["localization"]
        assert lamar["hololens"]["num_queries"] == cameras
        assert mine["hololens"]["num_queries"] == images
        assert lamar["phone"] == mine["phone"]  # single cameras count the same either way
        low, high = mine["hololens"]["top1_ci95"]["5deg_1m"]
        assert low <= mine["hololens"]["top1"]["5deg_1m"] <= high
        assert per_image["rerankers"][name]["poses"] == results["rerankers"][name]["poses"]
    assert "LaMAR's counting" in localization_table(results, POSE_THRESHOLDS)


def test_same_command_same_numbers(run, tmp_path):
    """A second cold run of the same command into fresh outputs gives the same results and
    byte-identical step outputs: triangulation, label draws, training and RANSAC are all
    seeded by --seed."""
    scene, out, results = run
    fresh = tmp_path / "outputs"
    again = lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(fresh),
                                 "--reranker", "none", "gcsa", "--no_pictures", *ARGS])
    assert again["steps"] == results["steps"]
    for name in ("none", "gcsa"):
        assert again["rerankers"][name] == results["rerankers"][name], name
    folders = [*again["steps"].values(), *(again["rerankers"][n]["poses"][k]
                                           for n in ("none", "gcsa") for k in ("top1", "top10"))]
    compared = 0
    for folder in folders:
        for path in (fresh / folder).rglob("*"):
            if path.suffix in (".txt", ".bin", ".npz", ".pt") and path.is_file():
                assert path.read_bytes() == (out / path.relative_to(fresh)).read_bytes(), path
                compared += 1
    assert compared >= 10


def test_none_reproduces_hloc_retrieval(run):
    """`none` pairs = brute-force dot product, self/negative pairs dropped, descending."""
    _, out, results = run
    pairs = list(out.glob("pairs/query-none-*/pairs-top10.txt"))
    assert len(pairs) == 1
    retrieval = pairs_to_retrieval(read_pairs(pairs[0]))
    global_path = out / results["steps"]["global"] / "global-feats.h5"
    names, desc = read_global_descriptors(global_path)
    db = [i for i, n in enumerate(names) if n.startswith("map/")]
    for q, got in retrieval.items():
        sim = desc[db] @ desc[names.index(q)]
        order = [db[j] for j in np.argsort(-sim, kind="stable") if sim[j] >= 0][:10]
        assert got == [names[i] for i in order]


def test_oracle_retrieval_localizes_nearly_every_query(run):
    """Pairs from the true poses localize (nearly) every query: the localization part works."""
    _, _, results = run
    oracle = results["rerankers"]["oracle"]["localization"]
    none = results["rerankers"]["none"]["localization"]
    for device in oracle:
        assert oracle[device]["top10"]["5deg_1m"] >= 85.0, (device, oracle[device])
        assert oracle[device]["top1"]["5deg_1m"] >= none[device]["top1"]["5deg_1m"], device


def scene_copy(run, tmp_path, name):
    """The tiny scene under another name; its content is the same, so the module run's
    outputs (passed as --outputs) serve as its cache."""
    scene, _, _ = run
    copy = tmp_path / name
    shutil.copytree(scene, copy)
    return copy


def test_query_session_without_ground_truth_is_localized_not_evaluated(run, tmp_path, caplog):
    _, out, _ = run
    scene = scene_copy(run, tmp_path, "tiny-nogt")
    (scene / "sessions/query_val_phone/proc/alignment_trajectories.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        results = lamar_localize.main(
            ["--scene_dir", str(scene), "--outputs", str(out), "--reranker", "none",
             "--queries", "query_val_phone", *ARGS])
    assert "query_val_phone has no ground truth" in caplog.text
    assert results["rerankers"]["none"]["localization"] == {}
    poses = out / results["rerankers"]["none"]["poses"]["top1"] / "poses_query_val_phone.txt"
    lines = [line for line in poses.read_text().splitlines() if not line.startswith("#")]
    assert 0 < len(lines) <= 8  # localized phone queries (no fallback pose for failures)


def test_checkpoint_for_another_descriptor_exits_with_message(run, tmp_path):
    _, out, _ = run
    scene = scene_copy(run, tmp_path, "tiny-ckpt")
    ckpt = save_checkpoint(tmp_path / "gcsa16.pt", GCSA(16, 16, 8, 4, 4, 1, 2, 4 + 5), ["positional-db", "radio"])
    with pytest.raises(SystemExit, match="error: .*16-D"):
        lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(out),
                             "--reranker", "gcsa", "--checkpoint", str(ckpt), *ARGS])


def test_warm_rerun_recomputes_nothing(run):
    """Nothing in any step folder is rewritten: h5 files, labels, checkpoints in sub-folders,
    pairs and results files."""
    scene, out, results = run
    files = [p for p in out.rglob("*") if p.suffix in (".h5", ".npz", ".pt", ".txt", ".bin")
             and "results" not in p.relative_to(out).parts[:1]]
    assert any(p.suffix == ".pt" and p.parent.name == "stage2" for p in files)
    assert any(p.name == "pairs-top10.txt" for p in files)
    before = {p: p.stat().st_mtime_ns for p in files}
    again = lamar_localize.main(
        ["--scene_dir", str(scene), "--outputs", str(out), "--reranker", "all", "--oracle",
         *ARGS])
    assert again == results
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_comparison_trains_variants_and_tables_every_reranker(run):
    scene, out, _ = run
    results_json = report_dir(out, scene) / "results.json"
    report = compare_rerankers.main(results_json, train_conf="tiny", variants=["csa", "gcsa +radio"])
    results = report["results"]
    assert {"none", "aqe", "alpha_qe", "superglobal", "radio_filter", "csa", "gcsa +radio",
            "gcsa +radio (stage 1 only)"} <= set(results)
    assert all(0 <= m["mAP@10"] <= 1 for m in results.values())
    assert all(m[f"{k}_ci95"][0] <= m[k] <= m[f"{k}_ci95"][1] for m in results.values()
               for k in ("mAP@10", "Recall@10"))
    assert report["num_queries"] == 15  # the query_val images of the tiny scene
    assert (results_json.parent / "compare" / "tiny.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="not the results.json"):
        compare_rerankers.cli(["--results", str(results_json.parent / "compare" / "tiny.png")])


def test_bad_scene_dir_exits_with_message(tmp_path):
    (tmp_path / "scene").mkdir()
    with pytest.raises(SystemExit, match="not a LaMAR scene"):
        lamar_localize.main(["--scene_dir", str(tmp_path / "scene"), "--outputs",
                             str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="unknown re-ranker"):
        lamar_localize.main(["--scene_dir", str(tmp_path / "scene"), "--reranker", "magic"])


# ---- the step layer: cache by data identity, safe concurrent appends ----

FAST = ["--matcher", "mnn", "--num_loc", "1", *ARGS]


def test_scene_edited_in_place_recomputes_side_info_and_results(run, tmp_path):
    _, out, _ = run
    scene = scene_copy(run, tmp_path, "tiny-edit")
    cmd = ["--scene_dir", str(scene), "--outputs", str(out), "--reranker", "radio_filter",
           "--num_loc", "1", *ARGS]
    before = lamar_localize.main(cmd)
    for sid in ("query_val_phone", "query_val_hololens"):  # the queries lose their radio
        for name in ("wifi.txt", "bt.txt"):
            (scene / "sessions" / sid / name).unlink(missing_ok=True)
    after = lamar_localize.main(cmd)
    assert after["steps"]["side_info"] != before["steps"]["side_info"]
    assert after["steps"]["features"] == before["steps"]["features"]  # the images did not change
    assert after["rerankers"]["radio_filter"]["retrieval"] != before["rerankers"]["radio_filter"]["retrieval"]


def test_a_moved_map_pose_keeps_the_descriptors(run, tmp_path):
    """The global descriptors read the map's images, not their poses: moving one map camera
    by 1 cm recomputes the side information and the map, not the VLAD step."""
    _, out, first = run
    scene = scene_copy(run, tmp_path, "tiny-moved")
    path = scene / "sessions" / "map" / "trajectories.txt"
    lines = path.read_text().splitlines()
    fields = lines[-1].split(",")
    fields[-1] = f" {float(fields[-1]) + 0.01:.9f}"
    path.write_text("\n".join([*lines[:-1], ",".join(fields)]) + "\n")
    moved = lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(out), "--reranker",
                                 "none", "--no_pictures", *FAST])
    assert moved["steps"]["global"] == first["steps"]["global"]
    assert moved["steps"]["features"] == first["steps"]["features"]
    assert moved["steps"]["side_info"] != first["steps"]["side_info"]
    assert moved["steps"]["sfm"] != first["steps"]["sfm"]


def test_another_scene_in_a_folder_of_the_same_name_shares_nothing(run, tmp_path):
    scene, out, first = run
    other = synthetic.generate(tmp_path / "elsewhere" / scene.name, preset="tiny", seed=1)
    cmd = ["--scene_dir", str(other), "--reranker", "none", "gcsa", *FAST]
    shared = lamar_localize.main([*cmd, "--outputs", str(out)])
    fresh = lamar_localize.main([*cmd, "--outputs", str(tmp_path / "fresh")])
    assert shared == fresh
    assert not set(shared["steps"].values()) & set(first["steps"].values())


def test_a_renamed_copy_of_the_scene_reuses_the_outputs(run, tmp_path):
    """A copy of the scene under another folder name, run into the outputs of the original:
    every step is found by content, and no file of a step is named after the scene folder."""
    scene, out, first = run
    copy = tmp_path / "RENAMED"
    shutil.copytree(scene, copy)
    again = lamar_localize.main(["--scene_dir", str(copy), "--outputs", str(out), "--reranker",
                                 "none", "--no_pictures", *ARGS])
    assert again["rerankers"]["none"]["localization"] == first["rerankers"]["none"]["localization"]
    assert not [p for p in out.rglob(f"*{scene.name}*") if "results" not in p.parts]


def test_one_query_session_after_a_full_run_gets_its_own_labels(run):
    scene, out, full = run
    res = lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(out), "--reranker",
                               "none", "--oracle", "--queries", "query_val_phone", *ARGS])
    labels = load_labels(out / res["steps"]["labels_val"] / "labels.npz")
    assert len(labels["query_names"]) == 8
    assert all(q.startswith("query_val_phone/") for q in labels["query_names"])
    oracle = res["rerankers"]["oracle"]["localization"]
    assert set(oracle) == {"phone"} and oracle["phone"] == full["rerankers"]["oracle"]["localization"]["phone"]


def test_concurrent_runs_into_one_outputs_lose_no_item(tiny_scene, tmp_path):
    out = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, "-m", "pipelines.lamar_localize", "--scene_dir",
                               str(tiny_scene), "--outputs", str(out), "--reranker", name, *FAST],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in ("none", "radio_filter")]
    for proc in procs:
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err[-3000:]
    matched = [*out.glob("pairs/map-*/pairs.txt"), *out.glob("pairs/query-*/pairs-top1.txt")]
    pairs = [p for f in matched for p in read_pairs(f)]  # what each run matched (--num_loc 1)
    assert len(list(out.glob("pairs/query-*"))) == 2 and len(matched) == 3
    [matches] = out.glob("matches/mnn-*/matches.h5")
    with h5py.File(matches, "r") as fd:
        for a, b in pairs:
            find_pair(fd, a, b)  # KeyError if a run's pair was lost
    assert len(list_h5_names(next(out.glob("features/*/features.h5")))) == 63  # every image once


def test_outputs_are_as_readable_as_the_umask_allows(run):
    _, out, _ = run
    mask = os.umask(0)
    os.umask(mask)
    for path in out.rglob("*"):
        want = (0o777 if path.is_dir() else 0o666) & ~mask & 0o444
        assert stat.S_IMODE(path.stat().st_mode) & want == want, path
