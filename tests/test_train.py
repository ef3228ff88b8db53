"""Two-stage training on a toy problem: it learns, resumes exactly, fails clearly, runs DDP."""
import json
import shutil
import socket
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gcsa_hloc import labels, train, train_conf
from gcsa_hloc.errors import FormatError
from gcsa_hloc.evaluate import retrieval_metrics
from gcsa_hloc.io import write_global_descriptors
from gcsa_hloc.labels import load_table
from gcsa_hloc.model import GCSA, load_checkpoint, read_checkpoint, save_checkpoint
from gcsa_hloc.side_info import DELTA_MAX, SideInfo

D = 16
CONF = {**train_conf.CONFS["cpu"], "K1": 15, "proj_dim": 8, "epochs1": 4, "K": 15, "L": 15,
        "output_dim": 32, "num_heads": 2, "epochs": 3, "batch_size": 16, "lr": 1e-2,
        "input_dropout": 0.0, "attn_dropout": 0.0, "radio_dropout": 0.0,
        "affinities": ["radio"], "val_batch_size": 64, "average_epochs": 0}


def make_toy(root: Path, labels_fn=None, seed=0, M=240, clusters=24, N=40):
    """Images of `clusters` places; descriptors = place signal + a strong nuisance part.

    The initial cosine ranking is poor, a learned projection that drops the nuisance helps.
    Writes desc.h5, train.npz (first 2/3 of the images as queries) and val.npz.
    """
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    cl = rng.integers(0, clusters, M)
    sig = rng.normal(size=(clusters, D // 2))[cl] + 0.6 * rng.normal(size=(M, D // 2))
    desc = np.concatenate([sig, 1.5 * rng.normal(size=(M, D // 2))], 1).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    names = np.array([f"map/raw_data/{i:04d}.jpg" for i in range(M)])
    write_global_descriptors(root / "desc.h5", names, desc)
    np.save(root / "clusters.npy", cl)
    with h5py.File(root / "side.h5", "w") as fd:  # stand-in: side_from_clusters reads clusters.npy
        for name, c in zip(names, cl):
            fd.create_dataset(f"{name}/place", data=c)
    for split, q in (("train", np.arange(2 * M // 3)), ("val", np.arange(2 * M // 3, M))):
        sim = desc[q] @ desc.T
        sim[np.arange(len(q)), q] = -np.inf
        topk = np.argsort(-sim, 1)[:, :N]
        labels = cl[topk] == cl[q][:, None] if labels_fn is None else labels_fn(topk)
        num_pos = np.maximum(np.bincount(cl, minlength=clusters)[cl[q]] - 1, labels.sum(1))
        np.savez(root / f"{split}.npz", topk=topk, labels=labels, num_pos=num_pos,
                 query_names=names[q], db_names=names,
                 scores=np.take_along_axis(sim, topk, 1).astype(np.float32))
    return root


def toy_side_info(names, clusters_of_image):
    """Real `SideInfo` for the toy: each place has a position, a heading and a radio beacon.

    Places lie 25 m apart, images of a place within ~1 m and ~10 degrees: positional-db and
    radio affinities tell places apart, as in a real map.
    """
    rng = np.random.default_rng(1)
    cl = np.asarray(clusters_of_image)
    n, places = len(cl), int(cl.max()) + 1
    yaw = rng.uniform(0, 2 * np.pi, places)[cl] + rng.normal(0, 0.2, n)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros((n, 4, 4), np.float32)
    T[:, :3, 0] = np.stack([s, -c, 0 * c], 1)   # camera x (right)
    T[:, :3, 1] = [0, 0, -1]                    # camera y (down)
    T[:, :3, 2] = np.stack([c, s, 0 * c], 1)    # camera z (forward), heading = yaw
    T[:, :3, 3] = np.stack([25.0 * (cl % 6), 25.0 * (cl // 6), 0 * c], 1) + rng.normal(0, 1, (n, 3))
    T[:, 2, 3] = 0
    T[:, 3, 3] = 1
    radio = np.full((n, places), DELTA_MAX, np.float32)
    radio[np.arange(n), cl] = rng.uniform(3, 8, n)
    return SideInfo(
        names=list(names), cam_to_world=torch.from_numpy(T), has_pose=torch.ones(n, dtype=bool),
        heading=torch.from_numpy(yaw.astype(np.float32)), has_heading=torch.ones(n, dtype=bool),
        radio=torch.from_numpy(radio), has_radio=torch.ones(n, dtype=bool),
        intrinsics=torch.full((n, 4), float("nan")), image_size=torch.full((n, 2), float("nan")),
        vocabulary=[f"beacon{i}" for i in range(places)],
    )


@pytest.fixture
def side_from_clusters(monkeypatch):
    """load_side_info reads the toy's place ids instead of a side-info file."""
    def load(path, names):
        cl = np.load(Path(path).parent / "clusters.npy")
        return toy_side_info(names, cl[[int(n[-8:-4]) for n in names]])

    monkeypatch.setattr(labels, "load_side_info", load)


def _run(root, out, conf=CONF, **kw):
    return train.main(conf, root / "train.npz", [root / "val.npz"], [root / "desc.h5"], out,
                      side_info=root / "side.h5", device="cpu", **kw)


def _baseline_map10(root):
    data = np.load(root / "val.npz")
    return retrieval_metrics(data["labels"], data["num_pos"])["mAP@10"]


@pytest.fixture
def toy(tmp_path):
    return make_toy(tmp_path / "toy")


def test_training_raises_map_and_writes_reference_checkpoints(toy, side_from_clusters):
    final = _run(toy, toy / "out")
    base = _baseline_map10(toy)
    w, w_ckpt = load_checkpoint(toy / "out" / "stage1" / "best.pt")
    assert w.conf["num_layers"] == 0 and w_ckpt["val_map10"] > base + 0.05
    model, ckpt = load_checkpoint(final)
    assert ckpt["affinity"] == ["radio"]
    assert ckpt["descriptor_conf"] == {"dim": D} and ckpt["reranker"] == "gcsa"
    assert ckpt["val_map10"] > w_ckpt["val_map10"] + 0.03  # the radio affinity helps
    torch.testing.assert_close(model.input_proj.weight, w.input_proj.weight)  # W frozen
    for stage, epochs in (("stage1", 4), ("stage2", 3)):
        names = {p.name for p in (toy / "out" / stage).glob("*.pt")}
        assert names == {f"epoch_{e:03d}.pt" for e in range(1, epochs + 1)} | {"best.pt", "last.pt"}
    # a rerun with the same conf does nothing; the saved model re-ranks like the trained one
    assert _run(toy, toy / "out") == final


def test_average_epochs_gives_the_mean_of_the_last_epochs(toy, side_from_clusters):
    conf = {**CONF, "epochs1": 2, "epochs": 3, "average_epochs": 2, "ensemble": 2}
    final = _run(toy, toy / "out", conf)
    stage2 = toy / "out" / "stage2"
    epochs = [read_checkpoint(stage2 / f"epoch_{e:03d}.pt")["model"] for e in (2, 3)]
    ckpt = read_checkpoint(final)
    assert ckpt["averaged_epochs"] == [2, 3] and ckpt["num_members"] == 2
    assert "members.0.layers.0.mlp.0.weight" in ckpt["model"]
    assert read_checkpoint(toy / "out" / "stage1" / "averaged.pt")["averaged_epochs"] == [1, 2]
    for key, value in ckpt["model"].items():
        torch.testing.assert_close(value, (epochs[0][key] + epochs[1][key]) / 2)
    key = "layers.0.mlp.0.weight"
    assert not torch.equal(ckpt["model"][key], epochs[1][key])
    assert 0 < ckpt["val_map10"] <= 1  # validated as the mean model
    # more epochs to average than the stage has: all of them
    conf = {**conf, "epochs": 2, "average_epochs": 5}
    assert read_checkpoint(_run(toy, toy / "out5", conf))["averaged_epochs"] == [1, 2]


def test_resume_after_interruption_matches_uninterrupted_run(toy, side_from_clusters, monkeypatch):
    conf = {**CONF, "epochs1": 1, "epochs": 2, "affinities": ["positional-db", "radio"],
            "input_dropout": 0.2, "attn_dropout": 0.2, "radio_dropout": 0.3}
    ref = read_checkpoint(_run(toy, toy / "ref", conf))
    calls = {"n": 0}
    validate = train.validate

    def interrupted(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 3:  # stage 2, epoch 2 (stage 1 has one epoch)
            raise KeyboardInterrupt
        return validate(*args, **kw)

    monkeypatch.setattr(train, "validate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(toy, toy / "resumed", conf)
    assert read_checkpoint(toy / "resumed" / "stage2" / "last.pt")["epoch"] == 1
    monkeypatch.setattr(train, "validate", validate)
    got = read_checkpoint(_run(toy, toy / "resumed", conf))
    assert got["model"].keys() == ref["model"].keys()
    for key in ref["model"]:
        assert torch.equal(got["model"][key], ref["model"][key]), key
    assert got["val_metrics"] == ref["val_metrics"]
    assert read_checkpoint(toy / "resumed" / "stage2" / "last.pt")["history"] == \
        read_checkpoint(toy / "ref" / "stage2" / "last.pt")["history"]


def test_other_data_in_the_same_output_trains_anew(toy, side_from_clusters):
    """The checkpoint knows its data: other labels and descriptors are a new training (not the
    old model, not a resumed stage 1), and --resume refuses them."""
    conf = {**CONF, "epochs1": 1, "epochs": 1}
    first = read_checkpoint(_run(toy, toy / "out", conf))
    other = make_toy(toy / "other", seed=1)
    with pytest.raises(ValueError, match="other data"):
        _run(other, toy / "out", conf, resume=True)
    with pytest.raises(SystemExit, match="^error: .*other data.*drop --resume"):  # the CLI: one line
        train.cli(["--train", str(other / "train.npz"), "--val", str(other / "val.npz"),
                   "--global_descriptors", str(other / "desc.h5"), "--output", str(toy / "out"),
                   "--conf", "cpu", "--affinities", "--K1", "15", "--K", "15", "--L", "15",
                   "--device", "cpu", "--resume"])
    second = read_checkpoint(_run(other, toy / "out", conf))
    assert second["step_key"] != first["step_key"]
    # the step layer's record of the folder is the training's only cache
    recorded = json.loads((toy / "out" / "configuration.json").read_text())
    assert recorded["step"] == "train" and recorded["key"] == second["step_key"]
    assert any(not torch.equal(second["model"][k], first["model"][k]) for k in first["model"])
    stage1 = read_checkpoint(toy / "out" / "stage1" / "last.pt")
    assert stage1["step_key"] == second["step_key"] and stage1["epoch"] == 1
    assert second["val_metrics"] == read_checkpoint(_run(other, toy / "fresh", conf))["val_metrics"]


def test_visual_only_and_csa_train(toy):
    conf = {**CONF, "affinities": [], "epochs1": 1, "epochs": 1}
    model, ckpt = load_checkpoint(_run(toy, toy / "vis", conf))
    assert ckpt["affinity"] == [] and model.aff_dim == 0
    model, ckpt = load_checkpoint(_run(toy, toy / "csa", conf, method="csa"))
    assert ckpt["reranker"] == "csa" and isinstance(model.input_proj, torch.nn.Identity)


def test_identity_projection_trains_stage2_only(toy, side_from_clusters):
    """proj_dim None (the cpu conf): W is the identity, no stage 1 is trained."""
    model, ckpt = load_checkpoint(_run(toy, toy / "identity", {**CONF, "proj_dim": None, "epochs": 1}))
    assert isinstance(model.input_proj, torch.nn.Identity) and model.conf["proj_dim"] == D
    assert not (toy / "identity" / "stage1").exists() and ckpt["stage1"] is None


def test_empty_training_set_is_an_error(tmp_path):
    root = make_toy(tmp_path / "empty", labels_fn=lambda topk: np.zeros(topk.shape, bool))
    with pytest.raises(ValueError, match="Empty training set"):
        _run(root, root / "out", {**CONF, "affinities": []})


def test_nan_descriptors_are_refused_and_a_nan_loss_is_an_error(toy, monkeypatch):
    good = toy / "desc.h5"
    names = [f"map/raw_data/{i:04d}.jpg" for i in range(240)]
    shutil.copy(good, toy / "good.h5")
    write_global_descriptors(good, names, np.full((240, D), np.nan, np.float32))
    with pytest.raises(FormatError, match="not finite"):  # before any training
        _run(toy, toy / "out", {**CONF, "affinities": []})
    shutil.copy(toy / "good.h5", good)
    monkeypatch.setattr(train.Objective, "forward", lambda self, *a: torch.tensor(float("nan")))
    with pytest.raises(FloatingPointError, match="loss"):  # a diverged training stops
        _run(toy, toy / "out", {**CONF, "affinities": []})


def test_stage1_checkpoint_of_other_descriptors_is_an_error(toy):
    other = GCSA(D + 4, 8, 32, 31, 31, 0, 1, 0)
    save_checkpoint(toy / "w.pt", other, [], descriptor_conf={"dim": D + 4})
    with pytest.raises(ValueError, match="descriptor"):
        _run(toy, toy / "out", {**CONF, "affinities": []}, stage1_checkpoint=toy / "w.pt")
    same_dim = GCSA(D, 8, 32, 31, 31, 0, 1, 0)
    save_checkpoint(toy / "w2.pt", same_dim, [], descriptor_conf={"name": "netvlad", "dim": D})
    with pytest.raises(ValueError, match="netvlad"):
        _run(toy, toy / "out", {**CONF, "affinities": []}, stage1_checkpoint=toy / "w2.pt")


def test_cli_flags_override_conf():
    args = train.parse_args(["--train", "t.npz", "--val", "v.npz", "--global_descriptors", "d.h5",
                             "--output", "o", "--conf", "lamar", "--K", "63", "--amp", "false",
                             "--lr", "0.001", "--affinities"])
    conf = train_conf.conf_from_args(args)
    assert conf["K"] == 63 and conf["amp"] is False and conf["lr"] == 1e-3
    assert conf["affinities"] == [] and conf["L"] == 127


# the `tiny` conf as checkpoints and pipeline steps store it (entries and order): it must keep
# matching what `check_conf` gives, so existing checkpoints and step keys stay valid
STORED_TINY = {
    "affinities": ["positional-db", "radio"], "affinity_conf": {}, "K1": 15, "proj_dim": 64,
    "input_dropout1": 0.2, "weight_decay1": 0.0, "epochs1": 2, "K": 15, "L": 15,
    "output_dim": 32, "num_heads": 2, "num_layers": 1, "input_dropout": 0.1, "attn_dropout": 0.1,
    "radio_dropout": 0.3, "weight_decay": 1e-4, "epochs": 3, "query_radio_dropout": 0.15,
    "ensemble": 1,
    "lr": 1e-3, "lr_decay": 0.9, "batch_size": 32, "num_bins": 20, "self_positive": True,
    "amp": False, "seed": 0, "val_batch_size": 256, "average_epochs": 0, "csa_temperature": 2.0,
    "csa_alpha": 0.5,
}


def test_check_conf_merges_over_the_defaults_in_the_stored_order():
    conf = train_conf.check_conf(train_conf.CONFS["tiny"])
    assert list(conf.items()) == list(STORED_TINY.items())  # entries, values and order
    assert conf is not train_conf.CONFS["tiny"]
    assert conf["affinity_conf"] is not train_conf.CONFS["tiny"]["affinity_conf"]
    for name, named in train_conf.CONFS.items():
        assert list(train_conf.check_conf(named).items()) == list(named.items()), name
    # hloc's rule: a partial conf is the defaults updated with it, in the defaults' order
    partial = train_conf.check_conf({"epochs": 2, "lr": 3e-4, "affinities": ("radio",)})
    assert list(partial) == list(train_conf.default_conf)
    assert partial == {**train_conf.default_conf, "epochs": 2, "lr": 3e-4, "affinities": ["radio"]}


def test_conf_errors_name_the_flag():
    with pytest.raises(ValueError, match=r"^--L \(99\) must be <= --K \(15\)\.$"):
        train_conf.check_conf({**STORED_TINY, "L": 99})
    with pytest.raises(ValueError, match=r"^--attn_dropout must be in \[0, 1\), not 1\.0\.$"):
        train_conf.check_conf({**STORED_TINY, "attn_dropout": 1.0})
    with pytest.raises(ValueError, match=r"^--L \(127\) must be <= --K \(15\)\.$"):
        train_conf.check_conf({"K": 15})  # checked after the merge: L is the default's
    with pytest.raises(ValueError, match=r"unknown entries \['K2'\]"):
        train_conf.check_conf({**STORED_TINY, "K2": 3})


def test_checkpoints_store_the_flat_conf(toy):
    """A checkpoint stores the flat conf it was given, entry for entry and in order, so an
    existing checkpoint of that conf and data is found done."""
    conf = {**CONF, "affinities": [], "epochs1": 1, "epochs": 1}
    final = _run(toy, toy / "out", conf)
    ckpt = read_checkpoint(final)
    assert list(ckpt["train_conf"].items()) == list(conf.items())
    stage2 = read_checkpoint(toy / "out" / "stage2" / "last.pt")
    assert stage2["signature"]["conf"] == conf and stage2["signature"]["stage"] == "stage2"
    mtime = final.stat().st_mtime_ns
    assert _run(toy, toy / "out", conf) == final and final.stat().st_mtime_ns == mtime


# ---- DDP: two gloo processes give the gradients of one process on the same batch ----

def _first_step_grads(d, root):
    table, (split,) = load_table([root / "train.npz"], [root / "desc.h5"])
    torch.manual_seed(0)
    objective = train.Objective(GCSA(D, 8, 32, 15, 15, 1, 2, 0), 20, True)
    net = train.wrap(objective, d)
    loader = train.make_loader(torch.arange(len(split.query)), 8, d, seed=0)
    loader.sampler.set_epoch(0)
    batch = next(iter(loader))
    desc, affs, labels = train.batch_inputs(table, split, batch, 15, [])
    net(desc, affs, labels).backward()
    return {n: p.grad.clone() for n, p in objective.named_parameters()}, batch


def _ddp_worker(rank, world, port, root, out):
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    d = train.init_distributed("cpu")
    torch.save(_first_step_grads(d, root), out / f"grads_{rank}.pt")
    dist.destroy_process_group()


def test_ddp_gloo_gradients_equal_single_process(toy, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, port, toy, tmp_path), nprocs=2, join=True)
    single, batch = _first_step_grads(train.Dist(0, 1, torch.device("cpu")), toy)
    (g0, b0), (g1, b1) = (torch.load(tmp_path / f"grads_{r}.pt") for r in (0, 1))
    assert sorted(torch.cat([b0, b1]).tolist()) == sorted(batch.tolist())  # the same 8 queries
    for name, grad in single.items():
        assert grad.abs().sum() > 0, name
        torch.testing.assert_close(g0[name], grad, rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(g1[name], grad, rtol=1e-5, atol=1e-7)


def test_batches_gathered_into_one_buffer_equal_fresh_batches(toy):
    table, (split,) = load_table([toy / "train.npz"], [toy / "desc.h5"])
    buffer = table.desc.new_empty((8 * 16, table.desc.shape[1]))
    for rows in (torch.arange(8), torch.arange(3, 8)):  # a full batch, then a last, short one
        fresh, _, labels = train.batch_inputs(table, split, rows, 15, [])
        held, _, held_labels = train.batch_inputs(table, split, rows, 15, [], buffer=buffer)
        assert held.shape == fresh.shape == (len(rows), 16, D) and torch.equal(held, fresh)
        assert torch.equal(held_labels, labels) and held.data_ptr() == buffer.data_ptr()
