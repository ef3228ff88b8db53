"""The error harness itself: a clean failure passes, a traceback or a changed file does not."""
import pytest

from clitest import Case, Tree, assert_fails_cleanly, check, run_cli


def test_a_traceback_is_not_a_clean_failure():
    proc = run_cli("json.tool", ["/nonexistent/file.json"])  # argparse error: one usage line
    assert_fails_cleanly(proc, ["/nonexistent/file.json"])
    crash = run_cli("runpy", [])
    with pytest.raises(AssertionError):
        assert_fails_cleanly(crash, [])


def test_a_changed_file_is_seen(tmp_path):
    (tmp_path / "a").write_text("1")
    tree = Tree(tmp_path)
    (tmp_path / "a").write_text("2")
    with pytest.raises(AssertionError, match="changed"):
        tree.assert_unchanged()


def test_check_runs_a_case(tmp_path):
    case = Case("missing", "gcsa_hloc.errors_probe", lambda g, t: [], lambda g, t: ["x"])
    with pytest.raises(AssertionError):
        check(case, None, tmp_path)  # no such module: python's own error, not ours
