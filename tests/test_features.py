"""Local feature extraction into hloc's features.h5."""
import shutil

import cv2
import h5py
import numpy as np
import pytest
import torch

from gcsa_hloc import features
from gcsa_hloc.capture import Capture
from gcsa_hloc.io import list_h5_names, read_features, read_keypoints

from helpers import hide_hloc  # noqa: E402


@pytest.fixture(scope="module")
def images(tiny_scene, tmp_path_factory):
    """An image folder with two phone images and one (grayscale-looking) HoloLens image."""
    cap = Capture(tiny_scene)
    phones = [r for r in cap.session("map").images() if "/ios_" in r.name][:2]
    rig = [r for r in cap.session("query_val_hololens").images()][:1]
    root = tmp_path_factory.mktemp("images")
    for r in phones + rig:
        (root / r.name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(r.path, root / r.name)
    return root, [r.name for r in phones + rig]


@pytest.fixture(scope="module")
def extracted(images, tmp_path_factory):
    root, names = images
    path = tmp_path_factory.mktemp("feats") / "feats.h5"
    return features.main("aliked-n16", root, image_list=names[:2], feature_path=path), names


def test_hloc_layout(images, extracted):
    root, _ = images
    path, names = extracted
    assert list_h5_names(path) == sorted(names[:2])
    for name in names[:2]:
        h, w = cv2.imread(str(root / name)).shape[:2]
        f = read_features(path, name)
        n = len(f["keypoints"])
        assert 50 < n <= 512
        assert f["keypoints"].dtype == np.float32 and f["keypoints"].shape == (n, 2)
        assert f["descriptors"].shape == (128, n)
        np.testing.assert_allclose(np.linalg.norm(f["descriptors"].astype(np.float32), axis=0),
                                   1, atol=1e-2)
        assert f["keypoint_scores"].shape == (n,)
        assert f["image_size"].dtype == np.int64 and f["image_size"].tolist() == [w, h]
        kp, unc = read_keypoints(path, [name])[name]
        assert unc == 1.0
        assert kp.min() >= -0.5 and np.all(kp.max(0) <= [w - 0.5, h - 0.5])
        assert kp[:, 0].max() > 0.8 * w and kp[:, 1].max() > 0.8 * h  # original resolution


def test_as_half_keeps_keypoints_float32(images, extracted):
    root, _ = images
    path, names = extracted
    with h5py.File(path, "r") as fd:
        assert fd[names[0]]["descriptors"].dtype == np.float16  # hloc's default as_half
        assert fd[names[0]]["keypoints"].dtype == np.float32


def test_existing_images_are_skipped(images, extracted, tmp_path, monkeypatch):
    root, names = images
    path = tmp_path / "feats.h5"
    shutil.copy(extracted[0], path)
    before = read_features(path, names[0])
    calls = []
    original = features.extract_image
    monkeypatch.setattr(features, "extract_image",
                        lambda model, image, conf: calls.append(1) or original(model, image, conf))
    features.main("aliked-n16", root, image_list=names, feature_path=path)
    assert len(calls) == 1  # only the new image
    assert list_h5_names(path) == sorted(names)
    after = read_features(path, names[0])
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])
    features.main("aliked-n16", root, image_list=names, feature_path=path)
    assert len(calls) == 1


def test_features_do_not_depend_on_the_thread_count(images, tmp_path):
    """Each image runs whole on one torch thread (`threads.spread_items`): 2 threads give a
    1-thread run's bits, float32 descriptors included (a convolution split over 2 threads
    rounds differently, ~1e-6)."""
    root, names = images
    before = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            out[n] = features.main("aliked-n16", root, image_list=names, as_half=False,
                                   feature_path=tmp_path / f"feats-{n}.h5")
    finally:
        torch.set_num_threads(before)
    for name in names:
        one, two = read_features(out[1], name), read_features(out[2], name)
        assert one.keys() == two.keys()
        for k in one:
            np.testing.assert_array_equal(one[k], two[k])


def test_resize_max_shrinks_and_scales_back(images, tmp_path):
    root, names = images
    conf = {**features.confs["aliked-n16"], "preprocessing": {"resize_max": 160}}
    path = features.main(conf, root, image_list=names[:1], feature_path=tmp_path / "f.h5")
    kp, unc = read_keypoints(path, [names[0]])[names[0]]
    assert unc == pytest.approx(2.0)
    assert kp[:, 0].max() > 200  # original 320 px coordinates
    image = np.zeros((240, 320, 3), np.uint8)
    assert features.resize_image(image, 1024)[0].shape == image.shape  # never up-sampled
    small, scale = features.resize_image(image, 160)
    assert small.shape == (120, 160, 3) and scale.tolist() == [2.0, 2.0]


def test_undecodable_image(images, extracted, tmp_path):
    root, names = images
    bad_root = tmp_path / "imgs"
    shutil.copytree(root, bad_root)
    (bad_root / names[2]).write_bytes(b"not a jpeg at all")
    path = tmp_path / "feats.h5"
    shutil.copy(extracted[0], path)
    before = path.read_bytes()
    with pytest.raises(features.ImageDecodeError, match=names[2]):
        features.main("aliked-n16", bad_root, image_list=names, feature_path=path)
    assert path.read_bytes() == before  # nothing half-written
    with pytest.raises(features.ImageDecodeError, match=names[2]):
        features.main("aliked-n16", bad_root, image_list=names[2:], feature_path=tmp_path / "n.h5")
    assert not (tmp_path / "n.h5").exists()


def test_missing_image_and_unknown_conf(images, tmp_path, monkeypatch):
    root, names = images
    with pytest.raises(FileNotFoundError, match="missing.jpg"):
        features.main("aliked-n16", root, image_list=["missing.jpg"],
                      feature_path=tmp_path / "f.h5")
    hide_hloc(monkeypatch)
    with pytest.raises(ValueError, match="hloc"):
        features.main("superpoint_aachen", root, image_list=names, feature_path=tmp_path / "f.h5")
    assert not (tmp_path / "f.h5").exists()


def test_disk_conf(images, tmp_path):
    root, names = images
    conf = {**features.confs["disk"], "model": {"name": "disk", "max_num_keypoints": 64}}
    path = features.main(conf, root, image_list=names[2:], feature_path=tmp_path / "d.h5")
    f = read_features(path, names[2])
    assert f["descriptors"].shape == (128, 64) and f["keypoint_scores"].shape == (64,)
