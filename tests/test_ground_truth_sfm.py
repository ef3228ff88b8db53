"""Labels from an hloc reference model (no Capture): same Sampson scores as from the Capture,
the neighbouring-frame exclusion, text models, the CLI."""

import numpy as np
import pycolmap
import pytest
import torch

from gcsa_hloc import global_features, ground_truth, hloc_export
from gcsa_hloc.capture import Capture

from helpers import shared_features  # noqa: E402


@pytest.fixture(scope="module")
def labelled(tiny_scene, tmp_path_factory):
    """Train labels of the tiny scene from its Capture and from its exported reference model,
    with the same features, VLAD descriptors and (mnn) matches."""
    out = tmp_path_factory.mktemp("labels-sfm")
    cap = Capture(tiny_scene)
    db = [r.name for r in cap.session("map").images()]
    feats = shared_features(tmp_path_factory, tiny_scene, db)
    glob = global_features.main("vlad", feats, image_list=db, global_path=out / "global.h5")
    export = hloc_export.main(tiny_scene, out / "hloc")
    from_capture = ground_truth.main(tiny_scene, glob, feats, out / "capture.npz", mode="train",
                                     num_candidates=16, matcher="mnn")
    matches = out / "capture-matches-mnn.h5"
    from_model = ground_truth.main_from_model(export / hloc_export.REFERENCE, glob, feats,
                                              out / "model.npz", num_candidates=16,
                                              matcher="mnn", matches=matches)
    return cap, export, glob, feats, matches, np.load(from_capture), np.load(from_model), out


def pair_scores(data) -> dict:
    return {(q, data["db_names"][j]): (s, lab) for q, row, srow, lrow in zip(
        data["query_names"], data["topk"], data["scores"], data["labels"])
        for j, s, lab in zip(row, srow, lrow)}


def test_labels_agree_with_the_capture_on_common_pairs(labelled):
    _, _, _, _, _, cap, model, _ = labelled
    assert set(model["db_names"]) == set(cap["db_names"])
    assert model["topk"].shape == (len(model["db_names"]), 16)
    a, b = pair_scores(cap), pair_scores(model)
    common = sorted(set(a) & set(b))
    assert len(common) >= 100, len(common)
    np.testing.assert_allclose([a[p][0] for p in common], [b[p][0] for p in common], rtol=1e-5,
                               atol=1e-3)
    assert [a[p][1] for p in common] == [b[p][1] for p in common]
    assert sum(a[p][1] for p in common) >= 20  # the agreement covers relevant pairs
    np.testing.assert_array_equal(model["labels"], model["scores"] >= ground_truth.MIN_SCORE)


def test_neighbouring_frames_are_excluded(labelled):
    """No candidate of the query's sequence within 10 frames; later frames of the same
    recording stay (unlike the Capture mode, which drops the whole subsession)."""
    _, _, _, _, _, cap, model, _ = labelled
    names = list(model["db_names"])
    seq, rank = ground_truth.frame_ranks(names)
    index = {n: i for i, n in enumerate(names)}
    qi = np.array([index[q] for q in model["query_names"]])
    same = seq[qi][:, None] == seq[model["topk"]]
    gap = np.abs(rank[qi][:, None] - rank[model["topk"]])
    assert not (same & (gap <= ground_truth.EXCLUDE_FRAMES)).any()
    assert (same & (gap > ground_truth.EXCLUDE_FRAMES)).any()
    assert not any(q == names[j]
                   for q, row in zip(model["query_names"], model["topk"]) for j in row)


def test_frame_ranks_and_mask():
    names = ["seq1/frame00012.png", "seq1/frame00013.png", "seq1/frame00040.png",
             "seq2/frame00013.png", "db/b.jpg", "db/a.jpg",
             "map/raw_data/hl_a/images/hetlf/100.jpg", "map/raw_data/hl_a/images/hetrf/100.jpg",
             "map/raw_data/hl_a/images/hetlf/250.jpg", "map/raw_data/ios_b/images/100.jpg"]
    seq, rank = ground_truth.frame_ranks(names)
    assert seq[0] == seq[1] == seq[2] != seq[3] and seq[6] == seq[7] == seq[8] != seq[9]
    assert rank[:3].tolist() == [0, 1, 2]  # dense: a gap in the numbering is one frame
    assert rank[6] == rank[7] == 0 and rank[8] == 1  # a rig's cameras share their frame
    assert sorted(rank[4:6].tolist()) == [0, 1] and rank[5] < rank[4]  # no digits: by name
    mask = ground_truth.neighbour_mask(names[:3], names, 1)(torch.arange(3),
                                                             torch.arange(len(names)))
    assert mask.tolist() == [[True, True, False] + [False] * 7,
                             [True, True, True] + [False] * 7,
                             [False, True, True] + [False] * 7]
    isolated = ground_truth.neighbour_mask(names[:3], names, 1, isolated={names[0]})(
        torch.arange(3), torch.arange(len(names)))
    assert isolated[0].tolist() == [True, True, True] + [False] * 7  # frame 40 of seq1 too
    assert isolated[1:].tolist() == mask[1:].tolist()


def test_isolated_queries_see_only_other_sequences(labelled):
    """The held-out queries of train_from_sfm: no candidate of their own recording (a real
    query comes from another one); the other queries' labels stay as they were."""
    _, export, glob, feats, _, _, model, out = labelled
    isolated = set(model["query_names"][:6].tolist())
    data = np.load(ground_truth.main_from_model(export / hloc_export.REFERENCE, glob, feats,
                                                out / "isolated.npz", num_candidates=16,
                                                matcher="mnn", isolated=isolated))
    names = list(data["db_names"])
    seq, _ = ground_truth.frame_ranks(names)
    qi = np.array([names.index(q) for q in data["query_names"]])
    same = seq[qi][:, None] == seq[data["topk"]]
    rows = np.isin(data["query_names"], list(isolated))
    assert rows.sum() == 6 and not same[rows].any()
    assert same[~rows].any()
    for key in ("topk", "labels"):
        np.testing.assert_array_equal(data[key][~rows], model[key][~rows])


def test_text_model_gives_the_same_labels(labelled):
    _, export, glob, feats, matches, _, model, out = labelled
    text = out / "model-text"
    text.mkdir()
    pycolmap.Reconstruction(export / hloc_export.REFERENCE).write_text(text)
    assert (text / "images.txt").exists() and not (text / "images.bin").exists()
    again = np.load(ground_truth.main_from_model(text, glob, feats, out / "text.npz",
                                                 num_candidates=16, matcher="mnn",
                                                 matches=matches))
    for key in ("topk", "labels", "query_names", "db_names"):
        np.testing.assert_array_equal(again[key], model[key])
    np.testing.assert_allclose(again["scores"], model["scores"], rtol=1e-5, atol=1e-3)


def test_default_matcher(monkeypatch, caplog):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert ground_truth.default_matcher() == "mnn"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert ground_truth.default_matcher() == "aliked+lightglue"


def test_cli(labelled, tmp_path, capsys):
    _, export, glob, feats, _, _, _, _ = labelled
    common = ["--global_descriptors", str(glob), "--features", str(feats),
              "--output", str(tmp_path / "x.npz")]
    with pytest.raises(SystemExit):  # --scene and --reference_sfm exclude each other
        ground_truth.parse_args(["--scene", "a", "--reference_sfm", "b", *common])
    assert "not allowed with" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ground_truth.parse_args(["--reference_sfm", "b", "--mode", "val", *common])
    with pytest.raises(SystemExit, match="^error: --reference_sfm: .*missing does not exist"):
        ground_truth.cli(["--reference_sfm", str(tmp_path / "missing"), *common])
    args = ground_truth.parse_args(["--reference_sfm", str(export), "--exclude_frames", "3",
                                    *common])
    assert args.exclude_frames == 3 and args.matcher is None and args.scene is None
    assert ground_truth.parse_args(["--reference_sfm", str(export), *common]).exclude_frames == \
        ground_truth.EXCLUDE_FRAMES
    with pytest.raises(SystemExit):  # a scene's labels have no use for it: refused, not ignored
        ground_truth.parse_args(["--scene", "a", "--exclude_frames", "-1", *common])
    assert "--exclude_frames is for --reference_sfm" in capsys.readouterr().err
