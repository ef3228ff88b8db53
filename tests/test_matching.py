"""Matching into hloc's matches.h5: layout, skipping, MNN, LightGlue on real features, errors."""
from pathlib import Path

import h5py
import numpy as np
import pytest

from gcsa_hloc import ground_truth, matching, synthetic
from gcsa_hloc.capture import Capture
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import (names_to_pair, read_keypoints, read_matches, read_matches_flat,
                          write_pairs)

from helpers import hide_hloc, shared_features  # noqa: E402


def write_features(path: Path, feats: dict[str, dict]) -> Path:
    with h5py.File(path, "w") as fd:
        for name, f in feats.items():
            g = fd.create_group(name)
            g.create_dataset("keypoints", data=f["keypoints"].astype(np.float32))
            g.create_dataset("descriptors", data=f["descriptors"].T.astype(np.float32))
            g.create_dataset("image_size", data=np.asarray(f.get("size", [320, 240])))
    return path


@pytest.fixture
def permuted(tmp_path):
    """Image a, image b holding a's descriptors permuted (+ noise) plus distractors, image c."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(80, 32))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = rng.permutation(100)
    db = np.concatenate([d + 0.02 * rng.normal(size=d.shape), rng.normal(size=(20, 32))])[perm]
    kp = lambda n: rng.uniform(0, [319, 239], (n, 2))  # noqa: E731
    feats = write_features(tmp_path / "feats.h5", {
        "q/a.jpg": {"keypoints": kp(80), "descriptors": d},
        "db/x/b.jpg": {"keypoints": kp(100), "descriptors": db},
        "db/x/c.jpg": {"keypoints": kp(60), "descriptors": rng.normal(size=(60, 32))},
    })
    pairs = tmp_path / "pairs.txt"
    write_pairs(pairs, [("q/a.jpg", "db/x/b.jpg"), ("q/a.jpg", "db/x/c.jpg")])
    expected = np.argsort(perm)[:80]  # where each of a's descriptors went in b
    return feats, pairs, expected


def test_mnn_recovers_permutation_and_hloc_layout(permuted, tmp_path):
    feats, pairs, expected = permuted
    out = matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    with h5py.File(out, "r") as fd:
        grp = fd[names_to_pair("q/a.jpg", "db/x/b.jpg")]
        assert "q-a.jpg" in fd and grp["matches0"].dtype == np.int16
        assert grp["matches0"].shape == (80,) and grp["matching_scores0"].dtype == np.float16
    m, s = read_matches(out, "q/a.jpg", "db/x/b.jpg")
    np.testing.assert_array_equal(m[:, 0], np.arange(80))
    np.testing.assert_array_equal(m[:, 1], expected)
    assert np.all((s > 0.9) & (s <= 1))
    m_rev, _ = read_matches(out, "db/x/b.jpg", "q/a.jpg")
    np.testing.assert_array_equal(m_rev, m[:, ::-1])
    m_c, _ = read_matches(out, "q/a.jpg", "db/x/c.jpg")
    assert len(m_c) < 10  # unrelated descriptors: few mutual, unambiguous neighbours


def test_mnn_batching_does_not_change_results(permuted, tmp_path):
    feats, pairs, _ = permuted
    outs = []
    for bs in (1, 2):
        conf = {"output": "m", "model": {**matching.confs["mnn"]["model"], "batch_size": bs}}
        outs.append(matching.main(conf, pairs, feats, matches=tmp_path / f"m{bs}.h5"))
    for a, b in (("q/a.jpg", "db/x/b.jpg"), ("q/a.jpg", "db/x/c.jpg")):
        m1, s1 = read_matches(outs[0], a, b)
        m2, s2 = read_matches(outs[1], a, b)
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(s1, s2)



def test_mnn_padding_never_wins_a_match():
    """Padded rows and columns (zero descriptors, similarity 0) must lose to every real
    similarity, also to negative ones: each pair of a padded batch matches as it does alone."""
    import torch

    rng = np.random.default_rng(0)
    sizes = [(5, 7), (9, 3), (4, 4)]  # pair 0 gets padded rows, pair 1 padded columns
    d0 = [torch.tensor(np.abs(rng.normal(size=(n, 8))), dtype=torch.float32) for n, _ in sizes]
    d1 = [-torch.tensor(np.abs(rng.normal(size=(n, 8))), dtype=torch.float32) for _, n in sizes]
    (b0, m0), (b1, m1) = matching._pad(d0), matching._pad(d1)  # every similarity < 0
    batched = matching.mutual_nn(b0, b1, m0, m1, None, None)
    for i, (n0, n1) in enumerate(sizes):
        alone = matching.mutual_nn(d0[i][None], d1[i][None], torch.ones(1, n0, dtype=torch.bool),
                                   torch.ones(1, n1, dtype=torch.bool), None, None)
        assert torch.equal(batched[0][i, :n0], alone[0][0]) and (alone[0][0] >= 0).any()
        assert torch.equal(batched[1][i, :n0], alone[1][0])
        assert (batched[0][i, n0:] == -1).all()

def test_existing_pairs_are_skipped_in_either_orientation(permuted, tmp_path, monkeypatch):
    feats, pairs, _ = permuted
    out = matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    before = out.read_bytes()
    reversed_pairs = tmp_path / "rev.txt"
    write_pairs(reversed_pairs, [("db/x/b.jpg", "q/a.jpg"), ("db/x/c.jpg", "q/a.jpg")])

    def fail(*args, **kwargs):
        raise AssertionError("nothing should be matched again")

    monkeypatch.setattr(matching, "mutual_nn", fail)
    matching.main("mnn", reversed_pairs, feats, matches=out)
    assert out.read_bytes() == before
    monkeypatch.undo()
    write_pairs(reversed_pairs, [("db/x/c.jpg", "db/x/b.jpg"), ("db/x/b.jpg", "q/a.jpg")])
    matching.main("mnn", reversed_pairs, feats, matches=out)
    m_old, _ = read_matches(out, "q/a.jpg", "db/x/b.jpg")
    assert len(m_old) == 80
    read_matches(out, "db/x/b.jpg", "db/x/c.jpg")  # the new pair was added


@pytest.mark.parametrize("content, match", [
    ("q/a.jpg db/x/b.jpg\n\nq/a.jpg db/x/c.jpg\n", r"pairs.txt:2"),
    ("q/a.jpg db/x/b.jpg 0.9\n", r"pairs.txt:1"),
])
def test_bad_pairs_files(permuted, tmp_path, content, match):
    feats, pairs, _ = permuted
    pairs.write_text(content)
    with pytest.raises(FormatError, match=match):
        matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()


def test_image_absent_from_features(permuted, tmp_path):
    feats, pairs, _ = permuted
    write_pairs(pairs, [("q/a.jpg", "db/x/b.jpg"), ("q/a.jpg", "db/missing.jpg")])
    with pytest.raises(KeyError, match="db/missing.jpg"):
        matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()


def test_keypoints_out_of_image(permuted, tmp_path):
    feats, pairs, _ = permuted
    out = matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    before = out.read_bytes()
    with h5py.File(feats, "a") as fd:
        fd["db/x/c.jpg"]["keypoints"][3] = [400.0, 10.0]
    write_pairs(pairs, [("db/x/b.jpg", "db/x/c.jpg")])
    with pytest.raises(FormatError, match="db/x/c.jpg.*outside"):
        matching.main("mnn", pairs, feats, matches=out)
    assert out.read_bytes() == before  # nothing half-written


def test_float_image_size_and_descriptor_size(permuted, tmp_path):
    feats, pairs, _ = permuted
    with h5py.File(feats, "a") as fd:
        del fd["db/x/b.jpg"]["image_size"]
        fd["db/x/b.jpg"]["image_size"] = np.array([320.0, 240.0])
    with pytest.raises(FormatError, match="image_size"):
        matching.main("mnn", pairs, feats, matches=tmp_path / "m.h5")
    with h5py.File(feats, "a") as fd:
        del fd["db/x/b.jpg"]["image_size"]
        fd["db/x/b.jpg"]["image_size"] = np.array([320, 240])
    with pytest.raises(FormatError, match="128-D"):  # 32-D descriptors for LightGlue(aliked)
        matching.main("aliked+lightglue", pairs, feats, matches=tmp_path / "m.h5")


def test_unknown_conf_without_hloc(permuted, tmp_path, monkeypatch):
    feats, pairs, _ = permuted
    hide_hloc(monkeypatch)
    with pytest.raises(ValueError, match="hloc"):
        matching.main("superglue", pairs, feats, matches=tmp_path / "m.h5")


def test_lightglue_on_tiny_scene(tiny_scene, tmp_path_factory, tmp_path):
    """LightGlue matches of overlapping same-room views are mostly epipolar inliers."""
    cap = Capture(tiny_scene)
    rooms = synthetic.load_image_rooms(tiny_scene)
    records = {r.name: r for r in cap.session("map").images()}
    first = min(rooms[n] for n in records)
    names = sorted(n for n in records if rooms[n] == first and "/ios_" in n)
    feats = shared_features(tmp_path_factory, tiny_scene, names)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    write_pairs(tmp_path / "all.txt", pairs)
    mnn = matching.main("mnn", tmp_path / "all.txt", feats, matches=tmp_path / "mnn.h5")
    cams = {n: records[n].camera for n in names}
    poses = {n: records[n].cam_to_world for n in names}
    scores, _ = ground_truth.score_pairs(pairs, feats, mnn, cams, poses)
    best = [pairs[i] for i in np.argsort(-scores)[:2]]  # the two most overlapping pairs
    write_pairs(tmp_path / "best.txt", best)
    lg = matching.main("aliked+lightglue", tmp_path / "best.txt", feats,
                       matches=tmp_path / "lg.h5")
    kps = read_keypoints(feats, names)
    owner, _, _, eps2 = ground_truth.match_sampson_errors(best, lg, kps, cams, poses)
    for i in range(len(best)):
        e = eps2[owner == i]
        assert len(e) >= 30 and np.mean(e < ground_truth.TAU2) > 0.7


KILL_AFTER = """
import os, signal, sys
from gcsa_hloc import distributed, matching
from gcsa_hloc.io import H5Appender
distributed.H5Appender = lambda *a, **k: H5Appender(*a, **{**k, "batch_size": 8})  # flush often
flush, written = H5Appender.flush, [0]
def dying_flush(self):  # killed right after its N-th batch is written (a kill mid-batch can
    written[0] += bool(self.buffer)  # leave a damaged file: test_damaged_matches_...)
    flush(self)
    if written[0] >= int(sys.argv[4]):
        os.kill(os.getpid(), signal.SIGKILL)
H5Appender.flush = dying_flush
matching.main({"output": "m", "model": {**matching.confs["mnn"]["model"], "batch_size": 4}},
              sys.argv[1], sys.argv[2], matches=sys.argv[3])
"""


def test_killed_matching_resumes_without_recomputing_finished_pairs(tmp_path, monkeypatch):
    import subprocess
    import sys

    rng = np.random.default_rng(1)
    names = [f"db/{i:02d}.jpg" for i in range(16)]
    feats = write_features(tmp_path / "feats.h5", {
        n: {"keypoints": rng.uniform(0, [319, 239], (40, 2)), "descriptors": rng.normal(size=(40, 16))}
        for n in names})
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]  # 120 pairs
    write_pairs(tmp_path / "pairs.txt", pairs)
    conf = {"output": "m", "model": {**matching.confs["mnn"]["model"], "batch_size": 4}}
    matches = tmp_path / "m.h5"
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER, str(tmp_path / "pairs.txt"), str(feats),
                           str(matches), "3"])
    assert proc.returncode != 0  # killed after its third batch of 8 writes
    done = len(matching.list_h5_names(matches))
    assert done == 24
    computed = []
    mnn = matching.mutual_nn
    monkeypatch.setattr(matching, "mutual_nn", lambda d0, *a: computed.append(len(d0)) or mnn(d0, *a))
    matching.main(conf, tmp_path / "pairs.txt", feats, matches=matches)
    assert sum(computed) == len(pairs) - done  # nothing finished is matched again
    monkeypatch.undo()
    fresh = matching.main(conf, tmp_path / "pairs.txt", feats, matches=tmp_path / "fresh.h5")
    for a, b in pairs:
        for x, y in zip(read_matches(matches, a, b), read_matches(fresh, a, b)):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("damage", ["garbled", "truncated"])
def test_damaged_matches_are_set_aside_and_matched_again(tmp_path, damage, caplog):
    """A matches file that a kill cut short in the middle of a batch (garbled metadata: HDF5
    cannot list it; truncated: it does not open) is moved to <name>.damaged with a warning,
    and the rerun matches every pair, as a fresh run does."""
    import logging

    rng = np.random.default_rng(3)
    names = [f"db/{i:02d}.jpg" for i in range(8)]
    feats = write_features(tmp_path / "feats.h5", {
        n: {"keypoints": rng.uniform(0, [319, 239], (30, 2)), "descriptors": rng.normal(size=(30, 16))}
        for n in names})
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    write_pairs(tmp_path / "pairs.txt", pairs)
    conf = {"output": "m", "model": matching.confs["mnn"]["model"]}
    fresh = matching.main(conf, tmp_path / "pairs.txt", feats, matches=tmp_path / "fresh.h5")
    matches = tmp_path / "m.h5"
    data = bytearray(fresh.read_bytes())
    if damage == "garbled":
        data[1000:1400] = b"\xff" * 400  # the root group's heap, after the superblock
    else:
        data = data[:len(data) // 2]
    matches.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        matching.main(conf, tmp_path / "pairs.txt", feats, matches=matches)
    assert f"{matches} cannot be read" in caplog.text and "written again" in caplog.text
    assert (tmp_path / "m.h5.damaged").read_bytes() == bytes(data)  # kept as it was
    assert sorted(matching.list_h5_names(matches)) == sorted(matching.list_h5_names(fresh))
    for a, b in pairs:
        for x, y in zip(read_matches(matches, a, b), read_matches(fresh, a, b)):
            np.testing.assert_array_equal(x, y)


@pytest.fixture
def many_sizes(tmp_path):
    """12 images of 5 to 60 keypoints (random descriptors) and all 66 pairs among them."""
    rng = np.random.default_rng(2)
    names = [f"db/{i:02d}.jpg" for i in range(12)]
    sizes = rng.integers(5, 61, len(names))
    feats = write_features(tmp_path / "feats.h5", {
        n: {"keypoints": rng.uniform(0, [319, 239], (k, 2)),
            "descriptors": rng.normal(size=(k, 16))} for n, k in zip(names, sizes)})
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    write_pairs(tmp_path / "pairs.txt", pairs)
    return feats, pairs, dict(zip(names, sizes))


def test_mnn_batches_by_size_on_threads_match_each_pair_alone(many_sizes, tmp_path):
    """Batches of 8 pairs of similar sizes, one per thread, give the matches of every pair
    matched alone; the pending pairs are ordered by the keypoint counts of both images."""
    import torch

    feats, pairs, sizes = many_sizes
    model = {**matching.confs["mnn"]["model"], "batch_size": 8}
    order = sorted(pairs, key=matching.batch_order(model, pairs, feats, feats))
    counts = [(sizes[a], sizes[b]) for a, b in order]
    assert counts == sorted(counts)
    outs = {}
    for bs, threads in ((1, 1), (8, 2)):
        conf = {"output": "m", "model": {**model, "batch_size": bs}}
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            outs[bs] = matching.main(conf, tmp_path / "pairs.txt", feats,
                                     matches=tmp_path / f"{bs}.h5")
        finally:
            torch.set_num_threads(before)
    for a, b in pairs:
        for x, y in zip(read_matches(outs[1], a, b), read_matches(outs[8], a, b)):
            np.testing.assert_array_equal(x, y)


def test_mnn_in_memory_holds_what_the_matches_file_holds(many_sizes, tmp_path):
    feats, pairs, _ = many_sizes
    held = matching.match_pairs("mnn", [*pairs, pairs[0][::-1]], feats)
    out = matching.main("mnn", tmp_path / "pairs.txt", feats, matches=tmp_path / "m.h5")
    assert len(held) == len(pairs)  # each unordered pair once, as in the file
    with h5py.File(out, "r") as fd:
        for a, b in pairs:
            m0, s0 = held[names_to_pair(a, b)]
            group = fd[names_to_pair(a, b)]
            assert m0.dtype == np.int16 and s0.dtype == np.float16
            np.testing.assert_array_equal(m0, group["matches0"][()])
            np.testing.assert_array_equal(s0, group["matching_scores0"][()])
    flipped = pairs[:3] + [(b, a) for a, b in pairs[3:]]
    for x, y in zip(read_matches_flat(held, flipped), read_matches_flat(out, flipped)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(KeyError, match="held in memory"):
        read_matches_flat(held, [("db/00.jpg", "db/99.jpg")])
