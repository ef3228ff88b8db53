"""Running a command line as a user would, and checking that it failed cleanly.

Used by the `test_errors_*.py` modules: each case runs one CLI in its own process on bad input
and asserts a non-zero exit, no traceback, a message that names the offending flag, file, line
or image, and that no output was created and no existing file changed.

A case's process is forked from a server process that has already imported the third-party
libraries (torch alone is 1.5 s of the 3 s a `python -m` start costs, and the suite runs ~150
cases). The forked child takes the test's environment, folder and sys.path, and runs the module
as `__main__` as `python -m` does, its stdout and stderr on files of its own: exit status,
messages and tracebacks are a fresh interpreter's. A case with its own environment runs in a
real subprocess (the server loaded torch under the test's environment).
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import runpy
import select
import signal
import subprocess
import sys
import tempfile
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

# Imported once by the server (gcsa_hloc first: it sets torch's allocator environment).
PRELOAD = ("gcsa_hloc", "torch", "numpy", "h5py", "pycolmap", "cv2", "tqdm", "threadpoolctl",
           "matplotlib.figure")
_server: subprocess.Popen | None = None


def serve() -> None:
    """The server: preload, then per request line (JSON: module, args, stdout, stderr, cwd,
    env, path) fork a child that runs it, answer its pid, then its exit status."""
    for name in PRELOAD:
        if importlib.util.find_spec(name.split(".")[0]) is not None:
            importlib.import_module(name)
    requests, answers = sys.stdin.buffer, sys.stdout.buffer
    for line in requests:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            run_request(request)
        answers.write(f"{pid}\n".encode())
        answers.flush()
        answers.write(f"{os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])}\n".encode())
        answers.flush()


def run_request(request: dict) -> None:
    """In the forked child: `python -m module args` with fd 0 on /dev/null and fds 1 and 2 on
    the request's files; exits as the interpreter would (SystemExit's code, 1 after a
    traceback)."""
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
    for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
        os.dup2(os.open(path, os.O_WRONLY | os.O_TRUNC), fd)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.path[:] = request["path"]
    warnings.simplefilter("ignore")  # PYTHONWARNINGS=ignore, as the subprocess runs get
    sys.argv = [request["module"], *request["args"]]
    code = 0
    try:
        runpy.run_module(request["module"], run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            code = exc.code or 0
        else:
            print(exc.code, file=sys.stderr)
            code = 1
    except BaseException:  # noqa: B036 - the interpreter's own last resort
        traceback.print_exc()
        code = 1
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(code)


def server() -> subprocess.Popen:
    """The running server (started on first use, ended with the test session)."""
    global _server
    if _server is None or _server.poll() is not None:
        _server = subprocess.Popen([sys.executable, __file__], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE)
    return _server


def run_cli(module: str, args: Sequence[str | Path], timeout: float = 600,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`python -m module args...` in its own process, with its output captured: forked from
    the preloaded server, or a real subprocess where `env` is given."""
    args = list(map(str, args))
    if env is not None:
        return subprocess.run(
            [sys.executable, "-m", module, *args], capture_output=True, text=True,
            timeout=timeout, env={**os.environ, "PYTHONWARNINGS": "ignore", **env})
    proc = server()
    with tempfile.TemporaryDirectory() as tmp:
        out, err = Path(tmp, "stdout"), Path(tmp, "stderr")
        out.touch()
        err.touch()
        request = dict(module=module, args=args, stdout=str(out), stderr=str(err),
                       cwd=os.getcwd(), env={**os.environ, "PYTHONWARNINGS": "ignore"},
                       path=sys.path)
        proc.stdin.write((json.dumps(request) + "\n").encode())
        proc.stdin.flush()
        pid = int(proc.stdout.readline())
        if not select.select([proc.stdout], [], [], timeout)[0]:
            os.kill(pid, signal.SIGKILL)
            proc.stdout.readline()
            raise subprocess.TimeoutExpired([module, *args], timeout)
        code = int(proc.stdout.readline())
        return subprocess.CompletedProcess([module, *args], code, out.read_text(),
                                           err.read_text())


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


if __name__ == "__main__":
    serve()
