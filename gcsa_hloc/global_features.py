"""The default global descriptor: VLAD over the local descriptors of a features.h5 (offline).

A k-means vocabulary (deterministic seed) is fitted on the local descriptors of the map images
and saved beside the output (`<output stem>-vocab.npz`), so that query images computed later
reuse it. Per image: hard-assign each descriptor to its nearest centre, sum the residuals per
centre, L2-normalise every centre's block (intra-normalisation), apply signed power
normalisation and L2-normalise the whole vector. With 64 centres and 128-D ALIKED/DISK
descriptors that is 8192-D, the size of hloc's NetVLAD/MegaLoc files (4096 / 8448).

The output is hloc's global-feats file (`global_descriptor` (D,), L2-normalised), so any hloc
global descriptor file (NetVLAD, MegaLoc, ...) can replace it downstream. Where hloc is
importable, its global confs (`netvlad`, `megaloc`, ...) are delegated to hloc.

k-means and the aggregation run on `device` (`--device`; default CUDA when available); the
k-means++ draws come from a CPU generator on every device, so the seed picks the same starts.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import logger
from .backends import (check_known_conf, hloc_module, resolve_conf, resolve_device,
                       running_hloc)
from .errors import (FormatError, MissingInputError, UnknownNameError, UserError, command,
                     existing_dir, existing_file, output_dir, output_file, positive)
from .io import (H5Appender, atomic_path, check_h5_output, list_h5_names, opened_h5, output_path,
                 read_features, read_npz)
from .retrieval import parse_names

confs = {
    "vlad": {
        "output": "global-feats-vlad",
        "num_clusters": 64,
        "max_fit_descriptors": 200_000,  # k-means sample size
        "iterations": 30,
        "power": 0.5,  # signed power normalisation exponent (1 = none)
        "seed": 0,
        "batch_size": 256,  # images aggregated at once
    },
}
DEFAULT_CONF = "vlad"
DEFAULT_FIT_PREFIX = "map/"  # LaMAR map session


def check_conf(conf: str | dict, flag: str | None = None) -> None:
    """Refuse a global descriptor conf that is neither ours nor hloc's (where hloc is
    importable); the UnknownNameError names `flag` (if given) and the known confs."""
    check_known_conf(conf, confs, "extract_features", "global descriptor", flag, is_ours)


def is_ours(conf: dict) -> bool:
    """Whether a global descriptor conf dict is run here (VLAD), not by hloc."""
    return "num_clusters" in conf


def vocabulary_path(global_path: Path) -> Path:
    """Where the vocabulary of a global-feats file is kept."""
    global_path = Path(global_path)
    return global_path.with_name(f"{global_path.stem}-vocab.npz")


def kmeans(x: torch.Tensor, k: int, iterations: int, seed: int) -> torch.Tensor:
    """Centres (k, D) of `x` (N, D): k-means++ seeding then Lloyd iterations, deterministic.

    An empty cluster is re-seeded with the point farthest from its centre. Runs on the device
    of `x`; the random draws are made on the CPU (the same on every device).
    """
    if len(x) < k:
        raise UserError(f"k-means needs at least {k} descriptors, got {len(x)}: fit on more "
                        "images or use fewer clusters (num_clusters).")
    gen = torch.Generator().manual_seed(seed)
    centres = x.new_empty((k, x.shape[1]))
    centres[0] = x[torch.randint(len(x), (1,), generator=gen).to(x.device)]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for i in range(1, k):
        idx = torch.multinomial(d2.clamp(min=0).cpu() + 1e-12, 1, generator=gen)
        centres[i] = x[idx.to(x.device)]
        d2 = torch.minimum(d2, ((x - centres[i]) ** 2).sum(1))
    for _ in range(iterations):
        assign, dist = assign_clusters(x, centres)
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        new = sums / counts.clamp(min=1)[:, None].to(x)
        empty = torch.nonzero(counts == 0)[:, 0]
        if len(empty):
            far = torch.topk(dist, len(empty)).indices
            new[empty] = x[far]
        if torch.allclose(new, centres):
            break
        centres = new
    return centres


def assign_clusters(x: torch.Tensor, centres: torch.Tensor, chunk: int = 65536
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centre (N,) and squared distance (N,) of each row of `x`, in chunks."""
    c2 = (centres ** 2).sum(1)
    idx, dist = [], []
    for s in range(0, len(x), chunk):
        xs = x[s:s + chunk]
        d = (xs ** 2).sum(1, keepdim=True) - 2 * xs @ centres.T + c2[None]
        m = d.min(1)
        idx.append(m.indices)
        dist.append(m.values.clamp(min=0))
    return torch.cat(idx), torch.cat(dist)


def vlad(descriptors: Sequence[torch.Tensor], centres: torch.Tensor, power: float = 0.5
         ) -> torch.Tensor:
    """VLAD vectors (B, K*D), L2-normalised, of B images' local descriptors (N_i, D) each,
    computed on the device of `centres`."""
    k, d = centres.shape
    owner = torch.cat([torch.full((len(x),), i, dtype=torch.long, device=centres.device)
                       for i, x in enumerate(descriptors)])
    x = torch.cat(list(descriptors)).to(centres)
    assign, _ = assign_clusters(x, centres)
    residuals = x - centres[assign]
    agg = centres.new_zeros((len(descriptors) * k, d)).index_add_(0, owner * k + assign, residuals)
    agg = F.normalize(agg.view(len(descriptors), k, d), dim=2)  # intra-normalisation
    agg = agg.flatten(1)
    agg = agg.sign() * agg.abs().pow(power)
    return F.normalize(agg, dim=1)


def _descriptors(features: Path, fd: h5py.File, name: str) -> torch.Tensor:
    """Local descriptors (N, D) float32 of an image."""
    return torch.from_numpy(read_features(features, name, fd)["descriptors"].T.astype(np.float32))


def fit_vocabulary(features: Path, names: Sequence[str], conf: dict, device: torch.device
                   ) -> np.ndarray:
    """k-means centres (K, D) float32 on a deterministic sample of the images' descriptors,
    fitted on `device`."""
    per_image = max(1, int(np.ceil(conf["max_fit_descriptors"] / max(len(names), 1))))
    rng = np.random.default_rng(conf["seed"])
    sample = []
    with opened_h5(features) as fd:
        for name in tqdm(names, desc="vocabulary sample", smoothing=0.1):
            desc = _descriptors(features, fd, name)
            if len(desc) > per_image:
                desc = desc[np.sort(rng.choice(len(desc), per_image, replace=False))]
            sample.append(desc)
    x = torch.cat(sample).to(device)
    logger.info("Fitting a %d-word vocabulary on %d descriptors of %d images.",
                conf["num_clusters"], len(x), len(names))
    return kmeans(x, conf["num_clusters"], conf["iterations"], conf["seed"]).cpu().numpy()


def read_vocabulary(path: Path) -> np.ndarray:
    """The centres (K, D) of a saved vocabulary; FormatError naming the file if it is not one."""
    centres = read_npz(path, "vocabulary").get("centres")
    if centres is None or centres.ndim != 2 or not len(centres):
        raise FormatError(f"The vocabulary {path} has no 'centres' array of shape (K, D).")
    return centres


def load_or_fit_vocabulary(path: Path, features: Path, fit_names: Sequence[str], conf: dict,
                           device: torch.device) -> np.ndarray:
    """The vocabulary saved at `path`, fitting (on `device`) and saving it first if it does
    not exist."""
    if path.exists():
        centres = read_vocabulary(path)
        logger.info("Reusing the vocabulary %s (%d words).", path, len(centres))
        return centres
    if not fit_names:
        raise UserError(
            f"No images to fit the VLAD vocabulary on (and no vocabulary at {path}); give "
            "fit_list or a fit_prefix matching the map images."
        )
    centres = fit_vocabulary(features, fit_names, conf, device)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fd:
            np.savez(fd, centres=centres, seed=conf["seed"], fit_names=np.asarray(fit_names))
    return centres


def main(
    conf: str | dict,
    features: Path | None,
    export_dir: Path | None = None,
    image_list: Path | Sequence[str] | None = None,
    global_path: Path | None = None,
    fit_list: Path | Sequence[str] | None = None,
    fit_prefix: str | Sequence[str] | None = None,
    vocabulary: Path | None = None,
    overwrite: bool = False,
    as_half: bool = False,
    image_dir: Path | None = None,
    device: str | torch.device | None = None,
) -> Path:
    """Write VLAD global descriptors of the images in `features` to an hloc global-feats file.

    `image_list` selects the images to describe (default: all in `features`), `fit_prefix`
    (which beats `fit_list`, as in hloc's parse_names) the images the vocabulary is fitted on
    (default: names starting with `map/`) if `vocabulary` (default `<global stem>-vocab.npz`)
    does not exist yet. Images already in
    the output are skipped unless `overwrite`. An hloc conf name (e.g. `netvlad`) runs hloc's
    extractor on `image_dir` instead. Conf, device, paths and image names are checked before
    any descriptor is computed; k-means and VLAD run on `device`.
    """
    conf, theirs = resolve_conf(conf, confs, "extract_features", "global descriptor", is_ours)
    dev = resolve_device(device)
    if theirs:
        hloc = hloc_module("extract_features")
        if image_dir is None:
            raise UserError("hloc's global extractors need image_dir.")
        with running_hloc("extract_features", conf):
            return Path(hloc.main(conf, Path(image_dir), export_dir, as_half=as_half,
                                  image_list=image_list, feature_path=global_path,
                                  overwrite=overwrite))
    if features is None or not Path(features).exists():
        raise MissingInputError(f"Local features file {features} does not exist.")
    features = Path(features)
    global_path = output_path(global_path, export_dir, conf, "global_path")
    vocab_file = Path(vocabulary) if vocabulary is not None else vocabulary_path(global_path)
    check_h5_output("global_path", global_path, [features, vocabulary, *(
        p for p in (image_list, fit_list) if isinstance(p, (str, Path)))])
    all_names = list_h5_names(features)
    names = parse_names(None, image_list, all_names, "image")
    absent = sorted(set(names) - set(all_names))
    if absent:
        raise UnknownNameError(
            f"{len(absent)} image(s) are not in the features file {features}, e.g. {absent[:3]}")
    if fit_prefix is None and fit_list is None:
        fit_prefix = DEFAULT_FIT_PREFIX
    try:
        fit_names = parse_names(fit_prefix, fit_list, all_names, "fit")
    except UnknownNameError:
        fit_names = []  # no image with the prefix: an existing vocabulary needs none
    absent = sorted(set(fit_names) - set(all_names))
    if absent:
        raise UnknownNameError(f"{len(absent)} vocabulary image(s) are not in the features "
                               f"file {features}, e.g. {absent[:3]}")
    dtype = np.float16 if as_half else np.float32
    with H5Appender(global_path, ("global_descriptor",), overwrite=overwrite) as output:
        todo = [n for n in names if n not in output.done]
        if not todo:
            logger.info("All %d images already in %s.", len(names), global_path)
            return global_path
        centres = torch.from_numpy(load_or_fit_vocabulary(vocab_file, features, fit_names, conf,
                                                          dev)).to(dev)
        with opened_h5(features) as fd:
            for s in tqdm(range(0, len(todo), conf["batch_size"]), desc="vlad", smoothing=0.1):
                batch = todo[s:s + conf["batch_size"]]
                feats = [read_features(features, n, fd) for n in batch]
                dims = {f["descriptors"].shape[0] for f in feats}
                if dims != {centres.shape[1]}:
                    raise FormatError(
                        f"Descriptors in {features} have dimension(s) {sorted(dims)}, the "
                        f"vocabulary {vocab_file} has {centres.shape[1]}."
                    )
                desc = [torch.from_numpy(f["descriptors"].T.astype(np.float32)) for f in feats]
                vecs = vlad(desc, centres, conf["power"]).cpu().numpy()
                for name, vec, f in zip(batch, vecs, feats):
                    output.add(name, {"global_descriptor": vec.astype(dtype),
                                      "image_size": np.asarray(f["image_size"], np.int64)})
    logger.info("Wrote %d VLAD descriptors (%d-D) to %s.", len(todo), len(vec), global_path)
    return global_path


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.global_features`; bad input exits with one line."""
    parser = argparse.ArgumentParser(description="VLAD global descriptors into an hloc h5 file.")
    parser.add_argument("--features", type=Path, help="local features h5 (our VLAD conf)")
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--global_path", type=Path)
    parser.add_argument("--conf", default=DEFAULT_CONF,
                        help=f"one of {sorted(confs)} (or an hloc conf name if hloc is installed)")
    parser.add_argument("--image_list", type=Path)
    parser.add_argument("--fit_list", type=Path)
    parser.add_argument("--fit_prefix", nargs="+", help=f"default: {DEFAULT_FIT_PREFIX}")
    parser.add_argument("--vocabulary", type=Path,
                        help="vocabulary .npz: read if it exists, else fitted and written there")
    parser.add_argument("--num_clusters", type=int)
    parser.add_argument("--image_dir", type=Path, help="images, for hloc's global confs")
    parser.add_argument("--as_half", action="store_true")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda if available)")
    args = parser.parse_args(argv)
    if args.export_dir is None and args.global_path is None:
        parser.error("give --export_dir or --global_path")
    check_conf(args.conf, "--conf")
    resolve_device(args.device)
    ours = args.conf in confs
    if ours and args.features is None:
        parser.error(f"--conf {args.conf} needs --features")
    if not ours and args.image_dir is None:
        parser.error(f"--conf {args.conf} (hloc's) needs --image_dir")
    positive("--num_clusters", args.num_clusters)
    existing_file("--features", args.features)
    existing_dir("--image_dir", args.image_dir)
    existing_file("--image_list", args.image_list)
    existing_file("--fit_list", args.fit_list)
    inputs = [args.features, args.image_list, args.fit_list, args.image_dir]
    output_dir("--export_dir", args.export_dir, inputs)
    check_h5_output("--global_path", args.global_path, [*inputs, args.vocabulary])
    if args.vocabulary is not None:
        if args.vocabulary.exists():
            existing_file("--vocabulary", args.vocabulary)
            read_vocabulary(args.vocabulary)
        else:
            output_file("--vocabulary", args.vocabulary, inputs)
    conf = args.conf
    if ours and args.num_clusters is not None:
        conf = {**confs[conf], "num_clusters": args.num_clusters}
    return main(conf, args.features, args.export_dir, args.image_list, args.global_path,
                args.fit_list, args.fit_prefix, args.vocabulary, args.overwrite, args.as_half,
                args.image_dir, args.device)


if __name__ == "__main__":
    cli()
