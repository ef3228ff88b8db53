"""Readers and writers for hloc's file formats (global/local features, matches, pairs).

The layouts follow hloc 1.5 exactly (see shared/spec/hloc-interface.md), so files written here
are read by hloc's own utilities and the other way round. Every writer goes through
`atomic_path`, so an interrupted step never leaves a half-written file behind.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import h5py
import numpy as np


class FormatError(ValueError):
    """An input file does not follow the expected format; the message names file and line."""


@contextlib.contextmanager
def atomic_path(path: Path | str, copy_existing: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `path` and rename it onto `path` only on success.

    With `copy_existing`, the temporary file starts as a copy of an existing `path`, so that
    appending writers (h5 files that skip what they already hold) stay atomic too.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        if copy_existing and path.exists():
            tmp.write_bytes(path.read_bytes())
        else:
            tmp.unlink()
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def list_h5_names(path: Path | str) -> list[str]:
    """Names of all groups that hold a dataset (hloc's list_h5_names), sorted."""
    names = set()

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            names.add(name.rpartition("/")[0])

    with h5py.File(str(path), "r", libver="latest") as fd:
        fd.visititems(visit)
    return sorted(names)


def read_global_descriptors(
    paths: Path | str | Sequence[Path | str],
    names: Sequence[str] | None = None,
    key: str = "global_descriptor",
) -> tuple[list[str], np.ndarray]:
    """Read (names, float32 (N, D)) from one or several hloc global-feature files.

    As in hloc, a name present in several files is taken from the last one. With `names`, a
    missing name raises a KeyError that names it and the files searched.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    name2file: dict[str, Path] = {}
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"Global descriptor file {p} does not exist.")
        for n in list_h5_names(p):
            name2file[n] = p
    if names is None:
        names = sorted(name2file)
    missing = [n for n in names if n not in name2file]
    if missing:
        raise KeyError(
            f"{len(missing)} image(s) missing from {', '.join(map(str, paths))}, "
            f"e.g. {missing[:3]}"
        )
    handles = {p: h5py.File(str(p), "r", libver="latest") for p in paths}
    try:
        desc = [np.asarray(handles[name2file[n]][n][key], dtype=np.float32) for n in names]
    finally:
        for h in handles.values():
            h.close()
    if not desc:
        return list(names), np.zeros((0, 0), np.float32)
    dims = {d.shape for d in desc}
    if len(dims) != 1 or len(next(iter(dims))) != 1:
        raise FormatError(
            f"Global descriptors in {', '.join(map(str, paths))} must all be 1-D of one size, "
            f"found shapes {sorted(dims)}."
        )
    return list(names), np.stack(desc)


def write_global_descriptors(
    path: Path | str,
    names: Sequence[str],
    descriptors: np.ndarray,
    image_sizes: np.ndarray | None = None,
    as_half: bool = False,
) -> None:
    """Write hloc's global-feats layout: one group per name with `global_descriptor` (D,).

    Existing names in `path` are replaced, others kept; the write is atomic.
    """
    descriptors = np.asarray(descriptors, np.float16 if as_half else np.float32)
    with atomic_path(path, copy_existing=True) as tmp:
        with h5py.File(str(tmp), "a", libver="latest") as fd:
            for i, name in enumerate(names):
                if name in fd:
                    del fd[name]
                grp = fd.create_group(name)
                grp.create_dataset("global_descriptor", data=descriptors[i])
                if image_sizes is not None:
                    grp.create_dataset("image_size", data=np.asarray(image_sizes[i], np.int64))


def read_keypoints(
    path: Path | str, name: str, return_uncertainty: bool = False
) -> np.ndarray | tuple[np.ndarray, float | None]:
    """Keypoints (N, 2) of image `name` in hloc's pixel convention (top-left centre at 0)."""
    with h5py.File(str(path), "r", libver="latest") as fd:
        if name not in fd:
            raise KeyError(f"Image {name} is not in the features file {path}.")
        dset = fd[name]["keypoints"]
        kp = dset.__array__()
        unc = dset.attrs.get("uncertainty")
    if return_uncertainty:
        return kp, (None if unc is None else float(unc))
    return kp


def read_local_features(path: Path | str, name: str) -> dict[str, np.ndarray]:
    """All datasets of image `name` in an hloc features file, descriptors as stored (D, N)."""
    with h5py.File(str(path), "r", libver="latest") as fd:
        if name not in fd:
            raise KeyError(f"Image {name} is not in the features file {path}.")
        return {k: v.__array__() for k, v in fd[name].items()}


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key."""
    return names_to_pair(name0, name1, separator="_")


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of (name0, name1) in an open matches file and whether it is stored reversed."""
    for key, reverse in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if key in hfile:
            return key, reverse
    raise KeyError(f"Pair ({name0}, {name1}) is not in the matches file {hfile.filename}.")


def output_path(path: Path | str | None, export_dir: Path | str | None, conf: dict, what: str
                ) -> Path:
    """hloc's output resolution: `path` if given, else export_dir/<conf["output"]>.h5."""
    if path is not None:
        return Path(path)
    if export_dir is None:
        raise ValueError(f"Give either export_dir or {what}.")
    return Path(export_dir) / f"{conf['output']}.h5"


@contextlib.contextmanager
def opened_h5(h5: Path | str | h5py.File) -> Iterator[h5py.File]:
    """An HDF5 file for reading: `h5` itself if already open (left open), else opened here."""
    if isinstance(h5, h5py.File):
        yield h5
    else:
        with h5py.File(str(h5), "r", libver="latest") as fd:
            yield fd


def read_matches(h5: Path | str | h5py.File, name0: str, name1: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Matches (K, 2) int64 [idx0, idx1] and their scores (K,), as hloc's get_matches.

    `h5` may be an open file, so that reading many pairs opens it once."""
    with opened_h5(h5) as fd:
        key, reverse = find_pair(fd, name0, name1)
        matches = fd[key]["matches0"].__array__()
        scores = fd[key]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1).astype(np.int64)
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores[idx]


def read_pairs(path: Path | str) -> list[tuple[str, str]]:
    """Pairs from an hloc pairs file; a malformed line raises FormatError naming file:line."""
    pairs = []
    with open(path, "r") as fd:
        for lineno, line in enumerate(fd, 1):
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
    """Write an hloc pairs file atomically, one `name0 name1` per line."""
    lines = []
    for a, b in pairs:
        if any(c.isspace() for c in a + b):
            raise FormatError(f"Image names in pairs files cannot contain spaces: {a!r} {b!r}")
        lines.append(f"{a} {b}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + ("\n" if lines else ""))


def read_image_list(path: Path | str) -> list[str]:
    """First token of every line of an hloc image list; blank and `#` lines skipped."""
    names = []
    with open(path, "r") as fd:
        for line in fd:
            line = line.strip()
            if line and not line.startswith("#"):
                names.append(line.split()[0])
    return names
