"""Readers and writers for hloc's file formats (global/local features, matches, pairs).

The layouts follow hloc 1.5 exactly (see shared/spec/hloc-interface.md), so files written here
are read by hloc's own utilities and the other way round. Text files, npz and models are
written through `atomic_path` (a temporary renamed on success), so an interrupted step never
leaves a half-written file behind; h5 files are appended in place by `H5Appender` (locked,
resumable, item by item) and read under a shared `locked`, so concurrent runs that share an
output folder neither lose items nor read a file in the middle of an append.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import io
import os
import resource
import secrets
import shutil
import socket
import time
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, Sequence

import h5py
import numpy as np

from .errors import (FormatError, MissingInputError, UnknownNameError, UserError, existing_dir,
                     existing_file, output_file)

if TYPE_CHECKING:
    import pycolmap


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
    except OSError as err:
        if err.filename is None and err.errno is not None:  # a write error names no file
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    finally:
        _remove(tmp)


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


def write_h5(path: Path | str, fill: Callable[[h5py.File], None]) -> Path:
    """Write a whole h5 file atomically: `fill` builds it in memory, and its bytes are then
    written as any file's, so that a full disk is one OSError naming `path`."""
    buffer = io.BytesIO()
    with h5py.File(buffer, "w", libver="latest") as fd:
        fill(fd)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())
    return Path(path)


@contextlib.contextmanager
def atomic_paths(*paths: Path | str) -> Iterator[list[Path]]:
    """`atomic_path` for several outputs that belong together (pairs and their scores): all
    are renamed into place only once every one was written, so none is left without the others.
    """
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(atomic_path(p)) for p in paths]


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


def list_h5_names(path: Path | str) -> list[str]:
    """Names of all groups that hold a dataset (hloc's list_h5_names), sorted.

    The same walk as hloc's `visititems` (HDF5's object visit), but typed by HDF5's object
    info instead of opening a Python object per entry: 3-4x faster on 50k-image files.
    """
    with opened_h5(path) as fd:
        return sorted(h5_items(fd))


def read_global_descriptors(
    paths: Path | str | Sequence[Path | str],
    names: Sequence[str] | None = None,
    key: str = "global_descriptor",
    listed: dict[Path, Sequence[str]] | None = None,
) -> tuple[list[str], np.ndarray]:
    """Read (names, float32 (N, D)) from one or several hloc global-feature files.

    As in hloc, a name present in several files is taken from the last one. With `names`, a
    missing name raises an UnknownNameError (a KeyError) that names it and the files searched;
    an image without a `key` dataset (e.g. a local features file) a FormatError. `listed` maps
    a path to its `list_h5_names`, so that a caller who listed a file already does not list it
    again.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    listed = listed or {}
    name2file: dict[str, Path] = {}
    for p in paths:
        if not p.exists():
            raise MissingInputError(f"Global descriptor file {p} does not exist.")
        name2file.update(dict.fromkeys(listed[p] if p in listed else list_h5_names(p), p))
    if names is None:
        names = sorted(name2file)
    missing = [n for n in names if n not in name2file]
    if missing:
        raise UnknownNameError(
            f"{len(missing)} image(s) missing from the global descriptors "
            f"{', '.join(map(str, paths))}, e.g. {missing[:3]}"
        )
    if len(names) == 0:
        return list(names), np.zeros((0, 0), np.float32)
    with contextlib.ExitStack() as stack:  # low-level reads: no Python object per group
        fids = {p: stack.enter_context(opened_h5(p)).id
                for p in dict.fromkeys(name2file[n] for n in names)}

        def dataset(name: str) -> h5py.h5d.DatasetID:
            try:
                return h5py.h5d.open(fids[name2file[name]], f"{name}/{key}".encode())
            except KeyError:
                raise FormatError(f"Image {name} in {name2file[name]} has no '{key}' dataset "
                                  "(is it a global descriptor file?).") from None

        shape = dataset(names[0]).shape
        desc = np.empty((len(names), *shape), np.float32)
        other_shapes = set()
        for i, n in enumerate(names):
            dset = dataset(n)
            if dset.shape != shape:
                other_shapes.add(dset.shape)
            elif not other_shapes and len(shape) == 1:
                dset.read(h5py.h5s.ALL, h5py.h5s.ALL, desc[i])
    if other_shapes or len(shape) != 1:
        raise FormatError(
            f"Global descriptors in {', '.join(map(str, paths))} must all be 1-D of one size, "
            f"found shapes {sorted(other_shapes | {shape})}."
        )
    return list(names), desc


def write_global_descriptors(
    path: Path | str,
    names: Sequence[str],
    descriptors: np.ndarray,
    image_sizes: np.ndarray | None = None,
    as_half: bool = False,
) -> None:
    """Write hloc's global-feats layout: one group per name with `global_descriptor` (D,).

    Existing names in `path` are replaced, others kept (an in-place `H5Appender`).
    """
    descriptors = np.asarray(descriptors, np.float16 if as_half else np.float32)
    with H5Appender(path, ("global_descriptor",), overwrite=True) as output:
        for i, name in enumerate(names):
            datasets = {"global_descriptor": descriptors[i]}
            if image_sizes is not None:
                datasets["image_size"] = np.asarray(image_sizes[i], np.int64)
            output.add(name, datasets)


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


def read_keypoints(
    path: Path | str, name: str, return_uncertainty: bool = False
) -> np.ndarray | tuple[np.ndarray, float | None]:
    """Keypoints (N, 2) of image `name` in hloc's pixel convention (top-left centre at 0)."""
    with opened_h5(path) as fd:
        dset = image_group(fd, name, ("keypoints",))["keypoints"]
        kp = dset.__array__()
        unc = dset.attrs.get("uncertainty")
    if return_uncertainty:
        return kp, (None if unc is None else float(unc))
    return kp


def read_local_features(path: Path | str, name: str) -> dict[str, np.ndarray]:
    """All datasets of image `name` in an hloc features file, descriptors as stored (D, N)."""
    with opened_h5(path) as fd:
        return {k: v.__array__() for k, v in image_group(fd, name, ()).items()}


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key."""
    return names_to_pair(name0, name1, separator="_")


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of (name0, name1) in an open matches file and whether it is stored reversed;
    UnknownNameError naming the pair and the file if it is not there."""
    for key, reverse in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if key in hfile:
            return key, reverse
    raise UnknownNameError(
        f"Pair ({name0}, {name1}) is not in the matches file {hfile.filename}.")


def output_path(path: Path | str | None, export_dir: Path | str | None, conf: dict, what: str
                ) -> Path:
    """hloc's output resolution: `path` if given, else export_dir/<conf["output"]>.h5."""
    if path is not None:
        return Path(path)
    if export_dir is None:
        raise UserError(f"Give either export_dir or {what}.")
    return Path(export_dir) / f"{conf['output']}.h5"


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


def read_matches(h5: Path | str | h5py.File, name0: str, name1: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Matches (K, 2) int64 [idx0, idx1] and their scores (K,), as hloc's get_matches.

    `h5` may be an open file, so that reading many pairs opens it once."""
    with opened_h5(h5) as fd:
        key, reverse = find_pair(fd, name0, name1)
        group = fd[key]
        dsets = [group.get(k) for k in ("matches0", "matching_scores0")]
        if not all(isinstance(d, h5py.Dataset) for d in dsets):
            raise FormatError(f"Pair ({name0}, {name1}) in {fd.filename} lacks the "
                              "'matches0' / 'matching_scores0' datasets.")
        matches, scores = (d.__array__() for d in dsets)
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1).astype(np.int64)
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores[idx]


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


def read_pairs(path: Path | str) -> list[tuple[str, str]]:
    """Pairs from an hloc pairs file; a malformed line raises FormatError naming file:line."""
    pairs = []
    for lineno, line in text_lines(path):
        tokens = line.split()
        if len(tokens) != 2:
            raise FormatError(
                f"{path}:{lineno}: expected two image names separated by a space, "
                f"got {len(tokens)} token(s): {line.rstrip()!r}"
            )
        pairs.append((tokens[0], tokens[1]))
    return pairs


def pairs_to_retrieval(pairs: Iterable[tuple[str, str]]) -> dict[str, list[str]]:
    """{query: [db, ...]} in file order (hloc's parse_retrieval)."""
    retrieval: dict[str, list[str]] = {}
    for q, r in pairs:
        retrieval.setdefault(q, []).append(r)
    return retrieval


def write_pairs(path: Path | str, pairs: Iterable[tuple[str, str]]) -> None:
    """Write an hloc pairs file atomically, one `name0 name1` per line.

    Names are checked in one pass over the text (its tokens must be the names); only a bad
    file is searched pair by pair, to name the offending pair.
    """
    pairs = list(pairs)
    text = "".join([f"{a} {b}\n" for a, b in pairs])
    if text.split() != [name for pair in pairs for name in pair]:
        a, b = next((a, b) for a, b in pairs if f"{a} {b}".split() != [a, b])
        raise FormatError(
            f"Image names in pairs files must be non-empty strings without spaces: {a!r} {b!r}"
        )
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_top_pairs(pairs: Path | str, ks: Iterable[int]) -> dict[int, Path]:
    """Beside a ranked pairs file, `<stem>-top<k>.txt` with the first k pairs of every query,
    for every k (the pairs that localization with the top k reads)."""
    pairs = Path(pairs)
    retrieval = pairs_to_retrieval(read_pairs(pairs))
    out = {}
    for k in sorted(set(ks)):
        out[k] = pairs.with_name(f"{pairs.stem}-top{k}.txt")
        write_pairs(out[k], [(q, r) for q, ranked in retrieval.items() for r in ranked[:k]])
    return out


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


def read_model(path: Path | str, what: str = "Reference model") -> pycolmap.Reconstruction:
    """A pycolmap.Reconstruction read from a COLMAP model folder (binary or text):
    MissingInputError, UserError for a file, FormatError naming the folder if no model is there
    or its files are not readable."""
    import pycolmap  # here: most readers and writers need no COLMAP

    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{what} {path} does not exist.")
    if not path.is_dir():
        raise UserError(f"{what} {path} is not a folder (a COLMAP model is a folder holding "
                        "cameras, images and points3D .bin or .txt files).")
    try:
        return pycolmap.Reconstruction(path)
    except (ValueError, RuntimeError, MemoryError) as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise FormatError(f"{what} {path} is not a readable COLMAP model: {reason}") from None


def read_model_image_names(path: Path | str, what: str = "Reference model") -> list[str]:
    """Image names of a COLMAP model folder from its images.bin (or images.txt) alone, as
    hloc's `pairs_from_retrieval --db_model` reads them: the other files may be absent.
    User errors name the folder or file."""
    path = Path(path)
    existing_dir(what, path)
    if (path / "images.bin").is_file():
        return _image_names_bin(path / "images.bin", what)
    if (path / "images.txt").is_file():
        return _image_names_txt(path / "images.txt", what)
    raise MissingInputError(f"{what}: {path} holds neither images.bin nor images.txt "
                            "(a COLMAP model folder).")


def _image_names_txt(path: Path, what: str) -> list[str]:
    """Names in a COLMAP images.txt, read as COLMAP reads it: a non-blank, non-comment line
    "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", then its 2D points line, blank when the
    image has none (a model without points)."""
    names, points_line = [], False
    for lineno, line in text_lines(path):
        if points_line:
            points_line = False
        elif line.strip() and not line.startswith("#"):
            fields = line.split(maxsplit=9)
            if len(fields) < 10:
                raise FormatError(f"{what}: {path}:{lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY "
                                  f"TZ CAMERA_ID NAME', got {line.rstrip()!r}")
            names.append(fields[9].strip())
            points_line = True
    return names


def _image_names_bin(path: Path, what: str) -> list[str]:
    """Names in a COLMAP images.bin: per image id (i4), pose (7 f8), camera id (i4), the
    name (NUL-terminated), the 2D point count (u8) and that many (x f8, y f8, point id i8)."""
    data = path.read_bytes()
    names, at = [], 8
    try:
        count = int(np.frombuffer(data, "<u8", 1)[0])
        for _ in range(count):
            at += 64
            end = data.index(b"\0", at)
            names.append(data[at:end].decode())
            num_points = int(np.frombuffer(data, "<u8", 1, end + 1)[0])
            at = end + 9 + 24 * num_points
    except (ValueError, UnicodeDecodeError):
        raise FormatError(f"{what}: {path} is truncated or not a COLMAP images.bin "
                          f"(read {len(names)} image names).") from None
    if at != len(data):
        raise FormatError(f"{what}: {path} is not a COLMAP images.bin ({len(data) - at} bytes "
                          f"after its {len(names)} images).")
    return names


def read_image_list(path: Path | str) -> list[str]:
    """First token of every line of an hloc image list; blank and `#` lines skipped."""
    names = []
    for _, line in text_lines(path):
        line = line.strip()
        if line and not line.startswith("#"):
            names.append(line.split()[0])
    return names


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


class H5Appender:
    """Append items (one group per name, hloc's layout) to an h5 file in place.

    Resumable and safe for concurrent writers: items are buffered and written in batches, each
    under an exclusive `locked` with the file opened and closed around it, so a kill between
    batches leaves a readable file holding every finished batch. New files are created in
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
        if self.path.exists() and not self.overwrite:
            with opened_h5(self.path) as fd:
                self.done = {n for n, keys in h5_items(fd).items() if self.required <= keys}
        elif self.path.exists():
            check_h5_output(None, self.path)
        return self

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
                if name in fd:
                    group = fd[name]
                    complete = isinstance(group, h5py.Group) and self.required <= set(group)
                    if complete and not self.overwrite:
                        continue  # written by a concurrent writer
                    del fd[name]
                group = fd.create_group(name)
                for key, value in datasets.items():
                    dset = group.create_dataset(key, data=value)
                    for k, v in attrs.get(key, {}).items():
                        dset.attrs[k] = v
                self.written += 1
        self.buffer.clear()
        self._last_flush = time.monotonic()


def check_h5_output(flag: str | None, path: Path | str | None,
                    inputs: Sequence[Path | str | None] = ()) -> None:
    """Refuse an h5 output path (appended to in place) that `errors.output_file` refuses, or
    that exists but is not a readable HDF5 file (a text file, a truncated file); the message
    names `flag` if given."""
    if path is None:
        return
    prefix = f"{flag}: " if flag else ""
    output_file(flag or "output", path, inputs)
    if Path(path).exists():
        try:
            with opened_h5(path):
                pass
        except UserError as err:
            raise type(err)(f"{prefix}{str(err).rstrip('.')}; remove it or give another "
                            "output path.") from None
