"""A speed lever judged by seed means (benchmarks/dev/lever_table): today's interval, the
lever's mean inside it or not, the paired difference."""
import numpy as np
import pytest

from benchmarks.dev import lever_table
from gcsa_hloc.errors import UserError
from test_seed_spread import results


def _runs(tmp_path, name, top1s):
    return [results(tmp_path / f"{name}-{i}.json", t, 50.0 + i) for i, t in enumerate(top1s)]


def test_a_lever_inside_every_interval_passes_and_its_paired_difference_is_seed_by_seed(
        tmp_path, capsys):
    today = _runs(tmp_path, "today", [70.0, 72.0, 68.0, 71.0, 69.0])
    lever = _runs(tmp_path, "lever", [69.0, 71.0, 67.0, 70.0, 68.0])  # one point lower, each seed
    assert lever_table.main(today, lever, "gcsa")
    rows = {(r[0], r[1]): r for r in lever_table.lever_rows(today, lever, "gcsa")}
    top1 = rows[("phone", "top1 5°/1m")]
    half = 2.776 * np.std([70.0, 72.0, 68.0, 71.0, 69.0], ddof=1) / np.sqrt(5)  # t, 4 dof
    assert top1[3] == f"[{70.0 - half:.1f}, {70.0 + half:.1f}]" and top1[4] == "69.0"
    assert top1[5] == "yes" and top1[6].startswith("-1.0 ±0.0")  # a constant difference
    assert rows[("phone", "mAP@10")][6].startswith("+0.0")
    assert "gcsa: 5 runs each" in capsys.readouterr().out


@pytest.mark.parametrize("shift", [-10.0, 10.0])  # below or above today's interval
def test_a_lever_outside_one_interval_fails(tmp_path, shift):
    today = _runs(tmp_path, "today", [70.0, 72.0, 68.0, 71.0, 69.0])
    lever = _runs(tmp_path, "lever", [t + shift for t in [70.0, 72.0, 68.0, 71.0, 69.0]])
    assert not lever_table.main(today, lever, "gcsa")
    rows = {(r[0], r[1]): r[5] for r in lever_table.lever_rows(today, lever, "gcsa")}
    assert rows[("phone", "top1 5°/1m")] == "NO" and rows[("phone", "mAP@10")] == "yes"


def test_unpaired_runs_or_an_absent_reranker_are_refused(tmp_path):
    today = _runs(tmp_path, "today", [70.0, 72.0, 68.0])
    with pytest.raises(UserError, match="same number"):
        lever_table.lever_rows(today, today[:2], "gcsa")
    with pytest.raises(UserError, match="csa is in no cell"):
        lever_table.lever_rows(today, today, "csa")
    with pytest.raises(SystemExit, match="^error: .*missing.json"):  # one line, no traceback
        lever_table.cli(["--today", *map(str, today), "--lever", str(tmp_path / "missing.json"),
                         str(today[0]), str(today[1])])
