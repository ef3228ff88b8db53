"""LaMAR Capture reader on a hand-written fixture with the real data's quirks, on malformed
copies of it, and on the generated tiny synthetic scene."""
import shutil
from pathlib import Path

import numpy as np
import pytest

from gcsa_hloc import capture
from gcsa_hloc.capture import Capture, RadioMeasurements
from gcsa_hloc.triangulation import reconstruction_from_images
from gcsa_hloc.errors import FormatError
from helpers import replace_line

FIXTURE = Path(__file__).parent / "fixtures" / "lamar_quirks"
IOS = "ios_2022-01-25_14.34.24_002"
HL = "hl_2020-12-13-10-20-31-544.000"
HLQ = "hl_2020-12-13-10-20-31-544.001"
IOSQ = "ios_2022-02-01_10.00.00_000"

RZ90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
RZ180 = np.diag([-1.0, -1.0, 1.0])


def pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def quirks() -> Capture:
    return Capture(FIXTURE)


@pytest.fixture
def scene_copy(tmp_path) -> Path:
    """A writable copy of the fixture scene."""
    root = tmp_path / "scene"
    shutil.copytree(FIXTURE, root)
    return root


def by_name(records):
    return {r.name: r for r in records}


def test_not_a_scene(tmp_path):
    (tmp_path / "map").mkdir()
    with pytest.raises(FormatError, match="not a LaMAR scene"):
        Capture(tmp_path)


def test_sessions(quirks):
    assert quirks.session_ids == ["map", "query_phone", "query_val_hololens"]
    assert quirks.session("map") is quirks.session("map")
    with pytest.raises(KeyError, match="query_val_phone"):
        quirks.session("query_val_phone")
    assert quirks.session("query_val_hololens").is_rig
    assert not quirks.session("query_phone").is_rig


def test_sensors_and_cameras(quirks):
    sensors = quirks.session("map").sensors
    assert sensors[f"{IOS}/cam_phone_1000"].name == ""
    assert sensors[f"{IOS}/cam_phone_2000"].name == "iPhone 12"
    assert sensors[f"{HL}/hetrf"].name == "right front"
    assert sensors[f"{HL}/wifi_sensor"].sensor_type == "wifi"
    assert sensors[f"{HL}/wifi_sensor"].camera is None
    assert sensors[f"{IOS}/lidar"].camera is None
    assert f"{HL}/bt_sensor" not in sensors  # radio sensors may be undeclared
    records = by_name(quirks.session("map").images())
    cam = records[f"map/raw_data/{IOS}/images/2000.jpg"].camera
    assert (cam.model_name, cam.width, cam.height) == ("PINHOLE", 8, 8)
    assert list(cam.params) == [7, 7.5, 3.5, 4]
    cam = records[f"map/raw_data/{HL}/images/hetrf/1000.jpg"].camera
    assert cam.model_name == "OPENCV"
    assert list(cam.params) == [5, 5.5, 4, 4, 0.1, -0.01, 0.001, 0.002]
    assert records[f"map/raw_data/{HL}/images/hetlf/1000.jpg"].camera.model_name == "SIMPLE_RADIAL"


SPEC_MODELS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
    "OPENCV_FISHEYE": 8, "FULL_OPENCV": 12, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12,
}


def test_all_camera_models(tmp_path):
    path = tmp_path / "sensors.txt"
    lines = [
        f"cam_{m}, , camera, {m}, 640, 480, " + ", ".join(str(100 + i) for i in range(n))
        for m, n in SPEC_MODELS.items()
    ]
    path.write_text("\n".join(lines) + "\n")
    sensors = capture.read_sensors(path)
    for model, n in SPEC_MODELS.items():
        cam = sensors[f"cam_{model}"].camera
        assert cam.model_name == model
        assert list(cam.params) == [100 + i for i in range(n)]
        assert (cam.width, cam.height) == (640, 480)
    for model, n in SPEC_MODELS.items():
        path.write_text(f"# header\ncam, , depth, {model}, 640, 480, " + ", 1" * (n + 1) + "\n")
        with pytest.raises(FormatError, match=rf"sensors.txt:2: .*expected {n} parameters"):
            capture.read_sensors(path)


def test_map_poses_through_rig(quirks):
    records = by_name(quirks.session("map").images())
    assert sorted(records) == [r.name for r in quirks.session("map").images()]
    expected = {
        f"{IOS}/images/1000.jpg": pose(np.eye(3), [1, 2, 3]),
        f"{IOS}/images/2000.jpg": pose(RZ90, [4, 5, 6]),  # quaternion -2, 0, 0, -2
        f"{HL}/images/hetlf/1000.jpg": pose(RZ90, [10, 0, 1.5]),
        # T_w<-rig @ T_rig<-cam with rig Rx(180) + (0.1, 0, 0) and Ry(90) + (0, 0.2, 0)
        f"{HL}/images/hetrf/1000.jpg": pose([[0, 1, 0], [1, 0, 0], [0, 0, -1]], [10, 0.1, 1.5]),
        f"{HL}/images/hetll/1000.jpg": pose([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], [9.8, 0, 1.5]),
        f"{HL}/images/hetlf/1500.jpg": pose(RZ180, [11, 0, 1.5]),
    }
    assert sorted(records) == sorted(f"map/raw_data/{k}" for k in expected)
    for rel, T in expected.items():
        r = records[f"map/raw_data/{rel}"]
        np.testing.assert_allclose(r.cam_to_world, T, atol=1e-12, err_msg=rel)
        assert r.prior_cam_to_world is None  # map: trajectories.txt is ground truth
        assert r.path == FIXTURE / "sessions" / "map" / "raw_data" / rel
        assert r.path.is_file()
    r = records[f"map/raw_data/{HL}/images/hetrf/1000.jpg"]
    assert (r.session, r.subsession, r.timestamp) == ("map", HL, 1000)
    assert (r.sensor_id, r.key_id) == (f"{HL}/hetrf", f"{HL}/hetrig")
    r = records[f"map/raw_data/{IOS}/images/1000.jpg"]
    assert (r.subsession, r.sensor_id, r.key_id) == (IOS,) + (f"{IOS}/cam_phone_1000",) * 2


def test_trajectories_file(quirks):
    s = quirks.session("map")
    assert s.ground_truth_source == "trajectories.txt" and s.ground_truth_available()
    traj = s.trajectories
    assert len(traj) == 4
    assert traj.keys()[2] == (1000, f"{HL}/hetrig")  # the same timestamp in two subsessions
    assert traj.linenos.tolist() == [2, 5, 6, 7]
    assert np.isnan(traj.covariances[:2]).all()
    np.testing.assert_array_equal(traj.covariances[2], np.eye(6) * 1e-4)
    np.testing.assert_allclose(traj[(2000, f"{IOS}/cam_phone_2000")], pose(RZ90, [4, 5, 6]),
                               atol=1e-12)
    assert s.rigs[f"{HL}/hetrig"].keys() == {f"{HL}/hetlf", f"{HL}/hetrf", f"{HL}/hetll"}
    assert s.subsessions == [IOS, HL]


def test_query_val_rig_session(quirks):
    s = quirks.session("query_val_hololens")
    assert s.ground_truth_source == "proc/alignment_trajectories.txt"
    assert s.queries == [(200, f"{HLQ}/hetrig"), (300, f"{HLQ}/hetrig")]
    queries = s.query_images()
    # the rig at 300 is partial: only hetrf has an image
    assert [r.name for r in queries] == [
        f"query_val_hololens/raw_data/{HLQ}/images/hetlf/200.png",
        f"query_val_hololens/raw_data/{HLQ}/images/hetrf/200.png",
        f"query_val_hololens/raw_data/{HLQ}/images/hetrf/300.png",
    ]
    # ground truth from the alignment (rig Rz90 at (5, y, 1)), prior from the odometry
    expected = [([5, 5.45, 1], [0.45, 0, 0]), ([5, 5.55, 1], [0.55, 0, 0]),
                ([5, 6.05, 1], [1.05, 0, 0])]
    for r, (gt, prior) in zip(queries, expected):
        assert r.key_id == f"{HLQ}/hetrig"
        np.testing.assert_allclose(r.cam_to_world, pose(RZ90, gt), atol=1e-12)
        np.testing.assert_allclose(r.prior_cam_to_world, pose(np.eye(3), prior), atol=1e-12)
    assert len(s.images()) == 5
    assert all(r.cam_to_world is not None for r in s.images())
    assert s.alignment.covariances.shape == (3, 6, 6)
    assert len(s.radios()) == 0


def test_test_query_session_without_ground_truth(quirks):
    s = quirks.session("query_phone")
    assert not s.ground_truth_available() and s.ground_truth_source is None
    assert s.alignment is None and s.rigs == {}
    (q,) = s.query_images()
    assert q.name == f"query_phone/raw_data/{IOSQ}/images/20.jpg"
    assert q.key_id == f"{IOSQ}/cam_phone_20"
    assert q.cam_to_world is None
    np.testing.assert_allclose(q.prior_cam_to_world, pose(RZ90, [0.2, 0.1, 0]), atol=1e-12)
    assert list(q.camera.params) == [6.5, 6.5, 4, 4]
    assert [r.cam_to_world for r in s.images()] == [None, None]


def test_radios(quirks):
    radios = quirks.session("map").radios()
    assert isinstance(radios, RadioMeasurements)
    # sorted by subsession then timestamp; SSIDs with commas keep their name and scan times
    assert radios.subsession.tolist() == [HL] * 4 + [IOS] * 2
    assert radios.timestamp.tolist() == [1000, 1000, 1200, 1500, 2000, 2000]
    assert radios.kind.tolist() == ["wifi", "wifi", "bt", "wifi", "wifi", "bt"]
    assert radios.source.tolist() == [
        "0a:1b:2c:3d:4e:5f", "11:22:33:44:55:66", "01234567-89ab-cdef-0123-456789abcdef:1:2",
        "0a:1b:2c:3d:4e:5f", "aa:bb:cc:dd:ee:ff", "fedcba98-7654-3210-fedc-ba9876543210:0:0",
    ]
    assert radios.rssi.tolist() == [-60.5, -71, -70, -65, -80.25, -85.5]
    assert radios.freq_mhz.tolist() == [2412, 5180, 2400, 2400, 2400, 2400]
    assert radios.name.tolist() == [
        "Office, Guest, 5GHz", "", "beacon, lobby", "Office, Guest, 5GHz", "", ""
    ]
    assert radios.scan_start_us.tolist() == [990, 990, -1, -1, -1, -1]
    assert radios.scan_end_us.tolist() == [1000, 1000, -1, -1, -1, -1]
    ios = quirks.session("map").radios(IOS)
    assert ios.timestamp.tolist() == [2000, 2000] and set(ios.subsession) == {IOS}
    # a line that stops after the RSSI gets the default name and scan times
    phone = quirks.session("query_phone").radios()
    assert (phone.freq_mhz.tolist(), phone.name.tolist(), phone.scan_end_us.tolist()) == (
        [2437.0], [""], [-1])


def test_reconstruction_from_images(quirks):
    records = quirks.session("map").images()
    rec = reconstruction_from_images(records)
    assert rec.num_images() == 6
    assert rec.num_cameras() == 5  # hetlf at 1000 and 1500 share one camera
    images = {im.name: im for im in rec.images.values()}
    assert set(images) == {r.name for r in records}
    for r in records:
        im = images[r.name]
        np.testing.assert_allclose(im.projection_center(), r.cam_to_world[:3, 3], atol=1e-9)
        np.testing.assert_allclose(
            im.cam_from_world().matrix(), np.linalg.inv(r.cam_to_world)[:3], atol=1e-9
        )
        assert list(rec.cameras[im.camera_id].params) == list(r.camera.params)
    with pytest.raises(ValueError, match=r"images/10.jpg has no known pose"):
        reconstruction_from_images(quirks.session("query_phone").images())


def test_parsing_is_lazy_per_session_and_cached(scene_copy):
    replace_line(scene_copy / "sessions/query_phone/trajectories.txt", "cam_phone_10", "10, x")
    c = Capture(scene_copy)
    s = c.session("map")
    assert len(s.images()) == 6
    assert s.trajectories is s.trajectories
    with pytest.raises(FormatError, match="query_phone/trajectories.txt:1: expected 7 or 43"):
        c.session("query_phone").images()


MALFORMED = [
    # (file, line containing, replacement, expected message after "file:line: ")
    ("map/trajectories.txt", "cam_phone_2000", f"2000, {IOS}/cam_phone_2000, 1, 0, 0, 0, 4",
     "expected 7 or 43 numbers after timestamp and device id, got 5"),
    ("map/trajectories.txt", "cam_phone_2000", f"2000, {IOS}/cam_phone_2000, 1, 0, 0, 0, 4, 5, x",
     "expected numbers qw, qx, qy, qz, tx, ty, tz"),
    ("map/trajectories.txt", "cam_phone_2000", f"2000, {IOS}/cam_phone_2000, 0, 0, 0, 0, 4, 5, 6",
     "expected a non-zero quaternion"),
    ("map/trajectories.txt", "cam_phone_2000", f"2000.5, {IOS}/cam_phone_2000, 1, 0, 0, 0, 4, 5, 6",
     "expected an integer timestamp"),
    ("map/trajectories.txt", "cam_phone_2000", f"2000, {IOS}/cam_phone_9, 1, 0, 0, 0, 4, 5, 6",
     "is neither a sensor"),
    ("map/trajectories.txt", "cam_phone_2000", f"1000, {IOS}/cam_phone_1000, 1, 0, 0, 0, 4, 5, 6",
     "duplicate key"),
    ("map/trajectories.txt", "1500,",
     f"1500, {HL}/hetrig, 1, 0, 0, 1, 11, 0, 1.5, nan" + ", 0" * 35,
     "expected finite 36 covariance numbers"),
    ("map/sensors.txt", "cam_phone_2000", f"{IOS}/cam_phone_2000, , camera, PINHOLE, 8, 8, 7, 7",
     "expected 4 parameters for model PINHOLE, got 2"),
    ("map/sensors.txt", "cam_phone_2000", f"{IOS}/cam_phone_2000, , camera, PINHOL, 8, 8, 7, 7",
     "unknown camera model 'PINHOL'"),
    ("map/sensors.txt", "cam_phone_2000",
     f"{IOS}/cam_phone_2000, , camera, PINHOLE, 8.0, 8, 7, 7, 3, 4",
     "expected integer width and height"),
    ("map/sensors.txt", "hetll", f"{HL}/hetll, camera", "expected 'sensor_id, name, sensor_type"),
    ("map/rigs.txt", "hetll", f"{HL}/hetrig, {HL}/hetll, 1, 0, 1, 0, 0, 0.2",
     "(9 fields), got 8"),
    ("map/rigs.txt", "hetll", f"{HL}/hetrig, {HL}/hetzz, 1, 0, 1, 0, 0, 0.2, 0",
     "rig sensor 'hl_2020-12-13-10-20-31-544.000/hetzz' is not in sensors.txt"),
    ("map/images.txt", "hetll", f"1000, {HL}/hetll", "expected 'timestamp, sensor_id, image_path'"),
    ("map/images.txt", "hetll", f"1000, {HL}/wifi_sensor, {HL}/images/hetll/1000.jpg",
     "is not a camera in sensors.txt"),
    ("map/images.txt", "hetll", f"1000, {HL}/hetrf, {HL}/images/hetll/1000.jpg", "duplicate key"),
    ("map/wifi.txt", "11:22:33:44:55:66", f"1000, {HL}/wifi_sensor, 11:22:33:44:55:66, 5180000",
     "expected 'timestamp, sensor_id, mac_addr"),
    ("map/wifi.txt", "11:22:33:44:55:66",
     f"1000, {HL}/wifi_sensor, 11:22:33:44:55:66, 5.18e6, -71, , 990, 1000",
     "expected an integer frequency in kHz"),
    ("map/wifi.txt", "11:22:33:44:55:66",
     f"1000, {HL}/wifi_sensor, 11:22:33:44:55:66, 5180000, -71, , 990, soon",
     "expected an integer scan end time"),
    ("map/bt.txt", "1200", f"1200, {HL}/bt_sensor, 01234567-89ab-cdef-0123-456789abcdef:1:2, loud",
     "expected RSSI in dBm"),
    ("map/proc/subsessions.txt", IOS, f"{IOS}, {HL}", "expected one subsession id"),
    ("query_val_hololens/proc/alignment_trajectories.txt", "300,",
     f"300, {HLQ}/hetrig, 1, 0, 0, 1, 5, 6, 1, 0",
     "expected 7 or 43 numbers after timestamp and device id, got 8"),
    ("query_val_hololens/queries.txt", "300", f"400, {HLQ}/hetrig", "is not in"),
    ("query_val_hololens/queries.txt", "300", f"100, {HLQ}/hetlf", "is not in"),
    ("query_val_hololens/queries.txt", "300", f"200, {HLQ}/hetrig", "duplicate query key"),
    ("query_val_hololens/queries.txt", "300", f"300 {HLQ}/hetrig",
     "expected 'timestamp, sensor_or_rig_id'"),
]


@pytest.mark.parametrize(
    "rel, contains, new, message", MALFORMED,
    ids=[f"{m[0]}-{i}" for i, m in enumerate(MALFORMED)],
)
def test_malformed_line_names_file_and_line(scene_copy, rel, contains, new, message):
    lineno = replace_line(scene_copy / "sessions" / rel, contains, new)
    with pytest.raises(FormatError) as err:
        capture.main(scene_copy)
    assert f"{rel}:{lineno}: " in str(err.value)
    assert message in str(err.value)


def test_query_without_image(scene_copy):
    path = scene_copy / "sessions/query_val_hololens"
    lineno = replace_line(path / "images.txt", "hetrf/300.png", "")
    (path / f"raw_data/{HLQ}/images/hetrf/300.png").unlink()
    assert lineno == 6
    with pytest.raises(FormatError, match=r"queries.txt:2: query key .* has no image"):
        Capture(scene_copy).session("query_val_hololens").query_images()


def test_missing_image_file(scene_copy):
    image = scene_copy / f"sessions/map/raw_data/{HL}/images/hetrf/1000.jpg"
    image.unlink()
    with pytest.raises(FileNotFoundError) as err:
        Capture(scene_copy).session("map").images()
    assert str(image) in str(err.value)
    assert "map/images.txt:6: " in str(err.value)


def test_missing_sensors_file(scene_copy):
    (scene_copy / "sessions/map/sensors.txt").unlink()
    with pytest.raises(FormatError, match="sensors.txt is missing"):
        Capture(scene_copy).session("map").images()


# ---------------------------------------------------------------------------------------------
# The generated tiny synthetic scene: the reader recovers the poses the images were rendered with


@pytest.fixture(scope="module")
def tiny(tiny_scene):
    from gcsa_hloc import synthetic

    desc = synthetic.load_scene_description(tiny_scene)
    return dict(
        capture=Capture(tiny_scene),
        synthetic=synthetic,
        desc=desc,
        rooms=synthetic.load_image_rooms(tiny_scene),
        building=synthetic.build(desc["params"], desc["seed"]),
    )


def room_index(building, floor: int, room: int) -> int:
    """Index into building.rooms of a (floor, room) pair (rooms are listed floor by floor)."""
    index = floor * building.params["rooms_per_floor"] + room
    assert (building.rooms[index].floor, building.rooms[index].index) == (floor, room)
    return index


def render_correlation(tiny, record, cam_to_world, scale: int = 4) -> float:
    """Correlation of the stored image with a re-rendering (at 1/scale size) from a pose."""
    import cv2

    building = tiny["building"]
    K = record.camera.calibration_matrix()
    K[:2] /= scale  # COLMAP convention: the principal point scales with the image
    w, h = record.camera.width // scale, record.camera.height // scale
    rgb, _ = tiny["synthetic"].render(
        building, room_index(building, *tiny["rooms"][record.name]), K, cam_to_world, w, h
    )
    image = cv2.imread(str(record.path), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return float(np.corrcoef(image.ravel(), rgb.mean(-1).ravel())[0, 1])


def test_tiny_scene_poses_match_rendered_images(tiny):
    """Re-render every image from the pose the reader gives: it must match the stored image far
    better than a plausible reader bug (rig pose not composed with the camera calibration, or a
    camera pose yawed by 10 degrees)."""
    c = tiny["capture"]
    assert c.session_ids == ["map", "query_val_hololens", "query_val_phone"]
    yaw = np.eye(4)
    yaw[:3, :3] = [[np.cos(0.17), -np.sin(0.17), 0], [np.sin(0.17), np.cos(0.17), 0], [0, 0, 1]]
    for sid in c.session_ids:
        s = c.session(sid)
        assert s.ground_truth_available()
        for r in s.images():
            if r.key_id in s.rigs:
                wrong = s.ground_truth[(r.timestamp, r.key_id)]  # rig-to-world
            else:
                wrong = r.cam_to_world @ yaw
            good = render_correlation(tiny, r, r.cam_to_world)
            bad = render_correlation(tiny, r, wrong)
            assert good > 0.5 and good > bad + 0.1, (r.name, good, bad)


def test_tiny_scene_structure(tiny):
    c, desc = tiny["capture"], tiny["desc"]
    box = {(r["floor"], r["room"]): (np.array(r["origin"]), np.add(r["origin"], r["size"]))
           for r in desc["rooms"]}
    radio_kinds = {r["id"]: r["kind"] for r in desc["radios"]}
    baseline = desc["params"]["rig_baseline"]
    for sid in c.session_ids:
        s = c.session(sid)
        images = s.images()
        assert images and set(r.session for r in images) == {sid}
        assert set(r.subsession for r in images) <= set(s.subsessions)
        # every camera centre lies in the room its image was rendered in
        for r in images:
            lo, hi = box[tiny["rooms"][r.name]]
            assert np.all(lo < r.cam_to_world[:3, 3]) and np.all(r.cam_to_world[:3, 3] < hi)
        # two cameras of a rig at one timestamp: relative pose = rig calibration
        by_key = {(r.timestamp, r.sensor_id): r for r in images}
        for rig_id, members in s.rigs.items():
            lf, rf = sorted(members)
            rel_calib = np.linalg.inv(members[lf]) @ members[rf]
            assert np.linalg.norm(rel_calib[:3, 3]) == pytest.approx(baseline)
            for ts in {t for t, cam in by_key if cam == lf}:
                if (ts, rf) in by_key:
                    rel = np.linalg.inv(by_key[ts, lf].cam_to_world) @ by_key[ts, rf].cam_to_world
                    np.testing.assert_allclose(rel, rel_calib, atol=1e-8)
        # radios come from the generator's transmitters, each with its kind
        radios = s.radios()
        assert len(radios) > 0
        assert all(radio_kinds[src] == kind for src, kind in zip(radios.source, radios.kind))
        assert set(radios.subsession) <= set(s.subsessions)
        assert np.all(np.diff(radios.timestamp[radios.subsession == radios.subsession[0]]) >= 0)
        rec = reconstruction_from_images(images)
        assert rec.num_images() == len(images)
        centres = {im.name: im.projection_center() for im in rec.images.values()}
        for r in images:
            np.testing.assert_allclose(centres[r.name], r.cam_to_world[:3, 3], atol=1e-9)
        assert rec.num_cameras() == len({
            (r.camera.model_name, r.camera.width, r.camera.height, tuple(r.camera.params))
            for r in images
        })


def test_tiny_scene_queries(tiny):
    c = tiny["capture"]
    assert not c.session("map").queries and c.session("map").query_images() == []
    for sid in ("query_val_phone", "query_val_hololens"):
        s = c.session(sid)
        queries = s.query_images()
        expected = sorted(
            f"{sid}/raw_data/{path}" for (ts, cam), path in s.image_paths.items()
            if (ts, cam) in s.queries
            or any((ts, rig) in s.queries for rig in s.rigs if cam in s.rigs[rig])
        )
        assert [r.name for r in queries] == expected and queries
        assert {(r.timestamp, r.key_id) for r in queries} == set(s.queries)
        assert all((r.key_id in s.rigs) == s.is_rig for r in queries)
        # ground truth from the alignment, prior from the drifting odometry: they differ
        for r in queries:
            assert r.prior_cam_to_world is not None
            assert np.linalg.norm(r.prior_cam_to_world[:3, 3] - r.cam_to_world[:3, 3]) > 0.01
