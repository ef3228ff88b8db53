"""The retrieval side fails cleanly: pairs_from_gcsa, side_info and capture refuse bad flags,
files, names and counts up front in one line naming them and write nothing; plus the specific
fixes (re-ranker confs, checkpoints, radio-less scenes, camera and radio lines of a capture)."""
import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from clitest import Case, Tree, bad_file, check
from gcsa_hloc import capture, pairs_from_gcsa, side_info
from gcsa_hloc.affinity import batch_affinities
from gcsa_hloc.capture import Capture
from gcsa_hloc.errors import FormatError, UnknownNameError, UserError
from gcsa_hloc.io import list_h5_names, read_pairs
from gcsa_hloc.model import load_checkpoint
from gcsa_hloc.rerank import get_reranker
from helpers import replace_line

PAIRS, SIDE, CAPTURE = "gcsa_hloc.pairs_from_gcsa", "gcsa_hloc.side_info", "gcsa_hloc.capture"
QUIRKS = Path(__file__).parent / "fixtures" / "lamar_quirks"


def pairs(g, t, **flags):
    """A working GCSA command line on the tiny run, with `flags` replaced (None drops one)."""
    args = {"descriptors": g.global_feats, "output": t / "pairs.txt", "num_matched": 5,
            "query_prefix": "query_val", "db_prefix": "map/", "reranker": "gcsa",
            "checkpoint": g.checkpoint, "side_info": g.side_info, "num_candidates": 20}
    args.update(flags)
    return [x for k, v in args.items() if v is not None for x in (f"--{k}", v)]


def map_names(g) -> list[str]:
    return [n for n in list_h5_names(g.global_feats) if n.startswith("map/")]


def descriptors(t, g, dim=None, key="global_descriptor") -> Path:
    """A descriptor file of the run's images: `dim`-D, or with `key` instead of the
    descriptor dataset."""
    path = t / f"desc-{dim}-{key}.h5"
    with h5py.File(path, "w") as fd:
        for n in list_h5_names(g.global_feats):
            fd.create_dataset(f"{n}/{key}", data=np.ones(dim or 4, np.float32))
    return path


def side_subset(t, g) -> Path:
    """A side-info file holding one database image only."""
    path = t / "side-one.h5"
    with h5py.File(g.side_info, "r") as src, h5py.File(path, "w") as dst:
        src.copy(src[map_names(g)[0]], dst, map_names(g)[0])
    return path


def side_with_nan_pose(t, g) -> Path:
    """A copy of the side-info file with one NaN in the pose of the first map image."""
    path = t / "side-nan.h5"
    shutil.copy(g.side_info, path)
    with h5py.File(path, "a") as fd:
        fd[f"{map_names(g)[0]}/cam_to_world"][0, 3] = np.nan
    return path


def checkpoint_with_a_nan_weight(t, g) -> Path:
    """A copy of the GCSA checkpoint with one weight set to NaN."""
    ckpt = torch.load(g.checkpoint, map_location="cpu", weights_only=False)
    key = next(k for k, v in ckpt["model"].items() if v.is_floating_point())
    ckpt["model"][key].view(-1)[0] = float("nan")
    torch.save(ckpt, t / "nan.pt")
    return t / "nan.pt"


def scene_copy(g, t) -> Path:
    """A copy of the tiny scene under `t` (watched with the rest of `t`)."""
    shutil.copytree(g.scene, t / "scene")
    return t / "scene"


def model_copy(g, t) -> Path:
    """A copy of the run's model under `t` (watched with the rest of `t`)."""
    shutil.copytree(g.model, t / "model")
    return t / "model"


def image_list(t, names) -> Path:
    path = t / "list.txt"
    path.write_text("".join(f"{n}\n" for n in names))
    return path


def copy(t, src) -> Path:
    dst = t / Path(src).name
    shutil.copy(src, dst)
    return dst


def edited_scene(g, t, session, file, edit) -> Path:
    """A copy of the tiny scene whose `session/file` lines are changed by edit(lines)."""
    root = t / "scene"
    shutil.copytree(g.scene, root)
    path = root / "sessions" / session / file
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    return root


def zero_focal(lines):
    i = next(i for i, line in enumerate(lines) if "camera, PINHOLE" in line)
    fields = lines[i].split(", ")
    lines[i] = ", ".join(fields[:6] + ["0"] + fields[7:])  # fx = 0
    return lines


def orphan_radio(lines):
    lines[2] = lines[2].replace("/wifi_sensor", "_typo/wifi_sensor")
    return lines


def line_of(g, t, session, file, needle) -> str:
    """`session/file:N` of the first line of the edited copy containing `needle`."""
    text = (t / "scene" / "sessions" / session / file).read_text().splitlines()
    return f"{session}/{file}:{next(i for i, x in enumerate(text, 1) if needle in x)}"


def with_old_pairs(g, t, **flags):
    """`pairs` with a good old pairs file in place, which a failed run must not change."""
    (t / "pairs.txt").write_text("old pairs\n")
    return pairs(g, t, **flags)


CASES = [
    # --descriptors: missing, garbage, truncated, folder, wrong shape, lacking the dataset
    Case("desc-missing", PAIRS, lambda g, t: pairs(g, t, descriptors=t / "nope.h5"),
         lambda g, t: ["--descriptors", t / "nope.h5"]),
    Case("desc-garbage", PAIRS, lambda g, t: pairs(g, t, descriptors=bad_file(t, "garbage")),
         lambda g, t: [t / "bad-garbage"]),
    Case("desc-truncated", PAIRS,
         lambda g, t: pairs(g, t, descriptors=bad_file(t, "truncated", g.global_feats)),
         lambda g, t: [t / "bad-truncated.h5"]),
    Case("desc-folder", PAIRS, lambda g, t: pairs(g, t, descriptors=bad_file(t, "folder")),
         lambda g, t: ["--descriptors", t / "bad-folder"]),
    Case("desc-wrong-dim", PAIRS, lambda g, t: pairs(g, t, descriptors=descriptors(t, g, 16)),
         lambda g, t: [g.checkpoint, "16-D"]),
    Case("desc-no-dataset", PAIRS,
         lambda g, t: pairs(g, t, descriptors=descriptors(t, g, key="image_size")),
         lambda g, t: [t / "desc-None-image_size.h5", map_names(g)[0], "global_descriptor"]),
    # image lists and the database model
    Case("query-list-unknown-image", PAIRS,
         lambda g, t: pairs(g, t, query_prefix=None,
                            query_list=image_list(t, ["query_val_phone/raw_data/nope.jpg"])),
         lambda g, t: ["--query_list", "query_val_phone/raw_data/nope.jpg"]),
    Case("db-model-not-colmap", PAIRS, lambda g, t: pairs(g, t, db_model=bad_file(t, "folder")),
         lambda g, t: ["--db_model", t / "bad-folder", "COLMAP"]),
    # side information
    Case("side-garbage", PAIRS, lambda g, t: pairs(g, t, side_info=bad_file(t, "garbage")),
         lambda g, t: [t / "bad-garbage"]),
    Case("side-lacks-images", PAIRS, lambda g, t: pairs(g, t, side_info=side_subset(t, g)),
         lambda g, t: [t / "side-one.h5", "lacks"]),
    Case("side-nan-pose", PAIRS, lambda g, t: pairs(g, t, side_info=side_with_nan_pose(t, g)),
         lambda g, t: [t / "side-nan.h5", map_names(g)[0], "cam_to_world", "finite"]),
    # checkpoints
    Case("ckpt-missing", PAIRS, lambda g, t: pairs(g, t, checkpoint=t / "nope.pt"),
         lambda g, t: ["--checkpoint", t / "nope.pt"]),
    Case("ckpt-garbage", PAIRS, lambda g, t: pairs(g, t, checkpoint=bad_file(t, "garbage")),
         lambda g, t: [t / "bad-garbage", "not a torch checkpoint"]),
    Case("ckpt-truncated", PAIRS,
         lambda g, t: pairs(g, t, checkpoint=bad_file(t, "truncated", g.checkpoint)),
         lambda g, t: [t / "bad-truncated.pt", "not a torch checkpoint"]),
    Case("ckpt-nan-weight", PAIRS,
         lambda g, t: pairs(g, t, checkpoint=checkpoint_with_a_nan_weight(t, g)),
         lambda g, t: [t / "nan.pt", "NaN or inf weights"]),
    Case("ckpt-gcsa-for-csa", PAIRS, lambda g, t: pairs(g, t, reranker="csa"),
         lambda g, t: [g.checkpoint, "--reranker gcsa"]),
    # names and counts
    Case("reranker-unknown", PAIRS, lambda g, t: pairs(g, t, reranker="gsca"),
         lambda g, t: ["--reranker"], code=2),
    Case("num-matched-negative", PAIRS, lambda g, t: pairs(g, t, num_matched=-1),
         lambda g, t: ["--num_matched", "-1"]),
    Case("num-candidates-zero", PAIRS, lambda g, t: pairs(g, t, num_candidates=0),
         lambda g, t: ["--num_candidates", "0"]),
    Case("batch-size-negative", PAIRS, lambda g, t: pairs(g, t, batch_size=-1),
         lambda g, t: ["--batch_size", "-1"]),
    Case("aqe-k-negative", PAIRS,
         lambda g, t: pairs(g, t, reranker="aqe", checkpoint=None, reranker_conf='{"k": -3}'),
         lambda g, t: ["'k'", "aqe", "-3"]),
    # outputs
    Case("output-folder", PAIRS, lambda g, t: pairs(g, t, output=bad_file(t, "folder")),
         lambda g, t: ["--output", t / "bad-folder"]),
    Case("output-is-descriptors", PAIRS,
         lambda g, t: pairs(g, t, descriptors=copy(t, g.global_feats),
                            output=t / g.global_feats.name),
         lambda g, t: ["--output", t / g.global_feats.name]),
    Case("pairs-output-inside-an-input", PAIRS,
         lambda g, t: pairs(g, t, db_prefix=None, db_model=model_copy(g, t),
                            output=t / "model" / "pairs.txt"),
         lambda g, t: ["--output", t / "model" / "pairs.txt", "inside the input folder"]),
    Case("scores-is-output", PAIRS,
         lambda g, t: pairs(g, t, scores=t / "pairs.txt"), lambda g, t: ["--scores"]),
    Case("scores-fails-keeps-old-pairs", PAIRS,
         lambda g, t: with_old_pairs(g, t, scores=bad_file(t, "text") / "scores.txt"),
         lambda g, t: ["--scores", t / "bad-text"]),
    # side_info
    Case("side-info-scene-missing", SIDE,
         lambda g, t: ["--scene_dir", t / "nope", "--output", t / "side.h5"],
         lambda g, t: ["--scene_dir", t / "nope"]),
    Case("side-info-session-unknown", SIDE,
         lambda g, t: ["--scene_dir", g.scene, "--sessions", "mpa", "--output", t / "side.h5"],
         lambda g, t: ["'mpa'", "'map'"]),
    Case("side-info-window-negative", SIDE,
         lambda g, t: ["--scene_dir", g.scene, "--window_s", "-1", "--output", t / "side.h5"],
         lambda g, t: ["--window_s"]),
    Case("side-info-zero-focal", SIDE,
         lambda g, t: ["--scene_dir", edited_scene(g, t, "map", "sensors.txt", zero_focal),
                       "--output", t / "side.h5"],
         lambda g, t: [line_of(g, t, "map", "sensors.txt", "PINHOLE"), "focal"]),
    Case("side-info-output-inside-an-input", SIDE,
         lambda g, t: ["--scene_dir", scene_copy(g, t), "--output",
                       t / "scene" / "sessions" / "map" / "images.txt"],
         lambda g, t: ["--output", "inside the input folder", t / "scene"]),
    Case("side-info-output-folder", SIDE,
         lambda g, t: ["--scene_dir", g.scene, "--output", bad_file(t, "folder")],
         lambda g, t: ["--output", t / "bad-folder"]),
    # capture
    Case("capture-scene-missing", CAPTURE, lambda g, t: ["--scene", t / "nope"],
         lambda g, t: ["--scene", t / "nope"]),
    Case("capture-session-unknown", CAPTURE,
         lambda g, t: ["--scene", g.scene, "--sessions", "map", "query_val_ipad"],
         lambda g, t: ["'query_val_ipad'", g.sessions, "'map'"]),
    Case("capture-orphan-radio", CAPTURE,
         lambda g, t: ["--scene", edited_scene(g, t, "map", "wifi.txt", orphan_radio)],
         lambda g, t: [line_of(g, t, "map", "wifi.txt", "_typo/"), "subsession"]),
]

# The same classes through other flags, run in process (no interpreter start: cheap).
MORE = [
    Case("db-desc-missing", PAIRS, lambda g, t: pairs(g, t, db_descriptors=t / "nope.h5"),
         lambda g, t: ["--db_descriptors", t / "nope.h5"]),
    Case("query-list-missing", PAIRS,
         lambda g, t: pairs(g, t, query_prefix=None, query_list=t / "nope.txt"),
         lambda g, t: ["--query_list", t / "nope.txt"]),
    Case("db-list-unknown-image", PAIRS,
         lambda g, t: pairs(g, t, db_prefix=None, db_list=image_list(t, ["map/nope.jpg"])),
         lambda g, t: ["--db_list", "map/nope.jpg"]),
    Case("db-model-missing", PAIRS, lambda g, t: pairs(g, t, db_model=t / "nope"),
         lambda g, t: ["--db_model", t / "nope"]),
    Case("side-missing", PAIRS, lambda g, t: pairs(g, t, side_info=t / "nope.h5"),
         lambda g, t: ["--side_info", t / "nope.h5"]),
    Case("ckpt-empty", PAIRS, lambda g, t: pairs(g, t, checkpoint=bad_file(t, "empty")),
         lambda g, t: [t / "bad-empty", "not a torch checkpoint"]),
    Case("ckpt-folder", PAIRS, lambda g, t: pairs(g, t, checkpoint=bad_file(t, "folder")),
         lambda g, t: ["--checkpoint", t / "bad-folder"]),
    Case("superglobal-unknown-option", PAIRS,
         lambda g, t: pairs(g, t, reranker="superglobal", checkpoint=None,
                            reranker_conf='{"m": 10}'),
         lambda g, t: ["'m'", "superglobal"]),
    Case("output-under-a-file", PAIRS,
         lambda g, t: pairs(g, t, output=bad_file(t, "text") / "pairs.txt"),
         lambda g, t: ["--output", t / "bad-text"]),
    Case("side-info-model-not-colmap", SIDE,
         lambda g, t: ["--db_model", bad_file(t, "folder"), "--output", t / "side.h5"],
         lambda g, t: ["--db_model", t / "bad-folder"]),
    Case("desc-text", PAIRS, lambda g, t: pairs(g, t, descriptors=bad_file(t, "text")),
         lambda g, t: [t / "bad-text"]),
    Case("side-truncated", PAIRS,
         lambda g, t: pairs(g, t, side_info=bad_file(t, "truncated", g.side_info)),
         lambda g, t: [t / "bad-truncated.h5"]),
    Case("query-list-folder", PAIRS,
         lambda g, t: pairs(g, t, query_prefix=None, query_list=bad_file(t, "folder")),
         lambda g, t: ["--query_list", t / "bad-folder"]),
    Case("num-matched-zero", PAIRS, lambda g, t: pairs(g, t, num_matched=0),
         lambda g, t: ["--num_matched", "0"]),
    Case("batch-size-zero", PAIRS, lambda g, t: pairs(g, t, batch_size=0),
         lambda g, t: ["--batch_size", "0"]),
    Case("alpha-qe-k-zero", PAIRS,
         lambda g, t: pairs(g, t, reranker="alpha_qe", checkpoint=None, reranker_conf='{"k": 0}'),
         lambda g, t: ["'k'", "alpha_qe"]),
    Case("scores-is-descriptors", PAIRS,
         lambda g, t: pairs(g, t, descriptors=copy(t, g.global_feats),
                            scores=t / g.global_feats.name),
         lambda g, t: ["--scores", t / g.global_feats.name]),
    Case("side-info-nothing-given", SIDE, lambda g, t: ["--output", t / "side.h5"],
         lambda g, t: ["--scene_dir", "--db_model"]),
    Case("capture-binary-file", CAPTURE,
         lambda g, t: ["--scene", edited_scene(g, t, "map", "images.txt",
                                               lambda lines: [*lines[:3], "\x00\x01", *lines[3:]])],
         lambda g, t: ["map/images.txt:4", "not a UTF-8 text file"]),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_cli_fails_cleanly(case, good, tmp_path):
    check(case, good, tmp_path)


@pytest.mark.parametrize("case", MORE, ids=lambda c: c.id)
def test_cli_fails_cleanly_in_process(case, good, tmp_path):
    args = [str(a) for a in case.args(good, tmp_path)]
    tree = Tree(*(case.watch(good, tmp_path) if case.watch else [tmp_path]))
    with pytest.raises(SystemExit) as exc:
        {PAIRS: pairs_from_gcsa.cli, SIDE: side_info.cli, CAPTURE: capture.cli}[case.module](args)
    message = exc.value.code
    assert isinstance(message, str) and message.startswith("error: ") and "\n" not in message
    for mention in case.mentions(good, tmp_path):
        assert str(mention) in message
    tree.assert_unchanged()


# ---------------------------------------------------------------------------------------------
# The specific fixes, in process
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, conf, key", [
    ("aqe", {"k": -3}, "'k'"), ("aqe", {"k": 0}, "'k'"), ("aqe", {"k": 2.5}, "'k'"),
    ("alpha_qe", {"alpha": -1.0}, "'alpha'"), ("superglobal", {"M": 0}, "'M'"),
    ("superglobal", {"K": -1}, "'K'"), ("superglobal", {"beta": float("nan")}, "'beta'"),
    ("radio_filter", {"fraction": 0}, "'fraction'"),
    ("radio_filter", {"fraction": 2}, "'fraction'"),
    ("aqe", {"q": 1}, "['q']"),
])
def test_reranker_conf_is_validated(name, conf, key):
    with pytest.raises(UserError, match=name) as err:
        get_reranker(name, conf)
    assert key in str(err.value)


def test_learned_reranker_conf_is_validated_before_the_checkpoint(tmp_path):
    missing = tmp_path / "never-read.pt"
    for conf, key in [({"affinity": ["floor-db"]}, "floor-db"),
                      ({"affinity_conf": {"radius": -1}}, "'radius'"),
                      ({"affinity_conf": {"radious": 1}}, "radious"),
                      ({"device": "gpu0"}, "'device'")]:
        with pytest.raises(UserError) as err:
            get_reranker("gcsa", conf, missing)
        assert key in str(err.value)


def test_checkpoint_errors_say_what_the_file_is(tmp_path):
    for kind in ("garbage", "empty", "text"):
        bad = bad_file(tmp_path, kind)
        with pytest.raises(FormatError, match="not a torch checkpoint") as err:
            load_checkpoint(bad)
        assert str(bad) in str(err.value) and "trusted" not in str(err.value)
    foreign = tmp_path / "foreign.pt"
    torch.save({"x": __import__("fractions").Fraction(1, 2)}, foreign)  # a pickled object
    with pytest.raises(FormatError, match="trusted=True"):
        load_checkpoint(foreign)


def radio_less_side(n: int, posed: bool) -> side_info.SideInfo:
    """Side information of n images without any radio source (empty vocabulary)."""
    T = torch.eye(4).repeat(n, 1, 1)
    T[:, 0, 3] = torch.arange(n, dtype=torch.float32)
    return side_info.SideInfo(
        names=[f"{i}.jpg" for i in range(n)], cam_to_world=T,
        has_pose=torch.full((n,), posed), heading=torch.zeros(n),
        has_heading=torch.full((n,), posed), radio=torch.zeros(n, 0),
        has_radio=torch.zeros(n, dtype=torch.bool), intrinsics=torch.full((n, 4), 50.0),
        image_size=torch.full((n, 2), 64.0), vocabulary=[])


def test_affinities_of_images_without_radio():
    side = radio_less_side(6, posed=True)
    index = torch.tensor([[0, 1, 2, 3], [5, 4, 3, 2]])
    pos, radio, radio_db = batch_affinities(["positional-db", "radio", "radio-db"], side, index,
                                            radio_dropout=0.5, query_radio_dropout=0.5)
    assert radio.shape == (2, 4, 4) and radio_db.shape == (2, 3, 3)
    assert not radio.any() and not radio_db.any()  # neutral: no radio anywhere
    assert torch.equal(torch.diagonal(pos, dim1=1, dim2=2), torch.ones(2, 3))  # posed, kept


def test_gcsa_reranks_a_scene_without_radio(good, tmp_path, caplog):
    scene = tmp_path / "scene"
    shutil.copytree(good.scene, scene)
    for radio in scene.glob("sessions/*/*.txt"):
        if radio.name in ("wifi.txt", "bt.txt"):
            radio.unlink()
    side = side_info.main(scene, tmp_path / "side.h5")
    assert side_info.load_side_info(side, map_names(good)).radio.shape[1] == 0
    out, scores = tmp_path / "pairs.txt", tmp_path / "scores.txt"
    caplog.clear()  # side_info warned about the missing radio already
    with caplog.at_level(logging.WARNING, logger="gcsa_hloc"):
        pairs_from_gcsa.main(good.global_feats, out, 5, query_prefix="query_val",
                             db_prefix="map/", reranker="gcsa", checkpoint=good.checkpoint,
                             side_info=side, num_candidates=20, scores=scores)
    queries = [n for n in list_h5_names(good.global_feats) if n.startswith("query_val")]
    assert len(read_pairs(out)) == 5 * len(queries)
    assert len(scores.read_text().splitlines()) == 5 * len(queries)
    warned = [r.getMessage() for r in caplog.records if "no radio" in r.getMessage()]
    assert len(warned) == 1 and "from the pose only" in warned[0]


def test_pairs_and_scores_appear_together(good, tmp_path, monkeypatch):
    out, scores = tmp_path / "pairs.txt", tmp_path / "scores.txt"
    out.write_text("old pairs\n")
    write_text = Path.write_text

    def failing(self, *args, **kwargs):
        if self.name.startswith(".scores.txt"):
            raise OSError(28, "No space left on device", str(self))
        return write_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", failing)
    tree = Tree(tmp_path)
    with pytest.raises(OSError):
        pairs_from_gcsa.main(good.global_feats, out, 5, query_prefix="query_val",
                             db_prefix="map/", reranker="none", scores=scores)
    tree.assert_unchanged()  # the old pairs stay, no scores, no temporaries


@pytest.fixture
def quirks(tmp_path) -> Path:
    root = tmp_path / "quirks"
    shutil.copytree(QUIRKS, root)
    return root


@pytest.mark.parametrize("params, message", [
    ("PINHOLE, 8, 8, 0, 6.25, 4, 4.5", "focal lengths > 0"),
    ("PINHOLE, 8, 8, 6.5, -6.25, 4, 4.5", "focal lengths > 0"),
    ("SIMPLE_RADIAL, 8, 8, 0, 4, 4, 0.01", "focal lengths > 0"),
    ("PINHOLE, 8, 8, inf, 6.25, 4, 4.5", "finite"),
    ("PINHOLE, 0, 8, 6.5, 6.25, 4, 4.5", "width and height > 0"),
    ("PINHOLE, 8, 0, 6.5, 6.25, 4, 4.5", "width and height > 0"),
])
def test_capture_refuses_bad_intrinsics(quirks, params, message):
    sensors = quirks / "sessions" / "map" / "sensors.txt"
    camera = "ios_2022-01-25_14.34.24_002/cam_phone_1000"
    lineno = replace_line(sensors, camera, f"{camera}, , camera, {params}")
    with pytest.raises(FormatError, match=message) as err:
        Capture(quirks).session("map").images()
    assert f"map/sensors.txt:{lineno}: " in str(err.value)


def test_capture_radio_sensors(quirks):
    """As in LaMAR, a radio sensor may be missing from sensors.txt (the fixture's bt_sensor
    and phone wifi_sensor are); one of no subsession of the session cannot be used: refused."""
    assert len(Capture(quirks).session("map").radios()) == 6
    bt = quirks / "sessions" / "map" / "bt.txt"
    beacon = "0123abcd-89ab-cdef-0123-456789abcdef:1:2"
    lineno = replace_line(bt, "1200", f"1200, bt_sensor, {beacon}, -70")
    with pytest.raises(FormatError, match="'bt_sensor' belongs to no subsession") as err:
        Capture(quirks).session("map").radios()
    assert f"map/bt.txt:{lineno}: " in str(err.value)


def test_capture_unknown_session_and_binary_file(quirks):
    with pytest.raises(UnknownNameError) as err:
        Capture(quirks).session("query_val_phone")
    text = str(err.value)
    assert "'query_val_phone'" in text and str(quirks / "sessions") in text and "'map'" in text
    (quirks / "sessions" / "map" / "rigs.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(FormatError, match=r"rigs.txt:1: not a UTF-8 text file"):
        Capture(quirks).session("map").images()
