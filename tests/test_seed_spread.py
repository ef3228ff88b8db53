"""The spread of the main job's numbers over seeds: mean, range and t interval of each cell,
from results.json files or by running the main job once per seed."""
import json

import numpy as np
import pytest

from gcsa_hloc.errors import UserError
from pipelines import lamar_localize, seed_spread


def entry(top1, map10):
    """One re-ranker's results on the phone queries."""
    loc = {"num_queries": 10, "top1": {"1deg_10cm": top1 / 2, "5deg_1m": top1},
           "top10": {"1deg_10cm": 1.0, "5deg_1m": 2.0}}
    return {"localization": {"phone": loc},
            "retrieval": {"phone": {"map@10": map10, "recall@10": 80.0},
                          "all": {"map@10": map10, "recall@10": 80.0}}}


def results(path, top1, map10, none=None):
    """A results.json of one run: gcsa on the phone queries (and `none` with its top1)."""
    rerankers = {"gcsa": entry(top1, map10), **({"none": entry(none, 20.0)} if none else {})}
    path.write_text(json.dumps({"scene": "s", "rerankers": rerankers}))
    return path


def test_mean_range_and_interval_over_runs(tmp_path, capsys):
    paths = [results(tmp_path / "a.json", 70.0, 50.0, none=20.0),
             results(tmp_path / "b.json", 71.7, 56.0), results(tmp_path / "c.json", 65.0, 53.0)]
    table = seed_spread.main(paths, tmp_path / "spread.json")
    assert set(table) == {"gcsa"}  # `none` is in one run only
    top1 = table["gcsa"]["phone"]["top1 5°/1m"]
    half = 4.303 * np.std([70.0, 71.7, 65.0], ddof=1) / np.sqrt(3)  # t, 2 degrees of freedom
    assert top1.pop("ci95") == pytest.approx([68.9 - half, 68.9 + half])
    top1.pop("predict95")
    assert top1 == pytest.approx({"mean": 68.9, "min": 65.0, "max": 71.7,
                                  "std": np.std([70.0, 71.7, 65.0], ddof=1)})
    assert table["gcsa"]["phone"]["mAP@10"]["ci95"] == pytest.approx([53 - 4.303 * 3 / np.sqrt(3),
                                                                      53 + 4.303 * 3 / np.sqrt(3)])
    assert set(table["gcsa"]["phone"]) == {*seed_spread.CELLS, "mAP@10", "R@10"}
    assert table["gcsa"]["all"]["R@10"]["ci95"] == [80.0, 80.0]
    assert f"68.9 ±{half:.1f} [65.0, 71.7]" in capsys.readouterr().out
    picture = (tmp_path / "spread.png").read_bytes()  # every cell's mean and intervals
    assert picture.startswith(b"\x89PNG") and len(picture) > 10_000
    on_disk = json.loads((tmp_path / "spread.json").read_text())
    assert on_disk["gcsa"]["phone"]["mAP@10"] == table["gcsa"]["phone"]["mAP@10"]
    assert set(on_disk["gcsa"]["phone"]["top1 5°/1m"]) == {"mean", "min", "max", "std", "ci95",
                                                          "predict95"}


def test_prediction_intervals_and_another_run_compared(tmp_path, capsys):
    """Each cell's 95 % prediction interval (cut to what a percentage can be), printed as a
    second table; --compare names a run's cells outside it."""
    paths = [results(tmp_path / f"{i}.json", top1, 50.0 + i, none=20.0 + i)
             for i, top1 in enumerate([60.0, 95.0, 65.0])]
    table = seed_spread.main(paths)
    assert table["gcsa"]["phone"]["top1 5°/1m"]["predict95"] == [0.0, 100.0]  # cut
    half = 4.303 * 1.0 * np.sqrt(1 + 1 / 3)  # t, sd 1, n 3
    assert table["gcsa"]["phone"]["mAP@10"]["predict95"] == pytest.approx([51 - half, 51 + half])
    assert table["gcsa - none"]["phone"]["mAP@10"]["predict95"] == pytest.approx(
        [31 - half, 31 + half])  # none's mAP@10 is 20 in every run
    out = capsys.readouterr().out
    assert "95 % prediction interval of one more run" in out
    assert f"[{51 - half:.1f}, {51 + half:.1f}]" in out
    assert f"[+{31 - half:.1f}, +{31 + half:.1f}]" in out
    mine = results(tmp_path / "mine.json", 70.0, 60.0, none=21.0)  # mAP@10 above the others
    seed_spread.cli([*map(str, paths), "--compare", str(mine)])
    out = capsys.readouterr().out.splitlines()
    first = out.index(next(line for line in out if line.startswith(str(mine))))
    cells = len(seed_spread.cell_values(json.loads(mine.read_text())))
    outside = [line.split()[:-2] for line in out[first + 1:]]
    assert out[first] == (f"{mine}: {cells - 4} of {cells} cells inside their 95 % prediction "
                          "interval, outside:")
    assert sorted(outside) == sorted([  # gcsa's phone and pooled mAP@10, and both differences
        ["gcsa", "phone", "mAP@10", "60.0", "not", "in"],
        ["gcsa", "all", "mAP@10", "60.0", "not", "in"],
        ["gcsa", "-", "none", "phone", "mAP@10", "40.0", "not", "in"],
        ["gcsa", "-", "none", "all", "mAP@10", "40.0", "not", "in"]])
    same = seed_spread.outside_prediction(table, seed_spread.cell_values(
        json.loads(paths[1].read_text())))
    assert same == (cells, [])


def test_a_run_to_compare_is_read_before_any_run(tmp_path, fake_main_job):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit) as exit_info:
        seed_spread.cli(["--seeds", "0", "1", "--compare", str(bad), "--", "--outputs",
                         str(tmp_path / "out")])
    assert "bad.json is not the results.json" in str(exit_info.value)
    assert fake_main_job == []


def test_differences_to_none_are_paired_by_run(tmp_path):
    """gcsa - none run by run: the runs' common offset cancels, so the difference's interval
    is narrower than either method's."""
    paths = [results(tmp_path / f"{i}.json", 60.0 + x, 50.0, none=30.0 + x + d)
             for i, (x, d) in enumerate([(0, 0), (10, 1), (-8, -1), (4, 0)])]
    table = seed_spread.main(paths)
    diff = table["gcsa - none"]["phone"]["top1 5°/1m"]
    assert diff["mean"] == pytest.approx(30.0) and diff["min"] == 29.0 and diff["max"] == 31.0
    gcsa = table["gcsa"]["phone"]["top1 5°/1m"]
    assert np.diff(diff["ci95"])[0] < np.diff(gcsa["ci95"])[0] / 5
    assert table["gcsa - none"]["phone"]["mAP@10"]["mean"] == pytest.approx(30.0)
    assert "+30.0 ±" in seed_spread.format_spread(table)


def test_runs_without_a_common_cell_are_refused(tmp_path):
    a = results(tmp_path / "a.json", 70.0, 50.0)
    b = tmp_path / "b.json"
    b.write_text(json.dumps({"rerankers": {}}))
    with pytest.raises(UserError, match="in common"):
        seed_spread.main([a, b])


def test_a_baseline_gives_each_cell_its_difference_with_welchs_interval(tmp_path, capsys):
    """--baseline (the runs of another conf over its own seeds): each cell's mean minus the
    baseline's with Welch's t interval, and the cells more than --margin below its mean."""
    new = [results(tmp_path / f"n{i}.json", top1, 60.0 + i, none=20.0)
           for i, top1 in enumerate([70.0, 72.0, 68.0, 71.0, 69.0])]
    old = [results(tmp_path / f"o{i}.json", top1, 55.0 + 2 * i, none=20.0)
           for i, top1 in enumerate([75.0, 71.0, 80.0, 66.0, 73.0])]
    table = seed_spread.cli([*map(str, new), "--baseline", *map(str, old),
                             "--output", str(tmp_path / "spread.json")])
    top1 = table["gcsa"]["phone"]["top1 5°/1m"]
    a, b = np.array([70.0, 72.0, 68.0, 71.0, 69.0]), np.array([75.0, 71.0, 80.0, 66.0, 73.0])
    va, vb = a.var(ddof=1) / 5, b.var(ddof=1) / 5
    dof = (va + vb) ** 2 / (va ** 2 / 4 + vb ** 2 / 4)  # 4.5: t of 4 degrees of freedom
    assert 4 < dof < 5
    half = 2.776 * np.sqrt(va + vb)
    assert top1["baseline_mean"] == pytest.approx(73.0)
    assert top1["difference"] == pytest.approx(-3.0)
    assert top1["difference_ci95"] == pytest.approx([-3.0 - half, -3.0 + half])
    assert table["none"]["phone"]["top1 5°/1m"]["difference_ci95"] == [0.0, 0.0]  # no spread
    out = capsys.readouterr().out
    assert f"-3.0 ±{half:.1f}" in out
    lines = out.splitlines()
    below = lines[next(i for i, line in enumerate(lines) if "at least the baseline" in line):]
    # of gcsa's 8 and none's 8 cells, gcsa's top1 (-3.0) and its half at (1°, 10 cm) (-1.5)
    assert below[0].startswith("14 of 16 cells") and below[0].endswith("below it:")
    assert [line.split()[:3] for line in below[1:3]] == [["gcsa", "phone", "top1"]] * 2
    assert "70.0 against 73.0" in below[1]
    chance = below[3]  # how often an equally good conf would pass, from these runs' spreads
    assert chance.startswith("An equally good conf") and "probability 0.95." in chance
    assert 0 <= float(chance.split("with probability ")[1].split(",")[0]) <= 1
    on_disk = json.loads((tmp_path / "spread.json").read_text())
    assert on_disk["gcsa"]["phone"]["mAP@10"]["difference"] == pytest.approx(62.0 - 59.0)
    seed_spread.cli([*map(str, new), "--baseline", *map(str, old), "--margin", "4"])
    assert "16 of 16 cells at least the baseline's mean - 4." in capsys.readouterr().out


@pytest.mark.parametrize("which, message", [
    ("one", "at least two results.json"), ("same", "is also one of the runs"),
    ("bad", "is not the results.json")])
def test_a_baseline_is_checked_before_any_run(tmp_path, fake_main_job, which, message):
    out = tmp_path / "out"
    mine = out / "results" / "synthetic-default-seed0" / "train-seed0" / "results.json"
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    other = results(tmp_path / "o.json", 70.0, 50.0)
    baseline = {"one": [other], "same": [other, mine], "bad": [other, bad]}[which]
    with pytest.raises(SystemExit) as exit_info:
        seed_spread.cli(["--train_seeds", "0", "1", "--baseline", *map(str, baseline), "--",
                         "--outputs", str(out)])
    assert str(exit_info.value).startswith("error: --baseline" if which != "bad" else "error: ")
    assert message in str(exit_info.value)
    assert fake_main_job == []


@pytest.fixture
def fake_main_job(monkeypatch):
    """The main job replaced by one that writes a results.json to its --json (top-1 70 + seed);
    the argument lists it was called with."""
    calls = []

    def main(argv):
        calls.append(argv)
        args = lamar_localize.parse_args(argv)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        return results(args.json, 70.0 + args.seed + 2 * args.train_seed, 50.0, none=20.0)

    monkeypatch.setattr(lamar_localize, "main", main)
    return calls


def test_seeds_run_the_main_job_once_per_seed(tmp_path, fake_main_job, capsys):
    out = tmp_path / "outputs"
    table = seed_spread.cli(["--seeds", "0", "1", "2", "--", "--outputs", str(out),
                             "--reranker", "none", "gcsa"])
    jsons = [out / "results" / f"synthetic-default-seed{s}" / "results.json" for s in range(3)]
    assert fake_main_job == [["--outputs", str(out), "--reranker", "none", "gcsa", "--seed",
                              str(s), "--json", str(path)] for s, path in zip(range(3), jsons)]
    assert table["gcsa"]["phone"]["top1 5°/1m"]["mean"] == pytest.approx(71.0)
    assert table["gcsa - none"]["phone"]["top1 5°/1m"]["mean"] == pytest.approx(51.0)
    written = out / "results" / "spread-synthetic-default-seeds0-1-2.json"
    assert json.loads(written.read_text()) == json.loads(json.dumps(table))
    assert "71.0 ±2.5 [70.0, 72.0]" in capsys.readouterr().out
    scene = tmp_path / "CAB"
    seed_spread.cli(["--seeds", "3", "4", "--output", str(tmp_path / "s.json"), "--",
                     "--outputs", str(out), "--scene_dir", str(scene), "--json",
                     str(tmp_path / "r{seed}" / "results.json")])
    assert [c[-1] for c in fake_main_job[3:]] == [str(tmp_path / f"r{s}" / "results.json")
                                                  for s in (3, 4)]
    assert (tmp_path / "s.json").exists()


def test_train_seeds_run_the_main_job_once_per_training_seed(tmp_path, fake_main_job):
    out = tmp_path / "outputs"
    table = seed_spread.cli(["--train_seeds", "0", "1", "--", "--outputs", str(out), "--seed",
                             "3"])
    results_dir = out / "results" / "synthetic-default-seed3"
    assert [c[-3:-2] for c in fake_main_job] == [["0"], ["1"]]
    assert [c[-1] for c in fake_main_job] == [
        str(results_dir / f"train-seed{s}" / "results.json") for s in (0, 1)]
    assert table["gcsa"]["phone"]["top1 5°/1m"]["mean"] == pytest.approx(74.0)
    assert (out / "results" / "spread-synthetic-default-seed3-train_seeds0-1.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0"], "at least two different seeds"),
    (["--seeds", "0", "0", "1"], "at least two different seeds"),
    (["--seeds", "0", "-1"], "--seeds must be >= 0"),
    (["--seeds", "0", "1", "--", "--seed", "3"], "--seeds sets it"),
    (["--seeds", "0", "1", "--", "--json", "r.json"], "put {seed} in it"),
    (["--train_seeds", "0", "1", "--", "--train_seed", "3"], "--train_seeds sets it"),
    (["--train_seeds", "2"], "at least two different seeds"),
])
def test_seeds_refused_before_any_run(argv, message, fake_main_job, capsys):
    with pytest.raises(SystemExit) as exit_info:
        seed_spread.cli(argv)
    assert str(exit_info.value).startswith("error: ") and message in str(exit_info.value)
    assert fake_main_job == []


def test_modes_are_not_mixed(tmp_path, fake_main_job):
    a = results(tmp_path / "a.json", 70.0, 50.0)
    for argv in ([str(a), str(a), "--seeds", "0", "1"], [str(a), str(a), "--", "--preset", "x"],
                 []):
        with pytest.raises(SystemExit) as exit_info:
            seed_spread.cli(argv)
        assert exit_info.value.code == 2  # argparse's usage error
    assert fake_main_job == []
