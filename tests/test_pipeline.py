"""End to end: pipelines.lamar_localize on the tiny synthetic scene, every re-ranker."""
import json
import logging
import shutil

import numpy as np
import pytest

from gcsa_hloc.io import pairs_to_retrieval, read_global_descriptors, read_pairs
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.rerank import RERANKERS
from pipelines import compare_rerankers, lamar_localize

ARGS = ["--train_conf", "tiny", "--num_label_candidates", "16",
        "--num_pairs_map", "5"]


@pytest.fixture(scope="module")
def run(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("outputs")
    results = lamar_localize.main(
        ["--scene_dir", str(tiny_scene), "--outputs", str(out), "--reranker", "all", "--oracle",
         *ARGS])
    return tiny_scene, out / tiny_scene.name, results


def test_json_schema(run):
    _, out, results = run
    on_disk = json.loads((out / "results.json").read_text())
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
        if name != "oracle":
            assert set(entry["retrieval"]) == {"map@10", "recall@10"}
            assert all(0 <= v <= 100 for v in entry["retrieval"].values())
    assert (out / "results.png").stat().st_size > 0
    # LaMAR submission poses, per query session
    assert list(out.glob("results-gcsa-*-top1-*_query_val_hololens.txt"))


def test_none_reproduces_hloc_retrieval(run):
    """`none` pairs = brute-force dot product, self/negative pairs dropped, descending."""
    _, out, _ = run
    pairs = [p for p in out.glob("pairs-query-none-*-top10.txt")]
    assert len(pairs) == 1
    retrieval = pairs_to_retrieval(read_pairs(pairs[0]))
    global_path = next(p for p in out.glob("global-*.h5"))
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
    """The tiny scene under another name, with the module run's outputs copied as its cache."""
    scene, out, _ = run
    copy = tmp_path / name
    shutil.copytree(scene, copy)
    shutil.copytree(out, tmp_path / "outputs" / name)
    return copy


def test_query_session_without_ground_truth_is_localized_not_evaluated(run, tmp_path, caplog):
    scene = scene_copy(run, tmp_path, "tiny-nogt")
    (scene / "sessions/query_val_phone/proc/alignment_trajectories.txt").unlink()
    pattern = "results-none-*-top1-*_query_val_phone.txt"
    cached = set((tmp_path / "outputs" / scene.name).glob(pattern))
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        results = lamar_localize.main(
            ["--scene_dir", str(scene), "--outputs", str(tmp_path / "outputs"), "--reranker", "none",
             "--queries", "query_val_phone", *ARGS])
    assert "query_val_phone has no ground truth" in caplog.text
    assert results["rerankers"]["none"]["localization"] == {}
    [poses] = set((tmp_path / "outputs" / scene.name).glob(pattern)) - cached
    lines = [line for line in poses.read_text().splitlines() if not line.startswith("#")]
    assert 0 < len(lines) <= 8  # localized phone queries (no fallback pose for failures)


def test_checkpoint_for_another_descriptor_exits_with_message(run, tmp_path):
    scene = scene_copy(run, tmp_path, "tiny-ckpt")
    ckpt = save_checkpoint(tmp_path / "gcsa16.pt", GCSA(16, 16, 8, 4, 4, 1, 2, 4 + 5), ["positional-db", "radio"])
    with pytest.raises(SystemExit, match="error: .*16-D"):
        lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(tmp_path / "outputs"),
                             "--reranker", "gcsa", "--checkpoint", str(ckpt), *ARGS])


def test_warm_rerun_recomputes_nothing(run, capsys):
    scene, out, results = run
    before = {p: p.stat().st_mtime_ns for p in out.iterdir() if p.suffix in (".h5", ".npz", ".pt")}
    again = lamar_localize.main(
        ["--scene_dir", str(scene), "--outputs", str(out.parent), "--reranker", "all", "--oracle",
         *ARGS])
    assert again == results
    after = {p: p.stat().st_mtime_ns for p in before}
    assert after == before


def test_comparison_trains_variants_and_tables_every_reranker(run):
    _, out, _ = run
    report = compare_rerankers.main(out, train_conf="tiny", variants=["csa", "gcsa +radio"])
    results = report["results"]
    assert {"none", "aqe", "alpha_qe", "superglobal", "radio_filter", "csa", "gcsa +radio",
            "gcsa +radio (stage 1 only)"} <= set(results)
    assert all(0 <= m["mAP@10"] <= 1 for m in results.values())
    assert report["num_queries"] == 15  # the query_val images of the tiny scene
    assert (out / "compare" / "tiny.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="holds 0 files"):
        compare_rerankers.cli(["--outputs", str(out / "compare")])


def test_bad_scene_dir_exits_with_message(tmp_path):
    with pytest.raises(SystemExit, match="not a LaMAR scene"):
        lamar_localize.main(["--scene_dir", str(tmp_path), "--outputs", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="unknown re-ranker"):
        lamar_localize.main(["--scene_dir", str(tmp_path), "--reranker", "magic"])
