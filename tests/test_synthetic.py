"""Tests of the synthetic LaMAR scene generator: layout, determinism, rendering, radios, CLI."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from gcsa_hloc import synthetic
from gcsa_hloc.geometry import fundamental_matrix, invert_pose, pose_matrix, sampson_error_sq

# A very small scene for tests that generate their own (a few seconds each).
MICRO = dict(
    floors=2,
    rooms_per_floor=1,
    designs=1,
    furniture_per_room=2,
    map_phone_subsessions=2,
    map_hololens_subsessions=1,
    map_phone_frames_per_room=2,
    map_rig_frames_per_room=1,
    query_phone_subsessions=2,
    query_hololens_subsessions=1,
    phone_queries=2,
    hololens_queries=2,
    query_rooms_per_subsession=1,
    image_size=96,
    texture_res=30.0,
)
SESSIONS = ("map", "query_val_phone", "query_val_hololens")
MAC_RE = re.compile(r"^[0-9a-f]{2}(:[0-9a-f]{2}){5}$")
BT_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}:\d+:\d+$")


def rows(path: Path) -> list[list[str]]:
    """Fields of the data lines of a LaMAR text file (comments and blank lines skipped)."""
    out = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            out.append([f.strip() for f in line.split(",")])
    return out


def poses(path: Path) -> dict[tuple[int, str], np.ndarray]:
    return {(int(r[0]), r[1]): pose_matrix(np.array(r[2:6], float), np.array(r[6:9], float))
            for r in rows(path)}


def camera_poses(sdir: Path, gt: bool) -> dict[str, np.ndarray]:
    """{image path: T_world<-cam} through the rig where the trajectory key is a rig."""
    traj = poses(sdir / ("proc/alignment_trajectories.txt" if gt else "trajectories.txt"))
    rigs = {}
    if (sdir / "rigs.txt").exists():
        for r in rows(sdir / "rigs.txt"):
            rigs[(r[0], r[1])] = pose_matrix(np.array(r[2:6], float), np.array(r[6:9], float))
    out = {}
    for ts, cam, path in rows(sdir / "images.txt"):
        ts = int(ts)
        if (ts, cam) in traj:
            out[path] = traj[ts, cam]
        else:
            rig = [(r, T) for (r, c), T in rigs.items() if c == cam and (ts, r) in traj]
            assert len(rig) == 1, f"{cam} at {ts} has no trajectory pose"
            out[path] = traj[ts, rig[0][0]] @ rig[0][1]
    return out


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def micro_scenes(tmp_path_factory):
    base = tmp_path_factory.mktemp("micro")
    a = synthetic.generate(base / "a", preset="tiny", seed=3, **MICRO)
    b = synthetic.generate(base / "b", preset="tiny", seed=3, num_workers=1, **MICRO)
    c = synthetic.generate(base / "c", preset="tiny", seed=4, **MICRO)
    return a, b, c


def test_determinism(micro_scenes):
    a, b, c = (all_files(r) for r in micro_scenes)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []  # same seed (and any worker count): same bytes
    jpgs_a = {v for k, v in a.items() if k.endswith(".jpg")}
    jpgs_c = {v for k, v in c.items() if k.endswith(".jpg")}
    assert jpgs_a and not jpgs_a & jpgs_c  # another seed: other images
    for f in ("sessions/map/wifi.txt", "sessions/map/trajectories.txt"):
        assert a[f] != c[f]


def test_layout(tiny_scene):
    root = tiny_scene / "sessions"
    assert sorted(p.name for p in root.iterdir()) == sorted(SESSIONS)
    for sid in SESSIONS:
        s = root / sid
        for f in ("sensors.txt", "images.txt", "trajectories.txt", "wifi.txt", "bt.txt",
                  "proc/subsessions.txt"):
            assert (s / f).is_file(), f"{sid}/{f}"
        subs = (s / "proc/subsessions.txt").read_text().splitlines()
        assert subs and len(set(subs)) == len(subs)
        sensors = {r[0]: r for r in rows(s / "sensors.txt")}
        rigs = {r[0] for r in rows(s / "rigs.txt")} if (s / "rigs.txt").exists() else set()
        assert not rigs & set(sensors)
        for sid_, r in sensors.items():
            assert sid_.split("/")[0] in subs
            if r[2] == "camera":
                assert r[3] == "PINHOLE" and len(r) == 10
                assert re.fullmatch(r"\d+", r[4]) and re.fullmatch(r"\d+", r[5])
        for ts, dev, *_ in rows(s / "trajectories.txt"):
            assert int(ts) >= 0 and (dev in sensors or dev in rigs)
        for ts, cam, path in rows(s / "images.txt"):
            assert cam in sensors and path.startswith(cam.split("/")[0] + "/images/")
            assert (s / "raw_data" / path).is_file()
        for r in rows(s / "wifi.txt"):
            assert len(r) == 8 and r[1] == f"{r[1].split('/')[0]}/wifi_sensor"
            assert r[1].split("/")[0] in subs and MAC_RE.match(r[2])
            assert int(r[3]) in (2412000, 2437000, 2462000) or int(r[3]) >= 5180000
            float(r[4]), int(r[6]), int(r[7])
            assert int(r[6]) <= int(r[7]) == int(r[0])
        for r in rows(s / "bt.txt"):
            assert len(r) == 5 and r[1] == f"{r[1].split('/')[0]}/bt_sensor"
            assert BT_RE.match(r[2]) and -100 < float(r[3]) < 0
        if sid == "map":
            assert len(subs) >= 3 and not (s / "queries.txt").exists()
            assert {x[:3] for x in subs} == {"ios", "hl_"}
        else:
            text = (s / "queries.txt").read_text()
            lines = text.splitlines()
            assert text.endswith("\n") and all(re.fullmatch(r"\d+, \S+", x) for x in lines)
            keys = [(int(x.split(", ")[0]), x.split(", ")[1]) for x in lines]
            assert keys == sorted(keys)
            traj, gt = poses(s / "trajectories.txt"), poses(s / "proc/alignment_trajectories.txt")
            assert set(keys) == set(traj) == set(gt)
            if "hololens" in sid:
                assert {k[1] for k in keys} <= rigs


def test_device_specifics(tiny_scene):
    root = tiny_scene / "sessions"
    phone = rows(root / "query_val_phone/sensors.txt")
    assert any(re.search(r"/cam_phone_\d+$", r[0]) for r in phone)  # per-frame intrinsics
    hl = root / "query_val_hololens"
    images = rows(hl / "images.txt")
    per_ts = {}
    for ts, cam, _ in images:
        per_ts.setdefault(ts, []).append(cam)
    assert any(len(v) == 1 for v in per_ts.values()) and any(len(v) == 2 for v in per_ts.values())
    for sid in ("query_val_phone", "query_val_hololens"):
        subs = (root / sid / "proc/subsessions.txt").read_text().split()
        with_radio = {r[1].split("/")[0] for r in rows(root / sid / "wifi.txt")}
        assert with_radio and with_radio < set(subs)  # some subsessions without radios
    # HoloLens images are grayscale and portrait, phone images colour and landscape
    ts, cam, path = images[0]
    im = cv2.imread(str(hl / "raw_data" / path), cv2.IMREAD_UNCHANGED)
    assert im.ndim == 2 and im.shape[0] > im.shape[1]
    ts, cam, path = rows(root / "query_val_phone/images.txt")[0]
    im = cv2.imread(str(root / "query_val_phone/raw_data" / path), cv2.IMREAD_UNCHANGED)
    assert im.ndim == 3 and im.shape[1] > im.shape[0] and im.std(-1).mean() > 1


def test_rooms_and_truth(tiny_scene):
    desc = synthetic.load_scene_description(tiny_scene)
    p = desc["params"]
    rooms = {(r["floor"], r["room"]): r for r in desc["rooms"]}
    image_rooms = synthetic.load_image_rooms(tiny_scene)
    for sid in SESSIONS:
        sdir = tiny_scene / "sessions" / sid
        cams = camera_poses(sdir, gt=sid != "map")
        assert len(cams) == len(rows(sdir / "images.txt"))
        for path, T in cams.items():
            floor, room = image_rooms[f"{sid}/raw_data/{path}"]
            box = rooms[floor, room]
            lo, size = np.array(box["origin"]), np.array(box["size"])
            c = T[:3, 3]
            assert np.all(c > lo) and np.all(c < lo + size), path
            assert p["camera_height_min"] - 0.1 < c[2] - lo[2] < p["camera_height_max"] + 0.1
            assert abs(T[2, 2]) < np.sin(np.deg2rad(p["max_pitch_deg"] + p["rig_yaw_deg"]))
    # every floor and room appears in the map with several images
    counts = {}
    for name, fr in image_rooms.items():
        if name.startswith("map/"):
            counts[fr] = counts.get(fr, 0) + 1
    assert set(counts) == set(rooms) and min(counts.values()) >= 4


def test_odometry_drifts_but_keeps_local_motion(tiny_scene):
    for sid in ("query_val_phone", "query_val_hololens"):
        sdir = tiny_scene / "sessions" / sid
        odo, gt = poses(sdir / "trajectories.txt"), poses(sdir / "proc/alignment_trajectories.txt")
        keys = sorted(gt)
        off = [np.linalg.norm(odo[k][:3, 3] - gt[k][:3, 3]) for k in keys]
        assert np.median(off) > 0.5  # a different (local) frame
        for k0, k1 in zip(keys[:-1], keys[1:]):
            if k0[1].split("/")[0] != k1[1].split("/")[0]:
                continue
            rel_o = invert_pose(odo[k0]) @ odo[k1]
            rel_g = invert_pose(gt[k0]) @ gt[k1]
            dt = (k1[0] - k0[0]) / 1e6
            assert np.linalg.norm(rel_o[:3, 3] - rel_g[:3, 3]) < 0.05 + 0.05 * dt


def test_radio_floor_separation(tiny_scene):
    desc = synthetic.load_scene_description(tiny_scene)
    src_floor = {r["id"]: r["floor"] for r in desc["radios"]}
    sdir = tiny_scene / "sessions" / "map"
    image_rooms = synthetic.load_image_rooms(tiny_scene)
    # floor of the device at each image time, per subsession
    times = {}
    for ts, cam, path in rows(sdir / "images.txt"):
        times.setdefault(cam.split("/")[0], []).append(
            (int(ts), image_rooms[f"map/raw_data/{path}"][0]))
    same, other, strongest = [], [], {}
    for r in rows(sdir / "wifi.txt") + rows(sdir / "bt.txt"):
        sub = r[1].split("/")[0]
        t = np.array([x[0] for x in times[sub]])
        i = int(np.argmin(np.abs(t - int(r[0]))))
        if abs(t[i] - int(r[0])) > 1e6:
            continue  # device between rooms
        rssi = float(r[4] if len(r) == 8 else r[3])
        on_floor = src_floor[r[2]] == times[sub][i][1]
        (same if on_floor else other).append(rssi)
        if len(r) == 8 and rssi > strongest.get((r[0], r[1]), (-999, None))[0]:
            strongest[r[0], r[1]] = (rssi, on_floor)
    assert len(same) > 20 and len(other) > 5
    assert np.mean(same) > np.mean(other) + 5  # other floors: weaker despite the detection floor
    assert np.mean([v[1] for v in strongest.values()]) > 0.9  # strongest AP of a scan: own floor
    assert min(same + other) >= desc["params"]["detection_floor_dbm"]


def test_render_photometric_consistency():
    params = synthetic.resolve_params("tiny", furniture_per_room=0, posters_per_room=1)
    b = synthetic.build(params, seed=0)
    K = np.array([[150.0, 0, 80], [0, 150, 60], [0, 0, 1]])
    room = b.rooms[0]
    c = room.origin + np.array([1.5, 3.0, 1.5])
    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = synthetic.look_rotation(0.0), c
    T1[:3, :3] = synthetic.look_rotation(np.deg2rad(20), np.deg2rad(5))
    T1[:3, 3] = c + np.array([0.6, -0.5, 0.1])
    img0, depth0 = synthetic.render(b, 0, K, T0, 160, 120)
    img1, depth1 = synthetic.render(b, 0, K, T1, 160, 120)
    assert img0.std() > 0.05  # textured
    v, u = np.mgrid[0:120, 0:160]
    pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1).reshape(-1, 3).astype(float)
    X = (pix @ np.linalg.inv(K).T) * depth0.reshape(-1, 1)
    Xw = X @ T0[:3, :3].T + T0[:3, 3]
    X1 = (Xw - T1[:3, 3]) @ T1[:3, :3]
    uv1 = X1 @ K.T
    uv1 = uv1[:, :2] / uv1[:, 2:]
    col, row = np.floor(uv1[:, 0]).astype(int), np.floor(uv1[:, 1]).astype(int)
    ok = (X1[:, 2] > 0) & (col >= 0) & (col < 160) & (row >= 0) & (row < 120)
    ok[ok] &= np.abs(depth1[row[ok], col[ok]] - X1[ok, 2]) < 0.02  # not occluded
    assert ok.mean() > 0.3
    a = img0.reshape(-1, 3)[ok]
    bb = img1[row[ok], col[ok]]
    err = np.abs(a - bb).mean()
    shuffled = np.abs(a - np.roll(bb, 37, 0)).mean()
    assert err < 0.35 * shuffled, (err, shuffled)


def test_look_rotation_convention():
    R = synthetic.look_rotation(np.pi / 2)  # heading +y: forward +y, right +x, down -z
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1)


def test_every_cli_flag_reaches_the_parameters(monkeypatch, tmp_path):
    seen = {}

    def fake_generate(root, preset, seed, overwrite=False, num_workers=None, **overrides):
        seen.update(synthetic.resolve_params(preset, **overrides), root=root, seed=seed)
        return root

    monkeypatch.setattr(synthetic.scene, "generate", fake_generate)
    defaults = synthetic.PRESETS["default"]
    argv = ["--output", str(tmp_path), "--preset", "tiny", "--seed", "7"]
    expected = {}
    for k, v in defaults.items():
        new = v + 1 if isinstance(v, int) else v * 1.5 + 0.25
        argv += [f"--{k}", str(new)]
        expected[k] = new
    synthetic.cli(argv)
    assert seen["seed"] == 7 and seen["root"] == tmp_path
    assert {k: seen[k] for k in expected} == expected
    with pytest.raises(SystemExit):
        synthetic.cli(["--output", str(tmp_path), "--preset", "nope"])
    with pytest.raises(ValueError, match="no_such_param"):
        synthetic.resolve_params("tiny", no_such_param=1)


def test_overrides_take_effect(tmp_path):
    over = dict(MICRO, floors=1, rooms_per_floor=2, designs=2, image_size=128, phone_queries=3,
                hololens_queries=1, query_hololens_subsessions=1, map_phone_subsessions=1,
                map_hololens_subsessions=2, wifi_aps_per_floor=2, bt_beacons_per_floor=1,
                radioless_query_subsessions=0)
    root = synthetic.cli(["--output", str(tmp_path / "s"), "--preset", "tiny"]
                          + [f"--{k}={v}" for k, v in over.items()])
    s = root / "sessions"
    rooms = synthetic.load_image_rooms(root)
    assert {fr for fr in rooms.values()} == {(0, 0), (0, 1)}
    subs = (s / "map/proc/subsessions.txt").read_text().split()
    assert sum(x.startswith("ios") for x in subs) == 1
    assert sum(x.startswith("hl_") for x in subs) == 2
    assert len(rows(s / "query_val_phone/queries.txt")) == 3
    assert len(rows(s / "query_val_hololens/queries.txt")) == 1
    macs = {r[2] for sid in SESSIONS for r in rows(s / sid / "wifi.txt")}
    assert len(macs) <= 2 * 2  # 2 APs, one 2.4 and one 5 GHz BSSID each
    assert len({r[2] for sid in SESSIONS for r in rows(s / sid / "bt.txt")}) == 1
    for sid in ("query_val_phone", "query_val_hololens"):  # no radioless subsession
        assert {r[1].split("/")[0] for r in rows(s / sid / "wifi.txt")} == set(
            (s / sid / "proc/subsessions.txt").read_text().split())
    ts, cam, path = rows(s / "map/images.txt")[-1]
    im = cv2.imread(str(s / "map/raw_data" / path), cv2.IMREAD_UNCHANGED)
    assert max(im.shape[:2]) == 128
    assert json.loads((root / "synthetic_scene.json").read_text())["params"]["floors"] == 1
    with pytest.raises(FileExistsError):
        synthetic.generate(root, preset="tiny", **MICRO)


def test_design_copies_are_turned_so_their_matches_fail_the_true_geometry():
    """Two copies of a design look the same from matching viewpoints, but those viewpoints differ
    by a rotation: pixel-identical matches x' = x then have large Sampson errors under the true
    relative pose (with a pure translation they would have none and labels would accept them)."""
    params = synthetic.resolve_params("tiny", posters_per_room=0)
    b = synthetic.build(params, seed=0)
    first, copy = [r for r in b.rooms if r.design == 0]
    assert first.floor != copy.floor and first.turns != copy.turns
    K = np.array([[150.0, 0, 80], [0, 150, 60], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = synthetic.look_rotation(np.deg2rad(30), np.deg2rad(3))
    T[:3, 3] = first.origin + np.array([2.0, 1.5, 1.4])
    T_copy = copy.world_from_local() @ first.local_pose(T)
    assert np.all(T_copy[:3, 3] > copy.origin) and np.all(T_copy[:3, 3] < copy.origin + copy.size)
    img, _ = synthetic.render(b, b.rooms.index(first), K, T, 160, 120)
    img_copy, _ = synthetic.render(b, b.rooms.index(copy), K, T_copy, 160, 120)
    assert np.abs(img - img_copy).max() < 1e-4
    v, u = np.mgrid[0:120:8, 0:160:8]
    x = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], -1).astype(float)
    err = sampson_error_sq(fundamental_matrix(K, K, T, T_copy), x, x)
    assert np.median(err) > 10 * 12.0  # tau^2 of the labels
    # the same test with a pure translation between the viewpoints accepts every match
    T_shift = T.copy()
    T_shift[:3, 3] += copy.origin - first.origin
    assert np.median(sampson_error_sq(fundamental_matrix(K, K, T, T_shift), x, x)) < 1e-6


def test_row_extrema_of_three_columns_equal_numpys_reductions():
    from gcsa_hloc.synthetic.render import _max3, _min3

    rng = np.random.default_rng(0)
    a = rng.standard_normal((1000, 3)).astype(np.float32)
    a[::7, 1] = a[::7, 0]  # ties
    a[5] = [np.inf, -np.inf, 0.0]
    a[9, 2] = -0.0
    assert np.array_equal(_max3(a), a.max(1)) and np.array_equal(_min3(a), a.min(1))
    assert _max3(a).dtype == a.dtype
