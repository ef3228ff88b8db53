"""Safe files: atomic writes, advisory locks, temporaries of killed writers, free space, and
the checked reading of text and .npz files that the formats here build on.

Text files, npz and models are written through `atomic_path` (a temporary renamed on success),
so an interrupted step never leaves a half-written file behind; `locked` serialises the writers
of a file and keeps readers out of a half-done append.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import os
import resource
import secrets
import shutil
import socket
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import FormatError, existing_file

TMP_SUFFIX = ".tmp"
LOCK_SUFFIX = ".lock"


def temporary_path(path: Path) -> Path:
    """A hidden temporary beside `path` that names its writer (host and pid), so that
    `clean_temporaries` can tell a live writer's file from a dead one's."""
    tag = f"{socket.gethostname()}.{os.getpid()}.{secrets.token_hex(4)}"
    return path.with_name(f".{path.name}.{tag}{TMP_SUFFIX}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside `path` and rename it onto `path` only on success.

    The temporary is not created here: the writer creates it (a file or a folder), so it gets
    the umask's permissions as any file would. A folder replaces an existing folder at `path`.
    Temporaries that killed writers left for the same `path` are removed first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_temporaries(path.parent, path.name)
    tmp = temporary_path(path)
    try:
        yield tmp
        if tmp.is_dir() and path.is_dir():
            _remove(path)
        os.replace(tmp, path)
    except OSError as err:  # a write error names the output, not no file or the temporary
        if err.errno is not None and (err.filename is None
                                      or str(err.filename).startswith(str(tmp))):
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    finally:
        _remove(tmp)


@contextlib.contextmanager
def atomic_paths(*paths: Path | str) -> Iterator[list[Path]]:
    """`atomic_path` for several outputs that belong together (pairs and their scores): all
    are renamed into place only once every one was written, so none is left without the others.
    """
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(atomic_path(p)) for p in paths]


def ensure_space(path: Path | str, nbytes: int) -> None:
    """Raise the OSError a write of about `nbytes` more to `path` would meet (a full disk, a
    file size limit), before HDF5 meets it: HDF5 cannot report a failed write cleanly, it
    leaves a broken file and crashes on cleanup. Allows for HDF5's own overhead."""
    path = Path(path)
    need = nbytes + nbytes // 4 + (256 << 10)
    folder = next(p for p in path.parents if p.exists())  # the step may not have made it yet
    free = shutil.disk_usage(folder).free
    if free < need:
        raise OSError(errno.ENOSPC, f"No space left on device ({free >> 20} MiB free, about "
                      f"{need >> 20} MiB needed)", str(path))
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    size = path.stat().st_size if path.exists() else 0
    if limit != resource.RLIM_INFINITY and size + need > limit:
        raise OSError(errno.EFBIG, f"File too large (the file size limit is {limit} bytes)",
                      str(path))


def _writer_alive(host: str, pid: int) -> bool:
    """Whether the writer of a temporary may still run (always True for another host)."""
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_temporaries(folder: Path | str, name: str | None = None) -> int:
    """Remove the temporaries of `atomic_path` in `folder` (of the file `name` only, if given)
    whose writer is gone (a killed run); returns how many. Those of live writers, and of other
    hosts, are left alone."""
    folder, removed = Path(folder), 0
    if not folder.is_dir():
        return 0
    for tmp in folder.glob(f".{glob.escape(name) + '.' if name else ''}*{TMP_SUFFIX}"):
        parts = tmp.name[: -len(TMP_SUFFIX)].rsplit(".", 3)
        if len(parts) != 4 or not parts[2].isdigit():
            continue
        if not _writer_alive(parts[1], int(parts[2])):
            _remove(tmp)
            removed += 1
    return removed


@contextlib.contextmanager
def locked(path: Path | str, shared: bool = False) -> Iterator[None]:
    """Hold an advisory lock on `path` (a hidden `.<name>.lock` beside it): exclusive for
    writers, shared for readers, so that readers never see a file half-appended."""
    path = Path(path)
    lock = path.with_name(f".{path.name}{LOCK_SUFFIX}")
    if not shared:
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        if not shared:
            raise
        yield  # a folder we cannot write to (read-only, not ours) has no writers to wait for
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def text_lines(path: Path | str) -> Iterator[tuple[int, str]]:
    """(line number, line) of a UTF-8 text file: MissingInputError if it does not exist,
    UserError for a folder, FormatError naming file:line for bytes that are not text."""
    path = Path(path)
    existing_file(None, path)
    lineno = 0
    try:
        with open(path, "r", encoding="utf-8") as fd:
            for lineno, line in enumerate(fd, 1):
                if "\0" in line:
                    raise UnicodeError
                yield lineno, line
    except UnicodeError:
        raise FormatError(f"{path}:{lineno + 1}: not a text file (binary data).") from None


def read_npz(path: Path | str, what: str = "file") -> dict[str, np.ndarray]:
    """All arrays of an .npz (no pickles): MissingInputError, UserError for a folder, FormatError
    naming the file if it is not a readable .npz (text, truncated, pickled)."""
    path = Path(path)
    existing_file(None, path)
    try:
        with open(path, "rb") as fd:
            data = np.load(fd, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            return {k: data[k] for k in data.files}
    except (ValueError, EOFError, OSError, zipfile.BadZipFile) as err:
        reason = str(err).split(". ")[0].rstrip(".") or type(err).__name__
        raise FormatError(f"The {what} {path} is not a readable .npz file (truncated or another "
                          f"format?): {reason}.") from None
