"""LaMAR Capture writers against their readers, component by component: a file read and
written again is the same file (the tiny synthetic scene), and what is written reads back as
the same object (hand-written files with quirks, objects built in memory)."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gcsa_hloc import capture
from gcsa_hloc.capture import RadioMeasurements, Rigs, Sensor, Trajectories

FIXTURE = Path(__file__).parent / "fixtures" / "lamar_quirks"


def sessions(root: Path) -> list[Path]:
    return sorted(p for p in (root / "sessions").iterdir() if p.is_dir())


def rewrite(src: Path, dst: Path) -> None:
    """Read every LaMAR file of the session folder `src` and write it into `dst`."""
    if (src / "sensors.txt").is_file():
        capture.write_sensors(dst / "sensors.txt", capture.read_sensors(src / "sensors.txt"))
    if (src / "rigs.txt").is_file():
        capture.write_rigs(dst / "rigs.txt", capture.read_rigs(src / "rigs.txt"))
    for name in ("trajectories.txt", "proc/alignment_trajectories.txt"):
        if (src / name).is_file():
            capture.write_trajectories(dst / name, capture.read_trajectories(src / name))
    if (src / "images.txt").is_file():
        images = capture.read_images(src / "images.txt", src / "raw_data", check_files=False)
        capture.write_images(dst / "images.txt", images)
    if (src / "wifi.txt").is_file():
        capture.write_wifi(dst / "wifi.txt", capture.read_wifi(src / "wifi.txt"))
    if (src / "bt.txt").is_file():
        capture.write_bt(dst / "bt.txt", capture.read_bt(src / "bt.txt"))
    if (src / "queries.txt").is_file():
        keys = [(ts, device) for ts, device, _ in capture.read_queries(src / "queries.txt")]
        capture.write_queries(dst / "queries.txt", keys)
    if (src / "proc/subsessions.txt").is_file():
        ids = capture.read_subsessions(src / "proc/subsessions.txt")
        capture.write_subsessions(dst / "proc/subsessions.txt", ids)


LAMAR_FILES = ["sensors.txt", "rigs.txt", "trajectories.txt", "images.txt", "wifi.txt",
               "bt.txt", "queries.txt", "proc/subsessions.txt", "proc/alignment_trajectories.txt"]


def test_tiny_scene_files_written_again_are_the_same_bytes(tiny_scene, tmp_path):
    compared = set()
    for src in sessions(tiny_scene):
        dst = tmp_path / src.name
        rewrite(src, dst)
        for name in LAMAR_FILES:
            if (src / name).is_file():
                assert (dst / name).read_bytes() == (src / name).read_bytes(), (src.name, name)
                compared.add(name)
            else:
                assert not (dst / name).exists()
    assert compared == set(LAMAR_FILES)  # the tiny scene has every kind of file


def assert_same_radios(a: RadioMeasurements, b: RadioMeasurements) -> None:
    for f in dataclasses.fields(RadioMeasurements):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


def assert_same_trajectories(a: Trajectories, b: Trajectories) -> None:
    assert a.keys() == b.keys() and a.device_ids == b.device_ids
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.qvecs, b.qvecs)
    assert (a.covariances is None) == (b.covariances is None)
    if a.covariances is not None:
        np.testing.assert_array_equal(a.covariances, b.covariances)  # NaN where a line has none


def assert_same_sensors(a: dict[str, Sensor], b: dict[str, Sensor]) -> None:
    assert list(a) == list(b)
    for sid in a:
        x, y = a[sid], b[sid]
        assert (x.id, x.name, x.sensor_type, x.params) == (y.id, y.name, y.sensor_type, y.params)
        assert (x.camera is None) == (y.camera is None)
        if x.camera is not None:
            assert (x.camera.model_name, x.camera.width, x.camera.height) == (
                y.camera.model_name, y.camera.width, y.camera.height)
            assert list(x.camera.params) == list(y.camera.params)


@pytest.mark.parametrize("session", ["map", "query_phone", "query_val_hololens"])
def test_quirky_files_read_back_the_same(session, tmp_path):
    """Comments, blank lines, no headers, covariance columns, SSIDs with commas, WiFi lines
    without the optional columns, BT lines without a name, non-unit quaternions (kept as written)."""
    src, dst = FIXTURE / "sessions" / session, tmp_path / session
    rewrite(src, dst)
    assert_same_sensors(capture.read_sensors(dst / "sensors.txt"),
                        capture.read_sensors(src / "sensors.txt"))
    for name in ("trajectories.txt", "proc/alignment_trajectories.txt"):
        if (src / name).is_file():
            assert_same_trajectories(capture.read_trajectories(dst / name),
                                     capture.read_trajectories(src / name))
    if (src / "rigs.txt").is_file():
        rigs, expected = capture.read_rigs(dst / "rigs.txt"), capture.read_rigs(src / "rigs.txt")
        assert {r: list(m) for r, m in rigs.items()} == {r: list(m) for r, m in expected.items()}
        for rig_id, members in expected.items():
            for sid, T in members.items():
                np.testing.assert_array_equal(rigs[rig_id][sid], T)
                np.testing.assert_array_equal(rigs.qvecs[rig_id][sid], expected.qvecs[rig_id][sid])
    images = capture.read_images(dst / "images.txt", src / "raw_data")
    expected = capture.read_images(src / "images.txt", src / "raw_data")
    assert list(images.items()) == list(expected.items())
    for name, read in (("wifi.txt", capture.read_wifi), ("bt.txt", capture.read_bt)):
        if (src / name).is_file():
            assert_same_radios(read(dst / name), read(src / name))
    if (src / "queries.txt").is_file():
        keys = [k[:2] for k in capture.read_queries(dst / "queries.txt")]
        assert keys == [k[:2] for k in capture.read_queries(src / "queries.txt")]
    assert (capture.read_subsessions(dst / "proc/subsessions.txt")
            == capture.read_subsessions(src / "proc/subsessions.txt"))


def test_quirky_wifi_and_bt_lines_are_written_in_full(tmp_path):
    capture.write_wifi(tmp_path / "wifi.txt",
                       capture.read_wifi(FIXTURE / "sessions/query_phone/wifi.txt"))
    capture.write_bt(tmp_path / "bt.txt", capture.read_bt(FIXTURE / "sessions/map/bt.txt"))
    assert (tmp_path / "wifi.txt").read_text().splitlines()[1:] == [
        "15, ios_2022-02-01_10.00.00_000/wifi_sensor, 12:34:56:78:9a:bc, 2437000, -55, , -1, -1"]
    assert (tmp_path / "bt.txt").read_text().splitlines()[1:] == [
        "1200, hl_2020-12-13-10-20-31-544.000/bt_sensor, 01234567-89ab-cdef-0123-456789abcdef:1:2"
        ", -70, beacon, lobby",
        "2000, ios_2022-01-25_14.34.24_002/bt_sensor, fedcba98-7654-3210-fedc-ba9876543210:0:0"
        ", -85.5, ",
    ]


def rotation_z(angle: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    T[:3, 3] = t
    return T


def test_trajectories_from_rows_read_back(tmp_path):
    rows = [(5, "sub/rig", rotation_z(0.3, [1, 2, 3])), (2, "sub/cam", rotation_z(-2.9, [0, 0, 0]))]
    cov = np.full((2, 6, 6), np.nan)
    cov[1] = np.eye(6) * 1e-4
    written = Trajectories.from_rows(rows, cov)
    assert written.keys() == [(5, "sub/rig"), (2, "sub/cam")]  # the given order
    capture.write_trajectories(tmp_path / "t.txt", written)
    lines = (tmp_path / "t.txt").read_text().splitlines()
    assert lines[0] == "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz, *covar"
    assert [len(line.split(", ")) for line in lines[1:]] == [9, 45]
    read = capture.read_trajectories(tmp_path / "t.txt")
    np.testing.assert_allclose(read.poses, written.poses, atol=1e-9)
    np.testing.assert_array_equal(read.covariances, cov)
    assert read.keys() == written.keys() and read.linenos.tolist() == written.linenos.tolist()
    capture.write_trajectories(tmp_path / "t2.txt", read)
    assert (tmp_path / "t2.txt").read_bytes() == (tmp_path / "t.txt").read_bytes()
    with pytest.raises(ValueError, match="duplicate trajectory key"):
        Trajectories.from_rows(rows + rows[:1])
    read.poses[0] = rotation_z(1.0, [0, 0, 0])
    with pytest.raises(ValueError, match="from_rows"):
        capture.write_trajectories(tmp_path / "t3.txt", read)
    capture.write_trajectories(tmp_path / "empty.txt", Trajectories.from_rows([]))
    assert (tmp_path / "empty.txt").read_text() == (
        "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz\n")
    assert len(capture.read_trajectories(tmp_path / "empty.txt")) == 0


def test_sensors_rigs_images_queries_read_back(tmp_path):
    sensors = [Sensor.from_values("s/cam", "phone", "camera", ["PINHOLE", 320, 240, 272.5, 272,
                                                                160, 120.25]),
               Sensor.from_values("s/wifi_sensor", "", "wifi")]
    assert sensors[0].params == ["PINHOLE", "320", "240", "272.5", "272", "160", "120.25"]
    assert list(sensors[0].camera.params) == [272.5, 272, 160, 120.25]
    capture.write_sensors(tmp_path / "sensors.txt", {s.id: s for s in sensors})
    assert (tmp_path / "sensors.txt").read_text().splitlines() == [
        "# sensor_id, name, sensor_type, [sensor_params]+",
        "s/cam, phone, camera, PINHOLE, 320, 240, 272.5, 272, 160, 120.25",
        "s/wifi_sensor, , wifi",
    ]
    assert_same_sensors(capture.read_sensors(tmp_path / "sensors.txt"),
                        {s.id: s for s in sensors})
    rigs = {"s/rig": {"s/a": rotation_z(0.1, [0.05, 0, 0]), "s/b": rotation_z(-0.1, [-0.05, 0, 0])}}
    capture.write_rigs(tmp_path / "proc/rigs.txt", Rigs.from_poses(rigs))  # folders created
    read = capture.read_rigs(tmp_path / "proc/rigs.txt")
    assert list(read) == ["s/rig"] and list(read["s/rig"]) == ["s/a", "s/b"]
    for sid, T in rigs["s/rig"].items():
        np.testing.assert_allclose(read["s/rig"][sid], T, atol=1e-9)
    read["s/rig"]["s/a"] = rotation_z(0.5, [0, 0, 0])
    with pytest.raises(ValueError, match="Rigs.from_poses"):
        capture.write_rigs(tmp_path / "rigs.txt", read)
    images = {(20, "s/cam"): "s/images/20.jpg", (10, "s/cam"): "s/images/10.jpg"}
    capture.write_images(tmp_path / "images.txt", images)
    read = capture.read_images(tmp_path / "images.txt", tmp_path, check_files=False)
    assert list(read.items()) == list(images.items())
    capture.write_queries(tmp_path / "queries.txt", [(20, "s/cam"), (10, "s/rig")])
    assert (tmp_path / "queries.txt").read_text() == "20, s/cam\n10, s/rig\n"
    assert capture.read_queries(tmp_path / "queries.txt") == [(20, "s/cam", 1), (10, "s/rig", 2)]
    capture.write_subsessions(tmp_path / "subsessions.txt", ["a", "b"])
    assert capture.read_subsessions(tmp_path / "subsessions.txt") == ["a", "b"]


def test_radios_from_rows_read_back(tmp_path):
    wifi_rows = [(1000, "s/wifi_sensor", "aa:bb", 2412000, -60.5, "Guest, 5GHz", 990, 1000),
                 (1000, "t/wifi_sensor", "cc:dd", -1, -71.0, "", -1, -1)]
    bt_rows = [(1200, "s/bt_sensor", "uuid:1:2", -70.25, "")]
    wifi = RadioMeasurements.from_wifi_rows(wifi_rows)
    bt = RadioMeasurements.from_bt_rows(bt_rows)
    assert wifi.subsession.tolist() == ["s", "t"]
    assert wifi.freq_mhz.tolist() == [2412, 2400] and wifi.freq_khz.tolist() == [2412000, -1]
    assert bt.freq_mhz.tolist() == [2400] and bt.scan_end_us.tolist() == [-1]
    capture.write_wifi(tmp_path / "wifi.txt", wifi)
    capture.write_bt(tmp_path / "bt.txt", bt)
    assert_same_radios(capture.read_wifi(tmp_path / "wifi.txt"), wifi)
    assert_same_radios(capture.read_bt(tmp_path / "bt.txt"), bt)
    assert (tmp_path / "wifi.txt").read_text().splitlines()[1:] == [
        "1000, s/wifi_sensor, aa:bb, 2412000, -60.5, Guest, 5GHz, 990, 1000",
        "1000, t/wifi_sensor, cc:dd, -1, -71, , -1, -1",
    ]
    capture.write_bt(tmp_path / "empty.txt", RadioMeasurements.from_bt_rows([]))
    assert (tmp_path / "empty.txt").read_text() == "# timestamp, sensor_id, id, rssi_dbm, name\n"
    assert len(capture.read_bt(tmp_path / "empty.txt")) == 0
    with pytest.raises(ValueError, match=r"cannot write \['bt'\] measurements to a wifi file"):
        capture.write_wifi(tmp_path / "mixed.txt", RadioMeasurements.concatenate([wifi, bt]))


def test_format_number():
    assert [capture.format_number(x) for x in (3, np.int64(-7), 2.0, -0.0, 0.1 + 0.2, 1e-12,
                                                "a b", np.float32(0.5))] == [
        "3", "-7", "2", "0", "0.3", "1e-12", "a b", "0.5"]
