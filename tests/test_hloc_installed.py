"""With hloc installed (a fake `hloc` on PYTHONPATH, tests/fixtures/fake_hloc, with hloc's conf
names and signatures) and with results written as hloc's localize_sfm names them."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcsa_hloc import evaluate
from gcsa_hloc.io import write_results
from pipelines import hloc_example

ROOT = Path(__file__).resolve().parents[1]
FAKE_HLOC = Path(__file__).parent / "fixtures" / "fake_hloc"
SESSION = "query_val_hololens/raw_data/hl_2023-02-08-10-00-00-000.000/images"
# rig cameras share basenames: hetlf/326479217.jpg and hetrf/326479217.jpg
GT_NAMES = [f"{SESSION}/{cam}/{t}.jpg" for cam in ("hetlf", "hetrf")
            for t in (326479217, 327479217)] + [f"{SESSION}/hetlf/328479217.jpg"]


def with_fake_hloc(code: str, tmp_path: Path, **env: str
                   ) -> tuple[subprocess.CompletedProcess, list[dict]]:
    """Run `code` in a fresh interpreter where the fake hloc is importable (`env`: more
    environment variables); returns the process and the calls of hloc's steps it made."""
    calls = tmp_path / "calls.jsonl"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(FAKE_HLOC), str(ROOT)]),
           "FAKE_HLOC_CALLS": str(calls), **env}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    lines = calls.read_text().splitlines() if calls.exists() else []
    return proc, [json.loads(line) for line in lines]


def gt_poses() -> dict:
    """Distinct camera-to-world poses of GT_NAMES."""
    out = {}
    for i, name in enumerate(GT_NAMES):
        T = np.eye(4)
        T[:3, 3] = [i, 0, 0]
        out[name] = T
    return out


def write_as_hloc(path: Path, poses: dict, prepend_camera_name: bool) -> Path:
    """A results file named as hloc's localize_sfm names it: basename, or camera/basename."""
    lines = []
    for name, T in poses.items():
        parts = name.split("/")
        short = "/".join(parts[-2:] if prepend_camera_name else parts[-1:])
        lines.append(f"{short} 1 0 0 0 {-T[0, 3]} {-T[1, 3]} {-T[2, 3]}\n")
    path.write_text("".join(lines))
    return path


def test_recall_table_maps_hloc_names(tmp_path, caplog):
    gt = gt_poses()
    results = write_as_hloc(tmp_path / "results.txt", gt, prepend_camera_name=True)
    with caplog.at_level("WARNING", logger="gcsa_hloc"):
        table = hloc_example.recall_table(results, gt, "none top1")
    assert table[SESSION.split("/")[0]]["5deg_1m"] == 100
    assert "not scored" not in caplog.text
    # hloc's default, basenames: the rig cameras' shared ones are reported, not dropped silently
    results = write_as_hloc(tmp_path / "results.txt", gt, prepend_camera_name=False)
    with caplog.at_level("WARNING", logger="gcsa_hloc"):
        table = hloc_example.recall_table(results, gt, "none top1")
    assert table[SESSION.split("/")[0]]["5deg_1m"] == pytest.approx(100 / len(gt))
    assert "repeats 2 name(s)" in caplog.text
    assert "2 estimate(s) match several ground-truth names" in caplog.text


def test_evaluate_scores_hloc_written_results(tmp_path, capsys):
    write_results(tmp_path / "gt.txt", {n: {"cam_to_world": T} for n, T in gt_poses().items()})
    results = write_as_hloc(tmp_path / "results.txt", gt_poses(), prepend_camera_name=True)
    summary = evaluate.cli(["--results", str(results), "--poses_gt", str(tmp_path / "gt.txt")])
    assert summary["num_estimated"] == len(GT_NAMES)
    assert summary["recall"]["1deg_10cm"] == 1.0
    basenames = write_as_hloc(tmp_path / "basenames.txt", gt_poses(), prepend_camera_name=False)
    summary = evaluate.cli(["--results", str(basenames), "--poses_gt", str(tmp_path / "gt.txt")])
    assert (summary["num_estimated"], summary["num_not_scored"]) == (1, 2)
    assert "not scored" in capsys.readouterr().out


def test_hloc_localize_sfm_writes_unambiguous_names(tmp_path):
    proc, calls = with_fake_hloc(
        "from gcsa_hloc import hloc_compat as c\n"
        "assert c.HLOC\n"
        "c.localize_sfm.main('sfm', 'q.txt', 'pairs.txt', 'f.h5', 'm.h5', 'results.txt')\n",
        tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert calls == [{"step": "localize_sfm", "results": "results.txt",
                      "prepend_camera_name": True}]


def test_hloc_feature_confs_run_by_hloc(tmp_path):
    (tmp_path / "images").mkdir()
    proc, calls = with_fake_hloc(
        "from gcsa_hloc import features\n"
        "features.cli(['--conf', 'sift', '--image_dir', 'images', '--export_dir', 'out'])\n"
        "features.cli(['--conf', 'superpoint_aachen', '--image_dir', 'images',"
        " '--export_dir', 'out'])\n"
        "features.main('sift', 'images', 'out')\n"
        "features.main('hloc:aliked-n16', 'images', 'out')\n"
        "from gcsa_hloc import global_features\n"
        "global_features.main('hloc:netvlad', None, 'out', image_dir='images')\n", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert [c["conf"]["output"] for c in calls] == [
        "feats-sift", "feats-superpoint-n4096-r1024", "feats-sift", "feats-aliked-n16",
        "global-feats-netvlad"]
    assert "hloc's conf" in proc.stderr


def test_hloc_matcher_confs_run_by_hloc(tmp_path):
    proc, calls = with_fake_hloc(
        "from pathlib import Path\n"
        "from gcsa_hloc import matching\n"
        "matching.main('superglue', Path('pairs.txt'), 'feats-sift', Path('out'))\n"
        "matching.main('hloc:aliked+lightglue', Path('pairs.txt'), 'feats-x', Path('out'))\n",
        tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert [c["conf"]["output"] for c in calls] == ["matches-superglue", "matches-aliked-lightglue"]


@pytest.mark.parametrize("module, args, missing", [
    ("matching", "'--pairs', 'pairs.txt', '--features', 'f.h5', '--matches', 'm.h5', "
     "'--conf', 'superglue'", "SuperGluePretrainedNetwork"),
    ("features", "'--conf', 'r2d2', '--image_dir', 'images', '--export_dir', 'out'", "extract"),
    ("global_features", "'--conf', 'dir', '--image_dir', 'images', '--export_dir', 'out'",
     "dirtorch"),
])
def test_an_hloc_model_without_its_submodule_is_a_user_error(tmp_path, module, args, missing):
    (tmp_path / "images").mkdir()
    (tmp_path / "pairs.txt").write_text("a.jpg b.jpg\n")
    (tmp_path / "f.h5").touch()
    proc, calls = with_fake_hloc(f"from gcsa_hloc import {module}\n{module}.cli([{args}])\n",
                                 tmp_path, FAKE_HLOC_NO_SUBMODULES="1")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("error: hloc's ") and f"No module named '{missing}'" in error
    assert "git submodule update --init --recursive" in error
    assert calls == [] and not (tmp_path / "out").exists()


def test_a_conf_name_means_one_conf(tmp_path):
    proc, _ = with_fake_hloc(
        "from gcsa_hloc import features, matching\n"
        "assert features.resolve('aliked-n16') == (features.confs['aliked-n16'], False)\n"
        "conf, theirs = features.resolve('hloc:aliked-n16')\n"
        "assert theirs and conf['output'] == 'feats-aliked-n16'\n"
        "assert matching.resolve('disk+lightglue') == (matching.confs['disk+lightglue'], False)\n"
        "assert matching.resolve('hloc:disk+lightglue')[1]\n", tmp_path)
    assert proc.returncode == 0, proc.stderr


def test_example_choices_with_hloc(tmp_path):
    proc, _ = with_fake_hloc(
        "import sys\n"
        "from pipelines import hloc_example\n"
        "a = hloc_example.parse_args(['--dataset', 'd', '--outputs', 'o', '--matcher', 'mnn',"
        " '--local_features', 'superpoint_aachen'])\n"
        "assert (a.matcher, a.local_features) == ('mnn', 'superpoint_aachen')\n"
        "hloc_example.parse_args(['--dataset', 'd', '--outputs', 'o', '--local_features',"
        " 'hloc:aliked-n16', '--matcher', 'superglue'])\n"
        "hloc_example.parse_args(['--dataset', 'd', '--outputs', 'o',"
        " '--local_features', 'netvlad'])\n", tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "invalid choice: 'netvlad'" in proc.stderr


def test_example_runs_hlocs_conf_by_hloc(tiny_scene, tmp_path):
    from gcsa_hloc import hloc_export

    dataset = hloc_export.main(tiny_scene, tmp_path / "dataset")
    proc, calls = with_fake_hloc(
        "from gcsa_hloc import global_features\n"
        "from pipelines import hloc_example\n"
        "def stop(*args, **kwargs):\n"
        "    raise SystemExit(0)  # after the local features\n"
        "global_features.main = stop\n"
        f"hloc_example.run(hloc_example.parse_args(['--dataset', {str(dataset)!r}, '--outputs',"
        " 'out', '--reranker', 'none', '--local_features', 'hloc:aliked-n16']))\n", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert [(c["step"], c["conf"]["output"]) for c in calls] == [
        ("extract_features", "feats-aliked-n16")]
