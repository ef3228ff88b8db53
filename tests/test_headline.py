"""The headline claim end to end: on small synthetic scenes of several seeds, GCSA with side
information localizes more queries at top 1 than plain retrieval, and loses that margin when
the query radio is shuffled between the queries (the negative control).

The scenes are the tiny preset with three floors (every interior design on more than one floor,
so retrieval confuses floors) and radio on every query subsession; GCSA trains with the `small`
conf. Each scene seed is one draw of the whole pipeline (scene, features, labels, training,
RANSAC); the claim is about the mean over seeds. The margin comes from the measured gains
(docs/results/headline.md): below the smallest seed mean measured with the scenes' radio, above
the largest measured with it shuffled.
"""
import numpy as np
import pytest

SEEDS = (0, 1, 2)
SCENE = {"floors": 3, "radioless_query_subsessions": 0}  # overrides of the tiny preset
MAIN_ARGS = ["--reranker", "none", "gcsa", "--train_conf", "small", "--num_label_candidates",
             "16", "--num_pairs_map", "5", "--num_loc", "1", "--no_pictures"]  # top 1 only
MARGIN = 10.0  # points of pooled top-1 (5°, 1 m) recall GCSA must gain over none, seed mean


def pooled_top1(results: dict, name: str) -> float:
    """Top-1 (5°, 1 m) recall in percent over every query of every device (weighted by #q)."""
    loc = results["rerankers"][name]["localization"]
    total = sum(d["num_queries"] for d in loc.values())
    return sum(d["num_queries"] * d["top1"]["5deg_1m"] for d in loc.values()) / total


@pytest.fixture(scope="module")
def gains(tmp_path_factory) -> dict[str, np.ndarray]:
    """gcsa - none pooled top-1 per scene seed, with the scene's radio and with it shuffled."""
    from gcsa_hloc import synthetic
    from pipelines import lamar_localize

    out = tmp_path_factory.mktemp("headline")
    found: dict[str, list[float]] = {"radio": [], "shuffled": []}
    for seed in SEEDS:
        scene = synthetic.generate(out / f"scene-{seed}", preset="tiny", seed=seed, **SCENE)
        for control, extra in (("radio", []), ("shuffled", ["--shuffle_query_radio"])):
            results = lamar_localize.main(
                ["--scene_dir", str(scene), "--seed", str(seed), "--outputs", str(out),
                 "--json", str(out / f"{control}-{seed}.json"), *MAIN_ARGS, *extra])
            found[control].append(pooled_top1(results, "gcsa") - pooled_top1(results, "none"))
    return {k: np.array(v) for k, v in found.items()}


def test_gcsa_beats_retrieval_over_scene_seeds(gains):
    print("gcsa - none, pooled top-1 (5°, 1 m), per seed:", gains)
    assert gains["radio"].mean() >= MARGIN, gains


def test_shuffled_query_radio_misses_the_margin(gains):
    assert gains["shuffled"].mean() < MARGIN, gains
