"""One error discipline for the package: user errors are `UserError`s, and every command line
entry point is wrapped in `command`, which turns them into one `error: ...` line.

A user error is a problem with what the user gave (a flag's value, a path, a file's content, a
name); its message names the flag, file, line or image, so that no traceback is needed. The
subclasses also derive from the builtin type a Python caller would expect (ValueError,
FileNotFoundError, KeyError), so library code that catches those keeps working.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import functools
import logging
import math
import re
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeVar

from tqdm import tqdm

logger = logging.getLogger(__name__.split(".")[0])

T = TypeVar("T")

EXIT_USER_ERROR = 1  # argparse's own usage errors exit with 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it
INTERRUPTED = ("interrupted: every output written so far is complete; run the same command "
               "again to resume")
# OS errors that come from the user's environment (full disk, rights, a folder where a file
# belongs), not from a bug: reported in one line, naming the file.
ENVIRONMENT_ERRNOS = {
    errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.EISDIR,
    errno.ENOTDIR, errno.ENOENT, errno.EEXIST, errno.ENAMETOOLONG, errno.EFBIG, errno.EIO,
}


class UserError(ValueError):
    """Bad input from the user; the message names the offending flag, file, line or image."""


class FormatError(UserError):
    """An input file does not follow the expected format; the message names file and line."""


class MissingInputError(UserError, FileNotFoundError):
    """An input file or folder does not exist."""


class UnknownNameError(UserError, KeyError):
    """A name (session, sensor, conf, image, re-ranker) that the input does not define."""

    def __str__(self) -> str:  # KeyError's str() would quote the whole message
        return str(self.args[0]) if self.args else ""


def message(err: BaseException) -> str:
    """The one-line text of an error for `error: ...`."""
    if isinstance(err, OSError) and err.strerror and not isinstance(err, UserError):
        where = err.filename if err.filename is not None else ""
        return f"{where}: {err.strerror}" if where else err.strerror
    text = str(err.args[0]) if len(err.args) == 1 else str(err)
    return text.strip().splitlines()[0] if text.strip() else type(err).__name__


def is_user_error(err: BaseException) -> bool:
    """Whether `err` is the user's (bad input or environment) rather than a bug."""
    return isinstance(err, UserError) or (
        isinstance(err, OSError) and err.errno in ENVIRONMENT_ERRNOS)


def close_progress_bars() -> None:
    """End the progress bars still open, so that the error's line starts a line of its own.
    A bar stays open when stopped before its loop started; one stopped while it printed its
    first line cannot close itself (tqdm's close needs the start time set after that print),
    so its line is ended here."""
    for bar in list(getattr(tqdm, "_instances", ())):
        half_built = not hasattr(bar, "last_print_t") and not getattr(bar, "disable", True)
        if hasattr(bar, "pos"):
            bar.close()  # also frees its position; a half-built one ends no line
        if half_built and getattr(bar, "fp", None) is not None:
            bar.fp.write("\n")


def command(main: Callable[..., T]) -> Callable[..., T]:
    """Wrap a CLI entry point: a user error exits 1 with one `error: ...` line on stderr,
    Ctrl-C exits 130 with one line saying that a re-run resumes. Bugs keep their traceback.

    The exits are `SystemExit`s, so that tests can call the entry point in process."""

    @functools.wraps(main)
    def run(*args: Any, **kwargs: Any) -> T:
        try:
            return main(*args, **kwargs)
        except KeyboardInterrupt:
            close_progress_bars()
            print(INTERRUPTED, file=sys.stderr)
            raise SystemExit(EXIT_INTERRUPTED) from None
        except Exception as err:  # noqa: BLE001 - re-raised unless it is the user's
            if not is_user_error(err):
                raise
            logger.debug("Stopped by a user error.", exc_info=True)
            close_progress_bars()
            raise SystemExit(f"error: {message(err)}") from err

    return run


@contextlib.contextmanager
def about(flag: str | None) -> Iterator[None]:
    """Name `flag` (the input they are about) in the user errors raised inside, as
    `flag: message`, unless they do already or `flag` is None."""
    try:
        yield
    except UserError as err:
        text = message(err)
        if flag is None or flag in text:
            raise
        raise type(err)(f"{flag}: {text}") from err


@contextlib.contextmanager
def as_flags(args: argparse.Namespace) -> Iterator[None]:
    """Name the command line's flags in the user errors raised inside: a message that starts
    with the name of one of `args` (`main` names its arguments: `results: ...`) starts with
    its flag instead (`--results: ...`), so that a CLI only parses and `main` checks once."""
    try:
        yield
    except UserError as err:
        text = message(err)
        if re.match(r"\w*", text).group() not in vars(args):
            raise
        raise type(err)(f"--{text}") from err


def is_number(value: Any, integer: bool = False) -> bool:
    """Whether a conf value is a finite number (an int if `integer`); a bool is not one."""
    kinds = int if integer else (int, float)
    return isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)


def finite_float(text: str) -> float:
    """The argparse type of every float flag: a finite number (argparse then names the flag)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


MAX_COUNT = 2**31 - 1  # no count of images, candidates, pairs or keypoints comes near it


def positive(flag: str, value: float | int | None, zero: bool = False,
             at_most: float | None = None) -> None:
    """Refuse a count or size that is not > 0 (>= 0 with `zero`), NaN or inf, or above
    `at_most` (e.g. `MAX_COUNT`: an absurd size, refused before any work); None passes (not
    given)."""
    if value is None:
        return
    if not math.isfinite(value):
        raise UserError(f"{flag} must be a finite number, not {value}.")
    if at_most is not None and value > at_most:
        raise UserError(f"{flag} must be at most {at_most}, not {value}.")
    if value < 0 or (value == 0 and not zero):
        raise UserError(f"{flag} must be {'>= 0' if zero else '> 0'}, not {value}.")


def existing_file(flag: str | None, path: Path | str | None) -> None:
    """Refuse an input path that is missing or not a file; None passes (not given)."""
    _existing(flag, path, Path.is_file, "a file")


def existing_dir(flag: str | None, path: Path | str | None) -> None:
    """Refuse an input folder that is missing or not a folder; None passes (not given)."""
    _existing(flag, path, Path.is_dir, "a folder")


def _existing(flag: str | None, path: Path | str | None, is_kind: Callable[[Path], bool],
              kind: str) -> None:
    if path is None:
        return
    path, prefix = Path(path), f"{flag}: " if flag else ""
    if not path.exists():
        raise MissingInputError(f"{prefix}{path} does not exist.")
    if not is_kind(path):
        raise UserError(f"{prefix}{path} is not {kind}.")


def output_file(flag: str, path: Path | str | None, inputs: Sequence[Path | str | None] = (),
                folders: Sequence[Path | str] = ()) -> None:
    """Refuse an output file path that is a folder (or one of the `folders` the command will
    write into, or above one), lies under a file, or is one of `inputs` (writing there would
    replace an input)."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag}: {path} is a folder, not a file.")
    for folder in map(Path, folders):
        if path.resolve() == folder.resolve() or path.resolve() in folder.resolve().parents:
            raise UserError(f"{flag}: {path} is a folder the command writes into ({folder}), "
                            "not a file.")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{flag}: {parent} is a file, not a folder.")
            break
    for other in inputs:
        if other is not None and Path(other).exists() and path.exists() \
                and Path(other).resolve() == path.resolve():
            raise UserError(f"{flag}: {path} is also an input; writing it would replace it.")
    _outside_input_folders(flag, path, inputs)


def output_dir(flag: str, path: Path | str | None, inputs: Sequence[Path | str | None] = ()
               ) -> None:
    """Refuse an output folder path that is an existing file (or lies under one), or that is
    or lies inside one of the input folders of `inputs`."""
    if path is None:
        return
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise UserError(f"{flag}: {p} is a file, not a folder.")
            break
    _outside_input_folders(flag, path, inputs)


def _outside_input_folders(flag: str, path: Path, inputs: Sequence[Path | str | None]) -> None:
    """Refuse an output that is, or lies inside, an input folder (a scene, a model): writing
    there would change an input."""
    target = path.resolve()
    for other in inputs:
        if other is not None and Path(other).is_dir():
            folder = Path(other).resolve()
            if target == folder or folder in target.parents:
                raise UserError(f"{flag}: {path} lies inside the input folder {other}; "
                                "write it elsewhere.")
