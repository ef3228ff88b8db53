"""Export of a LaMAR Capture to hloc's dataset layout, read back the way hloc reads it."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gcsa_hloc import hloc_export
from gcsa_hloc.capture import Capture
from gcsa_hloc.errors import UnknownNameError
from gcsa_hloc.io import read_results


def hloc_query_list(path: Path) -> list[tuple[str, pycolmap.Camera]]:
    """hloc's `parse_image_lists(path, with_intrinsics=True)` as its spec states it (§4):
    `name MODEL W H p1 p2 ...` -> (name, pycolmap.Camera(model, width, height, params))."""
    out = []
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, model, width, height, *params = line.split()
        out.append((name, pycolmap.Camera(model=model, width=int(width), height=int(height),
                                          params=np.array(params, float))))
    return out


@pytest.fixture(scope="module")
def exported(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("hloc") / "dataset"
    return Capture(tiny_scene), hloc_export.main(tiny_scene, out)


def test_queries_with_intrinsics(exported):
    cap, out = exported
    queries = [r for s in ("query_val_hololens", "query_val_phone")
               for r in cap.session(s).query_images()]
    parsed = hloc_query_list(out / hloc_export.QUERY_LIST)
    assert [n for n, _ in parsed] == [r.name for r in queries]
    assert sum("hololens" in n for n, _ in parsed) > 0  # rig frames expanded to cameras
    for (name, camera), r in zip(parsed, queries):
        assert (camera.model_name, camera.width, camera.height) == (
            r.camera.model_name, r.camera.width, r.camera.height)
        np.testing.assert_allclose(camera.params, r.camera.params)
        assert (out / "images" / name).resolve() == r.path.resolve()


def test_reference_model_and_ground_truth(exported):
    cap, out = exported
    db = {r.name: r for r in cap.session("map").images() if r.cam_to_world is not None}
    ref = out / hloc_export.REFERENCE
    assert {p.name for p in ref.iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    rec = pycolmap.Reconstruction(ref)
    assert rec.num_points3D() == 0
    assert sorted(im.name for im in rec.images.values()) == sorted(db)
    for im in rec.images.values():
        r = db[im.name]
        assert (out / "images" / im.name).is_file()
        np.testing.assert_allclose(im.projection_center(), r.cam_to_world[:3, 3], atol=1e-6)
        cam = rec.cameras[im.camera_id]
        np.testing.assert_allclose(cam.params, r.camera.params)
    gt = read_results(out / hloc_export.QUERY_GT)
    for s in ("query_val_hololens", "query_val_phone"):
        for r in cap.session(s).query_images():
            np.testing.assert_allclose(gt[r.name], r.cam_to_world, atol=1e-6)
    assert len(gt) == len(hloc_query_list(out / hloc_export.QUERY_LIST))


def test_existing_export_is_kept_unless_overwrite(exported, tiny_scene):
    _, out = exported
    gt = out / hloc_export.QUERY_GT
    gt.write_text(gt.read_text() + "# marker\n")
    hloc_export.main(tiny_scene, out)
    assert gt.read_text().endswith("# marker\n")
    hloc_export.main(tiny_scene, out, overwrite=True)
    assert "# marker" not in gt.read_text()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporaries


def test_bad_input(tiny_scene, tmp_path):
    with pytest.raises(UnknownNameError, match="query_val_nope"):
        hloc_export.main(tiny_scene, tmp_path / "x", query_sessions=["query_val_nope"])
    assert not (tmp_path / "x").exists()
    proc = subprocess.run([sys.executable, "-m", "gcsa_hloc.hloc_export", "--scene",
                           str(tmp_path), "--output", str(tmp_path / "y")],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in proc.stderr
