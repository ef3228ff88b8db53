"""Covisibility clustering in localization: the clusters of a model, and a look-alike place."""
import h5py
import numpy as np
import pycolmap
import pytest

from gcsa_hloc import localize
from gcsa_hloc.geometry import invert_pose, pose_matrix
from gcsa_hloc.io import names_to_pair, read_results, write_pairs

from helpers import CAMERA, look_at, write_projected_keypoints  # noqa: E402

SHIFT = np.array([40.0, 0, 0])  # where the look-alike copy of the place stands


def shifted(T: np.ndarray) -> np.ndarray:
    """The camera-to-world pose `T` moved to the look-alike place."""
    return pose_matrix([1, 0, 0, 0], SHIFT) @ T


def build_model(points: np.ndarray, views: dict[str, tuple[np.ndarray, np.ndarray]]
                ) -> pycolmap.Reconstruction:
    """A model of `points` (n, 3) seen by `views` {name: (cam_to_world, indices of the points
    it observes)}: 2D point j of a view is its j-th observed point, at its projection, and a
    last 2D point has no 3D point."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=320, height=240,
                                                    params=CAMERA.params, camera_id=1))
    tracks: dict[int, pycolmap.Track] = {}
    for image_id, (name, (T, seen)) in enumerate(views.items(), 1):
        Tc = invert_pose(T)
        xy = np.asarray(CAMERA.img_from_cam(points[seen] @ Tc[:3, :3].T + Tc[:3, 3]))
        points2D = pycolmap.Point2DList([pycolmap.Point2D(x) for x in [*xy, np.ones(2)]])
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=image_id, points2D=points2D),
            pycolmap.Rigid3d(Tc[:3, :4]))
        for j, i in enumerate(seen):
            tracks.setdefault(int(i), pycolmap.Track()).add_element(image_id, j)
    for i, track in sorted(tracks.items()):
        rec.add_point3D(points[i], track)
    return rec


def test_clusters_of_model_images():
    """Images linked through chains of common points form one cluster; largest first, then
    by the earliest image; an image without points is a cluster of its own."""
    points = np.random.default_rng(0).uniform(-1, 1, (40, 3)) + [0, 0, 5]
    seen = {"c0": [0, 1, 20], "c1": [1, 2], "c2": [2, 3, 21], "c3": [3, 22],  # chain c0..c3
            "d0": [10, 11], "d1": [11, 23], "e0": [12, 24], "e1": [12, 13],
            "f": [30, 31], "g": []}
    rec = build_model(points, {n: (np.eye(4), np.array(s, int)) for n, s in seen.items()})
    order = ["d0", "c2", "e1", "f", "c0", "g", "d1", "c3", "e0", "c1"]
    observed = [localize.point3D_ids(rec.find_image_with_name(n)) for n in order]
    assert all(o[-1] == -1 for o in observed)  # 2D points without a 3D point link nothing
    clusters = localize.covisibility_clusters(observed)
    assert [[order[i] for i in c] for c in clusters] == [
        ["c2", "c0", "c3", "c1"], ["d0", "d1"], ["e1", "e0"], ["f"], ["g"]]
    assert localize.covisibility_clusters([]) == []


@pytest.fixture
def look_alike(tmp_path):
    """A true place seen by two covisible map images (A0, A1: the first 72 of 120 points) and
    a look-alike copy of it, SHIFT away, seen by two map images that share no point (B0: the
    first 60 points, B1: the others); a phone query and a two-camera rig query of the true
    place, with keypoints the exact projections, each matched to what the map images see."""
    rng = np.random.default_rng(0)
    X = rng.uniform([-1.5, -0.5, -0.8], [1.5, 0.5, 0.8], (120, 3)) + [0, 5, 1.5]
    target = np.array([0, 5, 1.5])
    a_poses = [look_at(np.array([x, 0.0, 1.4]), target) for x in (-0.5, 0.5)]
    views = {"map/A0.jpg": (a_poses[0], np.arange(72)), "map/A1.jpg": (a_poses[1], np.arange(72)),
             "map/B0.jpg": (shifted(a_poses[0]), np.arange(120, 180)),
             "map/B1.jpg": (shifted(a_poses[1]), np.arange(180, 240))}
    rec = build_model(np.concatenate([X, X + SHIFT]), views)
    rig_to_world = look_at(np.array([-0.4, 0.4, 1.6]), target)
    rig_from_cam = {"L": pose_matrix([np.cos(0.1), 0, -np.sin(0.1), 0], [-0.05, 0, 0]),
                    "R": pose_matrix([np.cos(0.1), 0, np.sin(0.1), 0], [0.05, 0, 0])}
    poses = {"q/phone.jpg": look_at(np.array([0.3, 0.6, 1.5]), target + [0.2, 0, 0]),
             "q/rig/L.jpg": rig_to_world @ rig_from_cam["L"],
             "q/rig/R.jpg": rig_to_world @ rig_from_cam["R"]}
    first_point = {"map/A0.jpg": 0, "map/A1.jpg": 0, "map/B0.jpg": 0, "map/B1.jpg": 60}
    feats, matches = tmp_path / "feats.h5", tmp_path / "matches.h5"
    with h5py.File(feats, "w") as ff, h5py.File(matches, "w") as fm:
        for name, T in poses.items():
            write_projected_keypoints(ff, name, X, T)
            for db, (_, seen) in views.items():  # query keypoint i <-> the view's point i
                m = np.full(len(X), -1, np.int16)
                m[first_point[db]:first_point[db] + len(seen)] = np.arange(len(seen))
                g = fm.create_group(names_to_pair(name, db))
                g.create_dataset("matches0", data=m)
                g.create_dataset("matching_scores0", data=np.ones(len(X), np.float16))
    queries = [localize.Query("q/phone.jpg", CAMERA, 100, "phone_cam"),
               localize.Query("q/rig/L.jpg", CAMERA, 200, "rig", rig_from_cam["L"]),
               localize.Query("q/rig/R.jpg", CAMERA, 200, "rig", rig_from_cam["R"])]
    retrieval = {"q/phone.jpg": ["map/B0.jpg", "map/A0.jpg", "map/B1.jpg", "map/A1.jpg"],
                 "q/rig/L.jpg": ["map/B0.jpg", "map/A0.jpg", "map/B1.jpg"],
                 "q/rig/R.jpg": ["map/B1.jpg", "map/A1.jpg", "map/B0.jpg"]}
    return dict(root=tmp_path, rec=rec, poses=poses, rig_to_world=rig_to_world, feats=feats,
                matches=matches, queries=queries, retrieval=retrieval)


def centre_error(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def test_look_alike_single_query(look_alike):
    """The union of the retrieved images settles in the look-alike place (the 120 points of
    its two clusters beat the 72 of the true place); each cluster on its own does not."""
    args = (look_alike["rec"], look_alike["queries"][:1],
            {"q/phone.jpg": look_alike["retrieval"]["q/phone.jpg"]}, look_alike["feats"],
            look_alike["matches"])
    union = localize.localize(*args)["q/phone.jpg"]
    assert localize.localize(*args, covisibility_clustering=False)["q/phone.jpg"].keys() == \
        union.keys() == {"cam_to_world", "num_inliers", "num_matches"}
    gt = look_alike["poses"]["q/phone.jpg"]
    assert centre_error(union["cam_to_world"], shifted(gt)) < 1e-4
    assert (union["num_inliers"], union["num_matches"]) == (120, 72 + 120)
    res = localize.localize(*args, covisibility_clustering=True)["q/phone.jpg"]
    assert centre_error(res["cam_to_world"], gt) < 1e-4
    assert (res["num_inliers"], res["num_matches"]) == (72, 72)
    assert (res["cluster"], res["num_clusters"]) == (0, 3)


def test_look_alike_rig_frame(look_alike):
    """A rig frame clusters the retrieved images of both cameras together; in each cluster a
    camera keeps its own retrieved images of it; the generalised pose with most inliers wins."""
    args = (look_alike["rec"], look_alike["queries"], look_alike["retrieval"],
            look_alike["feats"], look_alike["matches"])
    union = localize.localize(*args, rig=True)
    res = localize.localize(*args, rig=True, covisibility_clustering=True)
    assert sorted(res) == sorted(union) == sorted(look_alike["poses"])
    for name in ("q/rig/L.jpg", "q/rig/R.jpg"):
        gt = look_alike["poses"][name]
        # union: 72 + 120 links per camera; the look-alike explains 120 points, the place 72
        # (pycolmap's generalised pose counts a 3D point seen by both cameras once)
        assert centre_error(union[name]["cam_to_world"], shifted(gt)) < 1e-4
        assert (union[name]["num_inliers"], union[name]["num_matches"]) == (120, 384)
        # clusters {A0, A1}: L via A0 and R via A1, 72 links each; {B0}, {B1}: 60 points each
        assert centre_error(res[name]["cam_to_world"], gt) < 1e-4
        assert (res[name]["num_inliers"], res[name]["num_matches"]) == (72, 144)
        assert (res[name]["cluster"], res[name]["num_clusters"]) == (0, 3)
    # the phone query, not in a rig, is localized on its own in the same call
    assert centre_error(res["q/phone.jpg"]["cam_to_world"], look_alike["poses"]["q/phone.jpg"]
                        ) < 1e-4


def test_cli_flag(look_alike):
    """`--covisibility_clustering` of `localize` reaches the pose estimation."""
    root = look_alike["root"]
    (root / "model").mkdir()
    look_alike["rec"].write(root / "model")
    (root / "queries.txt").write_text("q/phone.jpg PINHOLE 320 240 "
                                      + " ".join(map(str, CAMERA.params)) + "\n")
    write_pairs(root / "pairs.txt", [("q/phone.jpg", d)
                                     for d in look_alike["retrieval"]["q/phone.jpg"]])
    base = ["localize", "--reference_sfm", str(root / "model"), "--queries",
            str(root / "queries.txt"), "--retrieval", str(root / "pairs.txt"), "--features",
            str(look_alike["feats"]), "--matches", str(look_alike["matches"])]
    gt = look_alike["poses"]["q/phone.jpg"]
    for flag, expected in (([], shifted(gt)),
                           (["--covisibility_clustering"], gt)):
        results = root / f"results{len(flag)}.txt"
        localize.cli([*base, "--results", str(results), *flag])
        assert centre_error(read_results(results)["q/phone.jpg"], expected) < 1e-4


def test_cluster_by_rank_follows_the_retrieval_order(look_alike):
    """By rank, the first cluster of the ranking that gives a pose wins, whatever the inliers:
    the phone's rank 1 (B0) is the look-alike, so is its pose; ranked after A0 it is right.
    A rig frame takes, per rank, the clusters of every camera's image of that rank together
    (rank 1: B0 of L and B1 of R, the look-alike place seen by both cameras)."""
    rec, feats, matches = look_alike["rec"], look_alike["feats"], look_alike["matches"]
    phone = look_alike["queries"][:1]
    gt = look_alike["poses"]["q/phone.jpg"]
    for ranking, expected in ((look_alike["retrieval"]["q/phone.jpg"], shifted(gt)),
                              (["map/A0.jpg", "map/B0.jpg", "map/B1.jpg", "map/A1.jpg"], gt)):
        res = localize.localize(rec, phone, {"q/phone.jpg": ranking}, feats, matches,
                                covisibility_clustering=True, cluster_by_rank=True)
        assert centre_error(res["q/phone.jpg"]["cam_to_world"], expected) < 1e-4
        assert (res["q/phone.jpg"]["cluster"], res["q/phone.jpg"]["num_clusters"]) == (0, 3)
    rig_retrieval = {n: look_alike["retrieval"][n] for n in ("q/rig/L.jpg", "q/rig/R.jpg")}
    rig = localize.localize(rec, look_alike["queries"][1:], rig_retrieval, feats, matches,
                            rig=True, covisibility_clustering=True, cluster_by_rank=True)
    for name in ("q/rig/L.jpg", "q/rig/R.jpg"):
        assert centre_error(rig[name]["cam_to_world"], shifted(look_alike["poses"][name])) < 1e-4
    groups = localize._map_groups(
        [localize.point3D_ids(rec.find_image_with_name(n)) for n in sorted(
            im.name for im in rec.images.values())],
        [[2, 0, 3], [3, 1, 2]], clustering=True, by_rank=True)  # B0 A0 B1 / B1 A1 B0
    assert [sorted(g.tolist()) for g in groups] == [[2, 3], [0, 1]]
