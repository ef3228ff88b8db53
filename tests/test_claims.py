"""Tests that guard the paper's claim on descriptor-level fixtures (no images): where two floors
look the same and only radio tells them apart, a trained GCSA beats the initial ranking.

The fixture is a building of two identical floors: every place of floor 0 has a twin on floor
1 with the same visual descriptor (one random vector per place, small noise per view), so `none`
cannot tell a query's floor from its twin's. Each floor has its own WiFi access points, seen
through the ceiling 25 dB weaker (mostly not at all): the radio descriptors (metres, 500 =
unseen, `side_info.radio_distance` of a path-loss RSSI) separate the floors. Every file is
written in the pipeline's formats (hloc global features, side information, ground-truth
labels), training runs through `train.main` and re-ranking through `pairs_from_gcsa.main`.
"""
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gcsa_hloc import pairs_from_gcsa, train, train_conf
from gcsa_hloc.evaluate import ranked_relevance, retrieval_metrics
from gcsa_hloc.ground_truth import candidates_by_name
from gcsa_hloc.io import pairs_to_retrieval, read_pairs, write_global_descriptors
from gcsa_hloc.side_info import DELTA_MAX, pose_entry, radio_distance, write_side_info

from helpers import look_at

D = 64  # global descriptor size
PLACES, MAP_VIEWS, VAL_VIEWS, TEST_VIEWS = 10, (3, 6), 1, 2  # places per floor, views per place
FLOOR_HEIGHT, SPACING = 4.0, 8.0  # metres
ACCESS_POINTS, FREQ_MHZ, FLOOR_LOSS_DB, SENSITIVITY_DBM = 3, 2437.0, 25.0, -80.0
K = 15  # candidates GCSA re-ranks (tiny conf)
MARGIN = 0.25  # mAP@10 GCSA must gain over `none`
# the tiny conf with W the identity (no stage 1), smaller batches and a higher lr: seconds
CONF = {**train_conf.CONFS["tiny"], "proj_dim": None, "batch_size": 8, "epochs": 3, "lr": 3e-3}


def view_names(session: str, views: np.ndarray) -> list[tuple[str, int, int]]:
    """(name, floor, place) of `views[floor, place]` views of every place of both floors."""
    return [(f"{session}/floor{f}/place{p:02d}/view{v}.jpg", f, p)
            for f in range(2) for p in range(PLACES) for v in range(views[f, p])]


def simulated_radio(centres: np.ndarray, floors: np.ndarray, aps: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
    """Radio descriptors (N, 2 * ACCESS_POINTS) of views at `centres`: free-space RSSI,
    FLOOR_LOSS_DB through the ceiling, 2 dB noise, DELTA_MAX (unseen) below the sensitivity."""
    ap_floor = np.repeat([0, 1], ACCESS_POINTS)
    dist = np.linalg.norm(centres[:, None] - aps[None], axis=-1)
    loss = 20 * np.log10(dist) + 20 * np.log10(FREQ_MHZ) - 27.55
    rssi = -loss - FLOOR_LOSS_DB * (floors[:, None] != ap_floor) + rng.normal(0, 2, dist.shape)
    return np.where(rssi >= SENSITIVITY_DBM, radio_distance(rssi, FREQ_MHZ), DELTA_MAX)


def write_labels(path: Path, queries: list[tuple], db: list[tuple], feats: Path) -> None:
    """Ground-truth .npz (labels.load_labels layout) of `queries` against all of `db`, in
    initial (descriptor) order: relevant iff same floor and same place."""
    qnames, dnames = [q[0] for q in queries], [d[0] for d in db]
    in_db = qnames[0] in dnames  # map queries: every other map image
    topk, sim = candidates_by_name(qnames, dnames, feats, len(dnames) - in_db)
    key = np.array([(f, p) for _, f, p in db])
    qkey = np.array([(f, p) for _, f, p in queries])
    labels = (key[topk] == qkey[:, None]).all(-1)
    np.savez(path, topk=topk, labels=labels, num_pos=labels.sum(1), query_names=qnames,
             db_names=dnames, similarity=sim)


def make_building(root: Path, seed: int) -> SimpleNamespace:
    """Write global-feats.h5, side_info.h5 and train/val/test labels of the two-floor building."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    # map coverage varies by place and floor: a place's number of views tells nothing
    map_views = rng.integers(MAP_VIEWS[0], MAP_VIEWS[1] + 1, (2, PLACES))
    sets = {s: view_names(s, np.broadcast_to(n, (2, PLACES))) for s, n in
            (("map", map_views), ("query_val", VAL_VIEWS), ("query_test", TEST_VIEWS))}
    views = [v for s in sets.values() for v in s]
    names = [n for n, _, _ in views]
    floor, place = np.array([f for _, f, _ in views]), np.array([p for _, _, p in views])
    # look-alike floors: one descriptor per place, shared by both floors; a common part keeps
    # every similarity positive, as with real global descriptors
    look = rng.normal(size=(PLACES, D))
    desc = 0.6 * rng.normal(size=D) + look[place] + 0.35 * rng.normal(size=(len(views), D))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    feats = root / "global-feats.h5"
    write_global_descriptors(feats, names, desc)

    grid = SPACING * np.stack([place % 5, place // 5], 1)
    centres = np.concatenate([grid + rng.normal(0, 1, grid.shape),
                              FLOOR_HEIGHT * floor[:, None] + 1.5], 1)
    yaw = rng.uniform(0, 2 * np.pi, PLACES)[place] + rng.normal(0, 0.15, len(views))
    extent = SPACING * np.array([4, 1])
    aps = np.concatenate([rng.uniform(0, 1, (2 * ACCESS_POINTS, 2)) * extent,
                          FLOOR_HEIGHT * np.repeat([[0], [1]], ACCESS_POINTS, 0) + 2.5], 1)
    radio = simulated_radio(centres, floor, aps, rng).astype(np.float32)
    entries = {}
    for i, (name, c, a) in enumerate(zip(names, centres, yaw)):
        pose = look_at(c, c + [np.cos(a), np.sin(a), 0]) if name.startswith("map/") else None
        entries[name] = {**pose_entry(pose), "radio": radio[i], "session": name.split("/")[0]}
    side = root / "side_info.h5"
    vocabulary = [f"wifi:02:00:00:00:0{f}:{a:02x}" for f in range(2) for a in range(ACCESS_POINTS)]
    write_side_info(side, entries, vocabulary, 10.0)
    for split, queries in (("train", sets["map"]), ("val", sets["query_val"]),
                           ("test", sets["query_test"])):
        write_labels(root / f"{split}.npz", queries, sets["map"], feats)
    return SimpleNamespace(root=root, feats=feats, side=side, map=[n for n, _, _ in sets["map"]],
                           test=[n for n, _, _ in sets["query_test"]])


def ranked(building: SimpleNamespace, reranker: str, checkpoint: Path | None = None
           ) -> dict[str, list[str]]:
    """The top K of every test query after `reranker`, from the pairs file it writes."""
    out = building.root / f"pairs-{reranker}-{checkpoint.parent.name if checkpoint else ''}.txt"
    pairs_from_gcsa.main(building.feats, out, K, query_list=building.test, db_list=building.map,
                         reranker=reranker, num_candidates=K, checkpoint=checkpoint,
                         side_info=building.side)
    return pairs_to_retrieval(read_pairs(out))


def map10(building: SimpleNamespace, retrieval: dict[str, list[str]]) -> float:
    """mAP@10 of ranked lists against the test labels."""
    labels = np.load(building.root / "test.npz")
    return retrieval_metrics(*ranked_relevance(retrieval, labels, 10))["mAP@10"]


def shuffled(retrieval: dict[str, list[str]], seed: int) -> dict[str, list[str]]:
    """Each query's candidates in a random order: a re-ranker that knows nothing."""
    rng = np.random.default_rng(seed)
    return {q: [db[i] for i in rng.permutation(len(db))] for q, db in retrieval.items()}


def trained(building: SimpleNamespace, affinities: list[str], seed: int) -> Path:
    """A GCSA checkpoint trained on the map with `affinities` (seeded: deterministic)."""
    root, label = building.root, "-".join(affinities) or "visual"
    return train.main({**CONF, "affinities": affinities, "seed": seed}, root / "train.npz",
                      [root / "val.npz"], [building.feats], root / f"gcsa-{label}",
                      side_info=building.side, device="cpu")


def claim_map10(root: Path, seed: int) -> dict[str, float]:
    """Test mAP@10 of none, a random permutation of its top K, GCSA with radio and GCSA
    without side information."""
    building = make_building(root, seed)
    initial = ranked(building, "none")
    return {"none": map10(building, initial), "random": map10(building, shuffled(initial, seed)),
            "gcsa": map10(building, ranked(building, "gcsa", trained(building, ["radio"], seed))),
            "visual": map10(building, ranked(building, "gcsa", trained(building, [], seed)))}


@pytest.fixture
def one_thread():
    """Train on one CPU thread: on a busy machine torch's thread pool makes the tiny model's
    steps 100 times slower (waiting on a preempted second thread); results move by rounding."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_gcsa_separates_look_alike_floors_by_radio(tmp_path, one_thread):
    """GCSA with the radio affinity, trained for a few seconds, beats `none` by MARGIN mAP@10
    on held-out queries of a building whose floors look the same. Neither a random
    permutation of the same candidates nor the same GCSA without side information reaches
    the margin: the gain is radio telling the floors apart, not a reshuffle or a leak of the
    fixture. (Measured, seeds 0-9: none 0.55-0.62, random 0.28-0.37, GCSA 0.99-1.0, visual
    only 0.53-0.66.) Radio alone: positional-db, a database-only affinity, is the same for
    a floor's views and their twins', so it cannot be what tells the floors apart."""
    got = claim_map10(tmp_path, seed=0)
    assert got["gcsa"] > got["none"] + MARGIN, got
    assert got["random"] < got["none"], got  # a reshuffle of the candidates loses order
    assert got["visual"] <= got["none"] + MARGIN, got
