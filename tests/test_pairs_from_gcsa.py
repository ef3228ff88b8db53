"""The hloc drop-in: `--reranker none` equals hloc's retrieval, hloc's name selection, the
re-rankers end to end on the tiny scene, pair filters, and every bad input via the CLI."""
import math
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch

from gcsa_hloc import side_info
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import list_h5_names, read_pairs, write_global_descriptors
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.pairs_from_gcsa import cli, main

D = 8


def random_desc(n: int, seed: int = 0, dim: int = D) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dim)).astype(np.float32)
    x[:, 0] += 0.3  # mostly positive scores, some negative
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture
def files(tmp_path: Path) -> dict:
    db = [f"db/{i:03d}.jpg" for i in range(60)]
    queries = [f"query/{i:02d}.jpg" for i in range(25)]
    desc = random_desc(85)
    path = tmp_path / "global-feats.h5"
    write_global_descriptors(path, queries[::-1] + db, np.concatenate([desc[60:][::-1], desc[:60]]))
    return dict(path=path, db=db, queries=queries, desc=desc, dir=tmp_path)


def brute_force(q: np.ndarray, q_names, db: np.ndarray, db_names, k: int) -> dict:
    """hloc's rule written out: drop self-matches and negative scores, descending score."""
    s = q.astype(np.float64) @ db.astype(np.float64).T
    out = {}
    for i, qn in enumerate(q_names):
        cols = [j for j in np.argsort(-s[i], kind="stable") if s[i, j] >= 0 and db_names[j] != qn]
        out[qn] = [db_names[j] for j in cols[:k]]
    return out


def by_query(path: Path) -> dict:
    out = {}
    for q, r in read_pairs(path):
        out.setdefault(q, []).append(r)
    return out


def test_none_equals_brute_force_and_hloc_format(files):
    out = files["dir"] / "pairs.txt"
    main(files["path"], out, 7, query_prefix="query/", db_prefix="db/", reranker="none")
    ref = brute_force(files["desc"][60:], files["queries"], files["desc"][:60], files["db"], 7)
    got = by_query(out)
    assert got == ref
    lines = out.read_text().splitlines()
    assert all(len(line.split()) == 2 for line in lines)
    assert [line.split()[0] for line in lines] == sorted(line.split()[0] for line in lines)


def test_none_scores_are_the_retrieval_similarities(files):
    """`none` runs through the registry like every re-ranker and writes hloc's top-k with the
    retrieval's own dot products as scores."""
    out, scores = files["dir"] / "pairs.txt", files["dir"] / "scores.txt"
    main(files["path"], out, 7, query_prefix="query/", db_prefix="db/", reranker="none",
         num_candidates=30, scores=scores)
    ref = brute_force(files["desc"][60:], files["queries"], files["desc"][:60], files["db"], 7)
    assert by_query(out) == ref
    desc = dict(zip([*files["db"], *files["queries"]], files["desc"]))
    for q, r, s in (line.split() for line in scores.read_text().splitlines()):
        assert float(s) == pytest.approx(float(desc[q] @ desc[r]), abs=1e-6)


def test_map_to_map_drops_self_pairs_and_negative_scores(files):
    out = files["dir"] / "db.txt"
    main(files["path"], out, 80, db_prefix="db/", query_prefix="db/", reranker="none")
    got = by_query(out)
    ref = brute_force(files["desc"][:60], files["db"], files["desc"][:60], files["db"], 80)
    assert got == ref
    assert all(q not in r for q, r in got.items())
    assert min(len(r) for r in got.values()) < 59  # negative scores were dropped


def test_lists_multiple_files_and_colmap_model(files, caplog):
    d = files["dir"]
    (d / "queries.txt").write_text("query/03.jpg\nquery/01.jpg\n")
    other = random_desc(3, seed=5)
    write_global_descriptors(d / "db2.h5", ["db/000.jpg", "db/001.jpg", "extra/x.jpg"], other)
    out = d / "p.txt"
    main(d / "global-feats.h5", out, 5, query_list=d / "queries.txt", db_prefix=["db/", "extra/"],
         db_descriptors=[files["path"], d / "db2.h5"], reranker="none")
    db_names = files["db"] + ["extra/x.jpg"]
    db_desc = np.concatenate([other[:2], files["desc"][2:60], other[2:]])  # the later file wins
    ref = brute_force(files["desc"][[61, 63]], ["query/01.jpg", "query/03.jpg"], db_desc, db_names, 5)
    assert by_query(out) == ref

    model = d / "model"
    model.mkdir()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=10, height=10, params=[5, 5, 5], camera_id=1))
    for i, name in enumerate(files["db"][:10], 1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i), pycolmap.Rigid3d())
    rec.write(str(model))
    main(files["path"], out, 20, query_prefix="query/", db_model=model, reranker="none")  # 20 > 10
    assert {r for rs in by_query(out).values() for r in rs} <= set(files["db"][:10])
    assert "exceeds the database size 10: capped" in caplog.text
    expected = by_query(out)
    for name in ("cameras.bin", "points3D.bin", "rigs.bin", "frames.bin"):  # hloc: images.bin only
        (model / name).unlink(missing_ok=True)
    main(files["path"], out, 20, query_prefix="query/", db_model=model, reranker="none")
    assert by_query(out) == expected
    (model / "images.bin").write_bytes((model / "images.bin").read_bytes()[:-5])
    with pytest.raises(FormatError, match="images.bin is truncated"):
        main(files["path"], out, 20, query_prefix="query/", db_model=model, reranker="none")


@pytest.mark.parametrize("reranker", ["aqe", "alpha_qe", "superglobal"])
def test_baselines_reorder_within_the_candidates(files, reranker):
    out, scores = files["dir"] / f"{reranker}.txt", files["dir"] / f"{reranker}-scores.txt"
    main(files["path"], out, 5, query_prefix="query/", db_prefix="db/", reranker=reranker,
         num_candidates=20, scores=scores)
    ref = brute_force(files["desc"][60:], files["queries"], files["desc"][:60], files["db"], 20)
    got = by_query(out)
    assert all(len(r) == 5 and set(r) <= set(ref[q]) for q, r in got.items())
    lines = [line.split() for line in scores.read_text().splitlines()]
    assert [(a, b) for a, b, _ in lines] == read_pairs(out)
    per_query = {}
    for a, _, s in lines:
        per_query.setdefault(a, []).append(float(s))
    assert all(s == sorted(s, reverse=True) for s in per_query.values())


# ---------------------------------------------------------------------------------------------
# Side information: the tiny scene end to end, and the frustum filter on hand-built poses
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(tiny_scene, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("pairs_scene")
    side = side_info.main(tiny_scene, d / "side.h5")
    names = list_h5_names(side)
    write_global_descriptors(d / "global.h5", names, random_desc(len(names), 3, 16))
    torch.manual_seed(0)
    K = L = 6
    ckpt = save_checkpoint(d / "gcsa.pt", GCSA(16, 8, 16, K, L, 1, 2, L + L + 1), ["positional-db", "radio"])
    return dict(dir=d, side=side, global_=d / "global.h5", ckpt=ckpt, names=names)


@pytest.mark.parametrize("reranker", ["gcsa", "radio_filter"])
def test_side_information_rerankers_on_tiny_scene(scene, reranker):
    out = scene["dir"] / f"{reranker}.txt"
    main(scene["global_"], out, 4, query_prefix="query_val", db_prefix="map/", reranker=reranker,
         num_candidates=10, checkpoint=scene["ckpt"] if reranker == "gcsa" else None,
         side_info=scene["side"])
    none = scene["dir"] / "none10.txt"
    main(scene["global_"], none, 10, query_prefix="query_val", db_prefix="map/", reranker="none")
    got, ref = by_query(out), by_query(none)
    assert got.keys() == ref.keys() and len(got) > 0
    assert all(len(r) == 4 and set(r) <= set(ref[q]) for q, r in got.items())
    assert any(r != ref[q][:4] for q, r in got.items())  # it did re-rank something


def write_side(path: Path, poses: dict) -> Path:
    with h5py.File(path, "w") as fd:
        fd.attrs["radio_vocabulary"] = np.asarray([], dtype=h5py.string_dtype())
        for name, T in poses.items():
            g = fd.create_group(name)
            if T is not None:
                g["cam_to_world"] = T
                g["intrinsics"] = np.array([50.0, 50.0, 32.0, 24.0])
                g["image_size"] = np.array([64, 48])
    return path


def look(x, yaw):
    f = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.cross(f, [0, 0, 1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
    T[:3, 3] = [x, 0, 1.5]
    return T


def test_frustum_filter_and_same_subsession(tmp_path):
    names = ["m/raw_data/s1/a.jpg", "m/raw_data/s1/b.jpg", "m/raw_data/s2/c.jpg", "m/raw_data/s2/d.jpg"]
    write_global_descriptors(tmp_path / "g.h5", names, np.tile(random_desc(1), (4, 1)))
    # a looks at +x from 0; b behind it looks at -x (disjoint); c faces a from 30 m; d: no pose
    side = write_side(tmp_path / "side.h5", dict(zip(names, [look(0, 0), look(-1, math.pi), look(30, math.pi), None])))
    out = tmp_path / "p.txt"
    main(tmp_path / "g.h5", out, 3, reranker="none", side_info=side, conf=dict(frustum_filter=True))
    got = by_query(out)
    assert got[names[0]] == [names[2], names[3]]  # b dropped, d (no pose) kept
    assert got[names[1]] == [names[3]]
    # GCSA paper's variant: the top 2 by similarity (ties: name order), then the filter
    main(tmp_path / "g.h5", out, 2, reranker="none", side_info=side,
         conf=dict(frustum_filter=True, frustum_before_topk=False))
    got = by_query(out)
    assert got[names[0]] == [names[2]] and got[names[2]] == [names[0]] and got[names[3]] == names[:2]
    assert names[1] not in got  # its top 2 (a, c) are both disjoint from it
    main(tmp_path / "g.h5", out, 3, reranker="none", conf=dict(exclude_same_subsession=True))
    assert by_query(out)[names[0]] == [names[2], names[3]]
    with pytest.raises(ValueError, match="frustum filter needs side information"):
        main(tmp_path / "g.h5", tmp_path / "q.txt", 3, reranker="none", conf=dict(frustum_filter=True))


# ---------------------------------------------------------------------------------------------
# Bad input: one clear error naming the culprit, non-zero exit, no output file
# ---------------------------------------------------------------------------------------------


def run_cli(args: list[str], out: Path) -> str:
    with pytest.raises(SystemExit) as exc:
        cli([*map(str, args), "--output", str(out)])
    assert isinstance(exc.value.code, str) and exc.value.code.startswith("error")
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}*"))  # no temporary left either
    return exc.value.code


def test_bad_inputs_via_cli(files, scene, tmp_path):
    d, out = files["dir"], tmp_path / "out.txt"
    base = ["--descriptors", files["path"], "--num_matched", 5]
    (d / "q.txt").write_text("query/00.jpg\nquery/99.jpg\n")
    msg = run_cli([*base, "--query_list", d / "q.txt", "--reranker", "none"], out)
    assert "query/99.jpg" in msg  # a name missing from the h5

    write_global_descriptors(d / "wide.h5", ["db/x.jpg"], random_desc(1, dim=12))
    msg = run_cli([*base, "--query_prefix", "query/", "--db_descriptors", d / "wide.h5", "--reranker", "none"], out)
    assert "8-D" in msg and "12-D" in msg

    bad = random_desc(3)
    bad[1, 2] = np.nan
    write_global_descriptors(d / "nan.h5", ["db/a.jpg", "db/b.jpg", "db/c.jpg"], bad)
    msg = run_cli([*base, "--query_prefix", "query/", "--db_descriptors", d / "nan.h5", "--reranker", "none"], out)
    assert "db/b.jpg" in msg and "not finite" in msg

    (d / "empty.txt").write_text("# nothing\n")
    msg = run_cli([*base, "--db_list", d / "empty.txt", "--reranker", "none"], out)
    assert "database is empty" in msg
    assert "prefix" in run_cli([*base, "--db_prefix", "nope/", "--reranker", "none"], out)

    g = ["--descriptors", scene["global_"], "--num_matched", 3, "--query_prefix", "query_val", "--db_prefix", "map/"]
    msg = run_cli([*g, "--reranker", "gcsa", "--checkpoint", scene["ckpt"], "--side_info", scene["side"],
                   "--num_candidates", 4], out)
    assert "K=6" in msg and "--num_candidates 4" in msg
    msg = run_cli([*base, "--query_prefix", "query/", "--reranker", "gcsa", "--checkpoint", scene["ckpt"],
                   "--side_info", scene["side"], "--num_candidates", 10], out)
    assert "16-D" in msg and "8-D" in msg  # descriptors vs checkpoint
    msg = run_cli([*g, "--reranker", "csa", "--checkpoint", scene["ckpt"]], out)
    assert "use --reranker gcsa" in msg  # a checkpoint for another affinity set
    msg = run_cli([*g, "--reranker", "gcsa", "--checkpoint", scene["ckpt"], "--num_candidates", 10,
                   "--reranker_conf", '{"affinity": ["positional-db"]}', "--side_info", scene["side"]], out)
    assert "trained for affinities" in msg
    msg = run_cli([*g, "--reranker", "gcsa", "--checkpoint", scene["ckpt"], "--num_candidates", 10], out)
    assert "--side_info" in msg

    partial = write_side(tmp_path / "partial.h5", {n: None for n in scene["names"][:5]})
    msg = run_cli([*g, "--reranker", "radio_filter", "--side_info", partial], out)
    assert "lacks" in msg and "image(s)" in msg


def test_gcsa_without_radio_warns_and_runs(scene, tmp_path, caplog):
    """A side-info file without radio: the radio affinities are empty, the positional ones
    still count (it used to be refused)."""
    posed_only = write_side(tmp_path / "posed.h5", {n: look(0, 0) for n in scene["names"]})
    out = tmp_path / "out.txt"
    main(scene["global_"], out, 3, query_prefix="query_val", db_prefix="map/", reranker="gcsa",
         checkpoint=scene["ckpt"], num_candidates=10, side_info=posed_only)
    assert len(read_pairs(out)) == 3 * len([n for n in scene["names"] if n.startswith("query_val")])
    warnings = [r.getMessage() for r in caplog.records if "no radio" in r.getMessage()]
    assert len(warnings) == 1 and "from the pose only" in warnings[0]


def test_cli_exit_code_in_a_subprocess(files, tmp_path):
    out = tmp_path / "pairs.txt"
    cmd = [sys.executable, "-m", "gcsa_hloc.pairs_from_gcsa", "--descriptors", str(files["path"]),
           "--output", str(out), "--num_matched", "3", "--query_prefix", "query/", "--db_prefix", "db/"]
    bad = subprocess.run(cmd + ["--reranker", "gcsa"], capture_output=True, text=True)
    assert bad.returncode != 0 and "needs a checkpoint" in bad.stderr and not out.exists()
    cli(cmd[3:] + ["--reranker", "none"])  # the same command line in-process
    assert len(read_pairs(out)) == 3 * 25


def test_each_descriptor_file_is_listed_once(files, monkeypatch):
    from gcsa_hloc import io, pairs_from_gcsa

    calls = []
    listing = io.list_h5_names

    def counted(path):
        calls.append(Path(path))
        return listing(path)

    monkeypatch.setattr(io.features, "list_h5_names", counted)
    monkeypatch.setattr(pairs_from_gcsa, "list_h5_names", counted)
    main(files["path"], files["dir"] / "p.txt", 5, query_prefix="query/", db_prefix="db/", reranker="none")
    assert calls == [files["path"]]
    other = files["dir"] / "db2.h5"
    write_global_descriptors(other, ["db/000.jpg"], random_desc(1, seed=5))
    calls.clear()
    main(files["path"], files["dir"] / "p.txt", 5, query_prefix="query/",
         db_descriptors=[files["path"], other], reranker="none")
    assert sorted(calls) == sorted([files["path"], other])
