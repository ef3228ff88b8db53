"""The scene generator, training and the auxiliary pipelines fail cleanly: bad flags, paths and
files are refused up front in one line naming them, and nothing is written. Plus the specific
fixes: training on a scene without radio, `--overwrite` deleting only a scene of ours."""
import json
import logging
import shutil

import h5py
import numpy as np
import pytest

from clitest import Case, Tree, bad_file, check
from gcsa_hloc import side_info, synthetic, train, train_conf
from gcsa_hloc.errors import UserError
from gcsa_hloc.model import read_checkpoint

SYNTH, TRAIN, VIZ = "gcsa_hloc.synthetic", "gcsa_hloc.train", "gcsa_hloc.visualization"
COMPARE, SFM, HLOC = "pipelines.compare_rerankers", "pipelines.train_from_sfm", \
    "pipelines.hloc_example"
SPREAD, CONF_DIFF = "pipelines.seed_spread", "pipelines.conf_difference"


def fit(g):
    return g.labels_train.parent / "labels-fit.npz"


def select(g):
    return g.labels_train.parent / "labels-select.npz"


def synth(g, t, *extra):
    return ["--output", t / "scene", "--preset", "tiny", *extra]


def training(g, t, *extra):
    """A good training command (tiny conf) into t/out, plus `extra` flags (the last wins)."""
    return ["--train", fit(g), "--val", select(g), "--global_descriptors", g.global_feats,
            "--side_info", g.side_info, "--conf", "tiny", "--device", "cpu", "--output",
            t / "out", *extra]


def first_query(g) -> str:
    return str(np.load(fit(g))["query_names"][0])


def side_info_without_an_image(g, t):
    path = t / "side.h5"
    shutil.copy(g.side_info, path)
    with h5py.File(path, "a") as fd:
        del fd[first_query(g)]
    return path


def descriptors_of_wrong_shape(g, t):
    path = t / "global.h5"
    shutil.copy(g.global_feats, path)
    with h5py.File(path, "a") as fd:
        name = f"{first_query(g)}/global_descriptor"
        dim = fd[name].shape[0]
        del fd[name]
        fd[name] = np.zeros((2, dim), np.float32)
    return path


def notes(t):
    """A user's folder that is not a scene."""
    (t / "notes").mkdir(exist_ok=True)
    (t / "notes" / "todo.txt").write_text("buy milk\n")
    return t / "notes"


def resumable_elsewhere(g, t):
    """A copy of the good training's output folder, for a run of another conf to resume."""
    shutil.copytree(g.checkpoint.parent, t / "out")
    return t / "out"


def results_json(t, text):
    (t / "run").mkdir(exist_ok=True)
    (t / "run" / "results.json").write_text(text)
    return t / "run" / "results.json"


def examples(g, t, *extra):
    return ["examples", "--scene", g.scene, "--pairs", g.query_pairs, g.gcsa_pairs, "--labels",
            g.labels_val, "--num", "1", "--output", t / "ex.png", *extra]


def sfm(g, t, *extra):
    return ["--reference_sfm", g.model, "--features", g.features, "--global_descriptors",
            g.global_feats, "--train_conf", "tiny", "--output", t / "out", *extra]


def hloc_dataset(t):
    """A folder in hloc's layout whose reference model folder holds no model."""
    root = t / "dataset"
    for sub in ("images", "reference_model", "queries"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "queries" / "queries_with_intrinsics.txt").write_text(
        "q.jpg PINHOLE 320 240 260 260 160 120\n")
    return root


def compare_summary_as_fit(g, t):
    """compare_rerankers on a copy of the run's results.json whose summary path
    (compare/tiny.json beside it) holds the training labels given as --fit."""
    results = results_json(t, g.results_json.read_text())
    (t / "run" / "compare").mkdir()
    shutil.copy(fit(g), t / "run" / "compare" / "tiny.json")
    return ["--results", results, "--outputs", g.outputs, "--fit", t / "run" / "compare" /
            "tiny.json", "--train_conf", "tiny"]


def scene_copy(g, t):
    """A copy of the tiny scene under t (a case may write into it only if it is broken)."""
    shutil.copytree(g.scene, t / "scene")
    return t / "scene"


def hloc(g, t, *extra):
    return ["--dataset", t / "nope", "--outputs", t / "out", "--matcher", "mnn", *extra]


CASES = [
    # the scene generator: counts, seed, the output folder
    Case("synthetic-negative-count", SYNTH, lambda g, t: synth(g, t, "--phone_queries", "-1"),
         lambda g, t: ["--phone_queries"]),
    Case("synthetic-overwrite-not-a-scene", SYNTH,
         lambda g, t: ["--output", notes(t), "--preset", "tiny", "--overwrite"],
         lambda g, t: ["--overwrite", t / "notes"]),
    Case("synthetic-exists", SYNTH, lambda g, t: ["--output", notes(t), "--preset", "tiny"],
         lambda g, t: ["--overwrite", t / "notes"]),
    Case("synthetic-output-is-a-file", SYNTH,
         lambda g, t: ["--output", bad_file(t, "text"), "--preset", "tiny"],
         lambda g, t: ["--output", t / "bad-text"]),
    # training: labels, descriptors, side info, counts, conf, output, resume
    Case("train-csa-with-affinities", TRAIN,
         lambda g, t: training(g, t, "--method", "csa", "--affinities", "radio"),
         lambda g, t: ["--affinities radio", "CSA"]),
    Case("train-labels-missing", TRAIN, lambda g, t: training(g, t, "--train", t / "nope.npz"),
         lambda g, t: ["--train", t / "nope.npz"]),
    Case("train-labels-garbage", TRAIN,
         lambda g, t: training(g, t, "--train", bad_file(t, "garbage", fit(g))),
         lambda g, t: ["--train", t / "bad-garbage.npz"]),
    Case("train-labels-truncated", TRAIN,
         lambda g, t: training(g, t, "--val", bad_file(t, "truncated", select(g))),
         lambda g, t: ["--val", t / "bad-truncated.npz"]),
    Case("train-labels-folder", TRAIN,
         lambda g, t: training(g, t, "--val", bad_file(t, "folder")),
         lambda g, t: ["--val", t / "bad-folder"]),
    Case("train-descriptors-lack-the-images", TRAIN,
         lambda g, t: training(g, t, "--global_descriptors", g.features),
         lambda g, t: ["--global_descriptors", g.features]),
    Case("train-descriptors-wrong-shape", TRAIN,
         lambda g, t: training(g, t, "--global_descriptors", descriptors_of_wrong_shape(g, t)),
         lambda g, t: [t / "global.h5"]),
    Case("train-side-info-lacks-an-image", TRAIN,
         lambda g, t: training(g, t, "--side_info", side_info_without_an_image(g, t)),
         lambda g, t: ["--side_info", first_query(g)]),
    Case("train-zero-epochs", TRAIN, lambda g, t: training(g, t, "--epochs", "0"),
         lambda g, t: ["--epochs"]),
    Case("train-unknown-conf", TRAIN, lambda g, t: training(g, t, "--conf", "huge"),
         lambda g, t: ["--conf"], code=2),
    Case("train-output-is-an-input", TRAIN, lambda g, t: training(g, t, "--output", fit(g)),
         lambda g, t: ["--output", fit(g)], watch=lambda g, t: [t, fit(g).parent]),
    Case("train-resume-other-conf", TRAIN,
         lambda g, t: training(g, t, "--output", resumable_elsewhere(g, t), "--epochs", "4",
                               "--resume"),
         lambda g, t: ["--resume"]),
    # the re-ranker comparison: its results.json (emptied, truncated, no steps), its inputs
    Case("compare-results-emptied", COMPARE,
         lambda g, t: ["--results", results_json(t, ""), "--train_conf", "tiny"],
         lambda g, t: ["--results", t / "run" / "results.json"]),
    Case("compare-results-truncated", COMPARE,
         lambda g, t: ["--results", results_json(t, g.results_json.read_text()[:200]),
                       "--train_conf", "tiny"],
         lambda g, t: ["--results", t / "run" / "results.json"]),
    Case("compare-results-without-steps", COMPARE,
         lambda g, t: ["--results", results_json(t, json.dumps({"rerankers": {}})),
                       "--train_conf", "tiny"],
         lambda g, t: ["--results", t / "run" / "results.json"]),
    Case("compare-results-folder", COMPARE,
         lambda g, t: ["--results", bad_file(t, "folder"), "--train_conf", "tiny"],
         lambda g, t: ["--results", t / "bad-folder"]),
    Case("compare-output-is-an-input", COMPARE, compare_summary_as_fit,
         lambda g, t: ["--results", t / "run" / "compare" / "tiny.json"]),
    Case("compare-fit-garbage", COMPARE,
         lambda g, t: ["--results", g.results_json, "--fit", bad_file(t, "garbage", fit(g)),
                       "--train_conf", "tiny"],
         lambda g, t: ["--fit", t / "bad-garbage.npz"],
         watch=lambda g, t: [t, g.results_json.parent]),
    # pictures
    Case("viz-labels-garbage", VIZ,
         lambda g, t: examples(g, t, "--labels", bad_file(t, "garbage", g.labels_val)),
         lambda g, t: ["--labels", t / "bad-garbage.npz"]),
    Case("viz-examples-output-is-an-input", VIZ,
         lambda g, t: examples(g, t, "--output", g.query_pairs),
         lambda g, t: ["--output", g.query_pairs], watch=lambda g, t: [t, g.query_pairs]),
    Case("viz-matches-output-inside-an-input", VIZ,
         lambda g, t: ["matches", "--scene", g.scene, "--results", g.localization,
                       "--reference_sfm", g.model, "--pairs", g.query_pairs, "--features",
                       g.features, "--matches", g.matches, "--output", g.model / "m.png"],
         lambda g, t: ["--output", g.model / "m.png", g.model], watch=lambda g, t: [t, g.model]),
    Case("viz-floormap-output-inside-an-input", VIZ,
         lambda g, t: ["floormap", "--scene", g.scene, "--results", g.localization,
                       "--output", g.sessions / "floor.png"],
         lambda g, t: ["--output", g.sessions / "floor.png"], watch=lambda g, t: [t, g.scene]),
    Case("viz-unknown-session", VIZ, lambda g, t: examples(g, t, "--queries", "query_val_ipad"),
         lambda g, t: ["--queries", "query_val_ipad"]),
    Case("viz-results-emptied", VIZ,
         lambda g, t: ["floormap", "--scene", g.scene, "--output", t / "floor.png",
                       "--results", bad_file(t, "empty", g.localization)],
         lambda g, t: ["--results", t / "bad-empty.txt"]),
    # training from a COLMAP model
    Case("sfm-not-a-model", SFM, lambda g, t: sfm(g, t, "--reference_sfm", bad_file(t, "folder")),
         lambda g, t: ["--reference_sfm", t / "bad-folder"]),
    Case("sfm-features-lack-keypoints", SFM, lambda g, t: sfm(g, t, "--features", g.global_feats),
         lambda g, t: ["--features", "keypoints"]),
    Case("sfm-zero-candidates", SFM, lambda g, t: sfm(g, t, "--num_candidates", "0"),
         lambda g, t: ["--num_candidates"]),
    Case("sfm-output-is-the-model", SFM, lambda g, t: sfm(g, t, "--output", g.model),
         lambda g, t: ["--output", g.model], watch=lambda g, t: [t, g.model]),
    # hloc's example pipeline
    Case("hloc-dataset-missing", HLOC, lambda g, t: hloc(g, t),
         lambda g, t: ["--dataset", t / "nope"]),
    Case("hloc-dataset-without-model", HLOC, lambda g, t: hloc(g, t, "--dataset", hloc_dataset(t)),
         lambda g, t: ["--dataset", t / "dataset" / "reference_model"]),
    Case("hloc-output-inside-an-input", HLOC,
         lambda g, t: hloc(g, t, "--dataset", hloc_dataset(t), "--outputs", t / "dataset" / "o"),
         lambda g, t: ["--outputs", t / "dataset" / "o", t / "dataset"]),
    Case("hloc-json-is-the-outputs", HLOC,
         lambda g, t: hloc(g, t, "--dataset", hloc_dataset(t), "--json", t / "out"),
         lambda g, t: ["--json", t / "out", "a folder the command writes into"]),
    Case("hloc-zero-num-loc", HLOC, lambda g, t: hloc(g, t, "--num_loc", "0"),
         lambda g, t: ["--num_loc"]),
    Case("hloc-checkpoint-truncated", HLOC,
         lambda g, t: hloc(g, t, "--checkpoint", bad_file(t, "truncated", g.checkpoint)),
         lambda g, t: ["--checkpoint", t / "bad-truncated.pt"]),
    # the spread over seeds
    Case("spread-results-missing", SPREAD, lambda g, t: [g.results_json, t / "nope.json"],
         lambda g, t: [t / "nope.json"]),
    Case("spread-results-garbage", SPREAD,
         lambda g, t: [g.results_json, bad_file(t, "garbage", g.results_json)],
         lambda g, t: [t / "bad-garbage.json"]),
    Case("spread-one-run", SPREAD, lambda g, t: [g.results_json], lambda g, t: ["at least two"]),
    Case("spread-output-is-its-picture", SPREAD,
         lambda g, t: [g.results_json, g.results_json, "--output", t / "spread.png"],
         lambda g, t: ["--output", t / "spread.png", "overwritten by its picture"]),
    Case("spread-output-is-an-input", SPREAD,
         lambda g, t: [g.results_json, g.results_json, "--output", g.results_json],
         lambda g, t: ["--output", g.results_json], watch=lambda g, t: [t, g.results_json.parent]),
    Case("spread-baseline-garbage", SPREAD,
         lambda g, t: [g.results_json, g.results_json, "--baseline",
                       *[bad_file(t, "garbage", g.results_json)] * 2],
         lambda g, t: [t / "bad-garbage.json"]),
    Case("spread-margin-negative", SPREAD,
         lambda g, t: [g.results_json, g.results_json, "--baseline", g.results_json,
                       g.results_json, "--margin", "-1"],
         lambda g, t: ["--margin", ">= 0"]),
    # a conf's runs against a baseline's on several scenes
    Case("conf-difference-unpaired", CONF_DIFF,
         lambda g, t: ["--runs", g.results_json, g.results_json, "--baseline", g.results_json,
                       g.results_json, "--runs", g.results_json, g.results_json],
         lambda g, t: ["one --baseline per --runs"]),
    Case("conf-difference-garbage", CONF_DIFF,
         lambda g, t: ["--runs", *[bad_file(t, "garbage", g.results_json)] * 2, "--baseline",
                       g.results_json, g.results_json],
         lambda g, t: [t / "bad-garbage.json"]),
    Case("conf-difference-output-is-an-input", CONF_DIFF,
         lambda g, t: ["--runs", g.results_json, g.results_json, "--baseline", g.results_json,
                       g.results_json, "--output", g.results_json],
         lambda g, t: ["--output", g.results_json], watch=lambda g, t: [t, g.results_json.parent]),
    Case("spread-seeds-output-inside-an-input", SPREAD,
         lambda g, t: ["--seeds", "0", "1", "--output", scene_copy(g, t) / "spread.json", "--",
                       "--scene_dir", t / "scene", "--outputs", t / "out", "--reranker", "none",
                       "--train_conf", "tiny"],
         lambda g, t: ["--output", t / "scene" / "spread.json", t / "scene"]),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_cli_fails_cleanly(case, good, tmp_path):
    check(case, good, tmp_path)


def fails_in_process(cli, argv, mentions, tmp):
    """`cli(argv)` in this process (no import cost): one `error:` line naming `mentions`,
    nothing written under `tmp`."""
    tree = Tree(tmp)
    with pytest.raises(SystemExit) as exit_:
        cli([str(a) for a in argv])
    text = str(exit_.value.code)
    assert text.startswith("error: ") and "\n" not in text, text
    for m in mentions:
        assert str(m) in text, (m, text)
    tree.assert_unchanged()


@pytest.mark.parametrize("flags, mention", [
    (["--batch_size", "-4"], "--batch_size"), (["--K1", "0"], "--K1"), (["--lr", "0"], "--lr"),
    (["--input_dropout", "1.5"], "--input_dropout"),
    (["--L", "99"], "--L"), (["--num_heads", "3"], "--num_heads"),
    (["--device", "gpu"], "--device"), (["--descriptor_conf", "{bad"], "--descriptor_conf"),
    (["--affinity_conf", '{"radiuss": 1}'], "--affinity_conf"),
    (["--side_info", "nope.h5"], "--side_info"),
])
def test_train_refuses_bad_flags_up_front(good, tmp_path, flags, mention):
    fails_in_process(train.cli, training(good, tmp_path, *flags), [mention], tmp_path)


def test_train_refuses_a_stage1_checkpoint_that_is_none(good, tmp_path):
    path = bad_file(tmp_path, "garbage", good.checkpoint)
    fails_in_process(train.cli, training(good, tmp_path, "--stage1_checkpoint", path),
                     ["--stage1_checkpoint", path], tmp_path)


def without_radio(scene, root):
    """A copy of `scene` without any WiFi/BT: no wifi.txt, bt.txt, nor their sensors."""
    shutil.copytree(scene, root)
    for session in (root / "sessions").iterdir():
        for name in ("wifi.txt", "bt.txt"):
            (session / name).unlink(missing_ok=True)
        sensors = session / "sensors.txt"
        lines = sensors.read_text().splitlines()
        sensors.write_text("".join(f"{line}\n" for line in lines
                                   if line.split(",")[2:3] not in ([" wifi"], [" bluetooth"])))
    return root


def test_a_scene_without_radio_trains_on_positions(good, tmp_path, caplog):
    """No WiFi/BT anywhere: the radio affinity is dropped with one warning, and the model
    trains on the positional affinity alone (it used to crash in radio_affinity)."""
    scene = without_radio(good.scene, tmp_path / "scene")
    assert "wifi" not in (scene / "sessions" / "map" / "sensors.txt").read_text()
    side = side_info.main(scene, tmp_path / "side_info.h5")
    conf = train.fit_to_labels(train_conf.CONFS["tiny"], fit(good))
    assert conf["affinities"] == ["positional-db", "radio"]
    caplog.clear()  # side_info warned about the missing radio already
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        final = train.main(conf, fit(good), [select(good)], [good.global_feats], tmp_path / "out",
                           side_info=side, device="cpu")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len([w for w in warnings if "radio" in w]) == 1, warnings
    ckpt = read_checkpoint(final)
    assert ckpt["affinity"] == ["positional-db"] and ckpt["train_conf"]["affinities"] == [
        "positional-db"]
    assert train.main(conf, fit(good), [select(good)], [good.global_feats], tmp_path / "out",
                      side_info=side, device="cpu") == final  # a rerun finds it done


def test_overwrite_replaces_only_a_scene_of_ours(tmp_path, monkeypatch):
    """--overwrite replaces a folder holding exactly a generated scene and refuses any other
    (a user's notes once got deleted); the message names the flag."""
    def fake_scene(root, building, preset, seed, num_workers):
        (root / "sessions" / "map").mkdir(parents=True)
        (root / synthetic.SCENE_FILE).write_text(json.dumps({"seed": seed}))
        return 0

    monkeypatch.setattr(synthetic.scene, "build", lambda params, seed: None)
    monkeypatch.setattr(synthetic.scene, "_write_scene", fake_scene)
    root = synthetic.generate(tmp_path / "scene", preset="tiny", seed=1)
    assert synthetic.is_scene(root)
    synthetic.generate(root, preset="tiny", seed=2, overwrite=True)
    assert json.loads((root / synthetic.SCENE_FILE).read_text()) == {"seed": 2}
    (root / "notes.txt").write_text("mine\n")
    assert not synthetic.is_scene(root)
    fails_in_process(synthetic.cli, ["--output", root, "--preset", "tiny", "--overwrite"],
                     ["--overwrite", root], tmp_path)
    assert (root / "notes.txt").read_text() == "mine\n"
    with pytest.raises(FileExistsError, match="--overwrite"):
        synthetic.generate(root, preset="tiny")


@pytest.mark.parametrize("flags, mention", [
    (["--floors", "0"], "--floors"), (["--seed", "-3"], "--seed"),
    (["--hololens_queries", "-2"], "--hololens_queries"), (["--designs", "0"], "--designs"),
    (["--image_size", "0"], "--image_size"), (["--num_workers", "0"], "--num_workers"),
    (["--miss_probability", "1.5"], "--miss_probability"),
    (["--phone_queries", "5", "--query_phone_subsessions", "0"], "--query_phone_subsessions"),
    (["--room_height", "9"], "--floor_height"),
])
def test_scene_counts_are_checked_before_building(tmp_path, monkeypatch, flags, mention):
    monkeypatch.setattr(synthetic.scene, "build", lambda *a: pytest.fail("built a bad scene"))
    fails_in_process(synthetic.cli, synth(None, tmp_path, *flags), [mention], tmp_path)


def test_scene_files_are_checked(tmp_path):
    (tmp_path / synthetic.SCENE_FILE).write_text('{"params": ')
    with pytest.raises(UserError, match="synthetic_scene.json"):
        synthetic.load_scene_description(tmp_path)
    rooms = tmp_path / "sessions" / "map" / "proc" / "synthetic_rooms.txt"
    rooms.parent.mkdir(parents=True)
    rooms.write_text("# image, floor, room\nmap/a.jpg, one, 2\n")
    with pytest.raises(UserError, match="synthetic_rooms.txt:2"):
        synthetic.load_image_rooms(tmp_path)


def test_ctrl_c_while_rendering_ends_in_one_line(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while the render
    workers run: one `interrupted:` line, exit 130, no worker traceback and no native stack
    dump (the workers used to print 46 lines of them)."""
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", SYNTH, "--output", str(tmp_path / "scene"), "--preset", "default",
         "--num_workers", "2"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # not ignored as in `&`
    seen = ""
    while "render:" not in seen:  # the progress bar of the render pool
        char = proc.stderr.read(1)
        assert char, seen[-2000:]
        seen += char
    os.killpg(proc.pid, signal.SIGINT)
    err = seen + proc.stderr.read()
    proc.wait(timeout=120)
    lines = [line for line in err.replace("\r", "\n").splitlines()
             if line.strip() and not line.startswith("render:")
             and not line.startswith("[")]  # log lines of the generator
    assert proc.returncode in (130, -signal.SIGINT), err[-3000:]
    assert len(lines) == 1 and lines[0].startswith("interrupted:"), lines[:20]
