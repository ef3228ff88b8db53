"""The error harness itself: a clean failure passes, a traceback or a changed file does not;
every command line has error cases, among them one of an output onto an input."""
import argparse
import importlib
import re
import sys
from pathlib import Path
from unittest import mock

import pytest
from tqdm import tqdm

from clitest import Case, Tree, assert_fails_cleanly, check, run_cli
from gcsa_hloc.errors import UserError, command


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


class Parsed(BaseException):
    """Raised instead of parsing: carries the parser the command line built."""


def parser_of(module: str, entry: str) -> argparse.ArgumentParser:
    """The argument parser of a command line, caught when its entry point parses."""
    def stop(self, *args, **kwargs):
        raise Parsed(self)

    with mock.patch.object(argparse.ArgumentParser, "parse_args", stop):
        try:
            getattr(importlib.import_module(module), entry)([])
        except Parsed as parsed:
            return parsed.args[0]
    raise AssertionError(f"{module}.{entry}([]) parsed no arguments")


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands of a command line (none for most), by name."""
    return {name: sub for action in parser._actions
            if isinstance(action, argparse._SubParsersAction)
            for name, sub in action.choices.items()}


def path_flags(parser: argparse.ArgumentParser) -> set[str]:
    """The flags that take a path, of a parser and its subcommands."""
    own = {a.option_strings[-1] for a in parser._actions if a.option_strings and a.type is Path}
    return own.union(*map(path_flags, subparsers(parser).values()))


def error_cases() -> list[Case]:
    """Every `Case` that the test_errors_* modules run (their lists of cases)."""
    modules = [importlib.import_module(p.stem)
               for p in sorted(Path(__file__).parent.glob("test_errors_*.py"))]
    return [case for module in modules for value in vars(module).values()
            if isinstance(value, list) for case in value if isinstance(case, Case)]


# An output case: the output is an input, or lies inside an input folder.
OUTPUT_ONTO_INPUT = re.compile(r"output-(inside|is)-(an-)?input|output-is-the-")
# The command lines the rule cannot apply to, why, their path flags (so the reason stays
# true) and the case of what applies instead (None: nothing is written).
EXEMPT = {
    "gcsa_hloc.capture": ("writes nothing: it checks and summarises a scene", {"--scene"}, None),
    "gcsa_hloc.synthetic": ("reads no input: it generates a scene; its output must not be an "
                            "existing file", {"--output"}, "synthetic-output-is-a-file"),
}


def test_every_command_line_goes_through_the_one_error_wrapper_and_has_error_cases():
    """Each command line runs through `errors.command` and is the module of at least three of
    the `Case`s the error modules run (a name in a comment or a string is not a case)."""
    cases = error_cases()
    modules = command_line_modules()
    assert len(modules) >= 17
    for module, entry in modules:
        function = getattr(importlib.import_module(module), entry)
        assert function.__code__.co_qualname == "command.<locals>.run", f"{module}.{entry}"
        assert sum(c.module == module for c in cases) >= 3, f"too few error cases run {module}"


def test_every_command_line_has_a_case_of_an_output_onto_an_input():
    """Each command line (each subcommand, where it has some) refuses an output that is an
    input or lies inside an input folder in a case of its own; the exempt ones read no input
    or write nothing, as their path flags show."""
    cases = error_cases()
    missing = []
    for module, entry in command_line_modules():
        ids = [c.id for c in cases if c.module == module]
        if module in EXEMPT:
            reason, flags, case = EXEMPT[module]
            found = path_flags(parser_of(module, entry))
            assert found == flags, f"{module} {reason}: no longer so, its path flags are {found}"
            assert case is None or case in ids, f"{module}: no case {case}"
            continue
        output_cases = [i for i in ids if OUTPUT_ONTO_INPUT.search(i)]
        for sub in subparsers(parser_of(module, entry)) or [None]:  # a case per subcommand
            if not any(sub is None or f"-{sub}-" in i for i in output_cases):
                missing.append(module if sub is None else f"{module} {sub}")
    assert missing == [], f"no output-onto-an-input case of {missing}"




@pytest.mark.parametrize("stop", [KeyboardInterrupt, UserError("the bad thing")], ids=repr)
@pytest.mark.parametrize("when", ["before the first item", "while printing the first line"])
def test_the_error_line_starts_its_own_line_after_an_open_progress_bar(stop, when, capsys,
                                                                        monkeypatch):
    """Ctrl-C or an error after a bar's first print: nothing had closed the bar, and the
    message went on its line (the Ctrl-C rendering test, 12 times in 30 under load:
    `render:   0%|...| 0/467 [00:00<?, ?it/s]interrupted: ...`). Ctrl-C lands mostly right
    after the first print, still inside the bar's constructor."""
    bars = []
    if when == "while printing the first line":
        refresh = tqdm.refresh

        def refresh_then_stop(self, *args, **kwargs):
            refresh(self, *args, **kwargs)
            raise stop
        monkeypatch.setattr(tqdm, "refresh", refresh_then_stop)

    @command
    def job():
        bars.append(tqdm(range(5), desc="work"))  # kept open, as a traceback keeps it
        raise stop

    with pytest.raises(SystemExit) as exit_:
        job()
    if isinstance(exit_.value.code, str):  # python prints it on the way out
        print(exit_.value.code, file=sys.stderr)
    err = capsys.readouterr().err
    assert err.startswith("\rwork:   0%"), err
    assert err.replace("\r", "\n").splitlines()[-1].startswith(
        "interrupted:" if stop is KeyboardInterrupt else "error: the bad thing"), err
