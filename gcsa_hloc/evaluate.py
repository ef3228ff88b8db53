"""Retrieval and pose metrics, and the re-ranker comparison on a labelled split.

Retrieval metrics follow the GCSA reference: queries without any relevant database image are
left out; Recall@k = share of queries with a relevant image in the top k; AP@k = sum over ranks
i <= k of precision@i * rel(i), divided by min(k, number of relevant images). Pose metrics follow
LaMAR: rotation angle of T_est^-1 T_gt and camera-centre distance, recall at (1 deg, 0.1 m) and
(5 deg, 1 m) with strict inequalities, a missing estimate counting as a failure.

`python -m gcsa_hloc.evaluate` runs every re-ranker on a labelled split (ground-truth .npz of
`gcsa_hloc.ground_truth`, global descriptors, optional side information and checkpoints), prints
the paper-style table and writes it as JSON and as a PNG bar chart. Metrics are fractions in
[0, 1]; the table and the chart show percentages, each metric with its 95 % bootstrap interval
(`gcsa_hloc.intervals`; the cameras of a rig frame resampled together where the LaMAR image
names tell the frame, see `frame_units`). With `--results RESULTS --poses_gt GT` it
evaluates poses instead: an hloc results file against ground truth in the same format (e.g.
`queries/queries_gt.txt` of `gcsa_hloc.hloc_export`). A results file without any pose is
refused there (an empty file is what a hand-emptied or truncated file looks like; were it a
run that localized nothing, every recall would be 0), and so is one that names none of the
ground-truth images. Result names are matched to ground-truth names one to one by their last
path components (`match_names`: hloc's localize_sfm writes basenames or camera/basename); an
estimate matching none or several is counted and logged, never scored silently.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from . import logger, report
from .backends import resolve_device
from .errors import UnknownNameError, UserError, command, existing_file, output_file, positive
from .geometry import rotation_error_deg
from .intervals import mean_interval
from .io import read_results
from .labels import Split, Table, load_table
from .model import read_checkpoint
from .rerank import LEARNED, RERANKERS, get_reranker

MAP_KS = (1, 5, 10, 20)
RECALL_KS = (5, 10, 20)
METRIC_NAMES = tuple(f"mAP@{k}" for k in MAP_KS) + tuple(f"Recall@{k}" for k in RECALL_KS)
POSE_THRESHOLDS = {"1deg_10cm": (1.0, 0.1), "5deg_1m": (5.0, 1.0)}  # name: (deg, m)


def _per_query(labels: np.ndarray | torch.Tensor, num_pos: np.ndarray | torch.Tensor | None,
               map_ks: Sequence[int], recall_ks: Sequence[int]
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    labels = torch.as_tensor(labels).bool()
    if labels.dim() != 2:
        raise ValueError(f"labels must be (Q, N), got shape {tuple(labels.shape)}.")
    in_list = labels.sum(1)
    num_pos = in_list if num_pos is None else torch.as_tensor(num_pos).to(in_list)
    if num_pos.shape != in_list.shape:
        raise ValueError(
            f"num_pos {tuple(num_pos.shape)} does not fit labels {tuple(labels.shape)}."
        )
    if (num_pos < in_list).any():
        q = int(torch.nonzero(num_pos < in_list)[0, 0])
        raise ValueError(
            f"Query {q} has {int(in_list[q])} relevant candidates but num_pos={int(num_pos[q])}."
        )
    keep = num_pos > 0
    labels, num_pos = labels[keep].double(), num_pos[keep].double()
    kmax = max([*map_ks, *recall_ks])
    if labels.shape[1] < kmax:  # ranks beyond the list are irrelevant
        labels = torch.nn.functional.pad(labels, (0, kmax - labels.shape[1]))
    ranks = torch.arange(1, labels.shape[1] + 1, dtype=torch.float64)
    prec_rel = labels.cumsum(1) / ranks * labels  # P(i) rel(i)
    values = {f"mAP@{k}": prec_rel[:, :k].sum(1) / num_pos.clamp(max=k) for k in map_ks}
    values.update({f"Recall@{k}": labels[:, :k].any(1).double() for k in recall_ks})
    return keep, values


def retrieval_metrics(
    labels: np.ndarray | torch.Tensor,
    num_pos: np.ndarray | torch.Tensor | None = None,
    map_ks: Sequence[int] = MAP_KS,
    recall_ks: Sequence[int] = RECALL_KS,
) -> dict[str, float]:
    """mAP@k and Recall@k of relevance `labels` (Q, N) given in ranked order.

    `num_pos` (Q,) is the number of relevant images in the whole database (defaults to the
    relevant ones among the N); queries with none are excluded, their count is returned as
    "num_queries". Ranks beyond N count as irrelevant.
    """
    keep, values = _per_query(labels, num_pos, map_ks, recall_ks)
    return {"num_queries": int(keep.sum()),
            **{m: float(v.mean()) if len(v) else float("nan") for m, v in values.items()}}


def retrieval_per_query(
    labels: np.ndarray | torch.Tensor,
    num_pos: np.ndarray | torch.Tensor | None = None,
    map_ks: Sequence[int] = MAP_KS,
    recall_ks: Sequence[int] = RECALL_KS,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The per-query values that `retrieval_metrics` averages, for bootstrap intervals: (kept
    (Q,) bool, the queries with a relevant image; {metric: AP@k or hit@k (kept.sum(),)})."""
    keep, values = _per_query(labels, num_pos, map_ks, recall_ks)
    return keep.cpu().numpy(), {m: v.cpu().numpy() for m, v in values.items()}


def retrieval_with_intervals(
    labels: np.ndarray | torch.Tensor, num_pos: np.ndarray | torch.Tensor | None,
    units: np.ndarray,
) -> dict[str, Any]:
    """`retrieval_metrics` and `<metric>_ci95` = [low, high], its 95 % bootstrap interval over
    the queries' `units` (Q,) or (Q, F), e.g. `frame_units` of their names."""
    keep, values = retrieval_per_query(labels, num_pos)
    cis = {m: mean_interval(v, np.asarray(units)[keep]) for m, v in values.items()}
    return {"num_queries": int(keep.sum()), **{m: ci.value for m, ci in cis.items()},
            **{f"{m}_ci95": ci.bounds for m, ci in cis.items()}}


def frame_units(names: Sequence[str]) -> np.ndarray:
    """Bootstrap unit of each image name: its query frame `<session>/<subsession>/<timestamp>`
    for LaMAR names (`<session>/raw_data/<subsession>/.../<timestamp>.<ext>`, so the cameras of
    a rig frame share one), the name itself otherwise (one unit per image)."""
    parts = [n.split("/") for n in names]
    stems = [p[-1].rsplit(".", 1)[0] for p in parts]
    return np.array([f"{p[0]}/{p[2]}/{stem}"
                     if len(p) >= 4 and p[1] == "raw_data" and stem.isdigit() else n
                     for n, p, stem in zip(names, parts, stems)])


def pose_errors(
    est: Mapping[str, np.ndarray], gt: Mapping[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and camera-centre (m) errors of camera-to-world poses, in `gt`'s order.

    Images of `gt` without an estimate get infinite errors (a failure at every threshold).
    """
    names = list(gt)
    rot = np.full(len(names), np.inf)
    trans = np.full(len(names), np.inf)
    has = np.array([n in est for n in names], bool)
    if has.any():
        T_gt = np.stack([np.asarray(gt[n], np.float64) for n, h in zip(names, has) if h])
        T_est = np.stack([np.asarray(est[n], np.float64) for n, h in zip(names, has) if h])
        rot[has] = rotation_error_deg(T_est[:, :3, :3], T_gt[:, :3, :3])
        trans[has] = np.linalg.norm(T_est[:, :3, 3] - T_gt[:, :3, 3], axis=-1)
    return rot, trans


def match_names(est: Mapping[str, np.ndarray], names: Sequence[str], what: str
                ) -> dict[str, np.ndarray]:
    """{name of `names`: estimate}, one to one: an estimate's name is one of `names` or the
    end (last path components) of exactly one, since hloc's localize_sfm writes basenames, or
    camera/basename with `prepend_camera_name`. Estimates matching no name or several, and
    names claimed by several estimates, are counted and logged (naming `what`), not scored."""
    ends: dict[str, list[str]] = {}
    for n in names:
        parts = n.split("/")
        for k in range(1, len(parts) + 1):
            ends.setdefault("/".join(parts[-k:]), []).append(n)
    claims: dict[str, list[str]] = {}
    unmatched, ambiguous = [], []
    for name in est:
        full = ends.get(name, [])
        if len(full) == 1:
            claims.setdefault(full[0], []).append(name)
        else:
            (ambiguous if full else unmatched).append(name)
    shared = {n: c for n, c in claims.items() if len(c) > 1}
    if unmatched:
        logger.warning("%s: %d estimate(s) match no ground-truth name, e.g. %s; not scored.",
                       what, len(unmatched), unmatched[:3])
    if ambiguous:
        logger.warning("%s: %d estimate(s) match several ground-truth names, e.g. %s -> %s "
                       "(hloc's localize_sfm without prepend_camera_name writes basenames); "
                       "not scored.", what, len(ambiguous), ambiguous[0], ends[ambiguous[0]])
    if shared:
        logger.warning("%s: %d ground-truth name(s) claimed by several estimates, e.g. %s <- %s;"
                       " not scored.", what, len(shared), *next(iter(shared.items())))
    return {n: est[c[0]] for n, c in claims.items() if len(c) == 1}


def pose_successes(
    rot_deg: np.ndarray,
    trans_m: np.ndarray,
    thresholds: Mapping[str, tuple[float, float]] = POSE_THRESHOLDS,
) -> dict[str, np.ndarray]:
    """Whether each pose has rotation error < deg and translation error < m, per threshold name
    of `thresholds` (name -> (deg, m)): the per-query values of `pose_recall`."""
    rot_deg, trans_m = np.asarray(rot_deg, float), np.asarray(trans_m, float)
    return {name: (rot_deg < deg) & (trans_m < m) for name, (deg, m) in thresholds.items()}


def pose_recall(
    rot_deg: np.ndarray,
    trans_m: np.ndarray,
    thresholds: Mapping[str, tuple[float, float]] = POSE_THRESHOLDS,
) -> dict[str, float]:
    """Share of poses with rotation error < deg and translation error < m, per threshold name
    of `thresholds` (name -> (deg, m))."""
    return {name: float(np.mean(ok)) if len(ok) else float("nan")
            for name, ok in pose_successes(rot_deg, trans_m, thresholds).items()}


def expand_rigs(poses: Mapping[tuple[int, str], np.ndarray],
                rigs: Mapping[str, Mapping[str, np.ndarray]]) -> dict[tuple[int, str], np.ndarray]:
    """LaMAR's evaluation keys: a (timestamp, rig) pose becomes one (timestamp, camera) pose per
    camera of the rig in rigs.txt (T_w<-cam = T_w<-rig @ T_rig<-cam), present in the images or
    not; (timestamp, camera) keys stay as they are."""
    out = {}
    for (ts, device), pose in poses.items():
        for cam, rig_from_cam in rigs.get(device, {device: np.eye(4)}).items():
            out[(ts, cam)] = np.asarray(pose, np.float64) @ rig_from_cam
    return out


def expanded_frames(poses: Mapping[tuple[int, str], Any],
                    rigs: Mapping[str, Mapping[str, np.ndarray]]) -> list[tuple[int, str]]:
    """The (timestamp, rig or camera) key that each pose of `expand_rigs(poses, rigs)` comes
    from, in its order: the errors of a rig frame's cameras share it (a bootstrap unit)."""
    out = {}
    for ts, device in poses:
        for cam in rigs.get(device, {device: None}):
            out[(ts, cam)] = (ts, device)
    return list(out.values())


def lamar_pose_errors(
    estimates: Mapping[tuple[int, str], np.ndarray], gt: Mapping[tuple[int, str], np.ndarray],
    rigs: Mapping[str, Mapping[str, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and centre (m) errors counted as LaMAR counts them: device-to-world poses
    keyed (timestamp, camera or rig id), both sides' rigs expanded to every camera of rigs.txt,
    one error per ground-truth camera; a missing estimate is an infinite error."""
    return pose_errors(expand_rigs(estimates, rigs), expand_rigs(gt, rigs))


def ranked_relevance(retrieval: Mapping[str, Sequence[str]], labels: Mapping[str, np.ndarray],
                     num: int) -> tuple[np.ndarray, np.ndarray]:
    """Relevance (Q, min(num, database size)) of each labelled query's ranked list
    (`{query: [db, ...]}`, e.g. a pairs file) by its labels, and the labels' num_pos;
    unlabelled candidates count as not relevant."""
    db_index = {n: i for i, n in enumerate(labels["db_names"])}
    num = min(num, len(db_index))  # no list is longer than the database
    rel = np.zeros((len(labels["query_names"]), num), bool)
    for qi, q in enumerate(labels["query_names"]):
        known = dict(zip(labels["topk"][qi].tolist(), labels["labels"][qi].tolist()))
        ranked = [db_index[n] for n in retrieval.get(str(q), [])][:num]
        rel[qi, : len(ranked)] = [known.get(j, False) for j in ranked]
    return rel, labels["num_pos"]


@torch.no_grad()
def ranked_labels(table: Table, split: Split, reranker: Any, batch_size: int = 64,
                  label: str = "re-ranking") -> tuple[torch.Tensor, float]:
    """Relevance (Q, N) of every query of `split` in `reranker`'s order, and the seconds the
    re-ranker itself took (on CUDA synchronised around each batch)."""
    orders, elapsed, n = [], 0.0, split.candidates.shape[1]
    device = table.desc.device
    for rows in tqdm(torch.arange(len(split.query)).split(batch_size), desc=label):
        index = torch.cat([split.query[rows, None], split.candidates[rows]], 1)
        desc = table.desc[index]
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        order = reranker(desc[:, 0], desc[:, 1:], table.side, index)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        elapsed += time.perf_counter() - start
        if order.shape != (len(rows), n):
            raise ValueError(f"Re-ranker {label} returned shape {tuple(order.shape)}, "
                             f"expected {(len(rows), n)}.")
        orders.append(order.to(device).long())
    return split.labels.gather(1, torch.cat(orders)).cpu(), elapsed


def compare(
    table: Table, split: Split, rerankers: Mapping[str, Any], batch_size: int = 64
) -> dict[str, dict[str, Any]]:
    """Retrieval metrics with their 95 % intervals (`<metric>_ci95`, the queries' frames
    resampled: `frame_units`) and time per query of each re-ranker on every query of `split`."""
    results = {}
    units = frame_units([table.names[i] for i in split.query.tolist()])
    for label, reranker in rerankers.items():
        labels, elapsed = ranked_labels(table, split, reranker, batch_size, label)
        results[label] = retrieval_with_intervals(labels, split.num_pos.cpu(), units)
        results[label]["ms_per_query"] = 1000 * elapsed / max(len(split.query), 1)
    return results


def main(
    gt: Sequence[Path],
    global_descriptors: Sequence[Path],
    output: Path,
    side_info: Path | None = None,
    rerankers: Sequence[str] | None = None,
    checkpoints: Mapping[str, Path] | None = None,
    confs: Mapping[str, dict] | None = None,
    device: str | None = None,
    batch_size: int = 64,
) -> dict:
    """Compare re-rankers on labelled splits; print the table, write `output` (.json) and .png.

    `rerankers`: registry names of training-free re-rankers (default: all of them);
    `checkpoints`: table label -> checkpoint of a learned one (its "reranker" entry, default
    gcsa, picks the class); `confs`: registry name -> conf overrides.
    """
    output = Path(output)
    device = resolve_device(device)
    if rerankers is None:
        names = [n for n in RERANKERS if n not in LEARNED]
        if side_info is None:
            skipped = [n for n in names if RERANKERS[n].needs]
            if skipped:
                logger.warning(f"No --side_info: skipping {skipped}.")
            names = [n for n in names if n not in skipped]
    else:
        names = list(rerankers)
    unknown = [n for n in [*names, *(confs or {})] if n not in RERANKERS]
    if unknown:
        raise UnknownNameError(f"Unknown re-rankers {unknown}; registered: {sorted(RERANKERS)}.")
    table, splits = load_table(gt, global_descriptors, side_info, device)
    split = Split.concat(splits)
    models = {n: get_reranker(n, (confs or {}).get(n)) for n in names}
    for label, path in (checkpoints or {}).items():
        ckpt = read_checkpoint(path)
        name = ckpt.get("reranker", "gcsa")
        conf = {"device": str(device), **(confs or {}).get(name, {})}
        models[label] = get_reranker(name, conf, checkpoint=path)
    for model in models.values():
        model.check(int(table.desc.shape[1]), int(split.candidates.shape[1]))
    results = compare(table, split, models, batch_size)
    print(report.retrieval_table(results, METRIC_NAMES))
    summary = {"split": split.path, "num_queries": len(split.query),
               "num_candidates": int(split.candidates.shape[1]), "results": results}
    report.write_json(output, summary)
    report.plot_retrieval(output.with_suffix(".png"), results, METRIC_NAMES, Path(split.path).name)
    logger.info(f"Wrote {output} and {output.with_suffix('.png')}.")
    return summary


def evaluate_poses(results: Path, poses_gt: Path, output: Path | None = None) -> dict:
    """Pose recall (`POSE_THRESHOLDS`) of an hloc results file against ground truth in the same
    format; prints it and writes it as JSON to `output` if given. A results file without any
    pose, or naming none of the ground-truth images, is refused (module docstring)."""
    gt = read_results(poses_gt)
    if not gt:
        raise UserError(f"The ground truth {poses_gt} holds no pose: nothing to evaluate on.")
    est = read_results(results)
    if not est:
        raise UserError(f"The results file {results} holds no pose at all (an empty file): "
                        "nothing to evaluate (had no query been localized, every recall would "
                        "be 0).")
    matched = match_names(est, list(gt), str(results))
    if not matched:
        raise UnknownNameError(f"The results file {results} names none of the {len(gt)} "
                               f"images of the ground truth {poses_gt} (not even by their "
                               f"last components), e.g. {list(est)[:3]}")
    recall = pose_recall(*pose_errors(matched, gt))
    summary = {"results": str(results), "ground_truth": str(poses_gt), "num_queries": len(gt),
               "num_estimated": len(matched), "num_not_scored": len(est) - len(matched),
               "recall": recall}
    print(f"{len(matched)} of {len(gt)} queries estimated"
          + (f" ({len(est) - len(matched)} estimates not scored: see the warnings)"
             if len(est) > len(matched) else "") + "; recall " + ", ".join(
        f"({deg:g}deg, {m:g}m): {100 * recall[name]:.1f}%"
        for name, (deg, m) in POSE_THRESHOLDS.items()))
    if output is not None:
        report.write_json(output, summary)
    return summary


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return key, value


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m gcsa_hloc.evaluate`; bad input exits with one error line.
    Flags, paths, names and confs are checked before anything is loaded."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gt", type=Path, nargs="+",
                        help="ground-truth .npz of the split (several are concatenated)")
    parser.add_argument("--global_descriptors", type=Path, nargs="+")
    parser.add_argument("--side_info", type=Path)
    parser.add_argument("--output", type=Path,
                        help="JSON path (PNG beside it); optional with --results")
    parser.add_argument("--results", type=Path,
                        help="pose mode: hloc results file (name qw qx qy qz tx ty tz)")
    parser.add_argument("--poses_gt", type=Path,
                        help="pose mode: ground truth in the same format (hloc_export's "
                             "queries/queries_gt.txt)")
    parser.add_argument("--rerankers", nargs="*", default=None,
                        help="training-free re-rankers (default: all registered)")
    parser.add_argument("--checkpoints", type=_key_value, nargs="*", default=[],
                        metavar="LABEL=PATH", help="learned re-rankers (GCSA/CSA checkpoints)")
    parser.add_argument("--conf", type=_key_value, nargs="*", default=[], metavar="NAME=JSON",
                        help="conf overrides of a registered re-ranker")
    parser.add_argument("--device", default=None)
    parser.add_argument("--batch_size", type=int, default=64)
    args = parser.parse_args(argv)
    if args.results is not None or args.poses_gt is not None:
        if args.results is None or args.poses_gt is None:
            parser.error("pose mode needs both --results and --poses_gt")
        if args.gt or args.global_descriptors:
            parser.error("--results evaluates poses; --gt / --global_descriptors evaluate "
                         "re-rankers: give one or the other")
        existing_file("--results", args.results)
        existing_file("--poses_gt", args.poses_gt)
        output_file("--output", args.output, [args.results, args.poses_gt])
        return evaluate_poses(args.results, args.poses_gt, args.output)
    if not args.gt or not args.global_descriptors or args.output is None:
        parser.error("give --gt, --global_descriptors and --output (or --results and "
                     "--poses_gt)")
    positive("--batch_size", args.batch_size)
    device = resolve_device(args.device)
    for flag, paths in (("--gt", args.gt), ("--global_descriptors", args.global_descriptors),
                        ("--side_info", [args.side_info]),
                        ("--checkpoints", [Path(v) for _, v in args.checkpoints])):
        for path in paths:
            existing_file(flag, path)
    inputs = [*args.gt, *args.global_descriptors, args.side_info,
              *(Path(v) for _, v in args.checkpoints)]
    output_file("--output", args.output, inputs)
    output_file("--output", args.output.with_suffix(".png"), inputs)
    unknown = [n for n in (args.rerankers or []) if n not in RERANKERS]
    if unknown:
        raise UnknownNameError(f"--rerankers: unknown {unknown}; registered: "
                               f"{sorted(RERANKERS)}.")
    confs = {}
    for name, text in args.conf:
        if name not in RERANKERS:
            raise UnknownNameError(f"--conf: unknown re-ranker {name!r}; registered: "
                                   f"{sorted(RERANKERS)}.")
        try:
            confs[name] = json.loads(text)
        except json.JSONDecodeError as err:
            raise UserError(f"--conf {name}: not JSON ({err}): {text!r}") from None
        if not isinstance(confs[name], dict):
            raise UserError(f"--conf {name}: expected a JSON object, got {text!r}")
    return main(args.gt, args.global_descriptors, args.output, args.side_info, args.rerankers,
                {k: Path(v) for k, v in args.checkpoints}, confs, device, args.batch_size)


if __name__ == "__main__":
    cli()
