"""Small helpers shared by several test modules."""
from pathlib import Path

import numpy as np
import pycolmap

from gcsa_hloc import features
from gcsa_hloc.capture import Capture
from gcsa_hloc.ground_truth import VAL_SESSIONS
from gcsa_hloc.io import write_global_descriptors

PIPELINE_ARGS = ["--train_conf", "tiny", "--num_label_candidates", "16", "--num_pairs_map", "5"]
CAMERA = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[260, 255, 161.3, 118.7])


def look_at(center, target, up=(0, 0, 1)) -> np.ndarray:
    """Camera-to-world pose (x right, y down, z forward) at `center` looking at `target`."""
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = center
    return T


def write_projected_keypoints(fd, name: str, points: np.ndarray, cam_to_world: np.ndarray):
    """Features of `name` in an open hloc features file: keypoints the exact projections of
    `points` through CAMERA (inside the image), uncertainty 1; returns its group."""
    Tc = np.linalg.inv(cam_to_world)
    x = np.asarray(CAMERA.img_from_cam(points @ Tc[:3, :3].T + Tc[:3, 3]))
    assert np.all((x > 0) & (x < [CAMERA.width, CAMERA.height]))
    g = fd.create_group(name)
    g.create_dataset("keypoints", data=(x - 0.5).astype(np.float32))
    g.create_dataset("image_size", data=np.array([CAMERA.width, CAMERA.height]))
    g["keypoints"].attrs["uncertainty"] = 1.0
    return g


def shared_features(tmp_path_factory, scene: Path, names: list[str]) -> Path:
    """Default local features of `names`, in one file per test session (extracted once)."""
    path = tmp_path_factory.getbasetemp() / "shared-features" / "feats.h5"
    return features.main(features.DEFAULT_CONF, scene / "sessions", image_list=names,
                         feature_path=path)


def step_inputs(tmp_path_factory, scene: Path, folder_name: str, dim: int
                ) -> tuple[list[str], Path, Path]:
    """Inputs of tiny step runs on `scene`: its map image names, the shared default features of
    its map and query_val images, and a new folder holding `global.h5`, seeded random
    `dim`-D global descriptors of them (any hloc file works)."""
    cap = Capture(scene)
    db = [r.name for r in cap.session("map").images()]
    val = [r.name for s in VAL_SESSIONS for r in cap.session(s).query_images()]
    feats = shared_features(tmp_path_factory, scene, db + val)
    folder = tmp_path_factory.mktemp(folder_name)
    desc = np.random.default_rng(0).normal(size=(len(db + val), dim))
    write_global_descriptors(folder / "global.h5", db + val,
                             desc / np.linalg.norm(desc, axis=1, keepdims=True))
    return db, feats, folder


def replace_line(path: Path, contains: str, new: str) -> int:
    """Replace the first line of `path` containing `contains` by `new`; its line number."""
    lines = path.read_text().splitlines()
    i = next(i for i, line in enumerate(lines) if contains in line)
    lines[i] = new
    path.write_text("\n".join(lines) + "\n")
    return i + 1


def hide_hloc(monkeypatch) -> None:
    """Make hloc unimportable for one test, wherever the tests run: the package and every
    submodule an earlier test imported."""
    import sys
    for name in [n for n in sys.modules if n == "hloc" or n.startswith("hloc.")] + ["hloc"]:
        monkeypatch.setitem(sys.modules, name, None)
