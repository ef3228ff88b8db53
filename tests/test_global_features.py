"""VLAD global descriptors: k-means, aggregation, hloc global-feats files, vocabulary reuse."""
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from gcsa_hloc import global_features
from gcsa_hloc.errors import FormatError
from gcsa_hloc.io import list_h5_names, read_global_descriptors

CONF = {**global_features.confs["vlad"], "num_clusters": 4, "iterations": 20}


def clustered(rng, n, centres, noise=0.05):
    d = centres[rng.integers(len(centres), size=n)] + noise * rng.normal(size=(n, centres.shape[1]))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.fixture
def feats(tmp_path):
    """Local features of 6 map and 3 query images of 3 'places' (image k shows place k % 3):
    descriptors are 4 visual words shifted by a place-specific offset, plus noise."""
    rng = np.random.default_rng(0)
    words = np.eye(16)[:4]
    offsets = 0.3 * np.eye(16)[4 + 3 * np.arange(3)]
    path = tmp_path / "feats.h5"
    with h5py.File(path, "w") as fd:
        for i, name in enumerate([f"map/{i}.jpg" for i in range(6)] +
                                 [f"query/{i}.jpg" for i in range(3)]):
            d = clustered(rng, 60, words + offsets[i % 3])
            g = fd.create_group(name)
            g.create_dataset("keypoints", data=rng.uniform(0, 100, (60, 2)).astype(np.float32))
            g.create_dataset("descriptors", data=d.T.astype(np.float16))
            g.create_dataset("image_size", data=np.array([320, 240]))
    return path


def test_kmeans_is_deterministic_and_finds_clusters():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 8)) * 5
    x = torch.from_numpy(np.concatenate([c + 0.1 * rng.normal(size=(50, 8)) for c in centres]))
    a = global_features.kmeans(x, 5, 20, seed=3)
    b = global_features.kmeans(x, 5, 20, seed=3)
    assert torch.equal(a, b)
    dist = torch.cdist(a, torch.from_numpy(centres)).min(1).values
    assert dist.max() < 0.2


def test_vlad_vectors():
    rng = np.random.default_rng(0)
    centres = torch.from_numpy(np.eye(8)[:4]).float()
    d = torch.from_numpy(clustered(rng, 30, np.eye(8)[:4])).float()
    v = global_features.vlad([d, d[torch.randperm(30)], d[:5]], centres)
    assert v.shape == (3, 4 * 8)
    torch.testing.assert_close(v.norm(dim=1), torch.ones(3))
    torch.testing.assert_close(v[0], v[1])  # order of local descriptors is irrelevant
    # intra-normalisation: every used word has the same weight (before power normalisation)
    blocks = global_features.vlad([d], centres, power=1.0)[0].view(4, 8).norm(dim=1)
    used = torch.bincount(global_features.assign_clusters(d, centres)[0], minlength=4) > 0
    torch.testing.assert_close(blocks[used], blocks[used][:1].expand(int(used.sum())))


def test_main_writes_hloc_file_and_reuses_vocabulary(feats, tmp_path, monkeypatch):
    out = tmp_path / "global-feats-vlad.h5"
    map_names = [f"map/{i}.jpg" for i in range(6)]
    global_features.main(CONF, feats, global_path=out, image_list=map_names)
    vocab = global_features.vocabulary_path(out)
    assert vocab == tmp_path / "global-feats-vlad-vocab.npz" and vocab.exists()
    with np.load(vocab) as data:
        assert sorted(data["fit_names"].tolist()) == map_names  # fitted on the map only
        assert data["centres"].shape == (4, 16)
    with h5py.File(out, "r") as fd:
        assert fd["map/0.jpg"]["global_descriptor"].shape == (64,)
        assert fd["map/0.jpg"]["image_size"].dtype == np.int64
    # queries later: the vocabulary is reused, not refitted; map descriptors are skipped
    monkeypatch.setattr(global_features, "kmeans", lambda *a: pytest.fail("refitted"))
    vocab_bytes = vocab.read_bytes()
    global_features.main(CONF, feats, global_path=out)
    assert vocab.read_bytes() == vocab_bytes
    names, desc = read_global_descriptors(out)
    assert names == sorted(list_h5_names(feats)) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    sim = desc @ desc.T
    # images of the same place are nearest neighbours
    label = {n: int(Path(n).stem) % 3 for n in names}
    for i, n in enumerate(names):
        sim[i, i] = -np.inf
        assert label[names[int(np.argmax(sim[i]))]] == label[n]


def test_vocabulary_dimension_mismatch(feats, tmp_path):
    vocab = tmp_path / "vocab.npz"
    np.savez(vocab, centres=np.eye(4, 8, dtype=np.float32))
    with pytest.raises(FormatError, match="dimension"):
        global_features.main(CONF, feats, global_path=tmp_path / "g.h5", vocabulary=vocab)
    assert not (tmp_path / "g.h5").exists()


def test_no_map_images_to_fit(feats, tmp_path):
    with pytest.raises(ValueError, match="fit"):
        global_features.main(CONF, feats, global_path=tmp_path / "g.h5", fit_prefix="db/")
    with pytest.raises(KeyError, match="nope.jpg"):
        global_features.main(CONF, feats, global_path=tmp_path / "g.h5",
                             image_list=["nope.jpg"])
    with pytest.raises(ValueError, match="hloc"):
        global_features.main("netvlad", feats, global_path=tmp_path / "g.h5")
