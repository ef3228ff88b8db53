"""HDF5 files in hloc's layout (one group per image or pair name): reading under a shared lock,
listing, whole-file writes, and `H5Appender`'s locked, resumable appends in place.

h5 files are appended in place by `H5Appender` (locked, resumable, item by item) and read under
a shared `locked`, so concurrent runs that share an output folder neither lose items nor read a
file in the middle of an append.
"""
from __future__ import annotations

import contextlib
import functools
import io
import os
import time
from pathlib import Path
from typing import Callable, Iterator, Sequence

import h5py
import numpy as np

from .. import logger
from ..errors import FormatError, UnknownNameError, UserError, existing_file, output_file
from .files import atomic_path, ensure_space, locked

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"  # the first bytes of an HDF5 file without a user block


@contextlib.contextmanager
def opened_h5(h5: Path | str | h5py.File) -> Iterator[h5py.File]:
    """An HDF5 file for reading: `h5` itself if already open (left open), else opened here
    under a shared `locked`, so that no appender writes to it meanwhile."""
    if isinstance(h5, h5py.File):
        yield h5
        return
    path = Path(h5)
    existing_file(None, path)
    with locked(path, shared=True):
        try:
            fd = h5py.File(str(path), "r", libver="latest")
        except OSError as err:
            raise FormatError(f"{path} is not a readable HDF5 file (truncated or another "
                              f"format?): {str(err).splitlines()[0]}") from err
        with fd:
            yield fd


def h5_items(fd: h5py.File) -> dict[str, set[str]]:
    """{group name: names of its datasets} for every group that holds a dataset, in one pass
    over the file (HDF5's own visit, no Python object per entry)."""
    items: dict[str, set[str]] = {}

    def visit(name: bytes, info) -> None:
        if info.type == h5py.h5o.TYPE_DATASET:
            group, _, key = name.decode().rpartition("/")
            items.setdefault(group, set()).add(key)

    h5py.h5o.visit(fd.id, visit, info=True)
    return items


def list_h5_names(path: Path | str) -> list[str]:
    """Names of all groups that hold a dataset (hloc's list_h5_names), sorted.

    The same walk as hloc's `visititems` (HDF5's object visit), but typed by HDF5's object
    info instead of opening a Python object per entry, which dominates on LaMAR-size files.
    """
    with opened_h5(path) as fd:
        return sorted(h5_items(fd))


def write_h5(path: Path | str, fill: Callable[[h5py.File], None]) -> Path:
    """Write a whole h5 file atomically: `fill` builds it in memory, and its bytes are then
    written as any file's, so that a full disk is one OSError naming `path`."""
    buffer = io.BytesIO()
    with h5py.File(buffer, "w", libver="latest") as fd:
        fill(fd)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())
    return Path(path)


def image_group(fd: h5py.File, name: str, keys: Sequence[str]) -> h5py.Group:
    """The group of image `name` in an open hloc file, holding the datasets `keys`:
    UnknownNameError if the image is absent, FormatError if a dataset is, naming file and image.
    """
    group = fd.get(name)
    if not isinstance(group, h5py.Group):
        raise UnknownNameError(f"Image {name} is not in the features file {fd.filename}.")
    for key in keys:
        if not isinstance(group.get(key), h5py.Dataset):
            raise FormatError(f"Image {name} in {fd.filename} has no '{key}' dataset.")
    return group


def output_path(path: Path | str | None, export_dir: Path | str | None, conf: dict, what: str
                ) -> Path:
    """hloc's output resolution: `path` if given, else export_dir/<conf["output"]>.h5."""
    if path is not None:
        return Path(path)
    if export_dir is None:
        raise UserError(f"Give either export_dir or {what}.")
    return Path(export_dir) / f"{conf['output']}.h5"


class H5Appender:
    """Append items (one group per name, hloc's layout) to an h5 file in place.

    Resumable and safe for concurrent writers: items are buffered and written in batches, each
    under an exclusive `locked` with the file opened and closed around it, so a kill between
    batches leaves a readable file holding every finished batch. A kill in the middle of a batch
    can leave an HDF5 file that no longer opens or lists: the next appender moves it to
    `<name>.damaged` with a warning and writes every item again. New files are created in
    HDF5's default format, whose superblock keeps no open-for-write flag (libver "latest"
    leaves a killed file unreadable). An item is complete once all its `required` datasets
    exist: `done` holds the complete items found at the start (one pass over the names);
    incomplete ones (a write cut short) are redone, and an item that a concurrent writer wrote
    meanwhile is not written twice.
    """

    def __init__(self, path: Path | str, required: Sequence[str], batch_size: int = 256,
                 max_seconds: float = 30.0, overwrite: bool = False):
        self.path, self.required = Path(path), set(required)
        self.batch_size, self.max_seconds, self.overwrite = batch_size, max_seconds, overwrite
        self.buffer: list[tuple[str, dict[str, np.ndarray], dict[str, dict]]] = []
        self.done: set[str] = set()
        self.written = 0
        self._last_flush = time.monotonic()

    def __enter__(self) -> H5Appender:
        if self.path.exists():
            check_h5_output(None, self.path)  # a folder or a file of another format refused
            complete = self._complete_items()  # a damaged file moved aside
            self.done = set() if self.overwrite else complete
        return self

    def _complete_items(self) -> set[str]:
        """The complete items of the existing HDF5 file, read under the exclusive lock (no
        writer meanwhile); a damaged file is moved aside (`H5Appender`)."""
        with locked(self.path):
            try:
                with h5py.File(str(self.path), "r", libver="latest") as fd:
                    return {n for n, keys in h5_items(fd).items() if self.required <= keys}
            except FileNotFoundError:  # moved aside by a concurrent writer
                return set()
            except (OSError, RuntimeError) as err:
                reason = str(err).splitlines()[0]
                damaged = self.path.with_name(self.path.name + ".damaged")
                os.replace(self.path, damaged)
        logger.warning("%s cannot be read (%s), as a run killed in the middle of writing it "
                       "leaves it: moved to %s, and its items are written again.", self.path,
                       reason, damaged)
        return set()

    def __exit__(self, exc_type, *args) -> None:
        self.flush()  # keep what was computed, also when interrupted

    def add(self, name: str, datasets: dict[str, np.ndarray],
            attrs: dict[str, dict] | None = None) -> None:
        """Queue an item; `attrs` maps a dataset key to its attributes."""
        self.buffer.append((name, datasets, attrs or {}))
        if (len(self.buffer) >= self.batch_size
                or time.monotonic() - self._last_flush > self.max_seconds):
            self.flush()

    def flush(self) -> None:
        """Write the queued items (under the lock, file closed afterwards)."""
        if not self.buffer:
            return
        ensure_space(self.path, sum(np.asarray(v).nbytes + 2048 for _, datasets, _ in self.buffer
                                    for v in datasets.values()))
        with locked(self.path), h5py.File(str(self.path), "a") as fd:
            for name, datasets, attrs in self.buffer:
                group = _new_group(fd, name)
                if group is None:  # the name exists
                    found = fd[name]
                    complete = isinstance(found, h5py.Group) and self.required <= set(found)
                    if complete and not self.overwrite:
                        continue  # written by a concurrent writer
                    del fd[name]
                    group = fd.create_group(name).id
                for key, value in datasets.items():
                    dset = _new_dataset(group, key, value)
                    if attrs.get(key):
                        h5py.Dataset(dset).attrs.update(attrs[key])
                self.written += 1
        self.buffer.clear()
        self._last_flush = time.monotonic()


def _link_plist(encoding: int) -> h5py.h5p.PropLCID:
    """Link creation properties as h5py's `create_group` / `create_dataset` set them:
    intermediate groups created, the name's character set."""
    lcpl = h5py.h5p.create(h5py.h5p.LINK_CREATE)
    lcpl.set_create_intermediate_group(True)
    lcpl.set_char_encoding(encoding)
    return lcpl


_LCPLS = {h5py.h5t.CSET_ASCII: _link_plist(h5py.h5t.CSET_ASCII),
          h5py.h5t.CSET_UTF8: _link_plist(h5py.h5t.CSET_UTF8)}


def _encoded(name: str) -> tuple[bytes, h5py.h5p.PropLCID]:
    """`name` in bytes and its link properties, by h5py's rule: ASCII if it can, else UTF-8."""
    try:
        return name.encode("ascii"), _LCPLS[h5py.h5t.CSET_ASCII]
    except UnicodeEncodeError:
        return name.encode("utf-8"), _LCPLS[h5py.h5t.CSET_UTF8]


def _new_group(fd: h5py.File, name: str) -> h5py.h5g.GroupID | None:
    """A new group `name` (hloc's nested pair names create their parents), or None if the name
    exists. Through h5py's low-level API, with `create_group`'s properties: new names need no
    separate existence test, which cost as much as the creation."""
    try:
        return h5py.h5g.create(fd.id, *_encoded(name))
    except ValueError:  # HDF5: the name exists
        return None


@functools.lru_cache(maxsize=None)
def _h5_type(dtype: np.dtype) -> h5py.h5t.TypeID:
    """The HDF5 type h5py's `create_dataset` stores a numeric dtype as."""
    return h5py.h5t.py_create(dtype, logical=True)


def _new_dataset(group: h5py.h5g.GroupID, key: str, value) -> h5py.h5d.DatasetID:
    """`create_dataset(key, data=value)` in `group` (same type, layout and creation properties)
    through h5py's low-level API for numeric arrays (about half the time per item of the
    high-level call); anything else through h5py's own."""
    data = np.asarray(value)
    if data.ndim == 0 or data.dtype.kind not in "biuf":
        return h5py.Group(group).create_dataset(key, data=data).id
    data = np.ascontiguousarray(data)
    name, lcpl = _encoded(key)
    dset = h5py.h5d.create(group, name, _h5_type(data.dtype), h5py.h5s.create_simple(data.shape),
                           lcpl=lcpl)
    if data.size:
        dset.write(h5py.h5s.ALL, h5py.h5s.ALL, data)
    return dset


def check_h5_output(flag: str | None, path: Path | str | None,
                    inputs: Sequence[Path | str | None] = ()) -> None:
    """Refuse an h5 output path (appended to in place) that `errors.output_file` refuses, or
    that exists but is not an HDF5 file (a text file); the message names `flag` if given. An
    HDF5 file that does not open (a run killed while writing it) passes: `H5Appender` moves
    it aside."""
    if path is None:
        return
    prefix = f"{flag}: " if flag else ""
    output_file(flag or "output", path, inputs)
    if Path(path).exists():
        try:
            with opened_h5(path):
                pass
        except UserError as err:
            with open(path, "rb") as head:
                if head.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    return
            raise type(err)(f"{prefix}{str(err).rstrip('.')}; remove it or give another "
                            "output path.") from None
