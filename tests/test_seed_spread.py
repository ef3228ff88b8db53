"""The spread of the main job's numbers over seeds: mean and range of each cell."""
import json

import pytest

from gcsa_hloc.errors import UserError
from pipelines import seed_spread


def results(path, top1, map10, extra=False):
    """A results.json of one run: gcsa on the phone queries (and `none` when `extra`)."""
    loc = {"num_queries": 10, "top1": {"1deg_10cm": top1 / 2, "5deg_1m": top1},
           "top10": {"1deg_10cm": 1.0, "5deg_1m": 2.0}}
    entry = {"localization": {"phone": loc}, "retrieval": {"phone": {"map@10": map10},
                                                          "all": {"map@10": map10}}}
    rerankers = {"gcsa": entry, **({"none": entry} if extra else {})}
    path.write_text(json.dumps({"scene": "s", "rerankers": rerankers}))
    return path


def test_mean_and_range_over_runs(tmp_path, capsys):
    paths = [results(tmp_path / "a.json", 70.0, 50.0, extra=True),
             results(tmp_path / "b.json", 71.7, 56.0), results(tmp_path / "c.json", 65.0, 53.0)]
    table = seed_spread.main(paths, tmp_path / "spread.json")
    assert set(table) == {"gcsa"}  # `none` is in one run only
    top1 = table["gcsa"]["phone"]["top1 5°/1m"]
    assert top1 == pytest.approx({"mean": 68.9, "min": 65.0, "max": 71.7})
    assert table["gcsa"]["phone"]["mAP@10"] == pytest.approx({"mean": 53.0, "min": 50.0,
                                                             "max": 56.0})
    assert "68.9 [65.0, 71.7]" in capsys.readouterr().out
    assert json.loads((tmp_path / "spread.json").read_text()) == json.loads(json.dumps(table))


def test_runs_without_a_common_cell_are_refused(tmp_path):
    a = results(tmp_path / "a.json", 70.0, 50.0)
    b = tmp_path / "b.json"
    b.write_text(json.dumps({"rerankers": {}}))
    with pytest.raises(UserError, match="in common"):
        seed_spread.main([a, b])
