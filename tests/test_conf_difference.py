"""A conf's runs against a baseline conf's runs on several scenes together: per scene and
averaged over the scenes, with Welch's interval and the chance line."""
import json

import numpy as np
import pytest

from pipelines import conf_difference
from test_seed_spread import results


def runs(tmp_path, name, top1s, map10=60.0):
    """One set of runs (results.json files) with these phone top-1 values."""
    return [results(tmp_path / f"{name}{i}.json", top1, map10 + i, none=20.0)
            for i, top1 in enumerate(top1s)]


def test_the_mean_over_scenes_of_each_cells_difference(tmp_path, capsys):
    """Scene 1 is 3 points below its baseline, scene 2 2 points above: over both, -0.5, inside
    a margin of 1, though scene 1 alone is not."""
    top1s = [[70, 72, 68, 71, 69], [75, 71, 80, 66, 73], [62, 61, 63, 62, 62], [60, 60, 61, 59, 60]]
    new1, old1, new2, old2 = (runs(tmp_path, f"{i}-", t) for i, t in enumerate(top1s))
    argv = ["--runs", *map(str, new1), "--baseline", *map(str, old1),
            "--runs", *map(str, new2), "--baseline", *map(str, old2),
            "--output", str(tmp_path / "diff.json")]
    result = conf_difference.cli(argv)
    top1 = result["cells"]["gcsa"]["phone"]["top1 5°/1m"]
    assert top1["per_scene"] == pytest.approx([-3.0, 2.0])
    assert top1["mean"] == pytest.approx(-0.5)
    parts = np.array([np.var(t, ddof=1) / 5 for t in top1s]) / 4  # s^2 / n / scenes^2
    half = top1["ci95"][1] - top1["mean"]
    dof = parts.sum() ** 2 / (parts ** 2 / 4).sum()
    assert 5 < dof < 6 and half == pytest.approx(2.571 * np.sqrt(parts.sum()))  # t of 5 dof
    assert result["cells"]["none"]["phone"]["top1 5°/1m"]["ci95"] == [0.0, 0.0]
    # gcsa's top1 at (1°, 10 cm) is half of it (-0.25); nothing below -1
    assert result["below"] == []
    assert 0 <= result["pass_probability_if_equal"] <= 1 and result["margin95_if_equal"] > 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.split()[:4] == ["gcsa", "phone", "top1", "5°/1m"])
    assert line.split()[4:] == ["-3.0", "+2.0", "-0.5", f"±{half:.1f}"]
    assert "16 of 16 cells' mean over the scenes at least -1." in out
    assert "An equally good conf" in out
    assert json.loads((tmp_path / "diff.json").read_text()) == result
    # one scene alone: scene 1's -3.0 and its half at (1°, 10 cm), -1.5, below the margin
    alone = conf_difference.main([new1], [old1])
    assert alone["below"] == [["gcsa", "phone", "top1 5°/1m"], ["gcsa", "phone", "top1 1°/10cm"]]
    assert "14 of 16 cells' mean over the scenes at least -1, below it: gcsa phone top1 5°/1m; " \
           "gcsa phone top1 1°/10cm" in capsys.readouterr().out


@pytest.mark.parametrize("which, message", [
    ("unpaired", "one --baseline per --runs"), ("one", "at least two results.json"),
    ("twice", "is also a run of another set"), ("bad", "is not the results.json")])
def test_bad_sets_are_refused(tmp_path, which, message):
    a, b = runs(tmp_path, "a", [70, 71]), runs(tmp_path, "b", [69, 72])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    argv = {"unpaired": ["--runs", *a, "--baseline", *b, "--runs", *b],
            "one": ["--runs", *a, "--baseline", b[0]],
            "twice": ["--runs", *a, "--baseline", b[0], a[1]],
            "bad": ["--runs", *a, "--baseline", b[0], bad]}[which]
    with pytest.raises(SystemExit) as exit_info:
        conf_difference.cli(list(map(str, argv)))
    assert str(exit_info.value).startswith("error: ") and message in str(exit_info.value)
