"""Side-information file: radio descriptors (LaMAR recipe, past-only queries), poses, headings,
COLMAP source, and the loader's errors."""
import math
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch

from gcsa_hloc import side_info
from gcsa_hloc.capture import Capture, ImageRecord, RadioMeasurements
from gcsa_hloc.triangulation import reconstruction_from_images
from gcsa_hloc.geometry import camera_heading
from gcsa_hloc.side_info import DELTA_MAX, load_side_info, radio_descriptors, radio_distance

CAM = pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50, 50, 32, 24])


def record(name: str, sub: str, t: int) -> ImageRecord:
    return ImageRecord(name, Path(name), "s", sub, t, f"{sub}/cam", f"{sub}/cam", CAM, None, None)


def radios(rows) -> RadioMeasurements:
    sub, t, kind, src, rssi, freq = map(np.asarray, zip(*rows))
    return RadioMeasurements(sub, t.astype(np.int64), kind, src, rssi.astype(float), freq.astype(float))


def test_radio_distance_formula():
    assert radio_distance(np.array([-50.0]), np.array([2400.0]))[0] == pytest.approx(
        10 ** ((27.55 - 20 * math.log10(2400) + 50) / 20))
    assert radio_distance(np.array([-120.0]), np.array([2400.0]))[0] == DELTA_MAX


def test_windows_past_only_and_closest():
    s = 1_000_000
    rows = [
        ("A", 95 * s, "wifi", "ap1", -40, 2412), ("A", 95 * s, "wifi", "ap2", -50, 2412),  # t - 5 s
        ("A", 102 * s, "wifi", "ap3", -60, 5180),  # t + 2 s: closer, but in the future
        ("A", 88 * s, "bt", "b1", -70, 2400),  # t - 12 s: outside the window
        ("A", 101 * s, "bt", "b1", -65, 2400),  # t + 1 s
        ("A", 97 * s, "bt", "b2", -75, 2400), ("A", 99 * s, "bt", "b2", -55, 2400),  # closest: 99
        ("B", 100 * s, "wifi", "ap4", -30, 2412),  # another subsession: never used for A
    ]
    meas = radios(rows)
    vocab = side_info.radio_vocabulary([meas])
    assert vocab == ["bt:b1", "bt:b2", "wifi:ap1", "wifi:ap2", "wifi:ap3", "wifi:ap4"]
    recs = [record("db.jpg", "A", 100 * s), record("q.jpg", "A", 100 * s), record("none.jpg", "C", 0)]
    desc = radio_descriptors(recs, np.array([False, True, False]), meas, vocab, 10.0)
    d = dict(zip(vocab, range(6)))

    def dist(rssi, f):
        return float(radio_distance(np.array([rssi], float), np.array([f], float))[0])

    db, q = desc[0], desc[1]
    assert db[d["wifi:ap3"]] == pytest.approx(dist(-60, 5180))  # db: closest scan either side
    assert db[d["wifi:ap1"]] == DELTA_MAX and db[d["wifi:ap4"]] == DELTA_MAX
    assert db[d["bt:b1"]] == pytest.approx(dist(-65, 2400))
    assert q[d["wifi:ap1"]] == pytest.approx(dist(-40, 2412))  # query: past scan only
    assert q[d["wifi:ap2"]] == pytest.approx(dist(-50, 2412))
    assert q[d["wifi:ap3"]] == DELTA_MAX
    assert q[d["bt:b1"]] == DELTA_MAX  # the future one is excluded, the past one too old
    assert q[d["bt:b2"]] == pytest.approx(dist(-55, 2400)) == db[d["bt:b2"]]
    assert (desc[2] == DELTA_MAX).all()


def brute_force_radio(rec: ImageRecord, meas: RadioMeasurements, vocab: list[str], past: bool) -> np.ndarray:
    """Reference recipe written out loop by loop."""
    out = np.full(len(vocab), DELTA_MAX, np.float32)
    col = {v: i for i, v in enumerate(vocab)}
    mine = [i for i in range(len(meas)) if meas.subsession[i] == rec.subsession]

    def ok(t):
        dt = rec.timestamp - t
        return (0 <= dt <= 10_000_000) if past else abs(dt) <= 10_000_000

    scans = sorted({int(meas.timestamp[i]) for i in mine if meas.kind[i] == "wifi" and ok(meas.timestamp[i])})
    if scans:
        best = min(scans, key=lambda t: (abs(rec.timestamp - t), t))
        for i in mine:
            if meas.kind[i] == "wifi" and meas.timestamp[i] == best:
                j = col[f"wifi:{meas.source[i]}"]
                out[j] = min(out[j], radio_distance(meas.rssi[i:i + 1], meas.freq_mhz[i:i + 1])[0])
    for src in {meas.source[i] for i in mine if meas.kind[i] == "bt"}:
        cand = [i for i in mine if meas.kind[i] == "bt" and meas.source[i] == src and ok(meas.timestamp[i])]
        if cand:
            i = min(cand, key=lambda i: (abs(rec.timestamp - meas.timestamp[i]), meas.timestamp[i]))
            out[col[f"bt:{src}"]] = radio_distance(meas.rssi[i:i + 1], meas.freq_mhz[i:i + 1])[0]
    return out


@pytest.fixture(scope="module")
def tiny_side(tiny_scene, tmp_path_factory) -> Path:
    return side_info.main(tiny_scene, tmp_path_factory.mktemp("side") / "side_info.h5")


def test_tiny_scene_file(tiny_scene, tiny_side):
    capture = Capture(tiny_scene)
    with h5py.File(tiny_side, "r") as fd:
        vocab = [v.decode() if isinstance(v, bytes) else v for v in fd.attrs["radio_vocabulary"]]
    all_radios = [capture.session(s).radios() for s in capture.session_ids]
    expected = sorted({f"{k}:{s}" for r in all_radios for k, s in zip(r.kind, r.source)})
    assert vocab == expected  # shared vocabulary of database and query sessions
    query_sessions = [capture.session(s) for s in capture.session_ids if capture.session(s).is_query]
    assert query_sessions
    for sid in capture.session_ids:
        session = capture.session(sid)
        records = session.query_images() if session.is_query else session.images()
        side = load_side_info(tiny_side, [r.name for r in records])
        for i, r in enumerate(records):
            ref = brute_force_radio(r, session.radios(), vocab, session.is_query)
            np.testing.assert_allclose(side.radio[i].numpy(), ref, rtol=1e-5)
            if session.is_query:  # no pose, no heading by default
                assert not side.has_pose[i] and not side.has_heading[i]
            else:
                np.testing.assert_allclose(side.cam_to_world[i].numpy(), r.cam_to_world, atol=1e-5)
                assert float(side.heading[i]) == pytest.approx(
                    float(camera_heading(torch.tensor(r.cam_to_world))), abs=1e-6)
            K = np.asarray(r.camera.calibration_matrix())
            assert side.intrinsics[i].tolist() == pytest.approx([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        assert side.has_radio.any()
    # the synthetic scene has radioless query subsessions: they load as "no radio"
    q_names = [r.name for s in query_sessions for r in s.query_images()]
    assert not load_side_info(tiny_side, q_names).has_radio.all()


def test_query_poses_option_and_colmap_model(tiny_scene, tmp_path):
    capture = Capture(tiny_scene)
    qs = next(capture.session(s) for s in capture.session_ids if capture.session(s).is_query)
    path = side_info.main(tiny_scene, tmp_path / "gt.h5", sessions=[qs.id], query_poses="gt")
    recs = qs.query_images()
    side = load_side_info(path, [r.name for r in recs])
    assert side.has_pose.all()
    np.testing.assert_allclose(side.cam_to_world[0].numpy(), recs[0].cam_to_world, atol=1e-5)

    db = capture.session("map").images()
    model = tmp_path / "model"
    model.mkdir()
    reconstruction_from_images(db).write(str(model))
    path = side_info.main(None, tmp_path / "colmap.h5", db_model=model)
    side = load_side_info(path, [r.name for r in db])
    assert side.has_pose.all() and not side.has_radio.any() and side.vocabulary == []
    np.testing.assert_allclose(side.cam_to_world.numpy(), np.stack([r.cam_to_world for r in db]), atol=1e-4)


def test_poses_stay_float64_to_the_3m_cut(tmp_path):
    """Two cameras at one place, 3 m + 1e-8 apart in height: exactly, beyond the 3 m cut. A
    pose read into float32 rounds the gap to 3.0 and keeps the pair at overlap 1."""
    from gcsa_hloc.affinity import positional_db

    low, high = np.eye(4), np.eye(4)
    low[:3, 3], high[:3, 3] = [12.3, -4.56, 0.0], [12.3, -4.56, 3.0 + 1e-8]
    entries = {"a.jpg": side_info.pose_entry(low), "b.jpg": side_info.pose_entry(high)}
    path = side_info.write_side_info(tmp_path / "side.h5", entries, [], 5.0)
    side = load_side_info(path, ["a.jpg", "b.jpg"])
    assert side.cam_to_world.dtype == torch.float64
    assert torch.equal(side.cam_to_world[1], torch.from_numpy(high))
    overlap = positional_db(side.cam_to_world[None], side.has_pose[None])[0]
    assert overlap[0, 1] == 0.0 and overlap[0, 0] == 1.0
    high[2, 3] = 3.0 - 1e-8  # within the cut: the same place, full overlap
    side = load_side_info(side_info.write_side_info(
        tmp_path / "side2.h5", {**entries, "b.jpg": side_info.pose_entry(high)}, [], 5.0),
        ["a.jpg", "b.jpg"])
    assert float(positional_db(side.cam_to_world[None], side.has_pose[None])[0, 0, 1]) == 1.0


def test_loader_errors(tiny_side, tmp_path):
    with pytest.raises(KeyError, match="lacks 1 image.*nope.jpg"):
        load_side_info(tiny_side, ["nope.jpg"])
    with pytest.raises(FileNotFoundError):
        load_side_info(tmp_path / "missing.h5", ["a"])
    with pytest.raises(ValueError, match="scene"):
        side_info.main(None, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


def test_shuffled_query_radio_is_a_seeded_permutation():
    from gcsa_hloc.side_info import shuffle_radio

    entries = {f"q{i}": {"radio": np.full(3, float(i))} for i in range(20)}
    entries["map"] = {"radio": np.zeros(3)}
    names = [f"q{i}" for i in range(20)]
    shuffle_radio(entries, names, seed=1)
    got = [float(entries[n]["radio"][0]) for n in names]
    assert sorted(got) == list(range(20)) and got != list(range(20))
    assert float(entries["map"]["radio"][0]) == 0.0  # only the named images move
    again = {f"q{i}": {"radio": np.full(3, float(i))} for i in range(20)}
    shuffle_radio(again, names, seed=1)
    assert [float(again[n]["radio"][0]) for n in names] == got


def test_a_negative_shuffle_seed_is_one_line(tmp_path, tiny_scene):
    from gcsa_hloc import side_info

    with pytest.raises(SystemExit, match=r"^error: --shuffle_query_radio must be >= 0"):
        side_info.cli(["--scene_dir", str(tiny_scene), "--output", str(tmp_path / "s.h5"),
                       "--shuffle_query_radio", "-1"])
    assert not (tmp_path / "s.h5").exists()
