"""Pictures: the examples and queries they show are the ones the labels and errors say; every
PNG the main job and the CLI write is a valid PNG that shows them (read back from its pixels)."""
import struct

import matplotlib.image
import numpy as np
import pytest

from gcsa_hloc import visualization as viz
from gcsa_hloc.io import pairs_to_retrieval, read_pairs
from gcsa_hloc.labels import load_labels
from gcsa_hloc.synthetic.params import PRESETS
from pipelines import lamar_localize
from pipelines.lamar_localize import device_of

ARGS = ["--reranker", "none", "gcsa", "--matcher", "mnn", "--train_conf", "tiny",
        "--num_label_candidates", "16", "--num_pairs_map", "5", "--num_loc", "1"]


def png_size(path):
    """(width, height) from the IHDR chunk of a PNG file; fails if it is not a PNG."""
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def bands(rows: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    edges = np.diff(np.r_[0, rows.astype(int), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def colour_mask(pixels: np.ndarray, colour: str) -> np.ndarray:
    """Pixels within a few levels of an opaque '#rrggbb' colour."""
    rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    return np.abs(pixels[..., :3] * 255 - rgb).max(-1) <= 12


def example_frames(png) -> list[list[bool]]:
    """The candidate frames of an examples figure, row by row: True for a relevant (green)
    frame, False for a red one; a row's frames are found along its top edge."""
    pixels = matplotlib.image.imread(png)
    green, red = colour_mask(pixels, viz.RELEVANT), colour_mask(pixels, viz.IRRELEVANT)
    edges = bands((green | red).sum(1) > 100)  # frame tops and bottoms span the row
    rows = []
    for top, _ in edges[::2]:
        line = green[top] | red[top]
        rows.append([bool(green[top, a:b].any()) for a, b in bands(line)])
    return rows


def panel_frames(png, axis: int = 1) -> int:
    """Panels of a figure stacked vertically (axis 1) or side by side (axis 0): the dark lines
    of their frames, two per panel, found as rows (columns) mostly dark."""
    pixels = matplotlib.image.imread(png)
    lines = bands((pixels[..., :3].mean(-1) < 0.3).mean(axis) > 0.6)
    assert len(lines) % 2 == 0, lines
    return len(lines) // 2


def hand_labels():
    """5 queries, 6 db images; q0..q4 with their labelled candidates."""
    db = np.array([f"db{i}" for i in range(6)])
    topk = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5], [4, 5, 0]])
    labels = np.array([[1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [0, 0, 0]], bool)
    return {"query_names": np.array([f"q{i}" for i in range(5)]), "db_names": db, "topk": topk,
            "labels": labels, "num_pos": labels.sum(1)}


# A ranks: q0 db0 (rel) | q1 db1 (not) | q2 db2 (rel) | q3 db3 (not) | q4 db4 (no positives)
RANKED_A = {"q0": ["db0", "db1"], "q1": ["db1", "db2"], "q2": ["db2", "db3"],
            "q3": ["db3", "db4", "db5"], "q4": ["db4"]}
# B ranks: q0 db1 first (breaks), q1 db2 first (fixes, AP 1), q2 db4 (breaks, rel at 2 and 3),
# q3 db5 (fixes)
RANKED_B = {"q0": ["db1", "db0"], "q1": ["db2", "db1"], "q2": ["db4", "db2", "db3"],
            "q3": ["db5", "db3"], "q4": ["db5"]}


def test_select_examples_follows_the_labels():
    labels = hand_labels()
    fixed, broken = viz.select_examples(labels, RANKED_A, RANKED_B, k=5)
    # gains in AP@5: q1 0.5 -> 1 (+0.5); q3 1/3 -> 1 (+0.67); q0 1 -> 0.5 (-0.5);
    # q2 1 -> (1/2 + 2/3) / 2 = 0.583 (-0.417)
    assert fixed == ["q3", "q1"]
    assert broken == ["q0", "q2"]
    assert viz.select_examples(labels, RANKED_A, RANKED_B, k=5, n=1) == (["q3"], ["q0"])
    assert viz.select_examples(labels, RANKED_B, RANKED_A) == (broken, fixed)
    assert viz.select_examples(labels, RANKED_A, RANKED_A) == ([], [])


def test_select_examples_depends_on_which_query_has_which_labels():
    labels = hand_labels()
    expected = viz.select_examples(labels, RANKED_A, RANKED_B)
    for perm in ([1, 2, 3, 4, 0], [4, 3, 2, 1, 0], [2, 0, 1, 4, 3]):
        shuffled = {**labels, "labels": labels["labels"][perm], "topk": labels["topk"][perm],
                    "num_pos": labels["num_pos"][perm]}
        assert viz.select_examples(shuffled, RANKED_A, RANKED_B) != expected, perm


def test_ties_are_ordered_by_name():
    labels = hand_labels()
    labels["labels"] = np.ones_like(labels["labels"])
    labels["num_pos"] = labels["labels"].sum(1)
    # A: a candidate outside each query's labelled ones at rank 1 (not relevant), B: a labelled one
    a = {f"q{i}": [f"db{(labels['topk'][i][0] + 3) % 6}"] for i in range(5)}
    b = {f"q{i}": [f"db{labels['topk'][i][0]}"] for i in range(5)}
    assert viz.select_examples(labels, a, b) == (["q0", "q1", "q2", "q3", "q4"], [])


def test_select_localized():
    names = ["c", "a", "b", "d", "e"]
    rot = np.array([1.0, 2.0, 30.0, np.inf, 1.0])
    trans = np.array([0.1, 0.5, 8.0, np.inf, 3.0])
    support = np.array([10, 10, 5, 0, 50])
    # correct: a and c tie on support -> a; failed: the wrongly localized with most support (e)
    assert viz.select_localized(names, rot, trans, support) == ("a", "e")
    assert viz.select_localized(names[:4], rot[:4], trans[:4], support[:4]) == ("a", "b")
    lost = np.full(2, np.inf)
    assert viz.select_localized(["y", "x"], lost, lost, np.zeros(2)) == (None, "x")


def test_floors_from_height():
    z = np.array([1.2, 1.7, 4.7, 5.2, 8.4, 0.9])  # camera heights on floors 0, 0, 1, 1, 2, 0
    assert viz.floor_of_height(z, 1.2, 3.5).tolist() == [0, 0, 1, 1, 2, 0]
    assert viz.place_text((1, 2)) == "F1 R2" and viz.place_text((3, None)) == "F3"


@pytest.fixture(scope="module")
def pictures(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("viz-outputs")
    results = lamar_localize.main(["--scene_dir", str(tiny_scene), "--outputs", str(out), *ARGS])
    return tiny_scene, out, results, out / "results" / tiny_scene.name


def test_main_job_writes_the_pictures(pictures):
    scene, out, results, folder = pictures
    labels = load_labels(out / results["steps"]["labels_val"] / "labels.npz")
    ranked = [pairs_to_retrieval(read_pairs(next(out.glob(f"pairs/query-{n}-*/pairs.txt"))))
              for n in ("none", "gcsa")]
    fixed, broken = viz.select_examples(labels, *ranked)
    # the same queries by the definition, checked one by one
    row = {q: i for i, q in enumerate(labels["query_names"])}

    def relevant_first(q, ranking):
        known = dict(zip(labels["db_names"][labels["topk"][row[q]]], labels["labels"][row[q]]))
        return bool(known.get(ranking[q][0], False))

    assert set(fixed) == {q for q in row if relevant_first(q, ranked[1])
                          and not relevant_first(q, ranked[0])}
    assert set(broken) == {q for q in row if relevant_first(q, ranked[0])
                           and not relevant_first(q, ranked[1])}
    # one query per pair of rows (none, gcsa), 5 frames each; at rank 1 a fixed query has a
    # red frame above a green one, a broken query the reverse
    first = [row[0] for row in example_frames(folder / "examples-none-vs-gcsa.png")]
    shown = [False, True] * min(len(fixed), 3) + [True, False] * min(len(broken), 3)
    assert first == shown and shown
    assert all(len(row) == 5 for row in example_frames(folder / "examples-none-vs-gcsa.png"))
    pixels = matplotlib.image.imread(folder / "matches-gcsa.png")
    assert colour_mask(pixels, viz.RELEVANT).sum() > 50  # the correct query's inlier lines

    floors = PRESETS["tiny"]["floors"]  # what the generator built, not what the pictures infer
    for name in ("none", "gcsa"):
        assert panel_frames(folder / f"floormap-{name}.png") == floors
    devices = {device_of(s) for s in ("query_val_hololens", "query_val_phone")}
    assert panel_frames(folder / "results.png", axis=0) == len(devices)  # top-1 only: one row


def test_no_pictures_flag(pictures, tmp_path):
    scene, out, _, _ = pictures
    json_path = tmp_path / "report" / "results.json"
    lamar_localize.main(["--scene_dir", str(scene), "--outputs", str(out), *ARGS,
                         "--json", str(json_path), "--no_pictures"])
    assert sorted(p.name for p in json_path.parent.iterdir()) == [
        "results-timings.json", "results.json", "results.png"]


def test_cli_writes_each_picture(pictures, tmp_path):
    scene, out, results, folder = pictures
    pairs = [next(out.glob(f"pairs/query-{n}-*/pairs.txt")) for n in ("none", "gcsa")]
    labels = out / results["steps"]["labels_val"] / "labels.npz"
    png = viz.cli(["examples", "--scene", str(scene), "--pairs", *map(str, pairs),
                    "--names", "none", "gcsa", "--labels", str(labels), "--num", "1",
                    "--output", str(tmp_path / "ex.png")])
    fixed, broken = viz.select_examples(load_labels(labels),
                                        *[pairs_to_retrieval(read_pairs(p)) for p in pairs], n=1)
    rows = example_frames(png)
    assert [r[0] for r in rows] == [False, True] * len(fixed) + [True, False] * len(broken)
    assert len(rows) == 2 * (len(fixed) + len(broken)) > 0
    loc = out / results["rerankers"]["gcsa"]["poses"]["top1"] / "results.txt"
    png = viz.cli(["floormap", "--scene", str(scene), "--results", str(loc), "--name", "gcsa",
                    "--output", str(tmp_path / "floor.png")])
    assert panel_frames(png) == PRESETS["tiny"]["floors"]
    feats = out / results["steps"]["features"] / "features.h5"
    matches = out / results["steps"]["matches"] / "matches.h5"
    png = viz.cli(["matches", "--scene", str(scene), "--results", str(loc),
                    "--pairs", str(pairs[1].with_name("pairs-top1.txt")),
                    "--reference_sfm", str(out / results["steps"]["sfm"] / "model"),
                    "--features", str(feats), "--matches", str(matches),
                    "--output", str(tmp_path / "m.png")])
    assert colour_mask(matplotlib.image.imread(png), viz.RELEVANT).sum() > 50
    assert png_size(png) == png_size(folder / "matches-gcsa.png")  # the same layout
    with pytest.raises(SystemExit, match="error: .*does not exist"):
        viz.cli(["floormap", "--scene", str(scene), "--results", str(tmp_path / "nope.txt"),
                  "--output", str(tmp_path / "x.png")])
