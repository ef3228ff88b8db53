"""The step layer: identities of inputs, step folders, temporaries, locks and safe appends."""
import json
import multiprocessing as mp
import os
import socket
import stat
import subprocess
import sys

import h5py
import numpy as np
import pytest

from gcsa_hloc.io import H5Appender, atomic_path, clean_temporaries, h5_items, list_h5_names
from gcsa_hloc.steps import DigestCache, Step, Steps, session_files


def test_digest_follows_content_not_name(tmp_path):
    cache = DigestCache(tmp_path / "digests.json")
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("same")
    b.write_text("same")
    assert cache.digest(a) == cache.digest(b)
    first = cache.digest(a)
    a.write_text("other")
    assert cache.digest(a) != first
    cache.save()
    again = DigestCache(tmp_path / "digests.json")  # cached by stat: not read again
    assert json.loads((tmp_path / "digests.json").read_text())[str(a.resolve())][3] == again.digest(a)


def test_step_key_covers_conf_and_inputs(tmp_path):
    steps = Steps(tmp_path)
    base = steps.step("pairs", "map", {"k": 5}, descriptors="global/x-1")
    assert base.dir.parent == tmp_path / "pairs" and base.dir.name.startswith("map-")
    assert steps.step("pairs", "map", {"k": 5}, descriptors="global/x-1").dir == base.dir
    assert steps.step("pairs", "map", {"k": 6}, descriptors="global/x-1").dir != base.dir
    assert steps.step("pairs", "map", {"k": 5}, descriptors="global/x-2").dir != base.dir
    assert not base.done
    base.finish()
    assert base.done and json.loads((base / "configuration.json").read_text())["conf"] == {"k": 5}
    downstream = steps.step("sfm", "t", {}, pairs=base)
    assert downstream.inputs == {"pairs": base.identity}


def test_session_identity_is_its_metadata_not_its_name(tmp_path):
    for name in ("a", "b"):
        root = tmp_path / name / "sessions" / "map"
        (root / "raw_data").mkdir(parents=True)
        (root / "raw_data" / "x.jpg").write_bytes(b"pixels")
        (root / "trajectories.txt").write_text("0, cam, 1, 0, 0, 0, 0, 0, 0\n")
    steps = Steps(tmp_path / "out")
    assert [p.name for p in session_files(tmp_path / "a", "map")] == ["trajectories.txt"]
    assert steps.session(tmp_path / "a", "map") == steps.session(tmp_path / "b", "map")
    (tmp_path / "b/sessions/map/trajectories.txt").write_text("0, cam, 1, 0, 0, 0, 9, 0, 0\n")
    assert steps.session(tmp_path / "a", "map") != steps.session(tmp_path / "b", "map")
    assert steps.images(tmp_path / "a/sessions") == steps.images(tmp_path / "b/sessions")


def test_temporaries_of_dead_writers_are_cleaned(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    stale = tmp_path / f".pairs.txt.{host}.{dead.pid}.ab12cd34.tmp"
    live = tmp_path / f".pairs.txt.{host}.{os.getpid()}.ab12cd34.tmp"
    other_host = tmp_path / ".pairs.txt.elsewhere.1.ab12cd34.tmp"
    for p in (stale, live, other_host):
        p.write_text("half")
    (tmp_path / ".sfm.{}.{}.00000000.tmp".format(host, dead.pid)).mkdir()
    assert clean_temporaries(tmp_path) == 2
    assert not stale.exists() and live.exists() and other_host.exists()


def test_atomic_writes_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("x")
        with atomic_path(tmp_path / "model") as tmp:
            tmp.mkdir()
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "model").stat().st_mode) == 0o750
    assert not list(tmp_path.glob(".*.tmp"))


def test_failed_atomic_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("half")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []


def _item(i):
    return {"matches0": np.full(8, i, np.int16), "matching_scores0": np.ones(8, np.float16)}


def test_appender_resumes_and_redoes_a_partial_item(tmp_path):
    path = tmp_path / "m.h5"
    with H5Appender(path, ("matches0", "matching_scores0"), batch_size=2) as out:
        for i in range(5):
            out.add(f"a/{i}", _item(i))
    with h5py.File(path, "a") as fd:  # a write cut short: the item lacks a dataset
        fd.create_group("a/5").create_dataset("matches0", data=np.zeros(8, np.int16))
    with H5Appender(path, ("matches0", "matching_scores0")) as out:
        assert out.done == {f"a/{i}" for i in range(5)}
        out.add("a/5", _item(5))
        out.add("a/0", _item(99))  # already complete: kept as it is
    with h5py.File(path, "r") as fd:
        assert set(h5_items(fd)["a/5"]) == {"matches0", "matching_scores0"}
        assert fd["a/5/matches0"][0] == 5 and fd["a/0/matches0"][0] == 0
    assert list_h5_names(path) == [f"a/{i}" for i in range(6)]


def _append_range(path, start, stop):
    with H5Appender(path, ("matches0", "matching_scores0"), batch_size=7) as out:
        for i in range(start, stop):
            out.add(f"p/{i}", _item(i))


def test_concurrent_appenders_lose_no_item(tmp_path):
    path = tmp_path / "m.h5"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_append_range, args=(path, s, s + 150)) for s in (0, 100)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    with h5py.File(path, "r") as fd:
        items = h5_items(fd)
        assert set(items) == {f"p/{i}" for i in range(250)}
        assert all(fd[f"p/{i}/matches0"][0] == i for i in range(250))


def test_a_killed_appender_leaves_a_readable_file(tmp_path):
    path = tmp_path / "m.h5"
    code = ("import os, signal, numpy as np; from gcsa_hloc.io import H5Appender\n"
            f"out = H5Appender({str(path)!r}, ['matches0', 'matching_scores0'], batch_size=4)\n"
            "out.__enter__()\n"
            "for i in range(10):\n"
            "    out.add(f'k/{i}', {'matches0': np.zeros(8, np.int16), "
            "'matching_scores0': np.zeros(8, np.float16)})\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    subprocess.run([sys.executable, "-c", code], check=False)
    assert list_h5_names(path) == [f"k/{i}" for i in range(8)]  # the two full batches


def test_step_finish_is_idempotent(tmp_path):
    step = Step(tmp_path, "pairs", "y", {"a": 1}, {}).begin()
    step.finish()
    mtime = (step / "configuration.json").stat().st_mtime_ns
    step.finish()
    assert (step / "configuration.json").stat().st_mtime_ns == mtime


def test_an_atomic_write_removes_what_a_killed_writer_of_the_same_file_left(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".a.txt.{socket.gethostname()}.{dead.pid}.0000abcd.tmp"
    other = tmp_path / f".b.txt.{socket.gethostname()}.{dead.pid}.0000abcd.tmp"
    stale.write_text("half")
    other.write_text("half")
    with atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("whole")
    assert not stale.exists() and other.exists()  # only the same file's leftovers
    assert (tmp_path / "a.txt").read_text() == "whole"


def test_an_output_edited_or_removed_by_hand_redoes_the_step(tmp_path, caplog):
    steps = Steps(tmp_path)
    step = steps.step("localization", "q", {"k": 1})
    (step / "results.txt").write_text("q.jpg 1 0 0 0 0 0 0\n")
    (step / "poses").mkdir()
    (step / "poses" / "p.txt").write_text("pose\n")
    step.finish()
    again = Steps(tmp_path).step("localization", "q", {"k": 1})
    assert again.done
    (again / "results.txt").write_text("")  # emptied by hand
    with caplog.at_level("WARNING"):
        assert not again.done
    assert "results.txt" in caplog.text
    (again / "results.txt").write_text("q.jpg 1 0 0 0 0 0 0\n")
    assert again.done  # the same content again
    (again / "poses" / "p.txt").unlink()
    assert not again.done
