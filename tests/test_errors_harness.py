"""The error harness itself: a clean failure passes, a traceback or a changed file does not."""
import importlib
import re
from pathlib import Path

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


def command_line_modules():
    """(module name, entry point name) of every module that runs as `python -m`."""
    root = Path(__file__).parents[1]
    found = []
    for path in sorted([*root.glob("gcsa_hloc/*.py"), *root.glob("pipelines/*.py")]):
        match = re.search(r'if __name__ == "__main__":\n\s+(\w+)\(\)', path.read_text())
        if match:
            found.append((f"{path.parent.name}.{path.stem}", match.group(1)))
    for path in sorted(root.glob("gcsa_hloc/*/__main__.py")):  # packages: python -m gcsa_hloc.X
        match = re.search(r"^(\w+)\(\)$", path.read_text(), re.MULTILINE)
        if match:
            found.append((f"gcsa_hloc.{path.parent.name}", match.group(1)))
    return found


def test_every_command_line_goes_through_the_one_error_wrapper_and_has_error_cases():
    cases = "".join(p.read_text() for p in Path(__file__).parent.glob("test_errors_*.py"))
    modules = command_line_modules()
    assert len(modules) >= 17
    for module, entry in modules:
        function = getattr(importlib.import_module(module), entry)
        assert function.__code__.co_qualname == "command.<locals>.run", f"{module}.{entry}"
        assert f'"{module}"' in cases, f"no error case runs {module}"
