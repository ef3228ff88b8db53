"""Match the local features of a pairs file into hloc's matches.h5 (LightGlue, or fast MNN).

Layout as hloc 1.5's `match_features`: one group per pair at `names_to_pair(a, b)`
with `matches0` int16 (N_a,) (index into b's keypoints or -1) and `matching_scores0` float16.
(a, b) and (b, a) are matched once; pairs already in the output (either orientation) are
skipped.

Matchers:
- `aliked+lightglue-fast` (default), `aliked+lightglue`, `disk+lightglue`: LightGlue, one pair
  at a time, on the CPU one pair per torch thread (`threads.spread_items`: faster than each
  pair on all threads, and the matches equal a 1-thread run's). The `-fast` conf stops and
  prunes earlier (depth / width confidence 0.9 / 0.95 instead of LightGlue's 0.95 / 0.99).
  Pairs are not batched: batching is no faster on a CPU and turns off LightGlue's adaptive
  depth and width, which is what makes it fast (docs/performance.md).
- `mnn`: mutual nearest neighbours of the (cosine) descriptor similarities with a ratio test
  and a minimum similarity, batched over pairs in torch (pairs of similar keypoint counts
  together, `batch_order`; on the CPU one batch per torch thread); ~100x faster than LightGlue
  on CPU, meant for labelling many candidate pairs (ground_truth.py).
Where hloc is importable, its matcher confs (e.g. `superglue`, `NN-mutual`) are delegated to
hloc. A name of ours means our conf whether or not hloc is installed (`mnn` always works): hloc's
confs of the names we define too are `hloc:aliked+lightglue` and `hloc:disk+lightglue`.

Both matchers run on `device` (`--device`; default CUDA when available). Under torchrun each
rank matches its share of the pending pairs (whole mnn batches, so results equal one
process's) and rank 0 merges the shares into the matches file (`gcsa_hloc.distributed`).
"""
from __future__ import annotations

import argparse
import contextlib
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .backends import (check_known_conf, hloc_module, hloc_names, lightglue_module,
                       resolve_conf, resolve_device, running_hloc)
from .distributed import h5_share, init_distributed, on_first_rank, rank_note
from .errors import (FormatError, MissingInputError, UnknownNameError, UserError, command,
                     existing_file, output_dir)
from .io import (check_h5_output, keypoint_counts, list_h5_names, names_to_pair,
                 names_to_pair_old, opened_h5, read_features, read_pairs, unique_pairs)
from .threads import network_time, spread_items

confs = {
    "aliked+lightglue": {
        "output": "matches-aliked-lightglue",
        "model": {
            "name": "lightglue",
            "features": "aliked",
            "depth_confidence": 0.95,
            "width_confidence": 0.99,
            "filter_threshold": 0.1,
        },
    },
    # the default: LightGlue stops and prunes earlier, ~0.75x the time on a CPU, localization
    # recall the same within its seed spread (docs/performance.md, "Levers")
    "aliked+lightglue-fast": {
        "output": "matches-aliked-lightglue-fast",
        "model": {
            "name": "lightglue",
            "features": "aliked",
            "depth_confidence": 0.9,
            "width_confidence": 0.95,
            "filter_threshold": 0.1,
        },
    },
    "disk+lightglue": {
        "output": "matches-disk-lightglue",
        "model": {
            "name": "lightglue",
            "features": "disk",
            "depth_confidence": 0.95,
            "width_confidence": 0.99,
            "filter_threshold": 0.1,
        },
    },
    "mnn": {
        "output": "matches-mnn",
        "model": {"name": "mnn", "ratio_threshold": 0.95, "min_similarity": 0.5, "batch_size": 32},
    },
}
DEFAULT_CONF = "aliked+lightglue-fast"
REQUIRED = ("matches0", "matching_scores0")  # datasets of a complete item
MATCHERS = ("lightglue", "mnn")


def check_conf(conf: str | dict, flag: str | None = None) -> None:
    """Refuse a matcher conf that is neither ours nor hloc's (where hloc is importable); the
    UnknownNameError names `flag` (if given) and the known confs. Builds no model."""
    check_known_conf(conf, confs, "match_features", "matcher", flag, is_ours)


def is_ours(conf: dict) -> bool:
    """Whether a matcher conf dict is run here (not by hloc)."""
    return conf.get("model", {}).get("name") in MATCHERS


def resolve(conf: str | dict) -> tuple[dict, bool]:
    """(conf dict, whether hloc runs it) of a matcher conf name or dict (`check_conf`)."""
    return resolve_conf(conf, confs, "match_features", "matcher", is_ours)


def names() -> list[str]:
    """Every matcher conf name: ours, then hloc's where importable (`hloc:<name>` for the
    names we define too)."""
    return [*confs, *hloc_names(confs, "match_features")]


class FeatureCache:
    """Local features of images by name from one or more open h5 files, LRU-cached tensors."""

    def __init__(self, paths: Sequence[Path], maxsize: int = 2048):
        self.paths = [Path(p) for p in paths]
        self._stack = contextlib.ExitStack()
        self.files = [self._stack.enter_context(opened_h5(p)) for p in self.paths]
        self.maxsize = maxsize
        self.cache: OrderedDict[tuple[int, str], dict[str, torch.Tensor]] = OrderedDict()

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> FeatureCache:
        return self

    def __exit__(self, *args) -> None:
        self.close()

    def get(self, name: str, file_index: int = 0) -> dict[str, torch.Tensor]:
        """keypoints (N, 2), descriptors (N, D), image_size (2,) float32 tensors of `name`."""
        key = (file_index, name)
        if key in self.cache:
            self.cache.move_to_end(key)
            return self.cache[key]
        feats = read_features(self.paths[file_index], name, self.files[file_index])
        out = {
            "keypoints": torch.from_numpy(feats["keypoints"].astype(np.float32)),
            "descriptors": torch.from_numpy(feats["descriptors"].T.astype(np.float32)),
            "image_size": torch.from_numpy(feats["image_size"].astype(np.float32)),
        }
        self.cache[key] = out
        if len(self.cache) > self.maxsize:
            self.cache.popitem(last=False)
        return out


def pending_pairs(pairs: Sequence[tuple[str, str]], done: set[str]) -> list[tuple[str, str]]:
    """Unique unordered pairs (first orientation kept) whose matches are not in `done` (the
    complete items of a matches file) under any of hloc's keys."""
    return [(a, b) for a, b in unique_pairs(pairs)
            if not any(k in done for k in (names_to_pair(a, b), names_to_pair(b, a),
                                           names_to_pair_old(a, b), names_to_pair_old(b, a)))]


def batch_order(model_conf: dict, pairs: Sequence[tuple[str, str]], features: Path,
                features_ref: Path) -> Callable[[tuple[str, str]], tuple] | None:
    """Sort key of the pending pairs: for mnn, the keypoint counts of both images first, so
    that the pairs of a batch pad to nearly their own sizes (name order padded every batch to
    about twice its work); None (name order) for LightGlue, which matches one pair at a time."""
    if batch_size(model_conf) == 1:
        return None
    if features_ref == features:
        counts0 = counts1 = keypoint_counts(features, {n for pair in pairs for n in pair})
    else:
        counts0 = keypoint_counts(features, {a for a, _ in pairs})
        counts1 = keypoint_counts(features_ref, {b for _, b in pairs})
    return lambda pair: (counts0[pair[0]], counts1[pair[1]], pair)


def check_names(pairs: Sequence[tuple[str, str]], features: Path, features_ref: Path) -> None:
    """UnknownNameError (a KeyError) naming the images of the pairs that are absent from the
    feature files."""
    have0 = set(list_h5_names(features))
    have1 = have0 if features_ref == features else set(list_h5_names(features_ref))
    for names, have, path in (({a for a, _ in pairs}, have0, features),
                              ({b for _, b in pairs}, have1, features_ref)):
        missing = sorted(names - have)
        if missing:
            raise UnknownNameError(
                f"{len(missing)} image(s) of the pairs are not in the features file {path}, "
                f"e.g. {missing[:3]}"
            )


class LightGlueMatcher:
    """LightGlue on one pair at a time on `device`; returns matches0 (N0,) and scores0 (N0,)
    numpy."""

    def __init__(self, conf: dict, device: torch.device):
        kwargs = {k: v for k, v in conf.items() if k != "name"}
        self.device = device
        self.model = lightglue_module().LightGlue(**kwargs).eval().to(device)
        self.input_dim = self.model.conf.input_dim

    @torch.no_grad()
    def __call__(self, f0: dict, f1: dict) -> tuple[np.ndarray, np.ndarray]:
        for f in (f0, f1):
            if f["descriptors"].shape[1] != self.input_dim:
                raise FormatError(
                    f"LightGlue({self.model.conf.weights}) needs {self.input_dim}-D descriptors, "
                    f"got {f['descriptors'].shape[1]}-D."
                )
        data = {k: {n: t[None].to(self.device) for n, t in f.items()} for k, f in
                (("image0", f0), ("image1", f1))}
        with network_time():  # up to the copies to the CPU, which wait for a GPU's work
            pred = self.model(data)
            matches0, scores0 = pred["matches0"][0].cpu(), pred["matching_scores0"][0].cpu()
        return matches0.numpy(), scores0.numpy()


def _pad(tensors: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-pad (N_i, D) tensors into (B, max N, D) plus a validity mask (B, max N)."""
    lengths = torch.tensor([len(t) for t in tensors])
    n = max(1, int(lengths.max()))
    out = torch.nn.utils.rnn.pad_sequence(list(tensors), batch_first=True)
    out = torch.nn.functional.pad(out, (0, 0, 0, n - out.shape[1]))  # all empty: one zero row
    return out, torch.arange(n)[None] < lengths[:, None]


@torch.no_grad()
def mutual_nn(desc0: torch.Tensor, desc1: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor,
              ratio_threshold: float | None, min_similarity: float | None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched mutual nearest neighbours of L2-normalised descriptors (B, N0, D) / (B, N1, D).

    A match must be mutual, have cosine similarity >= `min_similarity` and a distance ratio
    (nearest / second nearest, Lowe) <= `ratio_threshold`. Returns matches0 (B, N0) with -1 and
    scores0 (B, N0) = the similarity clipped to [0, 1] (0 where unmatched).
    """
    desc0 = torch.nn.functional.normalize(desc0, dim=-1)
    desc1 = torch.nn.functional.normalize(desc1, dim=-1)
    sim = desc0 @ desc1.transpose(1, 2)
    sim[~mask0] = -2.0  # padded rows, then columns: writes only those (a mask over all is 16x)
    sim.transpose(1, 2)[~mask1] = -2.0
    k = min(2, sim.shape[2])
    top = sim.topk(k, dim=2)
    nn01 = top.indices[..., 0]
    best = top.values[..., 0]
    nn10 = sim.max(dim=1).indices  # argmax's first-maximum rule, 3x faster over dim 1
    arange = torch.arange(sim.shape[1], device=sim.device)[None]
    ok = mask0 & (best > -2.0) & (nn10.gather(1, nn01) == arange)
    if ratio_threshold is not None and k == 2:
        second = top.values[..., 1]
        d1 = (2 - 2 * best).clamp(min=0).sqrt()
        d2 = (2 - 2 * second).clamp(min=0).sqrt()
        ok &= (second <= -2.0) | (d1 <= ratio_threshold * d2)
    if min_similarity is not None:
        ok &= best >= min_similarity
    matches0 = torch.where(ok, nn01, torch.full_like(nn01, -1))
    scores0 = torch.where(ok, best.clamp(0, 1), torch.zeros_like(best))
    return matches0, scores0


def batch_size(model_conf: dict) -> int:
    """Pairs matched at once: the mnn conf's batch (32 by default), LightGlue one by one."""
    return model_conf.get("batch_size", 32) if model_conf["name"] == "mnn" else 1


def _iter_matches(conf: dict, pairs: list[tuple[str, str]], cache: FeatureCache, ref_index: int,
                  device: torch.device) -> Iterator[tuple[str, str, np.ndarray, np.ndarray]]:
    """(a, b, matches0, scores0) for every pair, with the matcher of `conf['model']` on
    `device`."""
    model_conf = conf["model"]
    if not pairs:
        return  # an idle rank builds no model
    if model_conf["name"] == "lightglue":
        matcher = LightGlueMatcher(model_conf, device)
        inputs = ((cache.get(a, 0), cache.get(b, ref_index)) for a, b in pairs)
        outputs = spread_items(lambda f: matcher(*f), inputs, device)
        for (a, b), (m, s) in zip(pairs, tqdm(outputs, "lightglue", len(pairs), smoothing=0.1)):
            yield a, b, m, s
        return
    bs = batch_size(model_conf)

    def match_batch(batch: tuple[list, list, list]) -> list[tuple]:
        """A batch (pairs, features of their first and second images) -> (a, b, matches0,
        scores0) per pair."""
        names, f0, f1 = batch
        d0, m0 = _pad([f["descriptors"] for f in f0])
        d1, m1 = _pad([f["descriptors"] for f in f1])
        matches0, scores0 = mutual_nn(d0.to(device), d1.to(device), m0.to(device), m1.to(device),
                                      model_conf.get("ratio_threshold"),
                                      model_conf.get("min_similarity"))
        matches0, scores0 = matches0.cpu().numpy(), scores0.cpu().numpy()
        return [(a, b, matches0[i, :len(f["keypoints"])], scores0[i, :len(f["keypoints"])])
                for i, ((a, b), f) in enumerate(zip(names, f0))]

    # features are read on this thread; on the CPU each batch runs whole on one torch thread
    # (`spread_items`), 1.3x faster than its ops split over the threads, the same matches
    batches = ((pairs[s:s + bs], [cache.get(a, 0) for a, _ in pairs[s:s + bs]],
                [cache.get(b, ref_index) for _, b in pairs[s:s + bs]])
               for s in range(0, len(pairs), bs))
    with tqdm(total=len(pairs), desc="mnn", smoothing=0.1) as bar:
        for matched in spread_items(match_batch, batches, device):
            yield from matched
            bar.update(len(matched))


def _stored(matches0: np.ndarray, scores0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pair's matches as a matches file stores them: int16 matches0, float16 scores0."""
    return matches0.astype(np.int16), scores0.astype(np.float16)


def match_pairs(conf: str | dict, pairs: Sequence[tuple[str, str]], features: Path,
                device: str | torch.device | None = None
                ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """What `main` would write for `pairs` with a conf of ours, held in memory instead:
    (matches0, scores0) by pair key, stored types, the same batches. For matches read once
    right away (the mnn labels: writing and reading back their file costs about what matching
    them does); one process, nothing resumable."""
    conf, theirs = resolve(conf)
    if theirs:
        raise UserError(f"hloc's matcher conf {conf.get('output')} writes a matches file: "
                        "use matching.main.")
    features = Path(features)
    check_names(pairs, features, features)
    todo = sorted(unique_pairs(pairs), key=batch_order(conf["model"], pairs, features, features))
    logger.info("Matching %d pairs with %s (gcsa_hloc's conf) in memory.", len(todo),
                conf["model"]["name"])
    with FeatureCache([features]) as cache:
        return {names_to_pair(a, b): _stored(m0, s0) for a, b, m0, s0 in
                _iter_matches(conf, todo, cache, 0, resolve_device(device))}


def main(
    conf: str | dict,
    pairs: Path,
    features: Path,
    export_dir: Path | None = None,
    matches: Path | None = None,
    features_ref: Path | None = None,
    overwrite: bool = False,
    device: str | torch.device | None = None,
) -> Path:
    """Match the pairs of `pairs` into an hloc matches file; returns its path.

    Same signature as hloc's match_features.main: `features` is a path (then `matches` is
    required) or a features name in `export_dir`; the first image of a pair is read from
    `features`, the second from `features_ref` (default: `features`). Conf, device, paths,
    pairs and their image names are checked before the matcher is built. Under torchrun each
    rank matches a share of the pending pairs (`distributed.h5_share`); hloc's confs run on
    rank 0 only.
    """
    conf, theirs = resolve(conf)
    d = init_distributed(device)
    if theirs:
        hloc = hloc_module("match_features")
        logger.info("Running hloc's match_features with hloc's conf %s (%s).",
                    conf.get("model", {}).get("name"), conf.get("output"))
        with running_hloc("match_features", conf):
            return on_first_rank(d, lambda: Path(hloc.main(
                conf, Path(pairs), features, export_dir, matches, features_ref, overwrite)))
    pairs = Path(pairs)
    if not (isinstance(features, Path) or Path(features).exists()):
        if export_dir is None:
            raise MissingInputError(f"Features file {features} does not exist.")
        name = str(features)
        features = Path(export_dir) / f"{name}.h5"
        if matches is None:
            matches = Path(export_dir) / f"{name}_{conf['output']}_{pairs.stem}.h5"
    if matches is None:
        raise UserError("With a features path, the matches path must be given.")
    features, matches = Path(features), Path(matches)
    features_ref = features if features_ref is None else Path(features_ref)
    for p in {features, features_ref}:
        if not p.exists():
            raise MissingInputError(f"Features file {p} does not exist.")
    check_h5_output("matches", matches, [pairs, features, features_ref])
    all_pairs = read_pairs(pairs)
    if not all_pairs:
        raise UserError(f"The pairs file {pairs} holds no pair: nothing to match.")
    check_names(all_pairs, features, features_ref)
    model = conf["model"]
    order = batch_order(model, all_pairs, features, features_ref)
    with h5_share(d, matches, REQUIRED,
                  lambda done: sorted(pending_pairs(all_pairs, done), key=order),
                  overwrite=overwrite, chunk=batch_size(model)) as (output, share):
        if not share.pending:
            logger.info("All %d pairs already in %s.", len(all_pairs), matches)
            return matches
        logger.info("Matching %d pairs with %s (gcsa_hloc's conf) into %s%s.",
                    len(share.items), model["name"], matches, rank_note(d, share))
        paths = [features] if features_ref == features else [features, features_ref]
        with FeatureCache(paths) as cache:
            for a, b, m0, s0 in _iter_matches(conf, share.items, cache, len(paths) - 1,
                                              d.device):
                output.add(names_to_pair(a, b), dict(zip(REQUIRED, _stored(m0, s0))))
    logger.info("Finished matching into %s.", matches)
    return matches


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.matching`; bad input exits with one error line."""
    parser = argparse.ArgumentParser(description="Match local features of an hloc pairs file.")
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--features", required=True,
                        help="features h5 path (or a features name in export_dir)")
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--matches", type=Path)
    parser.add_argument("--features_ref", type=Path)
    parser.add_argument("--conf", default=DEFAULT_CONF,
                        help=f"ours: {sorted(confs)}; hloc's: "
                             f"{hloc_names(confs, 'match_features') or 'need hloc'} "
                             "(hloc:NAME is hloc's conf of a name we define too)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda if available)")
    args = parser.parse_args(argv)
    check_conf(args.conf, "--conf")
    resolve_device(args.device)
    existing_file("--pairs", args.pairs)
    feats: Path | str = Path(args.features)  # what main takes: a path, or a name in export_dir
    features_file = feats
    if not feats.exists() and args.export_dir is not None:
        feats = args.features
        features_file = args.export_dir / f"{feats}.h5"
    existing_file("--features", features_file)
    if isinstance(feats, Path) and args.matches is None:
        parser.error("--features is a path: give --matches")
    existing_file("--features_ref", args.features_ref)
    output_dir("--export_dir", args.export_dir)
    check_h5_output("--matches", args.matches, [args.pairs, features_file, args.features_ref])
    return main(args.conf, args.pairs, feats, args.export_dir, args.matches, args.features_ref,
                args.overwrite, args.device)


if __name__ == "__main__":
    cli()
