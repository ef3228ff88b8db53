"""Re-rankers: registry, the baselines on hand-built cases with a known answer, and the learned
ones from a checkpoint (same order after save and reload, clear errors)."""
import math

import pytest
import torch
import torch.nn.functional as F

from gcsa_hloc.affinity import batch_affinities
from gcsa_hloc.model import GCSA, save_checkpoint
from gcsa_hloc.rerank import RERANKERS, get_reranker
from gcsa_hloc.side_info import DELTA_MAX, SideInfo


def v(*x) -> torch.Tensor:
    return F.normalize(torch.tensor(x, dtype=torch.float32), dim=0)


def test_registry():
    assert set(RERANKERS) == {"none", "aqe", "alpha_qe", "superglobal", "csa", "gcsa", "radio_filter"}
    with pytest.raises(ValueError, match="Unknown re-ranker"):
        get_reranker("magic")
    with pytest.raises(ValueError, match="Unknown option"):
        get_reranker("aqe", {"kk": 3})
    with pytest.raises(ValueError, match="needs a checkpoint"):
        get_reranker("gcsa")
    assert get_reranker("superglobal").conf == dict(M=400, K=9, beta=0.15)


def test_none_keeps_the_initial_order():
    q, c = torch.randn(3, 8), torch.randn(3, 5, 8)
    order, scores = get_reranker("none").rerank(q, c)
    assert order.tolist() == [list(range(5))] * 3
    assert torch.allclose(scores, torch.einsum("bnd,bd->bn", c, q))
    assert [name for name, cls in RERANKERS.items() if cls.keeps_order] == ["none"]


@pytest.mark.parametrize("name", ["aqe", "alpha_qe"])
def test_query_expansion_recovers_the_relevant_third(name):
    q = v(1, 0, 0)
    relevant1, distractor, relevant3 = v(1, 0.5, 0), v(1, 0, 0.8), v(1, 1, 0)
    cands = torch.stack([relevant1, distractor, relevant3])[None]
    assert get_reranker("none")(q[None], cands).tolist() == [[0, 1, 2]]
    assert get_reranker(name, {"k": 1})(q[None], cands).tolist() == [[0, 2, 1]]


def cluster_case():
    """Three relevant images close to each other, two isolated distractors, and a relevant
    image ranked last that resembles the cluster."""
    q = v(1, 0, 0, 0, 0)
    cands = torch.stack([
        v(1, 0.6, 0, 0, 0), v(1, 0.65, 0.1, 0, 0), v(1, 0.7, -0.1, 0, 0),  # relevant cluster
        v(1, 0, 0, 0.9, 0), v(1, 0, 0, 0, 0.95),  # distractors
        v(1, 1.0, 0, 0, 0),  # relevant, initially last
    ])[None]
    return q[None], cands


def test_superglobal_promotes_the_cluster_member():
    q, cands = cluster_case()
    order = get_reranker("superglobal", {"K": 2})(q, cands)
    assert order[0, :3].sort().values.tolist() == [0, 1, 2]
    assert order[0, 3:].tolist() == [5, 3, 4]
    # candidates beyond M keep their initial order after the re-ranked top M
    order = get_reranker("superglobal", {"M": 3, "K": 1})(q, cands)
    assert order[0, 3:].tolist() == [3, 4, 5]


def test_superglobal_matches_the_written_recipe():
    g = torch.Generator().manual_seed(0)
    q = F.normalize(torch.randn(2, 6, generator=g), dim=-1)
    c = F.normalize(torch.randn(2, 12, 6, generator=g), dim=-1)
    order, scores = get_reranker("superglobal", {"M": 8, "K": 3, "beta": 0.15}).rerank(q, c)
    for b in range(2):
        top = c[b, :8]
        sim = top @ top.T
        refined = []
        for i in range(8):
            w, j = torch.topk(sim[i], 4)
            w = torch.cat([torch.ones(1), 0.15 * w[1:]])
            refined.append((w[:, None] * top[j]).sum(0) / w.sum())
        refined = torch.stack(refined)
        s1 = refined @ q[b]
        expanded = refined[torch.topk(s1, 4).indices].max(0).values
        final = (s1 + refined @ expanded) / 2
        assert order[b, :8].tolist() == torch.argsort(final, descending=True).tolist()
        assert order[b, 8:].tolist() == list(range(8, 12))
        assert torch.allclose(scores[b, :8], final.sort(descending=True).values, atol=1e-6)


def side_with_radio(radio: torch.Tensor) -> SideInfo:
    n = len(radio)
    nan = torch.full((n, 4, 4), float("nan"))
    return SideInfo([f"im{i}" for i in range(n)], nan, torch.zeros(n, dtype=torch.bool),
                    torch.zeros(n), torch.zeros(n, dtype=torch.bool), radio,
                    (radio < DELTA_MAX).any(1), torch.zeros(n, 4), torch.zeros(n, 2),
                    [str(i) for i in range(radio.shape[1])])


def test_radio_filter_keeps_the_radio_closest_first():
    radio = torch.full((6, 3), DELTA_MAX)
    radio[0, :2] = torch.tensor([5.0, 8.0])  # query
    radio[1, :2] = torch.tensor([40.0, 90.0])
    radio[2, 2] = 3.0  # other sources only
    radio[3, :2] = torch.tensor([6.0, 7.0])  # closest to the query
    radio[4, :2] = torch.tensor([5.5, 10.0])  # second closest
    # radio[5] observed nothing (neither does the second query below)
    side = side_with_radio(radio)
    q, c = torch.randn(2, 4), torch.randn(2, 4, 4)
    index = torch.tensor([[0, 1, 2, 3, 4], [5, 1, 2, 3, 4]])
    r = get_reranker("radio_filter", {"fraction": 0.5})
    assert r(q, c, side, index).tolist() == [[2, 3, 0, 1], [0, 1, 2, 3]]
    assert get_reranker("radio_filter", {"fraction": 0.25})(q, c, side, index)[0].tolist() == [2, 0, 1, 3]
    with pytest.raises(ValueError, match="side information"):
        r(q, c)


K, L, D = 5, 4, 16
AFF = ["positional-db", "radio"]


def look(x, y, yaw):
    T = torch.eye(4)
    f = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
    right = torch.linalg.cross(f, torch.tensor([0.0, 0.0, 1.0]))
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, torch.linalg.cross(f, right), f, torch.tensor([x, y, 1.5])
    return T


@pytest.fixture
def learned_inputs():
    g = torch.Generator().manual_seed(0)
    n = 2 * (K + 2)
    T = torch.stack([look(float(i % 5) * 2, float(i // 5), 0.7 * i) for i in range(n)])
    radio = torch.full((n, 6), DELTA_MAX)
    radio[:, :4] = torch.rand(n, 4, generator=g) * 60
    side = side_with_radio(radio)
    side.cam_to_world, side.has_pose = T, torch.ones(n, dtype=torch.bool)
    index = torch.arange(n).reshape(2, K + 2)  # N = K + 1 candidates: the last keeps its place
    desc = F.normalize(torch.randn(2, K + 2, D, generator=g), dim=-1)
    return side, index, desc


def test_gcsa_same_order_after_save_and_reload(tmp_path, learned_inputs):
    side, index, desc = learned_inputs
    torch.manual_seed(0)
    model = GCSA(D, 8, 16, K, L, 1, 2, aff_dim=L + L + 1).eval()
    path = save_checkpoint(tmp_path / "gcsa.pt", model, AFF)
    r = get_reranker("gcsa", {"device": "cpu"}, path)
    order, scores = r.rerank(desc[:, 0], desc[:, 1:], side, index)
    affs = batch_affinities(AFF, side, index[:, : K + 1])
    direct = model.rerank(desc[:, : K + 1], affs)
    assert order[:, :K].tolist() == direct.tolist()
    assert order[:, K].tolist() == [K, K]  # beyond K: initial order
    assert (scores[:, : K - 1] >= scores[:, 1:K]).all()
    again = get_reranker("gcsa", {"device": "cpu"}, path)(desc[:, 0], desc[:, 1:], side, index)
    assert torch.equal(order, again)
    assert r.needs == ("pose", "radio") and r.needs_query_side and r.min_candidates == K


def test_gcsa_computes_affinities_as_trained(tmp_path, learned_inputs):
    """The checkpoint's affinity_conf (e.g. MSLS's 50 m FoV radius) is used at re-ranking time."""
    side, index, desc = learned_inputs
    torch.manual_seed(0)
    model = GCSA(D, 8, 16, K, L, 1, 2, aff_dim=L + L + 1).eval()
    trained = {"radius": 1.0, "radio_beta": 1e-2}
    path = save_checkpoint(tmp_path / "gcsa.pt", model, AFF, affinity_conf=trained)
    r = get_reranker("gcsa", {"device": "cpu"}, path)
    assert r.affinity_conf == trained
    _, scores = r.rerank(desc[:, 0], desc[:, 1:], side, index)
    for conf, same in ((trained, True), (None, False)):
        direct = model.scores(desc[:, : K + 1], batch_affinities(AFF, side, index[:, : K + 1], conf=conf))
        assert torch.allclose(torch.sort(direct, 1, descending=True).values, scores[:, :K]) == same
    override = get_reranker("gcsa", {"device": "cpu", "affinity_conf": {"radius": 3.0}}, path)
    assert override.affinity_conf == {"radius": 3.0, "radio_beta": 1e-2}


def test_csa_and_checkpoint_errors(tmp_path, learned_inputs):
    side, index, desc = learned_inputs
    csa_path = save_checkpoint(tmp_path / "csa.pt", GCSA.csa(D, 16, K, L, 1, 2), [])
    csa = get_reranker("csa", {"device": "cpu"}, csa_path)
    assert csa(desc[:, 0], desc[:, 1:]).shape == (2, K + 1)  # no side information needed
    gcsa_path = save_checkpoint(tmp_path / "gcsa.pt", GCSA(D, 8, 16, K, L, 1, 2, L + L + 1), AFF)
    with pytest.raises(ValueError, match="use --reranker gcsa"):
        get_reranker("csa", None, gcsa_path)
    with pytest.raises(ValueError, match="trained for affinities"):
        get_reranker("gcsa", {"affinity": ["positional-db", "heading"]}, gcsa_path)
    odd = save_checkpoint(tmp_path / "odd.pt", GCSA(D, 8, 16, K, L, 1, 2, L), ["floor-db"])
    with pytest.raises(ValueError, match="floor-db"):
        get_reranker("gcsa", None, odd)
    r = get_reranker("gcsa", None, gcsa_path)
    with pytest.raises(ValueError, match="16-D"):
        r.check(32, 100)
    with pytest.raises(ValueError, match="num_candidates 3"):
        r.check(D, 3)
    with pytest.raises(ValueError, match="side information"):
        r(desc[:, 0], desc[:, 1:])
