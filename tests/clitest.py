"""Running a command line as a user would, and checking that it failed cleanly.

Used by the `test_errors_*.py` modules: each case runs one CLI in a subprocess on bad input
and asserts a non-zero exit, no traceback, a message that names the offending flag, file, line
or image, and that no output was created and no existing file changed.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence


def run_cli(module: str, args: Sequence[str | Path], timeout: float = 600,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`python -m module args...` in a subprocess, with its output captured."""
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
        timeout=timeout, env={**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})})


def assert_fails_cleanly(proc: subprocess.CompletedProcess, mentions: Sequence[str],
                         code: int | None = None) -> None:
    """Non-zero exit (exactly `code` if given), no traceback, and an `error:` line (or
    argparse's usage error) that names every string of `mentions`."""
    err = proc.stderr
    assert proc.returncode != 0, f"exit 0:\n{proc.stdout[-2000:]}\n{err[-2000:]}"
    if code is not None:
        assert proc.returncode == code, err[-2000:]
    assert "Traceback" not in err, err[-4000:]
    lines = [line for line in err.splitlines() if line.startswith("error:") or ": error:" in line]
    assert len(lines) == 1, f"expected one error line:\n{err[-2000:]}"
    for m in mentions:
        assert m in lines[0], f"{m!r} not in {lines[0]!r}"


class Tree:
    """A snapshot of files (names and bytes) under some folders, to check that a failed
    command created, removed or changed nothing there."""

    def __init__(self, *roots: Path):
        self.roots = [Path(r) for r in roots]
        self.before = self._read()

    def _read(self) -> dict[Path, str]:
        files = {}
        for root in self.roots:
            paths = [root] if root.is_file() else sorted(root.rglob("*")) if root.exists() else []
            for p in paths:
                if p.is_file() and not p.name.endswith(".lock") and p.name != ".digests.json":
                    files[p] = hashlib.sha1(p.read_bytes()).hexdigest()
                elif p.is_dir():
                    files[p] = "folder"
        return files

    def assert_unchanged(self) -> None:
        after = self._read()
        assert sorted(set(after) - set(self.before)) == [], "created"
        assert sorted(set(self.before) - set(after)) == [], "removed"
        assert [p for p in after if after[p] != self.before[p]] == [], "changed"


@dataclass
class Case:
    """One bad invocation: `args(inputs, tmp)` builds the command line from the shared good
    inputs and a fresh folder; the error line must name every string of `mentions(inputs,
    tmp)`. `watch(inputs, tmp)` lists the paths that must stay unchanged (tmp by default)."""

    id: str
    module: str
    args: Callable[..., list]
    mentions: Callable[..., list]
    watch: Callable[..., list] | None = None
    code: int | None = None


def check(case: Case, inputs, tmp: Path) -> None:
    """Run one case and assert that it failed cleanly and wrote nothing."""
    args = case.args(inputs, tmp)
    watched = case.watch(inputs, tmp) if case.watch else [tmp]
    tree = Tree(*watched)
    proc = run_cli(case.module, args)
    assert_fails_cleanly(proc, [str(m) for m in case.mentions(inputs, tmp)], case.code)
    tree.assert_unchanged()


def bad_file(tmp: Path, kind: str, like: Path | None = None) -> Path:
    """A bad input file of a kind: missing, empty, text, garbage, folder, truncated (the
    first half of `like`)."""
    path = tmp / f"bad-{kind}{like.suffix if like is not None else ''}"
    if kind == "missing":
        return path
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("this is not the file you are looking for\n")
    elif kind == "garbage":
        path.write_bytes(bytes(range(256)) * 64)
    elif kind == "folder":
        path.mkdir()
    elif kind == "truncated":
        data = Path(like).read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        raise ValueError(kind)
    return path
