"""hloc's matches files (matches.h5): pair keys, the matches of one pair, all matches of many
pairs at once (hloc-interface.md §3)."""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import h5py
import numpy as np

from ..errors import FormatError, UnknownNameError
from .h5 import opened_h5


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key."""
    return names_to_pair(name0, name1, separator="_")


def _pair_keys(name0: str, name1: str) -> Iterator[tuple[str, bool]]:
    """hloc's possible keys of pair (name0, name1) and whether each is stored reversed: the
    current ones first, then the legacy ones (built only when asked for)."""
    yield names_to_pair(name0, name1), False
    yield names_to_pair(name1, name0), True
    yield names_to_pair_old(name0, name1), False
    yield names_to_pair_old(name1, name0), True


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of (name0, name1) in an open matches file and whether it is stored reversed;
    UnknownNameError naming the pair and the file if it is not there."""
    for key, reverse in _pair_keys(name0, name1):
        if key in hfile:
            return key, reverse
    raise UnknownNameError(
        f"Pair ({name0}, {name1}) is not in the matches file {hfile.filename}.")


def _as_matches(matches0: np.ndarray, scores0: np.ndarray, reverse: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """hloc's (K, 2) [idx0, idx1] matches and their scores from a pair's datasets."""
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1).astype(np.int64)
    if reverse:
        matches = np.flip(matches, -1).copy()
    return matches, scores0[idx]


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
        matches, scores = (d[()] for d in dsets)
    return _as_matches(matches, scores, reverse)


def _read_dataset(fd: h5py.File, path: str) -> np.ndarray | None:
    """The dataset at `path` of an open file, or None where there is none (or no dataset):
    through h5py's low-level API, which is cheaper per dataset than `group.get` + `[()]` (it
    matters for the tens of thousands of label pairs `read_matches_flat` reads)."""
    try:
        dset = h5py.h5d.open(fd.id, path.encode())
    except (KeyError, ValueError, TypeError):
        return None
    out = np.empty(dset.shape, dset.dtype)
    if out.size:  # HDF5 reads no empty selection
        dset.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


def _read_pair_fast(fd: h5py.File, name0: str, name1: str
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """`read_matches` of a pair under hloc's current key (either orientation), None where it
    needs the slow path (a legacy key, a missing pair or dataset: that path names it)."""
    for key, reverse in itertools.islice(_pair_keys(name0, name1), 2):
        matches = _read_dataset(fd, f"{key}/matches0")
        if matches is not None:
            scores = _read_dataset(fd, f"{key}/matching_scores0")
            return None if scores is None else _as_matches(matches, scores, reverse)
    return None


Held = Mapping[str, tuple[np.ndarray, np.ndarray]]  # matches in memory: key -> (matches0, scores0)


def _held_pair(held: Held, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """`read_matches` of a pair from matches held in memory (either orientation)."""
    for key, reverse in itertools.islice(_pair_keys(name0, name1), 2):
        if key in held:
            return _as_matches(*held[key], reverse)
    raise UnknownNameError(f"Pair ({name0}, {name1}) is not among the matches held in memory.")


def read_matches_flat(matches: Path | Held, pairs: Sequence[tuple[str, str]],
                      min_score: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All matches of `pairs` concatenated: pair index (T,), idx0 (T,), idx1 (T,), scores (T,).

    `matches`: a matches file (read through one open handle), or matches held in memory as a
    file would hold them, (matches0, scores0) by hloc's pair key (`matching.match_pairs`).
    Orientation follows each pair as given (reversed keys are flipped, as hloc's get_matches);
    UnknownNameError (a KeyError) naming a pair that is missing.
    """
    if not pairs:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, np.zeros(0, np.float32)
    if isinstance(matches, Mapping):
        return _concatenated(pairs, lambda a, b: _held_pair(matches, a, b), min_score)
    with opened_h5(matches) as fd:
        return _concatenated(
            pairs, lambda a, b: _read_pair_fast(fd, a, b) or read_matches(fd, a, b), min_score)


def _concatenated(pairs: Sequence[tuple[str, str]],
                  read: Callable[[str, str], tuple[np.ndarray, np.ndarray]],
                  min_score: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`read_matches_flat` of the pairs, each read by `read(name0, name1)` -> (K, 2), (K,)."""
    owner, idx0, idx1, scores = [], [], [], []
    for i, (a, b) in enumerate(pairs):
        m, s = read(a, b)
        if min_score is not None:
            m, s = m[s >= min_score], s[s >= min_score]
        owner.append(np.full(len(m), i, np.int64))
        idx0.append(m[:, 0])
        idx1.append(m[:, 1])
        scores.append(s.astype(np.float32))
    return tuple(np.concatenate(x) for x in (owner, idx0, idx1, scores))
