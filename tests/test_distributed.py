"""Steps sharded under torchrun (2 gloo processes on the CPU) write the same hloc files as one
process: features, matching (mnn and LightGlue) and the labels' matching and scoring; a resumed
run computes only what is missing; no part file is left behind. The whole main job under
torchrun shares those steps, runs the others on rank 0 and writes a single process's results."""
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from gcsa_hloc import distributed, features, matching
from gcsa_hloc.io import H5Appender, list_h5_names, write_pairs
from helpers import PIPELINE_ARGS, step_inputs

# Runs a list of step calls (one JSON spec) and writes how many images / pairs this process
# computed per job to <calls>.<rank>; the same script runs with and without torchrun.
DRIVER = """
import json, os, sys
from pathlib import Path
from gcsa_hloc import features, ground_truth, matching

spec = json.loads(Path(sys.argv[1]).read_text())
counts, job = {}, [None]
extract, iterate = features.extract_image, matching._iter_matches

def counted_extract(*args):
    counts[job[0]] = counts.get(job[0], 0) + 1
    return extract(*args)

def counted_iterate(conf, pairs, *args):
    counts[job[0]] = counts.get(job[0], 0) + len(pairs)
    return iterate(conf, pairs, *args)

features.extract_image, matching._iter_matches = counted_extract, counted_iterate
for name, step, kwargs in spec["jobs"]:
    job[0] = name
    paths = {k: Path(v) for k, v in kwargs.pop("paths").items()}
    if step == "features":
        out = features.main(kwargs["conf"], paths["image_dir"], image_list=kwargs["names"],
                            feature_path=paths["out"], device="cpu")
    elif step == "matching":
        out = matching.main(kwargs["conf"], paths["pairs"], paths["features"],
                            matches=paths["out"], device="cpu")
    else:
        out = ground_truth.main(paths["scene"], paths["global"], paths["features"], paths["out"],
                                device="cpu", **kwargs)
    assert Path(out).exists(), out  # every rank returns once the output is whole
Path(f"{spec['calls']}.{os.environ.get('RANK', '0')}").write_text(json.dumps(counts))
"""

SMALL = {**features.confs["aliked-n16"], "preprocessing": {"resize_max": 160}}  # 4x faster
MNN = {"output": "matches-mnn", "model": {**matching.confs["mnn"]["model"], "batch_size": 4}}


def launch(args: list, world: int, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run `python [torchrun in world processes] args`, one torch thread each; it must end."""
    launcher = ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(world)]
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    proc = subprocess.run(
        [sys.executable, *(launcher if world > 1 else []), *map(str, args)],
        capture_output=True, text=True, timeout=timeout,
        env={**env, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore",
             "PYTHONPATH": os.pathsep.join(sys.path)})
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


def run_steps(folder: Path, jobs: list, world: int) -> dict[str, int]:
    """Run the jobs in `world` processes (torchrun when > 1); images / pairs computed per job,
    summed over the ranks."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "driver.py").write_text(DRIVER)
    spec = folder / "spec.json"
    spec.write_text(json.dumps({"jobs": jobs, "calls": str(folder / "calls")}))
    launch([folder / "driver.py", spec], world)
    total: dict[str, int] = {}
    for rank in range(world):
        for name, n in json.loads((folder / f"calls.{rank}").read_text()).items():
            total[name] = total.get(name, 0) + n
    return total


def h5_contents(path: Path) -> dict:
    """Every group and dataset of an h5 file: attributes, dtype, shape and bytes."""
    items = {}

    def visit(name, obj):
        attrs = {k: np.asarray(v).tolist() for k, v in obj.attrs.items()}
        if isinstance(obj, h5py.Dataset):
            items[name] = (obj.dtype.str, obj.shape, obj[()].tobytes(), attrs)
        else:
            items[name] = attrs

    with h5py.File(path, "r") as fd:
        fd.visititems(visit)
    return items


def assert_same_h5(a: Path, b: Path) -> None:
    ca, cb = h5_contents(a), h5_contents(b)
    assert sorted(ca) == sorted(cb)
    for key in ca:
        assert ca[key] == cb[key], key


def no_parts(folder: Path) -> None:
    assert [p.name for p in folder.rglob("*.part-*")] == []


@pytest.fixture(scope="module")
def scene_inputs(tiny_scene, tmp_path_factory):
    """Images, features of the map and query_val images, a global descriptor file (seeded
    random: any hloc file works), map pairs for mnn and LightGlue."""
    db, feats, folder = step_inputs(tmp_path_factory, tiny_scene, "dist-inputs", 16)
    pairs = [(a, b) for i, a in enumerate(db[:10]) for b in db[i + 1:10]]  # 45 pairs
    write_pairs(folder / "pairs-mnn.txt", pairs)
    phones = [n for n in db if "/ios_" in n]
    write_pairs(folder / "pairs-lg.txt", [(phones[0], phones[1]), (phones[1], phones[2]),
                                          (phones[2], phones[3])])
    return SimpleNamespace(scene=tiny_scene, images=tiny_scene / "sessions", features=feats,
                           folder=folder, db=db)


def jobs(s: SimpleNamespace, out: Path) -> list:
    """Features of 6 images, mnn (12 batches of 4) and LightGlue matching, and val labels."""
    return [
        ["features", "features", {"conf": SMALL, "names": s.db[:6],
                                  "paths": {"image_dir": s.images, "out": out / "feats.h5"}}],
        ["mnn", "matching", {"conf": MNN, "paths": {"pairs": s.folder / "pairs-mnn.txt",
                                                    "features": s.features,
                                                    "out": out / "mnn.h5"}}],
        ["lightglue", "matching", {"conf": "aliked+lightglue",
                                   "paths": {"pairs": s.folder / "pairs-lg.txt",
                                             "features": s.features, "out": out / "lg.h5"}}],
        ["labels", "labels", {"mode": "val", "num_candidates": 4, "max_queries": 6,
                              "matcher": "mnn",
                              "paths": {"scene": s.scene, "global": s.folder / "global.h5",
                                        "features": s.features, "out": out / "labels.npz"}}],
    ]


def fresh(jobs: list) -> list:
    """A copy of the jobs with str paths (JSON) and a new kwargs dict each."""
    return [[n, step, {**kw, "paths": {k: str(v) for k, v in kw["paths"].items()}}]
            for n, step, kw in jobs]


@pytest.fixture(scope="module")
def runs(scene_inputs, tmp_path_factory):
    """The same jobs in one process and sharded over 2 torchrun processes."""
    root = tmp_path_factory.mktemp("dist-runs")
    one = run_steps(root / "one", fresh(jobs(scene_inputs, root / "one")), 1)
    two = run_steps(root / "two", fresh(jobs(scene_inputs, root / "two")), 2)
    return root, one, two


def test_sharded_outputs_equal_one_process(runs):
    root, one, two = runs
    assert one == two and one["features"] == 6 and one["mnn"] == 45 and one["lightglue"] == 3
    for name in ("feats.h5", "mnn.h5", "lg.h5"):
        assert_same_h5(root / "one" / name, root / "two" / name)
    # the ranks' shares of the mnn labels pass through a matches file; one process keeps them
    # in memory
    assert (root / "two" / "labels-matches-mnn.h5").is_file()
    assert not (root / "one" / "labels-matches-mnn.h5").exists()
    with np.load(root / "one" / "labels.npz") as a, np.load(root / "two" / "labels.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert a[key].dtype == b[key].dtype
            np.testing.assert_array_equal(a[key], b[key])
    for name in ("labels-pairs.txt", "labels-scores.txt"):
        assert (root / "one" / name).read_bytes() == (root / "two" / name).read_bytes()
    no_parts(root)


def test_resumed_sharded_run_computes_only_the_rest(runs, scene_inputs, tmp_path):
    """Outputs already holding some items (and a part file a killed run left): 2 ranks
    compute only the missing items, and the result equals the one-process files."""
    root, _, _ = runs
    s = scene_inputs
    with h5py.File(root / "one" / "feats.h5") as src, h5py.File(tmp_path / "feats.h5", "w") as dst:
        for name in s.db[:2]:
            src.copy(src[name], dst, name)
    done = list_h5_names(root / "one" / "mnn.h5")
    with h5py.File(root / "one" / "mnn.h5") as src:
        for path, names in ((tmp_path / "mnn.h5", done[:10]),
                            (distributed.part_path(tmp_path / "mnn.h5", 1, 3), done[10:15])):
            with h5py.File(path, "w") as dst:
                for name in names:
                    src.copy(src[name], dst, name)
    calls = run_steps(tmp_path / "run", fresh(jobs(s, tmp_path)[:2]), 2)
    assert calls == {"features": 4, "mnn": 45 - 15}
    assert_same_h5(root / "one" / "feats.h5", tmp_path / "feats.h5")
    assert_same_h5(root / "one" / "mnn.h5", tmp_path / "mnn.h5")
    no_parts(tmp_path)


def test_shard_is_disjoint_covering_and_batch_aligned():
    items = list(range(23))
    for world in (1, 2, 3, 5, 30):
        for chunk in (1, 4):
            shares = [distributed.shard(items, r, world, chunk) for r in range(world)]
            assert sum(shares, []) == items
            assert all(len(s) % chunk == 0 for s in shares[:-1])
            assert max(map(len, shares)) - min(map(len, shares)) <= chunk + chunk * (world > 1)


def test_merge_parts_keeps_datasets_and_attributes(tmp_path):
    out = tmp_path / "f.h5"
    with H5Appender(out, ["x"]) as output:
        output.add("a", {"x": np.arange(3, dtype=np.int16)})
    for rank, name in ((0, "b"), (1, "c/d"), (1, "a")):
        with H5Appender(distributed.part_path(out, rank, 2), ["x"]) as part:
            part.add(name, {"y": np.float16([1.5]), "x": np.float32([rank])},
                     attrs={"x": {"uncertainty": 2.0}})
    with H5Appender(distributed.part_path(out, 0, 2), ["x", "z"]) as part:
        part.add("cut", {"x": np.zeros(1)})  # incomplete for required x and z: not merged
    assert distributed.merge_parts(out, ["x", "z"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [".f.h5.lock", "f.h5"]  # parts gone
    for rank, name in ((0, "b"), (1, "c/d"), (1, "a")):
        with H5Appender(distributed.part_path(out, rank, 2), ["x"]) as part:
            part.add(name, {"y": np.float16([1.5]), "x": np.float32([rank])},
                     attrs={"x": {"uncertainty": 2.0}})
    assert distributed.merge_parts(out, ["x"]) == 2  # "a" is already in the output
    items = h5_contents(out)
    assert items["a/x"][:2] == ("<i2", (3,))
    assert items["c/d/x"] == ("<f4", (1,), np.float32([1]).tobytes(), {"uncertainty": 2.0})
    assert items["b/y"][:2] == ("<f2", (1,))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".f.h5.lock", "f.h5"]


def test_one_process_needs_no_group():
    d = distributed.init_distributed("cpu")
    assert (d.rank, d.world, d.device.type) == (0, 1, "cpu")
    distributed.barrier(d)
    assert distributed.broadcast(d, [1]) == [1]
    assert distributed.on_first_rank(d, lambda: 7) == 7


def test_main_job_under_torchrun_writes_one_process_results(good, tmp_path):
    """`torchrun --nproc_per_node 2 -m pipelines.lamar_localize` with the shared tiny run's
    flags: the same results.json, the features and both matchers' work shared by the ranks,
    each training and each report written once, no part file left."""
    out = tmp_path / "outputs"
    proc = launch(["-m", "pipelines.lamar_localize", "--scene_dir", good.scene, "--outputs", out,
                   "--reranker", "all", "--oracle", *PIPELINE_ARGS], 2, timeout=900)
    assert json.loads((out / "results" / good.scene.name / "results.json").read_text()) == \
        json.loads(good.results_json.read_text())
    log = proc.stderr.splitlines()
    for shared in ("Extracting aliked features", "Matching", "with mnn", "with lightglue"):
        ranks = {r for r in (0, 1) if any(shared in line and f"(rank {r} of 2," in line
                                          for line in log)}
        assert ranks == {0, 1}, shared
    assert sum(" INFO] Wrote " in line and line.endswith(".pt.") for line in log) == 2  # gcsa, csa
    assert proc.stdout.count("Time per step:") == 1
    timings = out / "results" / good.scene.name / "results-timings.json"
    assert json.loads(timings.read_text())["seconds"]["process start"] > 0  # the program's start
    no_parts(out)
