"""hloc-format readers/writers: layouts, atomic writes, pair-file errors."""
import re

import h5py
import numpy as np
import pytest

from gcsa_hloc import io
from gcsa_hloc.errors import FormatError


def test_global_descriptors_roundtrip_nested_names(tmp_path):
    path = tmp_path / "global-feats.h5"
    names = ["map/raw_data/a/b.jpg", "map/raw_data/c.jpg"]
    desc = np.random.default_rng(0).normal(size=(2, 8)).astype(np.float32)
    io.write_global_descriptors(path, names, desc, image_sizes=[[320, 240]] * 2)
    with h5py.File(path, "r") as fd:  # hloc layout: nested groups, (D,) datasets
        assert fd["map"]["raw_data"]["a"]["b.jpg"]["global_descriptor"].shape == (8,)
        assert fd["map/raw_data/c.jpg/image_size"].dtype == np.int64
    assert io.list_h5_names(path) == sorted(names)
    got_names, got = io.read_global_descriptors(path, names[::-1])
    assert got_names == names[::-1]
    np.testing.assert_array_equal(got, desc[::-1])


def test_global_descriptors_later_file_wins_and_missing_name(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    io.write_global_descriptors(a, ["x", "y"], np.ones((2, 4)))
    io.write_global_descriptors(b, ["y"], np.zeros((1, 4)))
    _, desc = io.read_global_descriptors([a, b], ["x", "y"])
    np.testing.assert_array_equal(desc[:, 0], [1, 0])
    with pytest.raises(KeyError, match="missing"):
        io.read_global_descriptors([a], ["x", "z"])


def test_global_descriptors_must_be_finite_numbers(tmp_path):
    """A NaN or inf descriptor, or one stored as strings, is refused naming image and file
    (it used to pass, or to end in a low-level traceback)."""
    desc = np.ones((3, 4), np.float32)
    io.write_global_descriptors(tmp_path / "ok.h5", ["a", "b", "c"], desc)
    assert io.read_global_descriptors(tmp_path / "ok.h5")[1].shape == (3, 4)
    desc[1, 2] = np.inf
    io.write_global_descriptors(tmp_path / "inf.h5", ["a", "b", "c"], desc)
    with pytest.raises(FormatError, match=r"image b in .*inf\.h5 is not finite"):
        io.read_global_descriptors(tmp_path / "inf.h5")
    with h5py.File(tmp_path / "text.h5", "w") as fd:
        fd["a/global_descriptor"] = np.array(["0.1", "0.2"], dtype=h5py.string_dtype())
    with pytest.raises(FormatError, match=r"image a in .*text\.h5 must be numbers"):
        io.read_global_descriptors(tmp_path / "text.h5")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with io.atomic_path(out) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with io.atomic_path(out) as tmp:
        tmp.write_text("whole")
    assert out.read_text() == "whole" and len(list(tmp_path.iterdir())) == 1


def test_a_write_error_names_the_output_not_its_temporary(tmp_path):
    import errno

    out = tmp_path / "out.h5"
    with pytest.raises(OSError) as exc:
        with io.atomic_path(out) as tmp:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp) + ".part")
    assert exc.value.filename == str(out) and exc.value.errno == errno.ENOSPC
    with pytest.raises(OSError) as exc:  # another file named: kept
        with io.atomic_path(out):
            raise OSError(errno.ENOENT, "No such file", str(tmp_path / "input.txt"))
    assert exc.value.filename == str(tmp_path / "input.txt")


def test_a_folder_in_place_of_an_image_is_named_a_folder(tmp_path):
    from gcsa_hloc.features import read_image

    (tmp_path / "img.jpg").mkdir()
    with pytest.raises(FormatError, match="img.jpg is a folder, not an image file"):
        read_image(tmp_path / "img.jpg", "map/img.jpg")


def test_pairs_roundtrip_and_errors(tmp_path):
    pairs = [("q/1.jpg", "db/2.jpg"), ("q/1.jpg", "db/3.jpg"), ("q/2.jpg", "db/2.jpg")]
    path = tmp_path / "pairs.txt"
    io.write_pairs(path, pairs)
    assert io.read_pairs(path) == pairs
    assert io.pairs_to_retrieval(pairs) == {"q/1.jpg": ["db/2.jpg", "db/3.jpg"], "q/2.jpg": ["db/2.jpg"]}
    bad = tmp_path / "bad.txt"
    bad.write_text("a b\n\nc d\n")
    with pytest.raises(FormatError, match=r"bad.txt:2: expected two image names"):
        io.read_pairs(bad)
    bad.write_text("a b\nc d 0.5\n")
    with pytest.raises(FormatError, match=r"bad.txt:2: .*3 token"):
        io.read_pairs(bad)
    with pytest.raises(FormatError, match="spaces"):
        io.write_pairs(tmp_path / "x.txt", [("a b", "c")])
    assert not (tmp_path / "x.txt").exists()


def test_matches_reader_follows_hloc_keys_and_reversal(tmp_path):
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as fd:
        grp = fd.create_group(io.names_to_pair("q/a.jpg", "db/b.jpg"))
        grp.create_dataset("matches0", data=np.array([2, -1, 0], np.int16))
        grp.create_dataset("matching_scores0", data=np.array([0.9, 0, 0.5], np.float16))
    m, s = io.read_matches(path, "q/a.jpg", "db/b.jpg")
    np.testing.assert_array_equal(m, [[0, 2], [2, 0]])
    m_rev, _ = io.read_matches(path, "db/b.jpg", "q/a.jpg")
    np.testing.assert_array_equal(m_rev, [[2, 0], [0, 2]])
    np.testing.assert_allclose(s, [0.9, 0.5], atol=1e-3)
    with pytest.raises(KeyError, match="not in the matches file"):
        io.read_matches(path, "q/a.jpg", "db/c.jpg")


def test_image_list_skips_comments(tmp_path):
    path = tmp_path / "list.txt"
    path.write_text("# header\nq/a.jpg PINHOLE 10 10 1 1 5 5\n\nq/b.jpg\n")
    assert io.read_image_list(path) == ["q/a.jpg", "q/b.jpg"]


def hloc_names(path) -> list[str]:
    """hloc's definition: the parent group of every dataset visititems meets."""
    names = set()
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda _, obj: names.add(obj.parent.name.strip("/"))
                      if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def test_list_h5_names_is_hloc_listing(tmp_path):
    path = tmp_path / "odd.h5"
    with h5py.File(path, "w") as fd:
        fd["root_dataset"] = 1  # lists ''
        fd["a/b.jpg/keypoints"] = np.zeros((2, 2))
        fd["a/b.jpg/sub/x"] = 1  # a group holding datasets and a group
        fd["q/c.jpg/descriptors"] = np.zeros((4, 2))
        fd.create_group("empty/d.jpg")  # no dataset: not listed
        fd["link"] = h5py.SoftLink("/a/b.jpg")  # not followed, as visititems
    assert io.list_h5_names(path) == hloc_names(path) == ["", "a/b.jpg", "a/b.jpg/sub", "q/c.jpg"]


def test_read_global_descriptors_uses_listed_names_and_checks_shapes(tmp_path, monkeypatch):
    path = tmp_path / "g.h5"
    desc = np.arange(12, dtype=np.float16).reshape(3, 4)
    io.write_global_descriptors(path, ["a", "b/c", "d"], desc, as_half=True)
    listed = {path: io.list_h5_names(path)}
    monkeypatch.setattr(io.features, "list_h5_names", lambda p: pytest.fail("listed again"))
    names, got = io.read_global_descriptors(path, ["d", "a"], listed=listed)
    assert names == ["d", "a"] and got.dtype == np.float32
    np.testing.assert_array_equal(got, desc[[2, 0]].astype(np.float32))
    monkeypatch.undo()
    with h5py.File(path, "a") as fd:
        del fd["b/c/global_descriptor"]
        fd["b/c/global_descriptor"] = np.zeros((1, 4), np.float32)  # hloc's (1, D) pitfall
    with pytest.raises(FormatError, match=r"1-D of one size, found shapes \[\(1, 4\), \(4,\)\]"):
        io.read_global_descriptors(path)


@pytest.mark.parametrize("bad", [("a\tb", "c"), ("a", "c "), ("", "c"), ("a", "b\nc")])
def test_write_pairs_names_the_bad_pair(tmp_path, bad):
    good = [("q/1.jpg", "db/2.jpg")] * 3
    with pytest.raises(FormatError, match=f"spaces: {re.escape(repr(bad[0]))} {re.escape(repr(bad[1]))}"):
        io.write_pairs(tmp_path / "x.txt", [*good, bad, *good])
    assert not (tmp_path / "x.txt").exists()
    io.write_pairs(tmp_path / "ok.txt", good)
    assert (tmp_path / "ok.txt").read_text() == "q/1.jpg db/2.jpg\n" * 3
    io.write_pairs(tmp_path / "empty.txt", iter([]))
    assert (tmp_path / "empty.txt").read_text() == ""


def test_model_image_names_from_images_file_alone(tmp_path):
    """hloc's --db_model reads only images.bin/.txt: names of a model without points (a blank
    points line per image in the text format) and of one with points, in either format."""
    import pycolmap

    from gcsa_hloc.io import read_model_image_names

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=10, height=10,
                                                    params=[5, 5, 5], camera_id=1))
    names = [f"db/{i}.jpg" for i in range(1, 6)]
    for i, name in enumerate(names, 1):
        points = pycolmap.Point2DList([pycolmap.Point2D(np.array([1.0, 2.0]))] * (i % 2))
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=i, points2D=points),
            pycolmap.Rigid3d())
    for fmt in ("bin", "txt"):
        folder = tmp_path / fmt
        folder.mkdir()
        if fmt == "bin":
            rec.write(str(folder))
        else:
            rec.write_text(str(folder))
        for other in folder.iterdir():
            if other.name != f"images.{fmt}":
                other.unlink()
        assert sorted(read_model_image_names(folder)) == names, fmt
    (tmp_path / "txt" / "images.txt").write_text("# comment\n1 1 0 0 0 0 0 0 1\n\n")
    with pytest.raises(FormatError, match=r"images.txt:2: expected .IMAGE_ID"):
        read_model_image_names(tmp_path / "txt")


def test_local_feature_readers_check_and_default_uncertainty(tmp_path):
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as fd:
        for name, unc in (("q/a.jpg", 2.0), ("db/b.jpg", None)):
            fd[f"{name}/keypoints"] = np.array([[0, 0], [9.5, 4.5]], np.float32)
            fd[f"{name}/descriptors"] = np.ones((4, 2), np.float16)
            fd[f"{name}/image_size"] = np.array([10, 5], np.int64)
            if unc is not None:
                fd[f"{name}/keypoints"].attrs["uncertainty"] = unc
        fd["db/out.jpg/keypoints"] = np.array([[10.5, 0]], np.float32)
        fd["db/out.jpg/descriptors"] = np.ones((4, 2), np.float16)  # 2 descriptors, 1 keypoint
        fd["db/out.jpg/image_size"] = np.array([10, 5], np.int64)
    kps = io.read_keypoints(path, ["q/a.jpg", "db/b.jpg"])
    assert [u for _, u in kps.values()] == [2.0, 1.0]  # hloc's default uncertainty
    assert all(kp.dtype == np.float64 and kp.shape == (2, 2) for kp, _ in kps.values())
    feats = io.read_features(path, "q/a.jpg")
    assert feats["descriptors"].dtype == np.float16 and feats["image_size"].tolist() == [10, 5]
    with pytest.raises(FormatError, match=r"db/out.jpg in .*1 keypoint\(s\) outside the 10x5"):
        io.read_keypoints(path, ["db/out.jpg"])
    with pytest.raises(KeyError, match="q/none.jpg is not in the features file"):
        io.read_features(path, "q/none.jpg")


def test_matches_flat_follow_pair_orientation_and_min_score(tmp_path):
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as fd:
        grp = fd.create_group(io.names_to_pair("q/a.jpg", "db/b.jpg"))
        grp.create_dataset("matches0", data=np.array([2, -1, 0], np.int16))
        grp.create_dataset("matching_scores0", data=np.array([0.9, 0, 0.5], np.float16))
    pairs = [("q/a.jpg", "db/b.jpg"), ("db/b.jpg", "q/a.jpg")]
    owner, idx0, idx1, scores = io.read_matches_flat(path, pairs)
    assert owner.tolist() == [0, 0, 1, 1]
    assert idx0.tolist() == [0, 2, 2, 0] and idx1.tolist() == [2, 0, 0, 2]
    assert scores.dtype == np.float32
    owner, idx0, _, _ = io.read_matches_flat(path, pairs[:1], min_score=0.6)
    assert owner.tolist() == [0] and idx0.tolist() == [0]
    assert all(len(x) == 0 for x in io.read_matches_flat(path, []))
    assert io.unique_pairs([("a", "b"), ("b", "a"), ("a", "c")]) == [("a", "b"), ("a", "c")]


def test_matches_flat_read_legacy_keys_and_name_a_missing_pair(tmp_path):
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as fd:
        for key, m in ((io.names_to_pair("q/a.jpg", "db/b.jpg"), [1, -1]),
                       (io.names_to_pair_old("q/a.jpg", "db/c.jpg"), [-1, 0]),
                       (io.names_to_pair("db/d.jpg", "q/a.jpg"), [0, 1])):
            fd[f"{key}/matches0"] = np.array(m, np.int16)
            fd[f"{key}/matching_scores0"] = np.array([0.5, 0.5], np.float16)
    pairs = [("q/a.jpg", "db/b.jpg"), ("q/a.jpg", "db/c.jpg"), ("q/a.jpg", "db/d.jpg")]
    owner, idx0, idx1, _ = io.read_matches_flat(path, pairs)
    assert owner.tolist() == [0, 1, 2, 2]
    assert idx0.tolist() == [0, 1, 0, 1] and idx1.tolist() == [1, 0, 0, 1]  # d's stored reversed
    with pytest.raises(KeyError, match=r"Pair \(q/a.jpg, db/e.jpg\) is not in the matches file"):
        io.read_matches_flat(path, [*pairs, ("q/a.jpg", "db/e.jpg")])


def test_matches_flat_equal_read_matches_pair_by_pair(tmp_path):
    """The low-level fast path of read_matches_flat gives read_matches' arrays: both
    orientations, an image without keypoints, and a pair lacking its scores (an error)."""
    rng = np.random.default_rng(0)
    path = tmp_path / "matches.h5"
    pairs = []
    with h5py.File(path, "w") as fd:
        for i in range(12):
            a, b = f"q/{i}.jpg", f"db/{i % 5}.jpg"
            n = 0 if i == 4 else int(rng.integers(1, 40))
            m = np.where(rng.random(n) < 0.6, rng.integers(0, 30, n), -1).astype(np.int16)
            key = io.names_to_pair(*((b, a) if i % 3 == 0 else (a, b)))  # a third reversed
            fd[f"{key}/matches0"] = m
            fd[f"{key}/matching_scores0"] = rng.random(n).astype(np.float16)
            pairs.append((a, b))
        fd["q-x.jpg/db-y.jpg/matches0"] = np.zeros(3, np.int16)
    owner, idx0, idx1, scores = io.read_matches_flat(path, pairs, min_score=0.2)
    for i, (a, b) in enumerate(pairs):
        m, s = io.read_matches(path, a, b)
        keep = s >= 0.2
        np.testing.assert_array_equal(np.stack([idx0, idx1], -1)[owner == i], m[keep])
        np.testing.assert_array_equal(scores[owner == i], s[keep].astype(np.float32))
    assert (owner == 4).sum() == 0
    with pytest.raises(FormatError, match=r"Pair \(q/x.jpg, db/y.jpg\) .* lacks"):
        io.read_matches_flat(path, [("q/x.jpg", "db/y.jpg")])


def test_appender_writes_what_h5py_create_dataset_writes(tmp_path):
    """The appender's low-level writes give the datasets, types, name encodings and creation
    properties that h5py's create_group / create_dataset give (what hloc then reads)."""
    rng = np.random.default_rng(0)
    items = {"q/a.jpg/map/b.jpg": {"matches0": rng.integers(-1, 9, 30).astype(np.int16),
                                   "matching_scores0": rng.random(30).astype(np.float16)},
             "img/é.jpg": {"keypoints": rng.random((5, 2)).astype(np.float32),
                           "image_size": np.array([640, 480]), "flag": np.array([True, False]),
                           "empty": np.zeros((0, 2), np.float32), "scalar": np.float64(3.5)}}
    ours = tmp_path / "ours.h5"
    with io.H5Appender(ours, ["keypoints"]) as out:
        for name, datasets in items.items():
            out.add(name, datasets, {"keypoints": {"uncertainty": 0.5}})
    with h5py.File(tmp_path / "h5py.h5", "w") as fd:
        for name, datasets in items.items():
            group = fd.create_group(name)
            for key, value in datasets.items():
                group.create_dataset(key, data=value)
        fd["img/é.jpg/keypoints"].attrs["uncertainty"] = 0.5

    def entries(fd):
        found = {}
        fd.visititems(lambda name, obj: found.__setitem__(name, obj))
        return found

    with h5py.File(ours) as a, h5py.File(tmp_path / "h5py.h5") as b:
        got, want = entries(a), entries(b)
        assert list(got) == list(want) and len(want) == 13
        for name, obj in want.items():
            assert a.id.links.get_info(name.encode()).cset == b.id.links.get_info(name.encode()).cset
            if isinstance(obj, h5py.Dataset):
                mine = got[name]
                assert mine.id.get_type() == obj.id.get_type() and mine.shape == obj.shape
                assert np.array_equal(mine[()], obj[()]) and dict(mine.attrs) == dict(obj.attrs)
                p, q = mine.id.get_create_plist(), obj.id.get_create_plist()
                for prop in ("get_fill_time", "get_obj_track_times", "get_layout", "get_alloc_time"):
                    assert getattr(p, prop)() == getattr(q, prop)(), (name, prop)
            else:
                assert isinstance(got[name], h5py.Group)
