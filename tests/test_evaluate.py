"""Retrieval and pose metrics against hand-computed values; label files and the table CLI."""
import json

import numpy as np
import pytest
import torch

from gcsa_hloc import evaluate
from gcsa_hloc.evaluate import (METRIC_NAMES, compare, expand_rigs, expanded_frames, frame_units,
                                lamar_pose_errors, pose_errors, pose_recall, pose_successes,
                                retrieval_metrics, retrieval_per_query,
                                retrieval_with_intervals)
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import write_global_descriptors
from gcsa_hloc.labels import Split, Table, load_labels, load_table
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.report import plot_retrieval, retrieval_table


def test_retrieval_metrics_hand_computed():
    labels = np.array([
        [1, 0, 1, 0, 0, 0, 0],  # 3 relevant in the database, 2 in the list
        [0, 0, 0, 0, 0, 0, 1],  # 1 relevant, at rank 7
        [0, 0, 0, 0, 0, 0, 0],  # none relevant: excluded
    ], bool)
    m = retrieval_metrics(labels, np.array([3, 1, 0]))
    assert m["num_queries"] == 2
    ap5_q0 = (1 / 1 + 2 / 3) / 3
    assert m["mAP@1"] == pytest.approx(0.5)
    assert m["mAP@5"] == pytest.approx(ap5_q0 / 2)
    assert m["mAP@10"] == pytest.approx((ap5_q0 + 1 / 7) / 2)
    assert m["mAP@20"] == pytest.approx((ap5_q0 + 1 / 7) / 2)
    assert m["Recall@5"] == pytest.approx(0.5)
    assert m["Recall@10"] == pytest.approx(1.0) and m["Recall@20"] == pytest.approx(1.0)


def test_per_query_values_are_what_the_metrics_average():
    labels = np.array([[1, 0, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1]], bool)
    keep, values = retrieval_per_query(labels, np.array([3, 0, 1]))
    np.testing.assert_array_equal(keep, [True, False, True])
    np.testing.assert_allclose(values["mAP@10"], [(1 + 2 / 3) / 3, 1 / 7])
    np.testing.assert_array_equal(values["Recall@5"], [1.0, 0.0])
    metrics = retrieval_metrics(labels, np.array([3, 0, 1]))
    assert metrics == pytest.approx({"num_queries": 2, **{m: v.mean() for m, v in values.items()}})
    intervals = retrieval_with_intervals(labels, np.array([3, 0, 1]), np.arange(3))
    assert set(intervals) == {*metrics, *(f"{m}_ci95" for m in METRIC_NAMES)}
    for m in METRIC_NAMES:
        low, high = intervals[f"{m}_ci95"]
        assert low <= intervals[m] <= high and intervals[m] == pytest.approx(metrics[m])
    assert intervals["Recall@5_ci95"] == [0.0, 1.0]  # two queries: one hit, one miss


def test_frame_units_of_lamar_names():
    """Cameras of one HoloLens frame share a unit, phone images and other names are their own."""
    names = ["query_val_hololens/raw_data/hl_1/images/hetlf/100.jpg",
             "query_val_hololens/raw_data/hl_1/images/hetrf/100.jpg",
             "query_val_hololens/raw_data/hl_1/images/hetlf/200.jpg",
             "query_val_hololens/raw_data/hl_2/images/hetlf/100.jpg",
             "query_val_phone/raw_data/ios_1/images/100.jpg", "q/raw_data/0.jpg",
             "query_val_phone/raw_data/ios_1/images/left.jpg"]
    units = frame_units(names)
    assert units[0] == units[1] == "query_val_hololens/hl_1/100"
    assert len(set(units)) == len(names) - 1
    assert units[4] == "query_val_phone/ios_1/100" and units[5:].tolist() == names[5:]


def test_ap_normalised_by_min_k_num_rel():
    labels = np.ones((1, 20), bool)
    m = retrieval_metrics(labels, np.array([50]))
    assert all(m[f"mAP@{k}"] == pytest.approx(1.0) for k in (1, 5, 10, 20))
    with pytest.raises(ValueError, match="num_pos"):
        retrieval_metrics(labels, np.array([3]))  # fewer relevant than in the list


def _pose(deg, t):
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_pose_errors_and_recall():
    base = _pose(30, [1.0, 2.0, 3.0])
    gt = {n: base for n in "abcd"}
    est = {
        "a": base @ _pose(0.5, [0.05, 0, 0]),   # passes both thresholds
        "b": base @ _pose(3.0, [0.0, 0.05, 0]),  # rotation too large for (1 deg, 0.1 m)
        "c": base @ _pose(0.2, [0.0, 0.0, 0.5]),  # translation too large for (1 deg, 0.1 m)
    }  # "d" missing: a failure
    rot, trans = pose_errors(est, gt)
    np.testing.assert_allclose(rot[:3], [0.5, 3.0, 0.2], atol=1e-6)
    np.testing.assert_allclose(trans[:3], [0.05, 0.05, 0.5], atol=1e-9)
    assert np.isinf(rot[3]) and np.isinf(trans[3])
    rec = pose_recall(rot, trans)
    assert rec == {"1deg_10cm": 0.25, "5deg_1m": 0.75}
    ok = pose_successes(rot, trans)
    np.testing.assert_array_equal(ok["1deg_10cm"], [True, False, False, False])
    np.testing.assert_array_equal(ok["5deg_1m"], [True, True, True, False])


def _write_gt(path, topk, labels, q_names, db_names):
    np.savez(path, topk=topk, labels=labels, num_pos=labels.sum(1), query_names=q_names,
             db_names=db_names, scores=np.zeros(topk.shape, np.float32))


def shifted(T, dx):
    out = np.array(T, float)
    out[0, 3] += dx
    return out


def test_lamar_counting_expands_rigs_to_every_camera():
    """LaMAR counts a rig frame once per camera of rigs.txt, whichever images exist; per image
    the same estimates weigh frames by their images. Rig: 2 cameras 10 cm apart; frame 1 has
    both images and is 2 m off, frame 2 has one image and is right, frame 3 is not localized."""
    left, right = np.eye(4), np.eye(4)
    left[0, 3], right[0, 3] = -0.05, 0.05
    rigs = {"rig": {"cam_l": left, "cam_r": right}}
    gt = {(1, "rig"): np.eye(4), (2, "rig"): shifted(np.eye(4), 3.0),
          (3, "rig"): shifted(np.eye(4), 6.0), (4, "phone"): np.eye(4)}
    est = {(1, "rig"): shifted(gt[(1, "rig")], 2.0), (2, "rig"): gt[(2, "rig")],
           (4, "phone"): shifted(np.eye(4), 0.05)}
    expanded = expand_rigs(gt, rigs)
    assert set(expanded) == {(1, "cam_l"), (1, "cam_r"), (2, "cam_l"), (2, "cam_r"),
                             (3, "cam_l"), (3, "cam_r"), (4, "phone")}
    np.testing.assert_allclose(expanded[(2, "cam_r")][:3, 3], [3.05, 0, 0])
    rot, trans = lamar_pose_errors(est, gt, rigs)
    assert len(rot) == 7 and np.isinf(trans).sum() == 2
    frames = expanded_frames(gt, rigs)  # the rig frame of each error, in their order
    assert frames == [(1, "rig")] * 2 + [(2, "rig")] * 2 + [(3, "rig")] * 2 + [(4, "phone")]
    assert [ts for ts, _ in expanded] == [ts for ts, _ in frames]
    np.testing.assert_array_equal(np.isinf(trans), [False, False, False, False, True, True, False])
    assert pose_recall(rot, trans)["5deg_1m"] == pytest.approx(3 / 7)  # frame 2 x 2, phone
    # per image present (frame 1: both cameras, frame 2: cam_l only, frame 3: cam_r only)
    images = {k: v for k, v in expanded.items() if k not in {(2, "cam_r"), (3, "cam_l")}}
    per_image = pose_recall(*pose_errors(expand_rigs(est, rigs), images))["5deg_1m"]
    assert per_image == pytest.approx(2 / 5)


def test_labels_checked_against_descriptors(tmp_path):
    db = np.array([f"map/raw_data/{i}.jpg" for i in range(6)])
    q = np.array(["q/raw_data/0.jpg", "q/raw_data/1.jpg"])
    topk = np.array([[0, 1, 2], [3, 4, 5]])
    labels = np.array([[1, 0, 0], [0, 1, 0]], bool)
    _write_gt(tmp_path / "gt.npz", topk, labels, q, db)
    desc = np.eye(8, dtype=np.float32)
    write_global_descriptors(tmp_path / "desc.h5", [*db, *q], desc)
    table, (split,) = load_table([tmp_path / "gt.npz"], [tmp_path / "desc.h5"])
    assert [table.names[i] for i in split.candidates[1].tolist()] == db[3:].tolist()
    assert table.names[int(split.query[0])] == q[0]
    write_global_descriptors(tmp_path / "short.h5", db[:5], desc[:5])
    with pytest.raises(ValueError, match="gt.npz"):
        load_table([tmp_path / "gt.npz"], [tmp_path / "short.h5"])
    _write_gt(tmp_path / "bad.npz", topk + 1, labels, q, db)
    with pytest.raises(FormatError, match="outside"):
        load_labels(tmp_path / "bad.npz")


def test_compare_table_and_plot(tmp_path):
    # 2 queries, 4 candidates; relevant ones at initial ranks 3 and 2
    split = Split("toy", torch.tensor([4, 5]), torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]),
                  torch.tensor([[0, 0, 1, 0], [0, 1, 0, 0]], dtype=torch.bool),
                  torch.tensor([1, 1]))
    table = Table([str(i) for i in range(6)], torch.eye(6))

    def identity(q, c, side, index):
        return torch.arange(c.shape[1]).expand(len(q), -1)

    def third_first(q, c, side, index):
        return torch.tensor([2, 0, 1, 3]).expand(len(q), -1)

    results = compare(table, split, {"none": identity, "third first": third_first}, batch_size=1)
    assert results["none"]["mAP@1"] == 0  # relevant at ranks 3 and 2
    assert results["none"]["mAP@5"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    assert results["third first"]["mAP@1"] == 0.5  # relevant at ranks 1 and 3
    assert results["third first"]["mAP@5"] == pytest.approx((1 + 1 / 3) / 2)
    for metrics in results.values():  # 2 images of one frame of a rig: one unit
        assert all(metrics[f"{m}_ci95"][0] <= metrics[m] <= metrics[f"{m}_ci95"][1]
                   for m in METRIC_NAMES)
    assert results["third first"]["mAP@1_ci95"] == [0.0, 1.0]  # 2 units: a hit, a miss
    text = retrieval_table(results, METRIC_NAMES)
    assert text.splitlines()[0].startswith("Method") and "third first" in text
    assert "50.0 ±50.0" in text  # mAP@1 of third first
    assert len({len(line) for line in text.splitlines()}) == 1  # aligned
    rig = Table(["q/raw_data/h/images/l/5.jpg", "q/raw_data/h/images/r/5.jpg",
                 *(str(i) for i in range(4))], torch.eye(6))
    frame = Split("rig", torch.tensor([0, 1]), split.candidates + 2, split.labels,
                  split.num_pos)
    together = compare(rig, frame, {"third first": third_first}, batch_size=2)["third first"]
    assert together["mAP@1_ci95"] == [0.5, 0.5]  # one frame: every resample is that frame
    plot_retrieval(tmp_path / "chart.png", results, METRIC_NAMES, "toy")
    assert (tmp_path / "chart.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_compares_registered_rerankers(tmp_path, capsys):
    rng = np.random.default_rng(0)
    db = np.array([f"map/raw_data/{i}.jpg" for i in range(30)])
    q = np.array([f"query_val_phone/raw_data/{i}.jpg" for i in range(6)])
    desc = rng.normal(size=(36, 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    write_global_descriptors(tmp_path / "desc.h5", [*db, *q], desc)
    sim = desc[30:] @ desc[:30].T
    topk = np.argsort(-sim, 1)[:, :20]
    labels = rng.random(topk.shape) < 0.3
    _write_gt(tmp_path / "gt.npz", topk, labels, q, db)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "gcsa.pt", GCSA(8, 4, 16, 10, 10, 1, 2, 0), [],
                    descriptor_conf={"dim": 8}, reranker="gcsa")
    report = evaluate.main([tmp_path / "gt.npz"], [tmp_path / "desc.h5"], tmp_path / "res.json",
                           rerankers=["none", "aqe"],
                           checkpoints={"GCSA (visual)": tmp_path / "gcsa.pt"}, device="cpu")
    assert list(report["results"]) == ["none", "aqe", "GCSA (visual)"]
    expected = retrieval_metrics(labels, labels.sum(1))
    for key in ("mAP@1", "mAP@10", "Recall@5"):
        assert report["results"]["none"][key] == pytest.approx(expected[key])
    on_disk = json.loads((tmp_path / "res.json").read_text())
    assert on_disk["num_queries"] == 6
    for metrics in on_disk["results"].values():
        assert all(metrics[f"{m}_ci95"][0] <= metrics[m] <= metrics[f"{m}_ci95"][1]
                   for m in METRIC_NAMES)
    assert (tmp_path / "res.png").exists()
    assert "GCSA (visual)" in capsys.readouterr().out
    save_checkpoint(tmp_path / "big.pt", GCSA(8, 4, 16, 25, 25, 1, 2, 0), [], reranker="gcsa")
    with pytest.raises(ValueError, match="candidates"):
        evaluate.main([tmp_path / "gt.npz"], [tmp_path / "desc.h5"], tmp_path / "r2.json",
                      rerankers=[], checkpoints={"big": tmp_path / "big.pt"}, device="cpu")


def test_ranked_relevance_is_as_wide_as_the_database_at_most():
    """A count far beyond the database (`--num_candidates 10**20` used to allocate (Q, 10**20))
    gives the same relevance as the database size."""
    from gcsa_hloc.evaluate import ranked_relevance

    labels = {"query_names": np.array(["q0", "q1"]), "db_names": np.array(["a", "b", "c"]),
              "topk": np.array([[0, 1], [2, 1]]), "labels": np.array([[False, True], [True, False]]),
              "num_pos": np.array([1, 1])}
    retrieval = {"q0": ["b", "a", "c"], "q1": ["c"]}
    rel, num_pos = ranked_relevance(retrieval, labels, 10**20)
    assert rel.tolist() == [[True, False, False], [True, False, False]]
    assert rel.tolist() == ranked_relevance(retrieval, labels, 3)[0].tolist()
