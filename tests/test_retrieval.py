"""Chunked top-k retrieval against brute force, tie rules, masks and hloc's parse_names."""
from pathlib import Path

import numpy as np
import pytest
import torch

from gcsa_hloc.retrieval import (
    combine_masks, drop_pairs, name_mask, parse_names, self_match_index, subsession_mask,
    topk_similar,
)


def brute_force(q: np.ndarray, db: np.ndarray, k: int, invalid: np.ndarray | None = None, min_score=0.0):
    """Independent reference: full score matrix, stable sort by (score desc, index asc)."""
    s = q.astype(np.float64) @ db.astype(np.float64).T
    out = []
    for i in range(len(q)):
        ok = np.ones(len(db), bool) if min_score is None else s[i] >= min_score
        if invalid is not None:
            ok &= ~invalid[i]
        cols = np.flatnonzero(ok)
        out.append(cols[np.argsort(-s[i, cols], kind="stable")][:k].tolist())
    return out


def as_lists(indices: torch.Tensor) -> list[list[int]]:
    return [[j for j in row if j >= 0] for row in indices.tolist()]


@pytest.mark.parametrize("chunks", [(1024, 16384), (7, 13), (1, 1)])
def test_topk_equals_brute_force(chunks):
    rng = np.random.default_rng(0)
    q, db = rng.normal(size=(37, 16)).astype(np.float32), rng.normal(size=(101, 16)).astype(np.float32)
    db[:, 0] += 2.5
    q[:3, 0] = -12  # these queries have few non-negative scores
    scores, idx = topk_similar(torch.from_numpy(q), torch.from_numpy(db), 10, None, *chunks)
    assert idx.shape == (37, 10)
    assert as_lists(idx) == brute_force(q, db, 10)
    valid = idx >= 0
    assert torch.allclose(scores[valid], torch.from_numpy(q @ db.T).gather(1, idx.clamp(min=0))[valid], atol=1e-5)
    assert (scores[~valid] == -torch.inf).all()
    # negative scores are dropped: some rows have fewer than 10 valid pairs
    assert (~valid).any()


def test_masks_tensor_and_callable_agree():
    rng = np.random.default_rng(1)
    q, db = rng.normal(size=(20, 8)).astype(np.float32), rng.normal(size=(50, 8)).astype(np.float32)
    invalid = rng.random((20, 50)) < 0.3
    ref = brute_force(q, db, 5, invalid, min_score=None)
    _, a = topk_similar(torch.from_numpy(q), torch.from_numpy(db), 5, torch.from_numpy(invalid), 6, 7, None)
    mask = torch.from_numpy(invalid)
    _, b = topk_similar(torch.from_numpy(q), torch.from_numpy(db), 5, lambda qi, mi: mask[qi][:, mi], 6, 7, None)
    assert as_lists(a) == ref == as_lists(b)


def test_exclude_equals_a_self_match_mask():
    rng = np.random.default_rng(2)
    db = rng.normal(size=(40, 6)).astype(np.float32)
    q = db[[3, 7, 7, 20]] + 0.01  # their best match is themselves
    names_db = [f"im{i}" for i in range(40)]
    names_q = ["im3", "im7", "other", "im20"]
    ex = self_match_index(names_q, names_db)
    assert ex.tolist() == [3, 7, -1, 20]
    for chunks in [(1024, 16384), (3, 5)]:
        _, a = topk_similar(torch.from_numpy(q), torch.from_numpy(db), 6, None, *chunks, exclude=ex)
        _, b = topk_similar(torch.from_numpy(q), torch.from_numpy(db), 6, name_mask(names_q, names_db), *chunks)
        assert torch.equal(a, b)
    assert a[0, 0] != 3 and a[2, 0] == 7


def test_ties_lowest_index_whatever_the_chunking():
    db = torch.tensor([[1.0, 0.0]] * 9 + [[0.0, 1.0]])
    q = torch.tensor([[1.0, 0.0]])
    for chunks in [(1, 2), (1, 3), (4, 100)]:
        scores, idx = topk_similar(q, db, 4, None, *chunks)
        assert idx.tolist() == [[0, 1, 2, 3]]
        _, idx = topk_similar(q, db, 4, None, *chunks, exclude=torch.tensor([1]))
        assert idx.tolist() == [[0, 2, 3, 4]]
    # k larger than the database: capped at M, the zero score (not negative) kept last
    scores, idx = topk_similar(q, db, 50, None, 3, 4)
    assert idx.shape == (1, 10) and idx[0, -1] == 9 and scores[0, -1] == 0


def test_name_and_subsession_masks():
    qn = ["map/raw_data/ios_a/images/1.jpg", "map/raw_data/ios_b/images/2.jpg"]
    dbn = ["map/raw_data/ios_a/images/1.jpg", "map/raw_data/ios_a/images/3.jpg", "map/raw_data/ios_b/images/4.jpg"]
    rows, cols = torch.arange(2), torch.arange(3)
    assert name_mask(qn, dbn)(rows, cols).tolist() == [[True, False, False], [False, False, False]]
    assert subsession_mask(qn, dbn)(rows, cols).tolist() == [[True, True, False], [False, False, True]]
    both = combine_masks(name_mask(qn, dbn), None, subsession_mask(qn, dbn))
    assert both(rows[1:], cols).tolist() == [[False, False, True]]
    assert combine_masks(None) is None


def test_parse_names_semantics(tmp_path: Path):
    names = ["db/a.jpg", "db/b.jpg", "query/c.jpg", "query/night/d.jpg"]
    assert parse_names("query/", ["db/a.jpg"], names) == ["query/c.jpg", "query/night/d.jpg"]  # prefix wins
    assert parse_names(["db/a", "query/n"], None, names) == ["db/a.jpg", "query/night/d.jpg"]
    with pytest.raises(ValueError, match="prefix"):
        parse_names("nothing/", None, names)
    (tmp_path / "list_1.txt").write_text("# comment\nquery/c.jpg SIMPLE_RADIAL 10 10 1 5 5 0\n\ndb/b.jpg\n")
    (tmp_path / "list_2.txt").write_text("db/a.jpg\n")
    assert parse_names(None, tmp_path / "list_1.txt", names) == ["query/c.jpg", "db/b.jpg"]
    assert parse_names(None, tmp_path / "list_*.txt", names) == ["query/c.jpg", "db/b.jpg", "db/a.jpg"]
    assert parse_names(None, iter(["db/a.jpg"]), names) == ["db/a.jpg"]
    assert parse_names(None, None, names) == names
    with pytest.raises(FileNotFoundError):
        parse_names(None, tmp_path / "missing.txt", names)


def test_drop_pairs_keeps_the_order_of_the_others():
    scores = torch.tensor([[0.9, 0.8, 0.7, -torch.inf], [0.5, 0.4, 0.3, 0.2]])
    idx = torch.tensor([[4, 2, 7, -1], [1, 4, 3, 0]])
    drop = {(0, 2), (1, 4), (1, 1)}
    s, i = drop_pairs(scores, idx, lambda qi, mi: torch.tensor(
        [[(int(q), int(m)) in drop for m in mi] for q in qi]), chunk_size=1)
    assert i.tolist() == [[4, 7, -1, -1], [3, 0, -1, -1]]
    assert s[0, :2].tolist() == pytest.approx([0.9, 0.7]) and (s[:, 2:] == -torch.inf).all()


def test_bounded_memory_shapes():
    """A 20k-image database with tiny chunks: only (chunk x db_chunk) blocks are built."""
    g = torch.Generator().manual_seed(0)
    q, db = torch.randn(3, 4, generator=g), torch.randn(20000, 4, generator=g)
    seen = []

    def spy(qi, mi):
        seen.append((len(qi), len(mi)))
        return torch.zeros(len(qi), len(mi), dtype=torch.bool)

    _, idx = topk_similar(q, db, 5, spy, 2, 4096)
    assert max(a * b for a, b in seen) == 2 * 4096
    assert as_lists(idx) == brute_force(q.numpy(), db.numpy(), 5)
