"""The main job fails cleanly: bad flags, paths, sessions and checkpoints are refused before
any step runs, in one line naming them; a full disk and Ctrl-C end in one line too, and leave
outputs that a re-run resumes from."""
import resource
import shutil
import signal
import subprocess
import sys

import pytest

from clitest import Case, Tree, assert_fails_cleanly, bad_file, check, run_cli
from gcsa_hloc.io import list_h5_names

MODULE = "pipelines.lamar_localize"


def job(g, t, *extra):
    """The main job on the tiny scene into a fresh outputs folder, plus `extra` flags."""
    return ["--scene_dir", g.scene, "--outputs", t / "out", "--train_conf", "tiny",
            "--no_pictures", *extra]


def scene_copy(g, t, edit):
    """A copy of the tiny scene (under `t`) changed by `edit(sessions folder)`."""
    root = t / "scene"
    if not root.exists():
        shutil.copytree(g.scene, root)
        edit(root / "sessions")
    return root


def empty_queries(sessions):
    (sessions / "query_val_phone" / "queries.txt").write_text("")


def broken_trajectory(sessions):
    path = sessions / "map" / "trajectories.txt"
    lines = path.read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 2)[0]  # a pose line missing its last two fields
    path.write_text("\n".join(lines) + "\n")


def checkpoint_copy(g, t):
    """A copy of the GCSA checkpoint under `t` (watched with the rest of `t`)."""
    shutil.copy(g.checkpoint, t / "gcsa.pt")
    return t / "gcsa.pt"


def on_copy(edit, *extra):
    return lambda g, t: ["--scene_dir", scene_copy(g, t, edit), "--outputs", t / "out",
                         "--no_pictures", *extra]


CASES = [
    Case("scene-missing", MODULE, lambda g, t: job(g, t) + ["--scene_dir", t / "nope"],
         lambda g, t: ["--scene_dir", t / "nope"]),
    Case("scene-is-a-file", MODULE,
         lambda g, t: job(g, t) + ["--scene_dir", bad_file(t, "text")],
         lambda g, t: ["--scene_dir", t / "bad-text"]),
    Case("scene-not-lamar", MODULE,
         lambda g, t: job(g, t) + ["--scene_dir", bad_file(t, "folder")],
         lambda g, t: [t / "bad-folder"]),
    Case("map-session-typo", MODULE, lambda g, t: job(g, t, "--map_session", "mpa"),
         lambda g, t: ["--map_session", "mpa"]),
    Case("query-session-unknown", MODULE, lambda g, t: job(g, t, "--queries", "query_val_ipad"),
         lambda g, t: ["--queries", "query_val_ipad"]),
    Case("query-session-empty", MODULE, on_copy(empty_queries),
         lambda g, t: ["--queries", "query_val_phone"], watch=lambda g, t: [t / "out"]),
    Case("scene-malformed-line", MODULE, on_copy(broken_trajectory),
         lambda g, t: [t / "scene" / "sessions" / "map" / "trajectories.txt"],
         watch=lambda g, t: [t / "out"]),
    Case("reranker-unknown", MODULE, lambda g, t: job(g, t, "--reranker", "gsca"),
         lambda g, t: ["--reranker", "gsca"]),
    Case("matcher-unknown", MODULE, lambda g, t: job(g, t, "--matcher", "lightgleu"),
         lambda g, t: ["--matcher", "lightgleu"]),
    Case("label-matcher-unknown", MODULE, lambda g, t: job(g, t, "--label_matcher", "nnm"),
         lambda g, t: ["--label_matcher", "nnm"]),
    Case("local-features-unknown", MODULE, lambda g, t: job(g, t, "--local_features", "sift9"),
         lambda g, t: ["--local_features", "sift9"]),
    Case("global-features-unknown", MODULE,
         lambda g, t: job(g, t, "--global_features", "netvlad9"),
         lambda g, t: ["--global_features", "netvlad9"]),
    Case("train-conf-unknown", MODULE, lambda g, t: job(g, t) + ["--train_conf", "huge"],
         lambda g, t: ["--train_conf"], code=2),
    Case("num-candidates-zero", MODULE, lambda g, t: job(g, t, "--num_candidates", "0"),
         lambda g, t: ["--num_candidates"]),
    Case("num-candidates-absurd", MODULE,
         lambda g, t: job(g, t, "--num_candidates", "99999999999999999999"),
         lambda g, t: ["--num_candidates", "at most"]),
    Case("outputs-are-the-scene", MODULE,
         lambda g, t: on_copy(lambda s: None)(g, t) + ["--outputs", t / "scene"],
         lambda g, t: ["--outputs", "inside the input folder"]),
    Case("outputs-inside-the-scene", MODULE,
         lambda g, t: on_copy(lambda s: None)(g, t) + ["--outputs", t / "scene" / "outputs"],
         lambda g, t: ["--outputs", "inside the input folder"]),
    Case("json-output-is-an-input", MODULE,
         lambda g, t: job(g, t, "--checkpoint", checkpoint_copy(g, t), "--json", t / "gcsa.pt"),
         lambda g, t: ["--json", t / "gcsa.pt", "is also an input"]),
    Case("num-loc-negative", MODULE, lambda g, t: job(g, t, "--num_loc", "1", "-10"),
         lambda g, t: ["--num_loc"]),
    Case("num-pairs-map-zero", MODULE, lambda g, t: job(g, t, "--num_pairs_map", "0"),
         lambda g, t: ["--num_pairs_map"]),
    Case("max-keypoints-negative", MODULE, lambda g, t: job(g, t, "--max_keypoints", "-5"),
         lambda g, t: ["--max_keypoints"]),
    Case("seed-negative", MODULE, lambda g, t: job(g, t, "--seed", "-1"),
         lambda g, t: ["--seed"]),
    Case("outputs-is-a-file", MODULE,
         lambda g, t: job(g, t) + ["--outputs", bad_file(t, "text")],
         lambda g, t: ["--outputs", t / "bad-text"]),
    Case("json-is-a-folder", MODULE, lambda g, t: job(g, t, "--json", bad_file(t, "folder")),
         lambda g, t: ["--json", t / "bad-folder"]),
    Case("json-is-the-outputs", MODULE, lambda g, t: job(g, t, "--json", t / "out"),
         lambda g, t: ["--json", t / "out", "a folder the command writes into"]),
    Case("json-is-above-the-outputs", MODULE,
         lambda g, t: job(g, t, "--outputs", t / "x" / "out", "--json", t / "x"),
         lambda g, t: ["--json", t / "x", "a folder the command writes into"]),
    *[Case(f"checkpoint-{kind}", MODULE,
           lambda g, t, kind=kind: job(g, t, "--checkpoint", bad_file(t, kind, g.checkpoint)),
           lambda g, t, kind=kind: ["--checkpoint", t / f"bad-{kind}.pt"])
      for kind in ("missing", "empty", "garbage", "truncated", "folder")],
    Case("csa-checkpoint-garbage", MODULE,
         lambda g, t: job(g, t, "--reranker", "csa", "--csa_checkpoint",
                          bad_file(t, "garbage", g.csa_checkpoint)),
         lambda g, t: ["--csa_checkpoint", t / "bad-garbage.pt"]),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_bad_input_is_refused_before_any_step(case, good, tmp_path):
    check(case, good, tmp_path)
    assert not (tmp_path / "out").exists()  # refused before the first step made its folder


def warm_outputs(good, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(good.outputs, out)
    shutil.rmtree(out / "results")
    return out


def test_a_full_disk_ends_in_one_line_and_a_rerun_completes(good, tmp_path):
    """A write that the disk refuses (here: a 64 KiB file size limit, EFBIG) names the file;
    nothing is left half-written, and the same command then finishes."""
    out = warm_outputs(good, tmp_path)
    args = ["--scene_dir", good.scene, "--outputs", out, "--reranker", "all", "--oracle",
            "--train_conf", "tiny", "--num_label_candidates", "16", "--no_pictures"]

    def small_disk():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 << 10, 64 << 10))

    proc = subprocess.run([sys.executable, "-m", MODULE, *map(str, args)], capture_output=True,
                          text=True, preexec_fn=small_disk, timeout=600)
    assert_fails_cleanly(proc, ["File too large"])
    assert not list(out.rglob("*.tmp")), "a temporary was left behind"
    done = run_cli(MODULE, args)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (out / "results" / good.scene.name / "results.json").is_file()


def test_ctrl_c_ends_in_one_line_and_leaves_readable_outputs(good, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", MODULE, "--scene_dir", str(good.scene), "--outputs", str(out),
         "--no_pictures"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # not ignored as in `&`
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if "Extracting" in line:
            break
    tree_before_kill = Tree(good.scene)
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    proc.wait(timeout=120)
    err = "".join(seen) + rest
    # 130 from our wrapper; -SIGINT where Python itself ends by the signal at shutdown (both
    # are Ctrl-C to a shell, which prints 130 for either)
    assert proc.returncode in (130, -signal.SIGINT), err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert [line for line in err.splitlines() if line.startswith("interrupted:")] != []
    assert "run the same command again to resume" in err
    tree_before_kill.assert_unchanged()
    assert not list(out.rglob("*.tmp"))
    for h5 in out.rglob("*.h5"):
        list_h5_names(h5)  # every appended file is readable: a re-run resumes from it
