"""Every float flag of every command line refuses NaN and inf in one line naming the flag,
before any work. The flags are read from the parsers themselves, so a new float flag gets its
two cases without being listed here, and a flag parsed with plain `float` fails the suite."""
import argparse

import pytest

from clitest import Tree, assert_fails_cleanly, run_cli
from gcsa_hloc.errors import finite_float
from test_errors_harness import command_line_modules, parser_of


def float_options(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
                  ) -> list[tuple[tuple[str, ...], argparse.Action]]:
    """(subcommands, action) of every option of a parser and its subparsers whose values are
    floats (by their type, or by a float default)."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += float_options(sub, (*prefix, name))
        elif action.option_strings and (action.type in (float, finite_float)
                                        or isinstance(action.default, float)):
            found.append((prefix, action))
    return found


FLOATS = [(module, sub, action.option_strings[-1], action.type)
          for module, entry in command_line_modules()
          for sub, action in float_options(parser_of(module, entry))]
IDS = [f"{m}{''.join(' ' + s for s in sub)} {f}" for m, sub, f, _ in FLOATS]


def test_the_float_flags_are_found():
    modules = {m for m, *_ in FLOATS}
    assert {"gcsa_hloc.train", "gcsa_hloc.synthetic", "gcsa_hloc.side_info",
            "gcsa_hloc.pairs_from_gcsa"} <= modules, modules
    assert len(FLOATS) >= 20


@pytest.mark.parametrize("module, sub, flag, kind", FLOATS, ids=IDS)
def test_float_flag_is_parsed_as_a_finite_number(module, sub, flag, kind):
    assert kind is finite_float, f"{module} {flag}: parsed with {kind}, which lets NaN and inf in"


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
@pytest.mark.parametrize("module, sub, flag, kind", FLOATS, ids=IDS)
def test_non_finite_value_is_refused(module, sub, flag, kind, value, tmp_path):
    tree = Tree(tmp_path)
    proc = run_cli(module, [*sub, f"{flag}={value}"])
    assert_fails_cleanly(proc, [flag, repr(value)], code=2)
    tree.assert_unchanged()


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_positive_refuses_non_finite_conf_values(value):
    from gcsa_hloc.errors import UserError, positive

    with pytest.raises(UserError, match="--lr must be a finite number"):
        positive("--lr", value)
