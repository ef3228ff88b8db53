"""The results tables against the exact text they printed before `gcsa_hloc.report` held them
(pipelines/report.py, evaluate.format_table, seed_spread, hloc_example), JSON and plots."""
import numpy as np

from gcsa_hloc.evaluate import METRIC_NAMES, POSE_THRESHOLDS
from gcsa_hloc.report import (format_header, format_row, localization_table, plot_recall_curves,
                              plot_retrieval, read_json, retrieval_table, with_interval,
                              write_json)
from pipelines.hloc_example import COLUMNS
from pipelines.seed_spread import CELLS, format_spread

LOCALIZATION = {"pose_counting": "lamar", "rerankers": {
    "gcsa": {"localization": {
        "phone": {"num_queries": 12, "top1": {"1deg_10cm": 50.0, "5deg_1m": 66.66666},
                  "top10": {"1deg_10cm": 8.333, "5deg_1m": 100.0}},
        "hololens": {"num_queries": 3, "top1": {"1deg_10cm": 0.0, "5deg_1m": 33.3}}},
        "retrieval": {"phone": {"map@10": 12.3, "recall@10": 45.6},
                      "all": {"map@10": 1.0, "recall@10": 2.0}}},
    "oracle": {"localization": {
        "phone": {"num_queries": 12, "top10": {"1deg_10cm": 50.0, "5deg_1m": 66.0}}},
        "retrieval": None}}}
RETRIEVAL = {
    "Method name long": {**{m: 0.1234 * (i + 1) for i, m in enumerate(METRIC_NAMES)},
                         "ms_per_query": 1.5},
    "none": {m: float("nan") if i == 2 else 0.5 for i, m in enumerate(METRIC_NAMES)},
    "x": {**{m: 1.0 for m in METRIC_NAMES}, "ms_per_query": 12345.678},
}


def test_localization_table_as_printed():
    assert localization_table(LOCALIZATION, POSE_THRESHOLDS) == (
        "re-ranker    device       #q  top1 1°/10cm  top1 5°/1m  top10 1°/10cm  top10 5°/1m"
        "   mAP@10    R@10\n" + "-" * 99 + "\n"
        "gcsa         phone        12          50.0        66.7            8.3        100.0"
        "     12.3    45.6\n"
        "gcsa         hololens      3           0.0        33.3              -            -"
        "        -       -\n"
        "gcsa         all           -             -           -              -            -"
        "      1.0     2.0\n"
        "oracle       phone        12             -           -           50.0         66.0"
        "        -       -\n"
        "#q, recall: LaMAR's counting (every queries.txt key, a rig expanded to every camera of "
        "rigs.txt).\n"
        "mAP@10, R@10: the query_val images with a relevant map image; all = pooled.")
    per_image = {**LOCALIZATION, "pose_counting": "per query image"}
    assert localization_table(per_image, POSE_THRESHOLDS).endswith(
        "\n#q, recall: per query image present (--recall_per_image).\n"
        "mAP@10, R@10: the query_val images with a relevant map image; all = pooled.")
    unknown = {**LOCALIZATION, "pose_counting": None}
    assert localization_table(unknown, POSE_THRESHOLDS).splitlines()[-1].startswith("oracle")


LOCALIZATION_CI = {"pose_counting": "lamar", "rerankers": {
    "none": {"localization": {
        "hololens": {"num_queries": 24, "top1": {"1deg_10cm": 8.3, "5deg_1m": 12.5},
                     "top1_ci95": {"1deg_10cm": [0.0, 16.7], "5deg_1m": [0.0, 25.0]}}},
        "retrieval": {"hololens": {"map@10": 23.7, "recall@10": 50.0, "map@10_ci95": [15.0, 32.4],
                                   "recall@10_ci95": [30.0, 70.0]}}},
    "gcsa": {"localization": {
        "hololens": {"num_queries": 24, "top1": {"1deg_10cm": 41.7, "5deg_1m": 70.8},
                     "top1_ci95": {"1deg_10cm": [25.0, 58.3], "5deg_1m": [54.2, 87.5]}}},
        "retrieval": {"hololens": {"map@10": 61.5, "recall@10": 100.0,
                                   "map@10_ci95": [50.0, 73.0], "recall@10_ci95": [100.0, 100.0]}},
        "minus_none": {"hololens": {
            "top1": {"1deg_10cm": {"value": 33.3, "ci95": [16.7, 50.0]},
                     "5deg_1m": {"value": 58.3, "ci95": [41.7, 75.0]}},
            "map@10": {"value": 37.8, "ci95": [25.0, 50.0]},
            "recall@10": {"value": 50.0, "ci95": [30.0, 70.0]}}}}}}


def test_localization_table_with_intervals_and_paired_differences():
    text = localization_table(LOCALIZATION_CI, POSE_THRESHOLDS)
    assert text == (
        "re-ranker    device       #q  top1 1°/10cm  top1 5°/1m  top10 1°/10cm  top10 5°/1m"
        "      mAP@10        R@10\n" + "-" * 106 + "\n"
        "none         hololens     24      8.3 ±8.3  12.5 ±12.5              -            -"
        "   23.7 ±8.7  50.0 ±20.0\n"
        "gcsa         hololens     24    41.7 ±16.6  70.8 ±16.6              -            -"
        "  61.5 ±11.5  100.0 ±0.0\n"
        "#q, recall: LaMAR's counting (every queries.txt key, a rig expanded to every camera of "
        "rigs.txt).\n"
        "mAP@10, R@10: the query_val images with a relevant map image; all = pooled.\n"
        "±: half the 95 % bootstrap interval (query frames resampled, the cameras of a rig frame "
        "together).\n\n"
        "difference   device       #q  top1 1°/10cm   top1 5°/1m  top10 1°/10cm  top10 5°/1m"
        "       mAP@10         R@10\n" + "-" * 109 + "\n"
        "gcsa - none  hololens     24   +33.3 ±16.6  +58.3 ±16.6              -            -"
        "  +37.8 ±12.5  +50.0 ±20.0\n"
        "Paired differences (same query frames resampled for both), 95 % interval as ±.")


def test_retrieval_table_as_printed():
    assert retrieval_table(RETRIEVAL, METRIC_NAMES) == (
        "Method           |     mAP@1     mAP@5    mAP@10    mAP@20  Recall@5 Recall@10 "
        "Recall@20 | ms/query\n" + "-" * 99 + "\n"
        "Method name long |      12.3      24.7      37.0      49.4      61.7      74.0      "
        "86.4 |     1.50\n"
        "none             |      50.0      50.0       nan      50.0      50.0      50.0      "
        "50.0 |      nan\n"
        "x                |     100.0     100.0     100.0     100.0     100.0     100.0     "
        "100.0 | 12345.68")


def test_spread_and_hloc_example_tables_as_printed():
    assert list(CELLS.items()) == [("top1 5°/1m", ("top1", "5deg_1m")),
                                   ("top10 5°/1m", ("top10", "5deg_1m")),
                                   ("top1 1°/10cm", ("top1", "1deg_10cm")),
                                   ("top10 1°/10cm", ("top10", "1deg_10cm"))]
    cell = {"mean": 1.234, "min": 0.5, "max": 99.25, "ci95": [0.2, 2.268]}
    spread = {"gcsa": {"phone": {c: cell for c in [*CELLS, "mAP@10", "R@10"]},
                       "hololens": {"top1 5°/1m": {"mean": 3, "min": 2, "max": 4,
                                                   "ci95": [1.0, 5.0]}}},
              "gcsa - none": {"phone": {"mAP@10": {"mean": 12.0, "min": -1.0, "max": 20.0,
                                                   "ci95": [4.0, 20.0]}}}}
    assert format_spread(spread) == (
        "re-ranker    device                top1 5°/1m           top10 5°/1m          "
        "top1 1°/10cm         top10 1°/10cm                   mAP@10                  R@10\n"
        + "-" * 158 + "\n"
        "gcsa         phone       1.2 ±1.0 [0.5, 99.2]  1.2 ±1.0 [0.5, 99.2]  "
        "1.2 ±1.0 [0.5, 99.2]  1.2 ±1.0 [0.5, 99.2]     1.2 ±1.0 [0.5, 99.2]  "
        "1.2 ±1.0 [0.5, 99.2]\n"
        "gcsa         hololens     3.0 ±2.0 [2.0, 4.0]                     -                     "
        "-                     -                        -                     -\n"
        "gcsa - none  phone                          -                     -                     "
        "-                     -  +12.0 ±8.0 [-1.0, 20.0]                     -")
    assert format_header(COLUMNS) == (
        "re-ranker     session                 #q    (1°, 0.1m)      (5°, 1m)")
    assert format_row(COLUMNS, ["none top10", "query_val_phone", "15", "12.3", "100.0"]) == (
        "none top10    query_val_phone         15          12.3         100.0")


def test_json_round_trip_and_plots(tmp_path):
    write_json(tmp_path / "r.json", LOCALIZATION)
    assert read_json(tmp_path / "r.json") == LOCALIZATION
    (tmp_path / "bad.json").write_text('{"truncated": ')
    assert read_json(tmp_path / "bad.json") is None
    plot_retrieval(tmp_path / "bars.png", RETRIEVAL, METRIC_NAMES, "toy")
    rng = np.random.default_rng(0)
    errors = {n: {d: {t: (rng.random(20) * 10, rng.random(20) * 3) for t in ("top1", "top10")}
                  for d in ("phone", "hololens")} for n in ("none", "gcsa")}
    errors["gcsa"]["phone"]["top1"] = (np.zeros(0), np.zeros(0))  # no query of that device
    plot_recall_curves(tmp_path / "curves.png", errors)
    for name in ("bars.png", "curves.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_a_value_that_rounds_to_zero_has_no_sign_of_its_rounding_error():
    assert with_interval(-1e-15, [-7.7, 7.7], True) == "+0.0 ±7.7"
    assert with_interval(-0.04) == "0.0" and with_interval(-0.06) == "-0.1"
    assert with_interval(-0.06, None, True) == "-0.1" and with_interval(0.0, None, True) == "+0.0"
