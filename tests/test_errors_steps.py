"""The image-side steps fail cleanly: features, global_features, matching, ground_truth,
localize, evaluate and hloc_export refuse bad flags, files, names and counts up front in one
line naming them and write nothing; plus the specific fixes (conf checks without a model,
readers naming the file and image or pair, h5 outputs that are not HDF5, empty results)."""
import importlib
import logging
import os
import re
import shutil
from collections import Counter
from functools import lru_cache
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest

from clitest import Case, Tree, bad_file, check
from gcsa_hloc import backends, evaluate, features, global_features, localize, matching
from gcsa_hloc.errors import FormatError, UnknownNameError, UserError
from gcsa_hloc.io import (H5Appender, list_h5_names, read_global_descriptors, read_keypoints,
                          read_matches, read_pairs, read_results)

FEATS, GLOBAL, MATCH = "gcsa_hloc.features", "gcsa_hloc.global_features", "gcsa_hloc.matching"
GT, LOC, EVAL, EXPORT = ("gcsa_hloc.ground_truth", "gcsa_hloc.localize", "gcsa_hloc.evaluate",
                         "gcsa_hloc.hloc_export")
TRI = "gcsa_hloc.triangulation"


def flags(defaults: dict, changes: dict) -> list:
    """A command line from `defaults` with `changes` applied (None drops a flag; a list value
    gives several arguments)."""
    args = {**defaults, **changes}
    out = []
    for k, v in args.items():
        if v is not None:
            out += [f"--{k}", *(v if isinstance(v, list) else [v])]
    return out


@lru_cache
def _names(features_path: Path) -> tuple[str, ...]:
    return tuple(list_h5_names(features_path))


def map_names(g) -> list[str]:
    return [n for n in _names(g.features) if n.startswith("map/")]


def query_names(g) -> list[str]:
    return [n for n in _names(g.features) if n.startswith("query_val_phone/")]


def text(t: Path, name: str, content: str) -> Path:
    path = t / name
    path.write_text(content)
    return path


def lines(t: Path, name: str, rows) -> Path:
    return text(t, name, "".join(f"{r}\n" for r in rows))


def undecodable_images(t: Path) -> Path:
    """An image folder whose one image, a.jpg, does not decode."""
    (t / "imgs").mkdir()
    bad_file(t, "garbage").rename(t / "imgs" / "a.jpg")
    return t / "imgs"


def feature_subset(t: Path, g, names) -> Path:
    """A features file holding only `names` of the run's features."""
    path = t / "feats-subset.h5"
    with h5py.File(g.features, "r") as src, h5py.File(path, "w") as dst:
        for n in names:
            src.copy(src[n], dst, n)
    return path


def scene_with(t: Path, g, empty_session: str | None = None) -> Path:
    """The run's scene as symlinks to its sessions (plus an empty query session)."""
    root = t / "scene"
    (root / "sessions").mkdir(parents=True)
    for s in g.sessions.iterdir():
        os.symlink(s, root / "sessions" / s.name)
    if empty_session:
        src, dst = g.sessions / "query_val_phone", root / "sessions" / empty_session
        (dst / "proc").mkdir(parents=True)
        shutil.copy(src / "sensors.txt", dst)
        for f in ("images.txt", "trajectories.txt", "proc/alignment_trajectories.txt"):
            (dst / f).write_text((src / f).read_text().splitlines(True)[0])  # header only
        (dst / "queries.txt").write_text("")
    return root


def image_folder(t: Path, g) -> Path:
    """A folder holding a copy of the first map image, under its name (that of list0.txt)."""
    path = t / "images" / map_names(g)[0]
    path.parent.mkdir(parents=True)
    shutil.copy(g.sessions / map_names(g)[0], path)
    return t / "images"


def model_copy(t: Path, g) -> Path:
    """A copy of the run's model, under `t` (watched with the rest of `t`)."""
    shutil.copytree(g.model, t / "model")
    return t / "model"


def features_copy(t: Path, g) -> Path:
    """A copy of the run's features, named `feats` in the export folder `t`."""
    shutil.copy(g.features, t / "feats.h5")
    return t / "feats.h5"


def model_folder(t: Path, content: bytes) -> Path:
    """A folder with COLMAP model file names holding `content`."""
    (t / "model").mkdir()
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        (t / "model" / f).write_bytes(content)
    return t / "model"


def feats(g, t, **changes):
    return flags({"image_dir": g.sessions, "feature_path": t / "f.h5", "resize_max": 160,
                  "image_list": lines(t, "list0.txt", map_names(g)[:1])}, changes)


def glob(g, t, **changes):
    one = lines(t, "one.txt", map_names(g)[:1])
    return flags({"features": g.features, "global_path": t / "g.h5", "num_clusters": 8,
                  "image_list": one, "fit_list": one}, changes)


def match(g, t, **changes):
    return flags({"pairs": two_map_pairs(g, t), "features": g.features,
                  "matches": t / "m.h5", "conf": "mnn"}, changes)


def two_map_pairs(g, t) -> Path:
    return lines(t, "pairs.txt", [f"{a} {b}" for a, b in read_pairs(g.map_pairs)[:2]])


def gt(g, t, **changes):
    return flags({"scene": g.scene, "global_descriptors": g.global_feats,
                  "features": g.features, "output": t / "labels.npz", "mode": "val",
                  "num_candidates": 2, "max_queries": 2, "matcher": "mnn"}, changes)


def loc(g, t, **changes):
    return ["localize", *flags({
        "reference_sfm": g.model, "scene": g.scene, "query_sessions": g.query_sessions,
        "retrieval": g.query_pairs.with_name("pairs-top1.txt"), "features": g.features,
        "matches": g.matches, "results": t / "results.txt"}, changes)]


def tri(g, t, **changes):
    return ["triangulate", *flags({
        "scene": g.scene, "sfm_dir": t / "sfm", "pairs": g.map_pairs, "features": g.features,
        "matches": g.matches}, changes)]


def poses(g, t, **changes):
    return flags({"results": g.localization, "poses_gt": g.localization}, changes)


def rerank(g, t, **changes):
    return flags({"gt": g.labels_val, "global_descriptors": g.global_feats,
                  "output": t / "eval.json", "rerankers": "none"}, changes)


def export(g, t, **changes):
    return flags({"scene": g.scene, "output": t / "hloc"}, changes)


def non_empty(t: Path) -> Path:
    (t / "mine").mkdir()
    (t / "mine" / "keep.txt").write_text("my own file\n")
    return t / "mine"



def device_cases(label: str, device: str, says: str) -> list[Case]:
    """`--device <device>` refused, naming the flag, by every step that runs a network."""
    steps = (("features", FEATS, feats), ("global", GLOBAL, glob), ("matching", MATCH, match),
             ("gt", GT, gt))
    return [Case(f"{name}-{label}", module, lambda g, t, run=run: run(g, t, device=device),
                 lambda g, t: [f"--device {device}", says]) for name, module, run in steps]


CASES = [
    # features
    Case("features-unknown-conf-before-images", FEATS,
         lambda g, t: feats(g, t, conf="nope", image_dir=undecodable_images(t),
                            image_list=lines(t, "list.txt", ["a.jpg"])),
         lambda g, t: ["--conf", "'nope'", "aliked-n16"]),
    Case("features-image-dir-is-a-file", FEATS, lambda g, t: feats(g, t, image_dir=g.features),
         lambda g, t: ["--image_dir", g.features]),
    Case("features-image-not-in-folder", FEATS,
         lambda g, t: feats(g, t, image_list=lines(t, "list.txt", [map_names(g)[0],
                                                                    "map/nope.jpg"])),
         lambda g, t: ["map/nope.jpg", g.sessions]),
    Case("features-undecodable-image", FEATS,
         lambda g, t: feats(g, t, image_dir=undecodable_images(t),
                            image_list=lines(t, "list.txt", ["a.jpg"])),
         lambda g, t: ["a.jpg"]),
    Case("features-output-inside-an-input", FEATS,
         lambda g, t: feats(g, t, image_dir=image_folder(t, g),
                            feature_path=t / "images" / "f.h5"),
         lambda g, t: ["--feature_path", t / "images" / "f.h5", "inside the input folder"]),
    Case("features-export-dir-output-inside-an-input", FEATS,
         lambda g, t: feats(g, t, image_dir=image_folder(t, g), feature_path=None,
                            export_dir=t / "images" / "feats"),
         lambda g, t: ["--export_dir", t / "images" / "feats", "inside the input folder"]),
    Case("features-output-is-text", FEATS,
         lambda g, t: feats(g, t, feature_path=bad_file(t, "text")),
         lambda g, t: ["--feature_path", t / "bad-text"]),
    # global_features
    Case("global-unknown-conf", GLOBAL, lambda g, t: glob(g, t, conf="netvlad2"),
         lambda g, t: ["--conf", "'netvlad2'", "vlad"]),
    Case("global-features-truncated", GLOBAL,
         lambda g, t: glob(g, t, features=bad_file(t, "truncated", g.features)),
         lambda g, t: [t / "bad-truncated.h5"]),
    Case("global-features-are-global-feats", GLOBAL,
         lambda g, t: glob(g, t, features=g.global_feats),
         lambda g, t: [g.global_feats, "no 'keypoints'"],
         watch=lambda g, t: [t, g.global_feats]),
    Case("global-output-is-the-input", GLOBAL, lambda g, t: glob(g, t, global_path=g.features),
         lambda g, t: ["--global_path", "input"], watch=lambda g, t: [t, g.features]),
    Case("global-output-inside-an-input", GLOBAL,
         lambda g, t: glob(g, t, image_dir=image_folder(t, g), global_path=t / "images" / "g.h5"),
         lambda g, t: ["--global_path", t / "images" / "g.h5", "inside the input folder"]),
    Case("global-vocabulary-garbage", GLOBAL,
         lambda g, t: glob(g, t, vocabulary=bad_file(t, "garbage")),
         lambda g, t: [t / "bad-garbage"]),
    # matching
    Case("matching-unknown-conf", MATCH, lambda g, t: match(g, t, conf="superglue2"),
         lambda g, t: ["--conf", "'superglue2'", "mnn"]),
    Case("matching-pairs-malformed", MATCH,
         lambda g, t: match(g, t, pairs=text(t, "p.txt", f"{map_names(g)[0]}\n")),
         lambda g, t: [f"{t / 'p.txt'}:1"]),
    Case("matching-pairs-name-unknown-image", MATCH,
         lambda g, t: match(g, t, pairs=text(t, "p.txt", f"{map_names(g)[0]} map/nope.jpg\n")),
         lambda g, t: ["map/nope.jpg", g.features]),
    Case("matching-output-is-an-input", MATCH,
         lambda g, t: match(g, t, features="feats", export_dir=t, matches=features_copy(t, g)),
         lambda g, t: ["--matches", t / "feats.h5", "is also an input"]),
    Case("matching-pairs-empty", MATCH,
         lambda g, t: match(g, t, pairs=bad_file(t, "empty")),
         lambda g, t: [t / "bad-empty"]),
    # ground_truth
    Case("gt-unknown-query-session", GT, lambda g, t: gt(g, t, query_sessions="query_val_nope"),
         lambda g, t: ["--query_sessions", "query_val_nope", g.scene, "query_val_phone"]),
    Case("gt-unknown-matcher", GT, lambda g, t: gt(g, t, matcher="nope"),
         lambda g, t: ["--matcher", "nope"], code=2),
    Case("gt-empty-session", GT,
         lambda g, t: gt(g, t, scene=scene_with(t, g, "query_val_empty"),
                         query_sessions="query_val_empty"),
         lambda g, t: ["query_val_empty"]),
    Case("gt-output-inside-an-input", GT,
         lambda g, t: gt(g, t, scene=scene_with(t, g), output=t / "scene" / "labels.npz"),
         lambda g, t: ["--output", t / "scene" / "labels.npz", "inside the input folder"]),
    Case("gt-matches-output-inside-an-input", GT,
         lambda g, t: gt(g, t, scene=scene_with(t, g), matches=t / "scene" / "m.h5"),
         lambda g, t: ["--matches", t / "scene" / "m.h5", "inside the input folder"]),
    Case("gt-features-lack-images", GT,
         lambda g, t: gt(g, t, features=feature_subset(t, g, map_names(g)[:3])),
         lambda g, t: [t / "feats-subset.h5"]),
    # --device: a CUDA device this machine lacks (none, or fewer than 100 GPUs)
    *device_cases("device-absent", "cuda:99", "CUDA"),
    # localize
    Case("loc-missing-model", LOC, lambda g, t: loc(g, t, reference_sfm=t / "nope"),
         lambda g, t: ["--reference_sfm", t / "nope"]),
    Case("loc-garbage-model", LOC,
         lambda g, t: loc(g, t, reference_sfm=model_folder(t, bytes(range(256)) * 64)),
         lambda g, t: [t / "model"]),
    Case("loc-unknown-query-session", LOC, lambda g, t: loc(g, t, query_sessions="query_val_x"),
         lambda g, t: ["--query_sessions", "query_val_x", g.scene, "query_val_phone"]),
    Case("loc-queries-malformed", LOC,
         lambda g, t: loc(g, t, scene=None, query_sessions=None,
                          queries=text(t, "q.txt", "q.jpg PINHOLE 320\n")),
         lambda g, t: [f"{t / 'q.txt'}:1"]),
    Case("loc-pairs-not-in-model", LOC,
         lambda g, t: loc(g, t, retrieval=text(t, "p.txt", f"{query_names(g)[0]} map/nope.jpg\n")),
         lambda g, t: ["map/nope.jpg"]),
    Case("loc-localize-output-inside-an-input", LOC,
         lambda g, t: loc(g, t, reference_sfm=model_copy(t, g), results=t / "model" / "r.txt"),
         lambda g, t: ["--results", t / "model" / "r.txt", "inside the input folder"]),
    Case("loc-triangulate-output-inside-an-input", LOC,
         lambda g, t: tri(g, t, scene=scene_with(t, g), sfm_dir=t / "scene" / "sfm"),
         lambda g, t: ["--sfm_dir", t / "scene" / "sfm", "inside the input folder"]),
    Case("triangulation-output-inside-an-input", TRI,
         lambda g, t: tri(g, t, scene=scene_with(t, g), sfm_dir=t / "scene" / "sfm")[1:],
         lambda g, t: ["--sfm_dir", t / "scene" / "sfm", "inside the input folder"]),
    Case("tri-sfm-dir-not-a-model", LOC, lambda g, t: tri(g, t, sfm_dir=non_empty(t)),
         lambda g, t: ["--sfm_dir", t / "mine"]),
    Case("triangulation-sfm-dir-not-a-model", TRI,
         lambda g, t: tri(g, t, sfm_dir=non_empty(t))[1:], lambda g, t: ["--sfm_dir", t / "mine"]),
    Case("triangulation-unknown-map-session", TRI,
         lambda g, t: tri(g, t, map_session="nope")[1:], lambda g, t: ["--map_session", "nope"]),
    # evaluate: poses
    Case("eval-results-empty", EVAL, lambda g, t: poses(g, t, results=bad_file(t, "empty")),
         lambda g, t: [t / "bad-empty", "no pose"]),
    Case("eval-results-garbage", EVAL, lambda g, t: poses(g, t, results=bad_file(t, "garbage")),
         lambda g, t: [f"{t / 'bad-garbage'}:"]),
    Case("eval-results-other-images", EVAL,
         lambda g, t: poses(g, t, results=text(t, "r.txt", "x.jpg 1 0 0 0 0 0 0\n")),
         lambda g, t: [t / "r.txt", g.localization]),
    # evaluate: re-rankers
    Case("eval-gt-truncated", EVAL, lambda g, t: rerank(g, t, gt=bad_file(t, "truncated",
                                                                          g.labels_val)),
         lambda g, t: [t / "bad-truncated.npz"]),
    # hloc_export
    Case("export-output-holds-the-scene", EXPORT,
         lambda g, t: export(g, t, scene=scene_with(t, g), output=t),
         lambda g, t: ["--output", "holds the scene"]),
    Case("export-output-inside-an-input", EXPORT,
         lambda g, t: export(g, t, scene=scene_with(t, g), output=t / "scene" / "hloc"),
         lambda g, t: ["--output", t / "scene" / "hloc", "inside the input folder"]),
    Case("export-unknown-session", EXPORT, lambda g, t: export(g, t, map_session="mop"),
         lambda g, t: ["--map_session", "mop", "query_val_phone"]),
]


# The same checks, run in process (cheap: no interpreter start): cli() exits with the line.
IN_PROCESS = [
    Case("features-negative-max-keypoints", FEATS, lambda g, t: feats(g, t, max_keypoints=-1),
         lambda g, t: ["--max_keypoints"]),
    Case("gt-zero-candidates", GT, lambda g, t: gt(g, t, num_candidates=0),
         lambda g, t: ["--num_candidates"]),
    Case("loc-results-is-a-folder", LOC, lambda g, t: loc(g, t, results=t),
         lambda g, t: ["--results", t]),
    Case("eval-unknown-reranker", EVAL, lambda g, t: rerank(g, t, rerankers="nope"),
         lambda g, t: ["--rerankers", "nope"]),
    Case("global-zero-clusters", GLOBAL, lambda g, t: glob(g, t, num_clusters=0),
         lambda g, t: ["--num_clusters"]),
    Case("matching-output-is-the-features", MATCH, lambda g, t: match(g, t, matches=g.features),
         lambda g, t: ["--matches", g.features], watch=lambda g, t: [t, g.features]),
    Case("matching-features-ref-missing", MATCH,
         lambda g, t: match(g, t, features_ref=t / "nope.h5"),
         lambda g, t: ["--features_ref", t / "nope.h5"]),
    Case("matching-matches-is-a-folder", MATCH, lambda g, t: match(g, t, matches=t),
         lambda g, t: ["--matches", t]),
    Case("eval-results-missing", EVAL, lambda g, t: poses(g, t, results=t / "nope.txt"),
         lambda g, t: ["--results", t / "nope.txt"]),
    Case("eval-conf-not-json", EVAL, lambda g, t: rerank(g, t, conf="none={oops"),
         lambda g, t: ["--conf", "none"]),
    Case("eval-unknown-device", EVAL, lambda g, t: rerank(g, t, device="tpu9"),
         lambda g, t: ["--device", "tpu9"]),
    Case("eval-output-is-the-labels", EVAL, lambda g, t: rerank(g, t, output=g.labels_val),
         lambda g, t: ["--output", g.labels_val], watch=lambda g, t: [t, g.labels_val]),
    Case("export-output-not-an-export", EXPORT, lambda g, t: export(g, t, output=non_empty(t)),
         lambda g, t: ["--output", t / "mine"]),
    *device_cases("unknown-device", "meta", "unknown device"),
    Case("loc-lamar-output-without-scene", LOC,
         lambda g, t: loc(g, t, scene=None, query_sessions=None, lamar_output=t / "l.txt",
                          queries=text(t, "q.txt", "q.jpg PINHOLE 320 240 1 1 1 1\n")),
         lambda g, t: ["--lamar_output"], code=2),
]


@pytest.mark.parametrize("module, command, output", [
    (FEATS, feats, "f.h5"), (GLOBAL, glob, "g.h5"), (MATCH, match, "m.h5"),
    (GT, gt, "labels.npz"), (LOC, loc, "results.txt"), (LOC, tri, "sfm"),
    (EVAL, poses, None), (EVAL, rerank, "eval.json"), (EXPORT, export, "hloc")],
    ids=lambda x: getattr(x, "__name__", None))
def test_the_good_commands_work(module, command, output, good, tmp_path):
    """The command lines that the cases break one flag at a time."""
    importlib.import_module(module).cli([str(a) for a in command(good, tmp_path)])
    assert output is None or (tmp_path / output).exists()


# The checks a step's module calls on its inputs, by the names it imports them under.
CHECKS = ("check_sessions", "existing_file", "existing_dir", "output_file", "output_dir",
          "positive", "check_h5_output", "check_output", "check_matcher", "resolve_device")


def spy(check: Callable, name: str, calls: list) -> Callable:
    """`check`, recording what each call is about in `calls`: the check and its first two
    arguments (a flag and its value, or the scene and a session list), a flag without its
    `--`."""
    def checked(*args, **kwargs):
        calls.append((name, *(a.removeprefix("--") if isinstance(a, str) else
                              tuple(a) if isinstance(a, (list, tuple)) else str(a)
                              for a in args[:2])))
        return check(*args, **kwargs)
    return checked


@pytest.mark.parametrize("module, command, sessions", [
    (GT, gt, [("map",), ("query_val_phone", "query_val_hololens")]),
    (LOC, loc, [("query_val_hololens", "query_val_phone")]),
    (EXPORT, export, [("map",), ("query_val_hololens", "query_val_phone")])],
    ids=["ground_truth", "localize", "hloc_export"])
def test_a_command_line_checks_each_input_once(module, command, sessions, good, tmp_path,
                                               monkeypatch):
    """The CLI parses, `main` checks: one good run checks each session list, path, count,
    conf and device once."""
    step = importlib.import_module(module)
    calls = []
    for name in CHECKS:
        if hasattr(step, name):
            monkeypatch.setattr(step, name, spy(getattr(step, name), name, calls))
    step.cli([str(a) for a in command(good, tmp_path)])
    assert [c[2] for c in calls if c[0] == "check_sessions"] == sessions
    assert [c for c, n in Counter(calls).items() if n > 1] == []


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_cli_fails_cleanly(case, good, tmp_path):
    check(case, good, tmp_path)


@pytest.mark.parametrize("case", IN_PROCESS, ids=lambda c: c.id)
def test_cli_fails_cleanly_in_process(case, good, tmp_path, capsys):
    module = importlib.import_module(case.module)
    args = [str(a) for a in case.args(good, tmp_path)]
    tree = Tree(*(case.watch(good, tmp_path) if case.watch else [tmp_path]))
    with pytest.raises(SystemExit) as exit_info:
        module.cli(args)
    line = str(exit_info.value.code) if case.code is None else capsys.readouterr().err
    assert (exit_info.value.code == case.code) if case.code else line.startswith("error: ")
    for mention in case.mentions(good, tmp_path):
        assert str(mention) in line
    tree.assert_unchanged()


# --------------------------------------------------------------------------- specific fixes


def test_check_conf_names_the_known_confs():
    for module, known in ((features, "aliked-n16"), (global_features, "vlad"),
                          (matching, "aliked+lightglue")):
        module.check_conf(known)
        module.check_conf(module.confs[known])
        with pytest.raises(UnknownNameError, match=f"--flag: unknown .*'nope'.*{re.escape(known)}"):
            module.check_conf("nope", "--flag")
    if backends.hloc_module("extract_features") is None:
        with pytest.raises(UnknownNameError, match="hloc"):
            features.check_conf({"model": {"name": "superpoint"}})


def test_readers_name_file_and_image_or_pair(good, tmp_path):
    name, e = map_names(good)[0], re.escape
    with pytest.raises(UnknownNameError, match=f"map/nope.jpg .*{e(str(good.features))}"):
        read_keypoints(good.features, ["map/nope.jpg"])
    with pytest.raises(FormatError, match=e(f"{name} in {good.global_feats} has no 'keypoints'")):
        read_keypoints(good.global_feats, [name])
    with pytest.raises(FormatError, match=e(f"{name} in {good.features} has no 'global_desc")):
        read_global_descriptors(good.features, [name])
    with pytest.raises(UnknownNameError, match=e(f"{name}, map/nope.jpg)") + ".*"
                       + e(str(good.matches))):
        read_matches(good.matches, name, "map/nope.jpg")
    with pytest.raises(UnknownNameError, match="map/nope.jpg"):
        read_global_descriptors(good.global_feats, [name, "map/nope.jpg"])
    bad = bad_file(tmp_path, "garbage")
    with pytest.raises(FormatError, match=e(f"{bad}:1: not a text file")):
        read_pairs(bad)


def test_h5_output_that_is_not_hdf5_is_refused(tmp_path):
    path = bad_file(tmp_path, "text")
    for overwrite in (False, True):
        with pytest.raises(FormatError, match="not a readable HDF5"):
            with H5Appender(path, ["x"], overwrite=overwrite) as out:
                out.add("a", {"x": np.zeros(1)})
    assert path.read_text().startswith("this is not")


def test_empty_results_warn_and_evaluate_refuses(good, tmp_path, caplog):
    empty = bad_file(tmp_path, "empty")
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        assert read_results(empty) == {}
    assert "holds no pose" in caplog.text
    with pytest.raises(UserError, match="holds no pose"):
        evaluate.evaluate_poses(empty, good.localization)
    report = evaluate.evaluate_poses(good.localization, good.localization, tmp_path / "p.json")
    assert all(v == 1.0 for v in report["recall"].values())
    zero_quaternion = text(tmp_path, "z.txt", f"{map_names(good)[0]} 0 0 0 0 1 2 3\n")
    with pytest.raises(FormatError, match="z.txt:1: .*non-zero quaternion"):
        read_results(zero_quaternion)


def test_partly_unknown_retrieval_warns_and_localizes(good, tmp_path, caplog):
    """hloc's behaviour: retrieved images absent from the model are dropped with a warning;
    only when none is left is it an error (the CLI case above)."""
    q = query_names(good)[0]
    pairs = [p for p in read_pairs(good.query_pairs) if p[0] == q][:1]  # one that is matched
    retrieval = lines(tmp_path, "p.txt", [f"{a} {b}" for a, b in pairs] + [f"{q} map/nope.jpg"])
    from gcsa_hloc.capture import Capture

    queries = localize.queries_from_capture(Capture(good.scene), ["query_val_phone"])
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        localize.main(good.model, queries, retrieval, good.features, good.matches,
                      tmp_path / "r.txt")
    assert "map/nope.jpg" in caplog.text
    assert (tmp_path / "r.txt").exists()


def test_ground_truth_writes_nothing_when_features_lack_images(good, tmp_path):
    """Checked before the pairs file is written and any pair is matched."""
    from gcsa_hloc import ground_truth

    subset = feature_subset(tmp_path, good, map_names(good)[:3])
    with pytest.raises(UnknownNameError, match="feats-subset.h5"):
        ground_truth.main(good.scene, good.global_feats, subset, tmp_path / "l.npz", "val",
                          num_candidates=2, matcher="mnn")
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == [
        "feats-subset.h5"]
