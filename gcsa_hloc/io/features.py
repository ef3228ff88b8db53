"""hloc's features files: global descriptors (global-feats.h5) and local features (features.h5,
keypoints in hloc's pixel convention), read and checked, or written (hloc-interface.md §1-2)."""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterable, Sequence

import h5py
import numpy as np

from ..errors import FormatError, MissingInputError, UnknownNameError
from .h5 import H5Appender, image_group, list_h5_names, opened_h5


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
            if dset.get_type().get_class() not in (h5py.h5t.FLOAT, h5py.h5t.INTEGER):
                raise FormatError(f"Global descriptor of image {n} in {name2file[n]} must be "
                                  f"numbers, got {dset.dtype}.")
            if dset.shape != shape:
                other_shapes.add(dset.shape)
            elif not other_shapes and len(shape) == 1:
                dset.read(h5py.h5s.ALL, h5py.h5s.ALL, desc[i])
    if other_shapes or len(shape) != 1:
        raise FormatError(
            f"Global descriptors in {', '.join(map(str, paths))} must all be 1-D of one size, "
            f"found shapes {sorted(other_shapes | {shape})}."
        )
    bad = ~np.isfinite(desc).all(1)
    if bad.any():
        n = names[int(np.argmax(bad))]
        raise FormatError(f"The global descriptor of image {n} in {name2file[n]} is not finite "
                          f"(NaN or Inf); {int(bad.sum())} image(s) affected.")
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


def check_keypoints(path: Path, name: str, kp: np.ndarray, size: np.ndarray) -> None:
    """FormatError naming image and file unless keypoints are (N, 2) inside an integer (W, H)
    image (hloc convention, with half a pixel of slack at the borders)."""
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise FormatError(f"Image {name} in {path}: keypoints must be (N, 2), got {kp.shape}.")
    if size.dtype.kind not in "iu" or size.shape != (2,):
        raise FormatError(
            f"Image {name} in {path}: image_size must be integer (W, H), got {size.dtype} "
            f"{size.shape}."
        )
    if len(kp):
        kp = kp.astype(np.float64)
        outside = (kp < -0.5).any(1) | (kp > size[None].astype(np.float64) - 0.5).any(1)
        if outside.any():
            i = int(np.argmax(outside))
            raise FormatError(
                f"Image {name} in {path}: {int(outside.sum())} keypoint(s) outside the "
                f"{size[0]}x{size[1]} image, e.g. #{i} at {kp[i].tolist()}."
            )


def check_features(path: Path, name: str, feats: dict[str, np.ndarray]) -> None:
    """FormatError naming image and file if local features are incomplete or inconsistent:
    `check_keypoints`, plus descriptors (D, N) for the N keypoints."""
    for key in ("keypoints", "descriptors", "image_size"):
        if key not in feats:
            raise FormatError(f"Image {name} in {path} has no '{key}' dataset.")
    check_keypoints(path, name, feats["keypoints"], feats["image_size"])
    desc = feats["descriptors"]
    if desc.ndim != 2 or desc.shape[1] != len(feats["keypoints"]):
        raise FormatError(
            f"Image {name} in {path}: descriptors must be (D, N) with N = "
            f"{len(feats['keypoints'])} keypoints, got {desc.shape}."
        )


def read_keypoints(path: Path, names: Iterable[str]) -> dict[str, tuple[np.ndarray, float]]:
    """{name: (keypoints (N, 2) float64, uncertainty)} read from one open file and checked;
    the uncertainty defaults to 1 when the attribute is missing (as hloc)."""
    out = {}
    with opened_h5(path) as fd:
        for name in names:
            group = image_group(fd, name, ("keypoints", "image_size"))
            dset = group["keypoints"]
            kp = dset[()]
            check_keypoints(path, name, kp, group["image_size"][()])
            out[name] = (kp.astype(np.float64), float(dset.attrs.get("uncertainty", 1.0)))
    return out


def keypoint_counts(path: Path, names: Iterable[str]) -> dict[str, int]:
    """{name: number of keypoints} from the shapes of the `keypoints` datasets (none read), of
    the `names` the file holds (hloc's localization may get a file of the queries alone)."""
    with opened_h5(path) as fd:
        return {n: int(image_group(fd, n, ("keypoints",))["keypoints"].shape[0])
                for n in names if isinstance(fd.get(n), h5py.Group)}


def read_features(path: Path, name: str, hfile: h5py.File | None = None) -> dict[str, np.ndarray]:
    """All datasets of image `name` (descriptors (D, N)), checked with `check_features`."""
    with opened_h5(path if hfile is None else hfile) as fd:
        feats = {k: v[()] for k, v in image_group(fd, name, ()).items()
                 if isinstance(v, h5py.Dataset)}
    check_features(path, name, feats)
    return feats
