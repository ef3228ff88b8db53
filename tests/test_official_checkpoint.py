"""Checkpoints of the reference implementation (official layout, no affinity_conf): stage 1 and
2 load; they re-rank with the reference's affinity conventions, ours with the corrected ones."""
import logging
import math
import re

import pytest
import torch
import torch.nn.functional as F

from gcsa_hloc.affinity import OFFICIAL_CONVENTIONS, batch_affinities
from gcsa_hloc.errors import FormatError
from gcsa_hloc.model import load_checkpoint, read_checkpoint, save_checkpoint
from gcsa_hloc.rerank import get_reranker
from gcsa_hloc.side_info import DELTA_MAX, SideInfo

from official_checkpoint import write_official_checkpoint

K, L, D = 5, 4, 16
AFF = ["positional-db", "radio"]
OFFICIAL_LINE = "an official GCSA one"


def look(x: float, y: float, yaw: float) -> torch.Tensor:
    """Camera-to-world pose at (x, y, 1.5) looking horizontally along yaw (ccw from +x)."""
    f = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
    right = torch.linalg.cross(f, torch.tensor([0.0, 0.0, 1.0]))
    T = torch.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = right, torch.linalg.cross(f, right), f
    T[:3, 3] = torch.tensor([x, y, 1.5])
    return T


@pytest.fixture
def batch():
    """Two queries (images 0 and 6, the second without radio) and candidates 1..5: 1 and 2 face
    each other 10 m apart, 1 and 3 face each other 15 m apart (beyond r, within 2 r), 4 observed
    no radio source."""
    g = torch.Generator().manual_seed(0)
    T = torch.stack([look(3, 3, 0.5), look(0, 0, 0.0), look(10, 0, math.pi), look(15, 0, math.pi),
                     look(2, 4, 2.0), look(5, 1, -1.0), look(1, 2, 1.0)])
    radio = torch.full((7, 6), DELTA_MAX)
    radio[:, :4] = torch.rand(7, 4, generator=g) * 60
    radio[[4, 6]] = DELTA_MAX
    side = SideInfo([f"im{i}" for i in range(7)], T, torch.ones(7, dtype=torch.bool),
                    torch.zeros(7), torch.zeros(7, dtype=torch.bool), radio,
                    (radio < DELTA_MAX).any(1), torch.zeros(7, 4), torch.zeros(7, 2),
                    [str(i) for i in range(6)])
    index = torch.tensor([[0, 1, 2, 3, 4, 5], [6, 1, 2, 3, 4, 5]])
    desc = F.normalize(torch.randn(2, K + 1, D, generator=g), dim=-1)
    return side, index, desc


def official_ckpt(path, stage: int):
    """An official checkpoint of this module's sizes (stage 2: positional-db and radio)."""
    return write_official_checkpoint(path, stage, AFF, input_dim=D, K=K, L=L)


def fed_affinities(reranker, monkeypatch) -> list:
    """Records the affinities the re-ranker's network is given (computed, where it is given the
    function that computes them)."""
    fed, scores = [], reranker.model.scores
    monkeypatch.setattr(reranker.model, "scores",
                        lambda d, a: fed.append(a() if callable(a) else a) or scores(d, a))
    return fed


def test_official_checkpoints_load(tmp_path):
    for stage in (1, 2):
        path = official_ckpt(tmp_path / f"stage{stage}.pt", stage)
        raw = torch.load(path, weights_only=True)
        assert "affinity_conf" not in read_checkpoint(path)
        model, ckpt = load_checkpoint(path)
        assert len(model.layers) == stage - 1 and ckpt["affinity"] == raw["affinity"]
        state = model.state_dict()
        assert set(state) == set(raw["model"])
        assert all(torch.equal(state[k], v) for k, v in raw["model"].items())
    # stage 1 returns the projected descriptors of the official W
    x = torch.randn(2, K + 3, D)
    model, ckpt = load_checkpoint(tmp_path / "stage1.pt")
    w, b = ckpt["model"]["input_proj.weight"], ckpt["model"]["input_proj.bias"]
    torch.testing.assert_close(model(x), F.normalize(x[:, : K + 1] @ w.T + b, dim=-1))


@pytest.mark.parametrize("stage, key, change", [
    (2, "layers.0.mlp.2.bias", "drop"),  # a missing key of a real model
    (2, "layers.1.mlp_norm.weight", "add"),  # an unexpected one
    (1, "affinity_proj.weight", "add"),  # stage 1 has no Wbar: still unexpected
])
def test_the_strict_load_still_names_bad_keys(tmp_path, stage, key, change):
    path = official_ckpt(tmp_path / "official.pt", stage)
    ckpt = torch.load(path, weights_only=True)
    if change == "drop":
        del ckpt["model"][key]
    else:
        ckpt["model"][key] = torch.zeros(3)
    torch.save(ckpt, path)
    what = "missing" if change == "drop" else "unexpected"
    with pytest.raises(FormatError, match=rf"{re.escape(str(path))}.*{what} keys \['{key}'\]"):
        load_checkpoint(path)


def test_official_stage2_reranks_with_the_official_conventions(tmp_path, batch, monkeypatch,
                                                               caplog):
    side, index, desc = batch
    path = official_ckpt(tmp_path / "official.pt", 2)
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        r = get_reranker("gcsa", {"device": "cpu"}, path)
    lines = [rec.getMessage() for rec in caplog.records if OFFICIAL_LINE in rec.getMessage()]
    assert len(lines) == 1 and str(path) in lines[0]
    assert all(f"{k}=True" in lines[0] for k in OFFICIAL_CONVENTIONS)
    assert r.affinity_conf == OFFICIAL_CONVENTIONS
    fed = fed_affinities(r, monkeypatch)
    order, _ = r.rerank(desc[:, 0], desc[:, 1:], side, index)
    official = batch_affinities(AFF, side, index, conf=OFFICIAL_CONVENTIONS)
    assert len(fed) == 1 and all(torch.equal(a, b) for a, b in zip(fed[0], official))
    assert torch.equal(order, r.model.rerank(desc, official))
    pos, rad = official
    ours_pos, ours_rad = batch_affinities(AFF, side, index)
    # facing each other 10 m apart: mirrored headings give no overlap; 15 m apart: early-out
    assert pos[0, 0, 1] == 0 and ours_pos[0, 0, 1] > 0.6
    assert pos[0, 0, 2] == 0 and ours_pos[0, 0, 2] > 0.01
    # candidate 4 (column 4) and the second query observed no radio: zero rows for us only
    assert ours_rad[:, 4].eq(0).all() and ours_rad[1, 0].eq(0).all()
    others = rad[0, 4, [0, 1, 2, 3, 5]]
    assert ((others >= 0.33) & (others < 1)).all() and rad[1, 0, 4] == 1


def test_a_conf_overrides_the_official_conventions(tmp_path):
    path = official_ckpt(tmp_path / "official.pt", 2)
    r = get_reranker("gcsa", {"device": "cpu", "affinity_conf": {"mirror_defect": False}}, path)
    assert r.affinity_conf == {**OFFICIAL_CONVENTIONS, "mirror_defect": False}


def test_our_checkpoint_keeps_the_corrected_conventions(tmp_path, batch, monkeypatch, caplog):
    """The same network saved by us (with affinity_conf) computes the affinities correctly."""
    side, index, desc = batch
    model, _ = load_checkpoint(official_ckpt(tmp_path / "official.pt", 2))
    path = save_checkpoint(tmp_path / "ours.pt", model, AFF)
    assert torch.load(path, weights_only=True)["affinity_conf"] == {}
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        r = get_reranker("gcsa", {"device": "cpu"}, path)
    assert OFFICIAL_LINE not in caplog.text and r.affinity_conf == {}
    fed = fed_affinities(r, monkeypatch)
    r.rerank(desc[:, 0], desc[:, 1:], side, index)
    ours = batch_affinities(AFF, side, index)
    assert all(torch.equal(a, b) for a, b in zip(fed[0], ours))
    assert fed[0][0][0, 0, 1] > 0.6 and fed[0][1][:, 4].eq(0).all()


def test_official_stage1_reranks_by_projected_similarity(tmp_path, batch, caplog):
    _, _, desc = batch
    path = official_ckpt(tmp_path / "stage1.pt", 1)
    with caplog.at_level(logging.INFO, logger="gcsa_hloc"):
        r = get_reranker("gcsa", {"device": "cpu"}, path)
    assert "stage-1 checkpoint" in caplog.text and OFFICIAL_LINE not in caplog.text
    assert r.needs == () and not r.needs_query_side  # no side information needed
    order, scores = r.rerank(desc[:, 0], desc[:, 1:])  # N = K
    state = torch.load(path, weights_only=True)["model"]
    x = F.normalize(desc @ state["input_proj.weight"].T + state["input_proj.bias"], dim=-1)
    sim = (x[:, 1:] @ x[:, :1].transpose(1, 2)).squeeze(-1)
    assert torch.equal(order, sim.argsort(1, descending=True))
    torch.testing.assert_close(scores, sim.sort(1, descending=True).values)
