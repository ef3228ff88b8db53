"""Triangulation and localization: exact synthetic correspondences, then the tiny scene."""
import h5py
import numpy as np
import pycolmap
import pytest

from gcsa_hloc import localize, matching, synthetic, triangulation
from gcsa_hloc.capture import Capture
from gcsa_hloc.triangulation import reconstruction_from_images
from gcsa_hloc.geometry import invert_pose, pose_matrix, rotation_error_deg
from gcsa_hloc.ground_truth import MIN_SCORE, score_pairs
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import names_to_pair, read_matches, write_pairs

from helpers import CAMERA, look_at, shared_features, write_projected_keypoints  # noqa: E402


def pose_errors(T_est, T_gt) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre distance (metres) of camera-to-world poses."""
    return (float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])),
            float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])))


@pytest.fixture
def exact(tmp_path):
    """Six map views, a phone query and a two-camera rig query of one set of 3D points, with
    keypoints the exact projections (hloc convention) and identity matches."""
    rng = np.random.default_rng(0)
    X = rng.uniform([-1.5, -0.5, -0.8], [1.5, 0.5, 0.8], (120, 3)) + [0, 5, 1.5]
    target = np.array([0, 5, 1.5])
    map_poses = {f"map/{i}.jpg": look_at(np.array([-1.5 + 0.6 * i, 0.2 * (i % 2), 1.4]), target)
                 for i in range(6)}
    phone = look_at(np.array([0.3, 0.6, 1.5]), target + [0.2, 0, 0])
    rig_to_world = look_at(np.array([-0.4, 0.4, 1.6]), target)
    rig_from_cam = {"L": pose_matrix([np.cos(0.1), 0, -np.sin(0.1), 0], [-0.05, 0, 0]),
                    "R": pose_matrix([np.cos(0.1), 0, np.sin(0.1), 0], [0.05, 0, 0])}
    poses = {**map_poses, "q/phone.jpg": phone,
             "q/rig/L.jpg": rig_to_world @ rig_from_cam["L"],
             "q/rig/R.jpg": rig_to_world @ rig_from_cam["R"]}
    feats = tmp_path / "feats.h5"
    with h5py.File(feats, "w") as fd:
        for name, T in poses.items():
            g = write_projected_keypoints(fd, name, X, T)
            g.create_dataset("descriptors", data=np.zeros((4, len(X)), np.float32))
    names = sorted(poses)
    matches = tmp_path / "matches.h5"
    with h5py.File(matches, "w") as fd:
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                g = fd.create_group(names_to_pair(a, b))
                g.create_dataset("matches0", data=np.arange(len(X), dtype=np.int16))
                g.create_dataset("matching_scores0", data=np.ones(len(X), np.float16))
    map_names = sorted(map_poses)
    write_pairs(tmp_path / "pairs-map.txt",
                [(a, b) for i, a in enumerate(map_names) for b in map_names[i + 1:]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=320, height=240,
                                                    params=CAMERA.params, camera_id=1))
    for i, n in enumerate(map_names, 1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(invert_pose(map_poses[n])[:3, :4]))
    queries = [
        localize.Query("q/phone.jpg", CAMERA, 100, "phone_cam"),
        localize.Query("q/rig/L.jpg", CAMERA, 200, "rig", rig_from_cam["L"]),
        localize.Query("q/rig/R.jpg", CAMERA, 200, "rig", rig_from_cam["R"]),
    ]
    retrieval = {q.name: map_names[:4] for q in queries}
    return dict(root=tmp_path, X=X, poses=poses, rig_to_world=rig_to_world, feats=feats,
                matches=matches, rec=rec, queries=queries, retrieval=retrieval)


def reprojection_errors(rec: pycolmap.Reconstruction) -> np.ndarray:
    errs = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            proj = rec.cameras[im.camera_id].img_from_cam((im.cam_from_world() * p.xyz)[None])[0]
            errs.append(np.linalg.norm(proj - im.points2D[el.point2D_idx].xy))
    return np.array(errs)


def test_triangulation_of_exact_matches(exact):
    rec = triangulation.triangulate(exact["root"] / "sfm", exact["rec"], exact["root"],
                                    exact["root"] / "pairs-map.txt", exact["feats"],
                                    exact["matches"])
    assert rec.num_points3D() == len(exact["X"])
    assert np.median(reprojection_errors(rec)) < 1e-3
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    d = np.linalg.norm(xyz[:, None] - exact["X"][None], axis=2).min(1)
    assert d.max() < 1e-4
    assert (exact["root"] / "sfm" / "database.db").exists()
    assert pycolmap.Reconstruction(exact["root"] / "sfm").num_points3D() == len(exact["X"])
    # the reference model is left untouched
    assert exact["rec"].num_points3D() == 0


def test_localize_single_and_rig(exact):
    rec = triangulation.triangulate(exact["root"] / "sfm", exact["rec"], exact["root"],
                                    exact["root"] / "pairs-map.txt", exact["feats"],
                                    exact["matches"])
    for rig in (False, True):
        res = localize.localize(rec, exact["queries"], exact["retrieval"], exact["feats"],
                                exact["matches"], rig=rig)
        assert sorted(res) == sorted(q.name for q in exact["queries"])
        for name, r in res.items():
            rot, dist = pose_errors(r["cam_to_world"], exact["poses"][name])
            assert rot < 1e-3 and dist < 1e-4, (rig, name, rot, dist)
            # one 2D-3D link per (query keypoint, 3D point) although 4 images share each point
            assert r["num_matches"] == len(exact["X"]) * (2 if rig and "rig" in name else 1)


def test_results_and_lamar_files(exact):
    rec = triangulation.triangulate(exact["root"] / "sfm", exact["rec"], exact["root"],
                                    exact["root"] / "pairs-map.txt", exact["feats"],
                                    exact["matches"])
    retrieval = exact["root"] / "pairs-loc.txt"
    write_pairs(retrieval, [(q, d) for q, dbs in exact["retrieval"].items() for d in dbs])
    results, lamar = exact["root"] / "results.txt", exact["root"] / "poses.txt"
    localize.main(rec, exact["queries"], retrieval, exact["feats"], exact["matches"], results,
                  rig=True, lamar_output=lamar)
    rows = [line.split() for line in results.read_text().splitlines()]
    assert sorted(r[0] for r in rows) == sorted(q.name for q in exact["queries"])
    for r in rows:  # cam_from_world, qw first
        T = invert_pose(pose_matrix(np.array(r[1:5], float), np.array(r[5:8], float)))
        assert pose_errors(T, exact["poses"][r[0]])[1] < 1e-4
    lines = [line for line in lamar.read_text().splitlines() if not line.startswith("#")]
    rows = {(int(f[0]), f[1]): np.array(f[2:], float) for f in
            (line.split(", ") for line in lines)}
    assert sorted(rows) == [(100, "phone_cam"), (200, "rig")]
    for key, gt in (((100, "phone_cam"), exact["poses"]["q/phone.jpg"]),
                    ((200, "rig"), exact["rig_to_world"])):  # camera/rig-to-world
        T = pose_matrix(rows[key][:4], rows[key][4:])
        assert pose_errors(T, gt)[0] < 1e-3 and pose_errors(T, gt)[1] < 1e-4


def test_per_camera_rig_poses_to_lamar(exact):
    """Per-camera mode writes the rig pose from its best camera."""
    rec = triangulation.triangulate(exact["root"] / "sfm", exact["rec"], exact["root"],
                                    exact["root"] / "pairs-map.txt", exact["feats"],
                                    exact["matches"])
    res = localize.localize(rec, exact["queries"], exact["retrieval"], exact["feats"],
                            exact["matches"], rig=False)
    poses = localize.lamar_poses(res, exact["queries"])
    assert pose_errors(poses[(200, "rig")], exact["rig_to_world"])[1] < 1e-4


def test_failed_query_gets_no_pose(exact):
    rec = triangulation.triangulate(exact["root"] / "sfm", exact["rec"], exact["root"],
                                    exact["root"] / "pairs-map.txt", exact["feats"],
                                    exact["matches"])
    with h5py.File(exact["matches"], "a") as fd:  # the phone query loses all its matches
        for d in exact["retrieval"]["q/phone.jpg"]:
            key = names_to_pair(*sorted((d, "q/phone.jpg")))
            fd[key]["matches0"][...] = -1
    results = exact["root"] / "results.txt"
    retrieval = exact["root"] / "pairs-loc.txt"
    write_pairs(retrieval, [(q, d) for q, dbs in exact["retrieval"].items() for d in dbs])
    localize.main(rec, exact["queries"], retrieval, exact["feats"], exact["matches"], results)
    names = [line.split()[0] for line in results.read_text().splitlines()]
    assert "q/phone.jpg" not in names and len(names) == 2


def test_unknown_query_camera(exact):
    retrieval = {**exact["retrieval"], "q/unknown.jpg": ["map/0.jpg"]}
    with pytest.raises(KeyError, match="q/unknown.jpg"):
        localize.localize(exact["rec"], exact["queries"], retrieval, exact["feats"],
                          exact["matches"])


def test_bad_queries_file_and_pairs(exact, tmp_path):
    bad = tmp_path / "queries.txt"
    bad.write_text("q/a.jpg PINHOLE 320 240 260 255 160 120\nq/b.jpg PINHOLE 320 240 260\n")
    with pytest.raises(FormatError, match=r"queries.txt:2"):
        localize.read_queries_with_intrinsics(bad)
    good = tmp_path / "good.txt"
    good.write_text("q/a.jpg SIMPLE_RADIAL 320 240 260 160 120 0.01\n")
    (q,) = localize.read_queries_with_intrinsics(good)
    assert q.camera.model_name == "SIMPLE_RADIAL" and q.camera.width == 320
    pairs = tmp_path / "pairs.txt"
    write_pairs(pairs, [("map/0.jpg", "map/missing.jpg")])
    with pytest.raises(KeyError, match="map/missing.jpg"):
        triangulation.triangulate(tmp_path / "sfm", exact["rec"], tmp_path, pairs, exact["feats"],
                                  exact["matches"])
    assert not (tmp_path / "sfm").exists()


# --------------------------------------------------------------------------- tiny scene


@pytest.fixture(scope="module")
def room(tiny_scene, tmp_path_factory):
    """All map images of one room of the tiny scene, their features and LightGlue matches."""
    cap = Capture(tiny_scene)
    rooms = synthetic.load_image_rooms(tiny_scene)
    records = {r.name: r for r in cap.session("map").images()}
    first = min(rooms[n] for n in records)
    names = sorted(n for n in records if rooms[n] == first)
    feats = shared_features(tmp_path_factory, tiny_scene, names)
    out = tmp_path_factory.mktemp("room")
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    write_pairs(out / "pairs-all.txt", pairs)
    matches = matching.main("aliked+lightglue", out / "pairs-all.txt", feats,
                            matches=out / "matches.h5")
    return dict(cap=cap, records=records, names=names, pairs=pairs, feats=feats,
                matches=matches, out=out)


def triangulable(room: dict, candidates: list[str]) -> list[str]:
    """The `candidates` that the room's ground-truth labels relate to two other views that
    are related to each other: views that see points triangulated without them."""
    names, records = room["names"], room["records"]
    scores, _ = score_pairs(room["pairs"], room["feats"], room["matches"],
                            {n: records[n].camera for n in names},
                            {n: records[n].cam_to_world for n in names})
    index = {n: i for i, n in enumerate(names)}
    related = np.zeros((len(names), len(names)), int)
    rows, cols = np.array([[index[a], index[b]] for a, b in room["pairs"]]).T
    related[rows, cols] = related[cols, rows] = scores >= MIN_SCORE
    in_triangle = ((related @ related) * related).sum(1) > 0
    return [n for n in candidates if in_triangle[index[n]]]


def test_held_out_map_images_localize(room):
    """Leave each phone view of the room that overlaps the rest (below) out of the map,
    triangulate the rest, localize it: every one is localized within (1 deg, 0.1 m).

    The held-out views are the phone views that see points of the rest of the map: related
    by the ground-truth labels (Sampson score of their matches under the true poses,
    `ground_truth.score_pairs`) to two map views related to each other, which triangulate
    the points. The tiny scene has 4 views per room and subsession, headings spread all
    around: a phone view may overlap one other view or none, and then has nothing to be
    localized from (3 of the 8 here; their field-of-view sectors and frustums overlap the
    others as much as those of the 5 kept, so the geometry of the poses alone cannot tell)."""
    phones = [n for n in room["names"] if "/ios_" in n]
    held_out = triangulable(room, phones)
    assert len(held_out) >= len(phones) / 2, (held_out, phones)  # not a vacuous test
    errors = {}
    for held in held_out:
        rest = [n for n in room["names"] if n != held]
        pairs = room["out"] / "pairs-map.txt"
        write_pairs(pairs, [p for p in room["pairs"] if held not in p])
        ref = reconstruction_from_images([room["records"][n] for n in rest])
        rec = triangulation.triangulate(room["out"] / "sfm", ref, room["cap"].sessions_dir, pairs,
                                        room["feats"], room["matches"])
        assert np.median(reprojection_errors(rec)) < 1.5
        for im in rec.images.values():  # the known poses stayed fixed
            gt = invert_pose(room["records"][im.name].cam_to_world)[:3]
            np.testing.assert_allclose(im.cam_from_world().matrix(), gt, atol=1e-9)
        res = localize.localize(rec, [localize.Query(held, room["records"][held].camera)],
                                {held: rest}, room["feats"], room["matches"])
        assert held in res, (held, errors)
        rot, dist = pose_errors(res[held]["cam_to_world"], room["records"][held].cam_to_world)
        errors[held[-16:]] = (res[held]["num_inliers"], round(rot, 3), round(dist, 4))
        assert rot < 1.0 and dist < 0.1, errors


def without_points2D(rec: pycolmap.Reconstruction, name: str, folder) -> pycolmap.Reconstruction:
    """A copy of `rec` in which image `name` has no 2D point at all, as a model written by a
    triangulation that only imported the keypoints of paired images holds it (text round trip,
    that image's point line emptied)."""
    folder.mkdir()
    rec.write_text(folder)
    lines = (folder / "images.txt").read_text().splitlines()
    row = next(i for i, line in enumerate(lines)
               if not line.startswith("#") and line.split()[-1:] == [name])
    lines[row + 1] = ""
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    return pycolmap.Reconstruction(folder)


def test_a_map_image_in_no_map_pair(room, tmp_path):
    """The frustum filter can leave a map image in no map pair. Triangulation still gives it
    every keypoint of the features file as a 2D point (none with a 3D point), and a query
    that retrieves it is localized from the other images, also where a model holds no 2D
    point at all for it: matches to keypoints without a 3D point contribute nothing."""
    phones = [n for n in room["names"] if "/ios_" in n]
    held = triangulable(room, phones)[0]
    rest = [n for n in room["names"] if n != held]
    matched = {n: len(read_matches(room["matches"], held, n)[0]) for n in rest}
    alone = min((n for n in rest if matched[n]), key=matched.get)  # matched, least needed
    pairs = tmp_path / "pairs-map.txt"
    write_pairs(pairs, [p for p in room["pairs"] if held not in p and alone not in p])
    ref = reconstruction_from_images([room["records"][n] for n in rest])
    rec = triangulation.triangulate(tmp_path / "sfm", ref, room["cap"].sessions_dir, pairs,
                                    room["feats"], room["matches"])
    image = rec.find_image_with_name(alone)
    with h5py.File(room["feats"], "r") as fd:
        assert image.num_points2D() == len(fd[alone]["keypoints"]) > 0
    assert image.num_points3D == 0
    bare = without_points2D(rec, alone, tmp_path / "bare")
    assert bare.find_image_with_name(alone).num_points2D() == 0
    query = [localize.Query(held, room["records"][held].camera)]
    for model in (rec, bare):
        res = localize.localize(model, query, {held: [alone, *(n for n in rest if n != alone)]},
                                room["feats"], room["matches"])
        rot, dist = pose_errors(res[held]["cam_to_world"], room["records"][held].cam_to_world)
        assert rot < 1.0 and dist < 0.1, (rot, dist)


def test_results_file_roundtrip_and_bad_line(tmp_path):
    from gcsa_hloc.io import read_results, write_results

    T = look_at(np.array([1.0, 2.0, 1.5]), np.array([4.0, 0.5, 1.2]))
    path = tmp_path / "results.txt"
    write_results(path, {"query_val_phone/raw_data/s/images/1.jpg": {"cam_to_world": T}})
    got = read_results(path)
    np.testing.assert_allclose(got["query_val_phone/raw_data/s/images/1.jpg"], T, atol=1e-8)
    path.write_text("a.jpg 1 0 0 0 0 0\n")
    with pytest.raises(FormatError, match="results.txt:1: expected a name and 7 numbers"):
        read_results(path)
