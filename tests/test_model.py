"""The GCSA network: shapes, zero-layer stage 1, tail order, checkpoint layout and reload."""
import threading

import pytest
import torch
import torch.nn.functional as F

from gcsa_hloc.model import GCSA, InputDropout, load_checkpoint, save_checkpoint

B, N, D, K, L = 3, 12, 16, 8, 6


def _desc(seed=0):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(B, 1 + N, D, generator=g), dim=-1)


def _model(aff_dim=0, layers=1):
    torch.manual_seed(0)
    return GCSA(D, 10, 24, K, L, layers, 4, aff_dim).eval()


def test_reference_state_dict_keys_and_param_count():
    m = GCSA(4096, 512, 512, 127, 127, 1, 8, 127 + 128)  # LaMAR: positional-db + radio
    keys = set(m.state_dict())
    expected = {"input_proj.weight", "input_proj.bias", "affinity_proj.weight",
                "affinity_proj.bias"}
    for sub in ("attn_norm.weight", "attn_norm.bias", "attn.in_proj_weight", "attn.in_proj_bias",
                "attn.out_proj.weight", "attn.out_proj.bias", "mlp_norm.weight", "mlp_norm.bias",
                "mlp.0.weight", "mlp.0.bias", "mlp.2.weight", "mlp.2.bias"):
        expected.add(f"layers.0.{sub}")
    assert keys == expected
    # the paper reports 5.4 M parameters for this configuration
    assert round(sum(p.numel() for p in m.parameters()) / 1e6, 1) == 5.4


def test_zero_layers_returns_projected_descriptors():
    m = _model(layers=0)
    d = _desc()
    out = m(d)
    assert out.shape == (B, 1 + K, 10)
    expected = F.normalize(m.input_proj(d[:, : K + 1]), dim=-1)
    torch.testing.assert_close(out, expected)


def test_identity_projection_when_dims_match():
    m = GCSA.csa(D, 32, K, L, 1, 4)
    assert isinstance(m.input_proj, torch.nn.Identity) and m.aff_dim == 0
    d = _desc()
    a = m.affinity_features(m.project(d))
    torch.testing.assert_close(a, d[:, : K + 1] @ d[:, : L + 1].transpose(1, 2))


def test_affinity_cuts_db_only_and_with_query():
    m = _model(aff_dim=L + (L + 1))
    d = _desc()
    db = torch.rand(B, N, N)
    wq = torch.rand(B, 1 + N, 1 + N)
    a = m.affinity_features(m.project(d), [db, wq])
    assert a.shape == (B, 1 + K, (L + 1) + L + (L + 1))
    db_part = a[:, :, L + 1: 2 * L + 1]
    assert torch.all(db_part[:, 0] == 0)  # query row of a database-only affinity is zero
    torch.testing.assert_close(db_part[:, 1:], db[:, :K, :L])
    torch.testing.assert_close(a[:, :, 2 * L + 1:], wq[:, : K + 1, : L + 1])
    assert m(d, [db, wq]).shape == (B, 1 + K, 24)


def test_affinities_computed_beside_the_projection_give_the_same_scores():
    """A function given for the affinities runs on another thread while the descriptors are
    projected, and the scores are those of the affinities given as tensors, bit for bit."""
    m, d = _model(aff_dim=L + (L + 1)), _desc()
    affs = [torch.rand(B, N, N), torch.rand(B, 1 + N, 1 + N)]
    ran_on = []

    def affinities():
        ran_on.append(threading.current_thread())
        return affs

    with torch.no_grad():
        assert torch.equal(m.scores(d, affinities), m.scores(d, affs))
    assert len(ran_on) == 1 and ran_on[0] is not threading.current_thread()


def test_wrong_affinities_raise():
    m = _model(aff_dim=L)
    d = _desc()
    with pytest.raises(ValueError, match="aff_dim"):
        m(d, [])
    with pytest.raises(ValueError, match="size"):
        m(d, [torch.rand(B, N - 1, N - 1)])
    with pytest.raises(ValueError, match="descriptors"):
        m(torch.rand(B, 1 + N, D + 1), [torch.rand(B, N, N)])


def test_rerank_permutes_top_k_and_keeps_tail():
    m = _model()
    order = m.rerank(_desc())
    assert order.shape == (B, N)
    assert torch.equal(order[:, K:], torch.arange(K, N).expand(B, -1))
    assert torch.equal(order[:, :K].sort(1).values, torch.arange(K).expand(B, -1))
    out = m(_desc())
    sim = (out[:, 1:] @ out[:, :1].transpose(1, 2)).squeeze(-1)
    assert torch.all(sim.gather(1, order[:, :K]).diff(dim=1) <= 1e-6)


def test_checkpoint_roundtrip_same_order(tmp_path):
    m = _model(aff_dim=L + 1)
    d, aff = _desc(), [torch.rand(B, 1 + N, 1 + N)]
    path = save_checkpoint(tmp_path / "gcsa.pt", m, ["radio"], epoch=3, descriptor_conf={"dim": D})
    raw = torch.load(path, weights_only=True)
    for key in ("input_dim", "proj_dim", "output_dim", "K", "L", "num_layers", "num_heads",
                "aff_dim", "input_dropout_p", "attn_dropout_p"):
        assert raw[key] == m.conf[key]
    assert raw["affinity"] == ["radio"] and raw["epoch"] == 3
    assert set(raw["model"]) == set(m.state_dict())
    m2, ckpt = load_checkpoint(path)
    assert not m2.training and ckpt["descriptor_conf"] == {"dim": D}
    assert torch.equal(m2.rerank(d, aff), m.rerank(d, aff))


def test_load_checkpoint_rejects_bad_files(tmp_path):
    torch.save({"model": {}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="lacks"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_stage1_builds_no_affinity_projection():
    """Zero layers: Wbar is unused, so not built (reference stage-1 checkpoints have none)."""
    assert set(_model(layers=0).state_dict()) == {"input_proj.weight", "input_proj.bias"}
    assert "affinity_proj.weight" in _model(layers=1).state_dict()


def test_load_checkpoint_names_misshapen_weights(tmp_path):
    path = save_checkpoint(tmp_path / "gcsa.pt", _model(aff_dim=L), ["positional-db"])
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["affinity_conf"] == {}  # ours always say how their affinities were computed
    ckpt["model"]["affinity_proj.weight"] = torch.zeros(24, 3)
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match=r"gcsa.pt.*wrong shapes \['affinity_proj.weight "
                                         r"\(24, 3\) instead of \(24, 13\)'\]"):
        load_checkpoint(path)


def test_input_dropout_drops_p_of_every_entry_and_keeps_the_mean():
    torch.manual_seed(0)
    dropout = InputDropout(0.3).train()
    x = torch.rand(16, 65, 4096) + 0.5
    y = dropout(x)
    dropped = (y == 0).view(16, 65, 512, 8).double()
    # each of the eight 8-bit lanes of a 64-bit draw drops p, rounded to 1/256 (a draw short
    # of 64 bits would never drop in its top lane)
    p = round(0.3 * 256) / 256
    torch.testing.assert_close(dropped.mean((0, 1, 2)), torch.full((8,), p, dtype=torch.float64),
                               atol=3e-3, rtol=0)
    kept = y != 0
    torch.testing.assert_close(y[kept], x[kept] / (1 - p))
    assert abs(float(y.mean() / x.mean()) - 1) < 2e-3
    assert torch.equal(dropout.eval()(x), x)
    assert not torch.equal(InputDropout(0.3).train()(x), y)  # a new mask per call


def test_input_dropout_before_an_identity_w_leaves_the_kept_entries_as_they_are():
    x = torch.rand(2, 9, 64) + 0.5
    torch.manual_seed(0)
    y = InputDropout(0.5, rescale=False).train()(x)
    torch.manual_seed(0)
    scaled = InputDropout(0.5).train()(x)
    assert torch.equal(y != 0, scaled != 0)  # the same mask, unscaled
    assert torch.equal(y[y != 0], x[y != 0])
    torch.testing.assert_close(F.normalize(y, dim=-1), F.normalize(scaled, dim=-1))
    assert not GCSA(64, 64, 24, 4, 4, 1, 4, 0, input_dropout_p=0.5).input_dropout.rescale
    assert GCSA(64, 32, 24, 4, 4, 1, 4, 0, input_dropout_p=0.5).input_dropout.rescale


def test_ensemble_shares_the_input_and_averages_its_members_scores(tmp_path):
    torch.manual_seed(0)
    single = GCSA(D, D, 24, K, L, 1, 4, 0).eval()
    torch.manual_seed(0)
    ensemble = GCSA(D, D, 24, K, L, 1, 4, 0, num_members=3).eval()
    # member 0 is the single model (same names and initialisation), the others differ
    members = {k: v for k, v in ensemble.state_dict().items() if k.startswith("members.")}
    assert {k: v for k, v in ensemble.state_dict().items() if k not in members}.keys() == \
        single.state_dict().keys()
    for key, value in single.state_dict().items():
        assert torch.equal(ensemble.state_dict()[key], value)
    assert not torch.equal(members["members.0.layers.0.mlp.0.weight"],
                           single.state_dict()["layers.0.mlp.0.weight"])
    desc = _desc()
    outs = ensemble.member_outputs(desc)
    each = torch.stack([(o[:, 1:] @ o[:, :1].transpose(1, 2)).squeeze(-1) for o in outs])
    torch.testing.assert_close(ensemble.scores(desc), each.mean(0))
    torch.testing.assert_close(each[0], single.scores(desc))
    assert not torch.allclose(each[1], each[0])
    path = save_checkpoint(tmp_path / "ens.pt", ensemble, [])
    loaded, ckpt = load_checkpoint(path)
    assert ckpt["num_members"] == 3 and len(loaded.members) == 2
    torch.testing.assert_close(loaded.scores(desc), ensemble.scores(desc))
    assert "num_members" not in torch.load(save_checkpoint(tmp_path / "one.pt", single, []))


@pytest.mark.parametrize("proj_dim", [D, 10])
def test_projecting_an_owned_batch_in_place_gives_the_same_values_and_spares_a_lent_one(proj_dim):
    torch.manual_seed(0)
    model = GCSA(D, proj_dim, 24, K, L, 1, 4, 0, input_dropout_p=0.3).train()
    desc = _desc() * 3  # not unit length: the normalisation must act
    for train in (True, False):
        model.train(train)
        torch.manual_seed(1)
        lent = desc.clone()
        expected = model.project(lent)
        assert torch.equal(lent, desc)  # a lent batch is left as it was
        torch.manual_seed(1)
        owned = desc.clone()
        got = model.project(owned, owned=True)
        assert torch.equal(got, expected)  # the same mask, bit for bit
        if proj_dim == D:  # W the identity: dropout and normalisation overwrote the batch
            assert got.data_ptr() == owned.data_ptr()
    stage1 = GCSA(D, proj_dim, 24, K, L, 0, 4, 0, input_dropout_p=0.3).train()
    out = stage1.project(desc.clone(), owned=True)
    assert out.requires_grad == (proj_dim != D)  # W trained: normalised out of place, for autograd
    if out.requires_grad:
        out.sum().backward()  # no in-place error
