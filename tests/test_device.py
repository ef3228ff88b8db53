"""One device switch: `--device` / `device=` of every step that runs a network, resolved in
one place (`backends.resolve_device`), and the CUDA / CPU defaults of the main job."""
import logging

import h5py
import pytest
import torch

from clitest import assert_fails_cleanly, run_cli
from gcsa_hloc import features, global_features, ground_truth, matching, pairs_from_gcsa
from gcsa_hloc.backends import resolve_device
from gcsa_hloc.errors import UnknownNameError, UserError
from gcsa_hloc.io import list_h5_names, write_pairs
from helpers import step_inputs
from pipelines import lamar_localize

CUDA = torch.cuda.is_available()


def test_resolve_device(monkeypatch):
    assert resolve_device(None) == torch.device("cuda" if CUDA else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    for bogus in ("meta", "tpu9", "cuda:x", "gpu"):
        with pytest.raises(UnknownNameError, match=f"--device {bogus}: unknown device"):
            resolve_device(bogus)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UserError, match="--device cuda: this machine has no CUDA device"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device(None) == torch.device("cuda")
    with pytest.raises(UserError, match="--device cuda:2: .* 2 CUDA"):
        resolve_device("cuda:2")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("cuda") == torch.device("cuda", 1)  # each rank its own GPU
    assert resolve_device("cuda:0") == torch.device("cuda", 0)  # as asked
    assert resolve_device("cpu") == torch.device("cpu")


def test_main_job_defaults_follow_the_device(caplog):
    resolve = lamar_localize.device_defaults
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        assert resolve(torch.device("cpu"), None, None, "aliked+lightglue") == ("mnn", "cpu")
    assert ("No CUDA: labelling with mnn and training with the cpu conf (give --label_matcher / "
            "--train_conf to change)") in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        assert resolve(torch.device("cuda"), None, None, "aliked+lightglue") == (
            "aliked+lightglue", "lamar")
        assert resolve(torch.device("cuda", 1), None, None, "disk+lightglue") == (
            "disk+lightglue", "lamar")
    assert "CUDA (cuda): labelling with aliked+lightglue and training with the lamar conf" in (
        caplog.text)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        assert resolve(torch.device("cuda"), "mnn", "tiny", "aliked+lightglue") == ("mnn", "tiny")
        assert resolve(torch.device("cpu"), None, "tiny", "x") == ("mnn", "tiny")
    assert caplog.text.count("labelling with") == 1  # nothing to choose: nothing logged


def test_main_job_parses_no_default_for_label_matcher_and_train_conf():
    args = lamar_localize.parse_args([])
    assert (args.label_matcher, args.train_conf, args.device) == (None, None, None)


@pytest.fixture(scope="module")
def small(tiny_scene, tmp_path_factory):
    """Inputs of tiny step runs: the scene, the default features of its map and query_val
    images (shared with other tests), a seeded random global descriptor file, two map pairs."""
    db, feats, folder = step_inputs(tmp_path_factory, tiny_scene, "device", 8)
    write_pairs(folder / "pairs.txt", [(db[0], db[1]), (db[1], db[2])])
    (folder / "one.txt").write_text(f"{db[0]}\n")
    return tiny_scene, feats, folder, db


def cli_runs(small, tmp_path) -> dict[str, tuple]:
    """(cli, arguments, output) of a tiny run of every step CLI that runs a network."""
    scene, feats, folder, db = small
    return {
        "features": (features.cli, ["--image_dir", scene / "sessions", "--image_list",
                                    folder / "one.txt", "--feature_path", tmp_path / "f.h5",
                                    "--resize_max", "120"], tmp_path / "f.h5"),
        "global_features": (global_features.cli, [
            "--features", feats, "--global_path", tmp_path / "g.h5", "--num_clusters", "8",
            "--image_list", folder / "one.txt", "--fit_list", folder / "one.txt"],
            tmp_path / "g.h5"),
        "matching": (matching.cli, ["--pairs", folder / "pairs.txt", "--features", feats,
                                    "--matches", tmp_path / "m.h5", "--conf", "mnn"],
                     tmp_path / "m.h5"),
        "ground_truth": (ground_truth.cli, [
            "--scene", scene, "--global_descriptors", folder / "global.h5", "--features", feats,
            "--output", tmp_path / "l.npz", "--mode", "val", "--num_candidates", "2",
            "--max_queries", "2", "--matcher", "mnn"], tmp_path / "l.npz"),
        "pairs_from_gcsa": (pairs_from_gcsa.cli, [
            "--descriptors", folder / "global.h5", "--output", tmp_path / "p.txt",
            "--num_matched", "2", "--reranker", "aqe", "--db_prefix", "map/"],
            tmp_path / "p.txt"),
    }


@pytest.mark.parametrize("step", ["features", "global_features", "matching", "ground_truth",
                                  "pairs_from_gcsa"])
def test_device_cpu_runs_each_step(step, small, tmp_path):
    cli, args, output = cli_runs(small, tmp_path)[step]
    cli([str(a) for a in args] + ["--device", "cpu"])
    assert output.exists()


@pytest.mark.parametrize("step", ["features", "global_features", "matching", "ground_truth",
                                  "pairs_from_gcsa"])
def test_device_cuda_without_cuda_is_one_error_naming_the_flag(step, small, tmp_path,
                                                               monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # a machine without CUDA
    cli, args, output = cli_runs(small, tmp_path)[step]
    with pytest.raises(SystemExit) as exit_info:
        cli([str(a) for a in args] + ["--device", "cuda"])
    assert str(exit_info.value.code).startswith("error: --device cuda: this machine has no CUDA")
    assert not output.exists()


def test_main_job_refuses_cuda_without_cuda_in_one_line(tmp_path):
    """As a user runs it (subprocess, CUDA hidden): exit 1, no traceback, one error line naming
    --device, before any work (no scene generated, no output folder)."""
    proc = run_cli("pipelines.lamar_localize", ["--outputs", tmp_path / "out", "--device", "cuda"],
                   env={"CUDA_VISIBLE_DEVICES": ""})
    assert_fails_cleanly(proc, ["--device cuda", "no CUDA"], code=1)
    assert not (tmp_path / "out").exists()


def test_bogus_device_is_refused_before_any_work(small, tmp_path):
    scene, feats, folder, db = small
    calls = {
        "features": lambda: features.main("aliked-n16", scene / "sessions", image_list=db[:1],
                                          feature_path=tmp_path / "f.h5", device="meta"),
        "global": lambda: global_features.main("vlad", feats, global_path=tmp_path / "g.h5",
                                               device="meta"),
        "matching": lambda: matching.main("mnn", folder / "pairs.txt", feats,
                                          matches=tmp_path / "m.h5", device="meta"),
        "labels": lambda: ground_truth.main(scene, folder / "global.h5", feats,
                                            tmp_path / "l.npz", mode="val", matcher="mnn",
                                            device="meta"),
        "labels_sfm": lambda: ground_truth.main_from_model(tmp_path / "model", folder / "global.h5",
                                                           feats, tmp_path / "l.npz",
                                                           device="meta"),
        "pairs": lambda: pairs_from_gcsa.main(folder / "global.h5", tmp_path / "p.txt", 2,
                                              reranker="none", device="meta"),
    }
    for name, call in calls.items():
        with pytest.raises(UnknownNameError, match="--device meta: unknown device"):
            call()
    assert list(tmp_path.iterdir()) == []


def test_learned_rerankers_get_the_step_device():
    conf = pairs_from_gcsa._reranker_conf
    assert conf("gcsa", {}, "cpu") == {"device": "cpu"}
    assert conf("csa", {}, None) == {"device": str(resolve_device(None))}
    assert conf("gcsa", {"device": "cpu"}, None) == {"device": "cpu"}  # --reranker_conf's
    assert conf("aqe", {"k": 3}, "cpu") == {"k": 3}  # no network: no device option
    with pytest.raises(UserError, match="--device cpu and the re-ranker option 'device'"):
        conf("gcsa", {"device": "cuda:1"}, "cpu")


def test_step_outputs_do_not_depend_on_passing_the_default_device(small, tmp_path):
    """`device=None` and the device it resolves to give the same matches, byte for byte."""
    _, feats, folder, _ = small
    a = matching.main("mnn", folder / "pairs.txt", feats, matches=tmp_path / "a.h5")
    b = matching.main("mnn", folder / "pairs.txt", feats, matches=tmp_path / "b.h5",
                      device=resolve_device(None))
    assert list_h5_names(a) == list_h5_names(b)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        for name in list_h5_names(a):
            for key in fa[name]:
                assert fa[name][key][()].tobytes() == fb[name][key][()].tobytes()
