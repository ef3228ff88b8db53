"""Sampson-score labels: exact and perturbed correspondences, files, and the tiny scene."""
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from gcsa_hloc import ground_truth, synthetic
from gcsa_hloc.capture import Capture
from gcsa_hloc.geometry import (flat_sampson_errors, fundamental_matrix, ideal_pixels,
                                invert_pose)
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import names_to_pair, write_global_descriptors

from helpers import CAMERA, look_at, shared_features  # noqa: E402


def project(camera, cam_to_world, X) -> np.ndarray:
    """COLMAP pixels of world points X (N, 3)."""
    T = invert_pose(cam_to_world)
    return np.asarray(camera.img_from_cam(X @ T[:3, :3].T + T[:3, 3]))


@pytest.fixture
def two_views():
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, -0.5], [1, 1, 0.5], (50, 3)) + [0, 4, 1.5]
    T0 = look_at(np.array([0.0, 0.0, 1.4]), [0.1, 4, 1.5])
    T1 = look_at(np.array([1.2, 0.5, 1.7]), [-0.3, 4, 1.2])
    return X, T0, T1, project(CAMERA, T0, X), project(CAMERA, T1, X)


def _errors(T0, T1, x0, x1, camera=CAMERA):
    K = camera.calibration_matrix()[None]
    return flat_sampson_errors(K, K, T0[None], T1[None], np.zeros(len(x0), int), x0, x1)


def test_exact_correspondences_have_zero_error(two_views):
    X, T0, T1, x0, x1 = two_views
    assert np.all((x0 > 0) & (x0 < [320, 240])) and np.all((x1 > 0) & (x1 < [320, 240]))
    assert _errors(T0, T1, x0, x1).max() < 1e-8
    # the configuration is sensitive to a half-pixel convention slip in one image
    assert _errors(T0, T1, x0, x1 + 0.5).max() > 1e-3


def test_error_grows_quadratically_across_the_epipolar_line(two_views):
    X, T0, T1, x0, x1 = two_views
    F = fundamental_matrix(CAMERA.calibration_matrix(), CAMERA.calibration_matrix(), T0, T1)
    lines = np.concatenate([x0, np.ones((len(x0), 1))], 1) @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    along = np.stack([-normal[:, 1], normal[:, 0]], 1)
    errs = [_errors(T0, T1, x0, x1 + d * normal) for d in (0.5, 1.0, 2.0, 4.0)]
    for small, big in zip(errs[:-1], errs[1:]):
        np.testing.assert_allclose(big / small, 4.0, rtol=0.05)
    # the Sampson error splits the offset between both images: between d^2/4 and d^2
    assert np.all(errs[1] > 0.25) and np.all(errs[1] < 1.0)
    assert _errors(T0, T1, x0, x1 + 3.0 * along).max() < 1e-8


def test_distorted_camera_is_undistorted():
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240,
                             params=[260, 160, 120, -0.2])
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, -0.5], [1, 1, 0.5], (40, 3)) + [0, 4, 1.5]
    T0 = look_at(np.array([0.0, 0.0, 1.4]), [0.1, 4, 1.5])
    T1 = look_at(np.array([1.2, 0.5, 1.7]), [-0.3, 4, 1.2])
    x0, x1 = project(camera, T0, X) - 0.5, project(camera, T1, X) - 0.5  # hloc convention
    K, u0 = ideal_pixels(camera, x0)
    _, u1 = ideal_pixels(camera, x1)
    eps = flat_sampson_errors(K[None], K[None], T0[None], T1[None], np.zeros(len(X), int),
                              u0, u1)
    assert eps.max() < 1e-8
    raw = flat_sampson_errors(K[None], K[None], T0[None], T1[None], np.zeros(len(X), int),
                              x0 + 0.5, x1 + 0.5)
    assert raw.max() > 1e-2  # distortion matters here


def test_sampson_score_formula():
    eps2 = np.array([0.0, 3.0, 12.0, 100.0, 1.0])
    owner = np.array([0, 0, 0, 0, 2])
    np.testing.assert_allclose(ground_truth.sampson_score(eps2, owner, 3), [21.0, 0.0, 11.0])


def _write_exact_files(root: Path, two_views, n_good: int):
    """features.h5 / matches.h5 for pairs (a, b): all matches exact, and (a, c): n_good exact."""
    X, T0, T1, x0, x1 = two_views
    feats = root / "feats.h5"
    matches = root / "matches.h5"
    with h5py.File(feats, "w") as fd:
        for name, kp in (("q/a.jpg", x0), ("db/b.jpg", x1), ("db/c.jpg", x1)):
            g = fd.create_group(name)
            g.create_dataset("keypoints", data=(kp - 0.5).astype(np.float32))
            g.create_dataset("descriptors", data=np.zeros((8, len(kp)), np.float32))
            g.create_dataset("image_size", data=np.array([320, 240]))
    with h5py.File(matches, "w") as fd:
        m = np.arange(len(X))
        g = fd.create_group(names_to_pair("q/a.jpg", "db/b.jpg"))
        g.create_dataset("matches0", data=m.astype(np.int16))
        g.create_dataset("matching_scores0", data=np.ones(len(X), np.float16))
        m = np.where(m < n_good, m, -1)
        g = fd.create_group(names_to_pair("db/c.jpg", "q/a.jpg"))  # stored reversed
        g.create_dataset("matches0", data=m.astype(np.int16))
        g.create_dataset("matching_scores0", data=np.ones(len(X), np.float16))
    poses = {"q/a.jpg": T0, "db/b.jpg": T1, "db/c.jpg": T1}
    return feats, matches, poses


def test_score_pairs_from_hloc_files(tmp_path, two_views):
    feats, matches, poses = _write_exact_files(tmp_path, two_views, n_good=5)
    cams = {n: CAMERA for n in poses}
    pairs = [("q/a.jpg", "db/b.jpg"), ("q/a.jpg", "db/c.jpg")]
    scores, num = ground_truth.score_pairs(pairs, feats, matches, cams, poses)
    np.testing.assert_array_equal(num, [50, 5])
    np.testing.assert_allclose(scores, [50 * 12.0, 5 * 12.0], atol=1e-5)
    assert (scores >= ground_truth.MIN_SCORE).tolist() == [True, False]
    with pytest.raises(KeyError, match="db/c.jpg"):
        ground_truth.score_pairs(pairs, feats, matches, cams, {**poses, "db/c.jpg": None})


def test_matches_beyond_keypoints_are_an_error(tmp_path, two_views):
    feats, matches, poses = _write_exact_files(tmp_path, two_views, n_good=5)
    with h5py.File(feats, "a") as fd:  # b loses keypoints that the matches still reference
        for k in ("keypoints", "descriptors"):
            data = fd["db/b.jpg"][k][()]
            del fd["db/b.jpg"][k]
            fd["db/b.jpg"][k] = data[:10] if k == "keypoints" else data[:, :10]
    with pytest.raises(FormatError, match="db/b.jpg"):
        ground_truth.score_pairs([("q/a.jpg", "db/b.jpg")], feats, matches,
                                 {n: CAMERA for n in poses}, poses)


# --------------------------------------------------------------------------- tiny scene


@pytest.fixture(scope="module")
def labelled(tiny_scene, tmp_path_factory):
    """Train and val labels of the tiny scene with the mnn matcher and a room-aware global
    descriptor file written by hand (as any hloc global descriptor file)."""
    cap = Capture(tiny_scene)
    rooms = synthetic.load_image_rooms(tiny_scene)
    design = {(r["floor"], r["room"]): r["design"]
              for r in synthetic.load_scene_description(tiny_scene)["rooms"]}
    db = [r.name for r in cap.session("map").images()]
    val = [r.name for s in ground_truth.VAL_SESSIONS for r in cap.session(s).query_images()]
    names = db + val
    feats = shared_features(tmp_path_factory, tiny_scene, names)
    # same design (same room, or the confusing same-looking room of another floor) first
    rng = np.random.default_rng(0)
    n_rooms = len(design)
    room_index = {k: i for i, k in enumerate(sorted(design))}
    desc = np.zeros((len(names), n_rooms + 4 + 8))
    for i, n in enumerate(names):
        desc[i, room_index[rooms[n]]] = 0.2
        desc[i, n_rooms + design[rooms[n]]] = 1.0
    desc[:, n_rooms + 4:] = 0.3 * rng.normal(size=(len(names), 8))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    out = tmp_path_factory.mktemp("labels")
    gfile = out / "global-feats-handmade.h5"
    write_global_descriptors(gfile, names, desc)
    train = ground_truth.main(tiny_scene, gfile, feats, out / "train.npz", mode="train",
                              num_candidates=8, max_queries=16, matcher="mnn")
    valid = ground_truth.main(tiny_scene, gfile, feats, out / "val.npz", mode="val",
                              num_candidates=6, max_queries=8, matcher="mnn")
    return cap, rooms, train, valid


def test_npz_layout(labelled):
    _, _, train, valid = labelled
    for path, q, n in ((train, 16, 8), (valid, 8, 6)):
        data = np.load(path)
        assert data["topk"].shape == (q, n) and data["topk"].dtype == np.int64
        assert data["labels"].shape == (q, n) and data["labels"].dtype == bool
        assert data["scores"].dtype == np.float32 and data["similarity"].dtype == np.float32
        np.testing.assert_array_equal(data["num_pos"], data["labels"].sum(1))
        np.testing.assert_array_equal(data["labels"], data["scores"] >= 120)
        assert np.all(np.diff(data["similarity"], axis=1) <= 0)  # ranked by similarity
        assert data["topk"].max() < len(data["db_names"])
        lines = Path(str(path)[:-4] + "-scores.txt").read_text().splitlines()
        assert len(lines) == q * n and len(lines[0].split()) == 4
        pairs = Path(str(path)[:-4] + "-pairs.txt").read_text().splitlines()
        assert pairs[0].split() == lines[0].split()[:2]


def test_training_candidates_exclude_own_subsession(labelled):
    cap, _, train, _ = labelled
    data = np.load(train)
    sub = {r.name: r.subsession for r in cap.session("map").images()}
    for q, row in zip(data["query_names"], data["topk"]):
        assert all(sub[data["db_names"][j]] != sub[q] for j in row)


def test_labels_follow_rooms(labelled):
    """Relevant pairs are same-room pairs; other-floor candidates (same-looking rooms) are
    almost never relevant. Not never: false matches between identical-looking rooms can fit
    the true epipolar geometry by chance (an epipolar line is a whole line), e.g. when one
    view is close to a translate of the other."""
    _, rooms, train, valid = labelled
    counts = {"same_room": 0, "same_room_relevant": 0, "other_floor": 0,
              "other_floor_relevant": 0}
    for path in (train, valid):
        data = np.load(path)
        for q, row, lab in zip(data["query_names"], data["topk"], data["labels"]):
            for j, relevant in zip(row, lab):
                d = data["db_names"][j]
                if rooms[d][0] != rooms[q][0]:
                    counts["other_floor"] += 1
                    counts["other_floor_relevant"] += int(relevant)
                elif rooms[d] == rooms[q]:
                    counts["same_room"] += 1
                    counts["same_room_relevant"] += int(relevant)
                else:
                    assert not relevant, (q, d)  # same floor, other room: no shared view
    assert counts["other_floor"] >= 20 and counts["same_room"] >= 20, counts
    same_rate = counts["same_room_relevant"] / counts["same_room"]
    other_rate = counts["other_floor_relevant"] / counts["other_floor"]
    assert counts["same_room_relevant"] >= 10 and same_rate >= 0.2, counts  # measured 24 of 97
    assert other_rate <= 0.05 and other_rate <= same_rate / 4, counts


def test_place_block_holds_out_a_contiguous_place_with_a_gap():
    from gcsa_hloc.ground_truth import place_block

    rng = np.random.default_rng(0)
    centres = np.stack([rng.uniform(0, 100, 400), rng.uniform(0, 10, 400), rng.uniform(0, 3, 400)], 1)
    held, dropped = place_block(centres, 0.15, 0.05, seed=3)
    assert held.sum() == 60 and dropped.sum() == 40 and not (held & dropped).any()
    x = centres[:, 0]  # the main horizontal axis
    kept = ~held & ~dropped
    lo, hi = x[held].min(), x[held].max()
    assert not ((x[kept] > lo) & (x[kept] < hi)).any()  # no kept image inside the place
    gap = np.minimum(np.abs(x[kept, None] - x[None, held]).min(1), 1e9)
    assert gap.min() > 0.5  # the dropped images stand between the place and the rest
    assert not np.array_equal(place_block(centres, 0.15, 0.05, seed=4)[0], held)


def test_mnn_labels_held_in_memory_equal_labels_through_a_matches_file(
        labelled, tiny_scene, tmp_path_factory, tmp_path):
    """The mnn labels keep their matches in memory (no file beside them); labelling through
    a matches file gives the same arrays and texts and leaves the file."""
    cap, _, train, _ = labelled
    assert not ground_truth.default_matches(train, "mnn").exists()
    names = [r.name for r in cap.session("map").images()] + [
        r.name for s in ground_truth.VAL_SESSIONS for r in cap.session(s).query_images()]
    feats = shared_features(tmp_path_factory, tiny_scene, names)  # the fixture's, extracted
    again = ground_truth.main(tiny_scene, train.parent / "global-feats-handmade.h5", feats,
                              tmp_path / "train.npz", mode="train", num_candidates=8,
                              max_queries=16, matcher="mnn", matches=tmp_path / "m.h5")
    assert (tmp_path / "m.h5").is_file()
    with np.load(train) as a, np.load(again) as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    for suffix in ("-pairs.txt", "-scores.txt"):
        assert (Path(str(train)[:-4] + suffix).read_text()
                == Path(str(again)[:-4] + suffix).read_text())
