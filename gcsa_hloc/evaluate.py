"""Retrieval and pose metrics, and the re-ranker comparison on a labelled split.

Retrieval metrics follow the GCSA reference: queries without any relevant database image are
left out; Recall@k = share of queries with a relevant image in the top k; AP@k = sum over ranks
i <= k of precision@i * rel(i), divided by min(k, number of relevant images). Pose metrics follow
LaMAR: rotation angle of T_est^-1 T_gt and camera-centre distance, recall at (1 deg, 0.1 m) and
(5 deg, 1 m) with strict inequalities, a missing estimate counting as a failure.

`python -m gcsa_hloc.evaluate` runs every re-ranker on a labelled split (ground-truth .npz of
`gcsa_hloc.ground_truth`, global descriptors, optional side information and checkpoints), prints
the paper-style table and writes it as JSON and as a PNG bar chart. Metrics are fractions in
[0, 1]; the table and the chart show percentages. With `--results RESULTS --poses_gt GT` it
evaluates poses instead: an hloc results file against ground truth in the same format (e.g.
`queries/queries_gt.txt` of `gcsa_hloc.hloc_export`). A results file without any pose is
refused there (an empty file is what a hand-emptied or truncated file looks like; were it a
run that localized nothing, every recall would be 0), and so is one that names none of the
ground-truth images.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .errors import (MissingInputError, UnknownNameError, UserError, command, existing_file,
                     output_file, positive)
from .geometry import rotation_error_deg
from .io import FormatError, atomic_path, list_h5_names, read_global_descriptors, read_npz

MAP_KS = (1, 5, 10, 20)
RECALL_KS = (5, 10, 20)
METRIC_NAMES = tuple(f"mAP@{k}" for k in MAP_KS) + tuple(f"Recall@{k}" for k in RECALL_KS)
POSE_THRESHOLDS = ((1.0, 0.1), (5.0, 1.0))
LABEL_KEYS = ("topk", "labels", "query_names", "db_names")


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
    out: dict[str, float] = {"num_queries": int(keep.sum())}
    kmax = max([*map_ks, *recall_ks])
    if labels.shape[1] < kmax:  # ranks beyond the list are irrelevant
        labels = torch.nn.functional.pad(labels, (0, kmax - labels.shape[1]))
    ranks = torch.arange(1, labels.shape[1] + 1, dtype=torch.float64)
    prec_rel = labels.cumsum(1) / ranks * labels  # P(i) rel(i)
    empty = len(labels) == 0
    for k in map_ks:
        ap = prec_rel[:, :k].sum(1) / num_pos.clamp(max=k)
        out[f"mAP@{k}"] = float("nan") if empty else float(ap.mean())
    for k in recall_ks:
        out[f"Recall@{k}"] = float("nan") if empty else float(labels[:, :k].any(1).double().mean())
    return out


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


def pose_recall(
    rot_deg: np.ndarray,
    trans_m: np.ndarray,
    thresholds: Sequence[tuple[float, float]] = POSE_THRESHOLDS,
) -> dict[str, float]:
    """Share of poses with rotation error < deg and translation error < m, per threshold."""
    rot_deg, trans_m = np.asarray(rot_deg, float), np.asarray(trans_m, float)
    return {
        f"({deg:g}deg, {m:g}m)": float(np.mean((rot_deg < deg) & (trans_m < m)))
        if len(rot_deg) else float("nan")
        for deg, m in thresholds
    }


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
    """Relevance (Q, num) of each labelled query's ranked list (`{query: [db, ...]}`, e.g. a
    pairs file) by its labels, and the labels' num_pos; unlabelled candidates count as not
    relevant."""
    db_index = {n: i for i, n in enumerate(labels["db_names"])}
    rel = np.zeros((len(labels["query_names"]), num), bool)
    for qi, q in enumerate(labels["query_names"]):
        known = dict(zip(labels["topk"][qi].tolist(), labels["labels"][qi].tolist()))
        ranked = [db_index[n] for n in retrieval.get(str(q), [])][:num]
        rel[qi, : len(ranked)] = [known.get(j, False) for j in ranked]
    return rel, labels["num_pos"]


def load_labels(path: Path | str) -> dict[str, np.ndarray]:
    """Read and check a ground-truth .npz (topk, labels, num_pos, query_names, db_names);
    user errors naming the file."""
    path = Path(path)
    out = read_npz(path, "ground-truth file")
    missing = [k for k in LABEL_KEYS if k not in out]
    if missing:
        raise FormatError(f"Ground-truth file {path} lacks the arrays {missing}.")
    topk, labels = out["topk"], out["labels"]
    q, m = len(out["query_names"]), len(out["db_names"])
    if topk.dtype.kind not in "iu" or labels.dtype.kind not in "biu":
        raise FormatError(f"{path}: topk ({topk.dtype}) and labels ({labels.dtype}) must be "
                          "integer / boolean arrays.")
    if topk.ndim != 2 or labels.shape != topk.shape or len(topk) != q:
        raise FormatError(
            f"{path}: topk {topk.shape} and labels {labels.shape} must both be (Q, N) with "
            f"Q = {q} query names."
        )
    if topk.size and (topk.min() < 0 or topk.max() >= m):
        raise FormatError(f"{path}: topk holds indices outside [0, {m}) of db_names.")
    out["labels"] = labels.astype(bool)
    out["topk"] = topk.astype(np.int64)
    if "num_pos" not in out:
        out["num_pos"] = out["labels"].sum(1)
    elif out["num_pos"].shape != (q,):
        raise FormatError(f"{path}: num_pos has shape {out['num_pos'].shape}, expected ({q},).")
    out["query_names"] = out["query_names"].astype(str)
    out["db_names"] = out["db_names"].astype(str)
    return out


@dataclass
class Split:
    """A labelled split as rows of a `Table`: queries, their candidates in initial order."""

    path: str
    query: torch.Tensor       # (Q,) long
    candidates: torch.Tensor  # (Q, N) long
    labels: torch.Tensor      # (Q, N) bool
    num_pos: torch.Tensor     # (Q,) long, relevant images in the whole database

    @staticmethod
    def concat(splits: Sequence["Split"]) -> "Split":
        """All queries of `splits` in one split, candidates cut to the shortest list."""
        n = min(s.candidates.shape[1] for s in splits)
        return Split(
            " + ".join(s.path for s in splits),
            torch.cat([s.query for s in splits]),
            torch.cat([s.candidates[:, :n] for s in splits]),
            torch.cat([s.labels[:, :n] for s in splits]),
            torch.cat([s.num_pos for s in splits]),
        )


@dataclass
class Table:
    """Every image of some splits: names (sorted), descriptors (M, D), side information."""

    names: list[str]
    desc: torch.Tensor
    side: Any = None  # gcsa_hloc.side_info.SideInfo, rows aligned with names


def _to_device(side: Any, device: torch.device | str) -> Any:
    changes = {
        f.name: getattr(side, f.name).to(device)
        for f in dataclasses.fields(side)
        if isinstance(getattr(side, f.name), torch.Tensor)
    }
    return dataclasses.replace(side, **changes)


def load_table(
    gt_paths: Sequence[Path | str],
    global_descriptors: Sequence[Path | str],
    side_info: Path | str | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Table, list[Split]]:
    """Load labelled splits with the descriptors (and side info) of all their images.

    Raises an UnknownNameError (a ValueError) naming the ground-truth file if it names images
    that the descriptor files lack.
    """
    gts = [load_labels(p) for p in gt_paths]
    if isinstance(global_descriptors, (str, Path)):
        global_descriptors = [global_descriptors]
    available = set()
    for p in global_descriptors:
        if not Path(p).exists():
            raise MissingInputError(f"Global descriptor file {p} does not exist.")
        available.update(list_h5_names(p))
    for path, gt in zip(gt_paths, gts):
        used = np.union1d(gt["query_names"], gt["db_names"])
        missing = used[~np.isin(used, list(available))]
        if len(missing):
            raise UnknownNameError(
                f"The labels {path} name {len(missing)} image(s) missing from the global "
                f"descriptors {[str(p) for p in global_descriptors]}, e.g. {missing[:3].tolist()}:"
                " labels and descriptors come from different image lists."
            )
    names = np.unique(np.concatenate([np.union1d(g["query_names"], g["db_names"]) for g in gts]))
    _, desc = read_global_descriptors(global_descriptors, names.tolist())
    side = None
    if side_info is not None:
        from .side_info import load_side_info

        side = _to_device(load_side_info(Path(side_info), names.tolist()), device)
    splits = []
    for path, gt in zip(gt_paths, gts):
        db_rows = np.searchsorted(names, gt["db_names"])
        splits.append(Split(
            str(path),
            torch.from_numpy(np.searchsorted(names, gt["query_names"])).to(device),
            torch.from_numpy(db_rows[gt["topk"]]).to(device),
            torch.from_numpy(gt["labels"]).to(device),
            torch.from_numpy(gt["num_pos"].astype(np.int64)).to(device),
        ))
    table = Table(names.tolist(), torch.from_numpy(desc).to(device), side)
    return table, splits


@torch.no_grad()
def compare(
    table: Table, split: Split, rerankers: Mapping[str, Any], batch_size: int = 64
) -> dict[str, dict[str, float]]:
    """Retrieval metrics and time per query of each re-ranker on every query of `split`."""
    results = {}
    n = split.candidates.shape[1]
    device = table.desc.device
    for label, reranker in rerankers.items():
        orders, elapsed = [], 0.0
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
        labels = split.labels.gather(1, torch.cat(orders))
        results[label] = retrieval_metrics(labels.cpu(), split.num_pos.cpu())
        results[label]["ms_per_query"] = 1000 * elapsed / max(len(split.query), 1)
    return results


def format_table(results: Mapping[str, Mapping[str, float]]) -> str:
    """The paper's table: mAP@1/5/10/20 and Recall@5/10/20 in percent, one row per method."""
    width = max([len("Method"), *map(len, results)])
    head = f"{'Method':<{width}} | " + " ".join(f"{m:>9}" for m in METRIC_NAMES) + " | ms/query"
    lines = [head, "-" * len(head)]
    for label, m in results.items():
        values = " ".join(f"{100 * m[k]:9.1f}" for k in METRIC_NAMES)
        lines.append(f"{label:<{width}} | {values} | {m.get('ms_per_query', float('nan')):8.2f}")
    return "\n".join(lines)


def plot(results: Mapping[str, Mapping[str, float]], path: Path, title: str = "") -> None:
    """Grouped bar chart of the metrics (percent) per method, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.5))
    width = 0.8 / max(len(results), 1)
    x = np.arange(len(METRIC_NAMES))
    for i, (label, m) in enumerate(results.items()):
        ax.bar(x + (i - (len(results) - 1) / 2) * width, [100 * m[k] for k in METRIC_NAMES],
               width, label=label)
    ax.set_xticks(x, METRIC_NAMES)
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=min(len(results), 6), loc="upper center",
              bbox_to_anchor=(0.5, -0.08), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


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
    from .model import read_checkpoint
    from .rerank import LEARNED, RERANKERS, get_reranker

    output = Path(output)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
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
    print(format_table(results))
    report = {"split": split.path, "num_queries": len(split.query),
              "num_candidates": int(split.candidates.shape[1]), "results": results}
    with atomic_path(output) as tmp:
        tmp.write_text(json.dumps(report, indent=2))
    plot(results, output.with_suffix(".png"), Path(split.path).name)
    logger.info(f"Wrote {output} and {output.with_suffix('.png')}.")
    return report


def evaluate_poses(results: Path, poses_gt: Path, output: Path | None = None) -> dict:
    """Pose recall (`POSE_THRESHOLDS`) of an hloc results file against ground truth in the same
    format; prints it and writes it as JSON to `output` if given. A results file without any
    pose, or naming none of the ground-truth images, is refused (module docstring)."""
    from .localize import read_results

    gt = read_results(poses_gt)
    if not gt:
        raise UserError(f"The ground truth {poses_gt} holds no pose: nothing to evaluate on.")
    est = read_results(results)
    if not est:
        raise UserError(f"The results file {results} holds no pose at all (an empty file): "
                        "nothing to evaluate (had no query been localized, every recall would "
                        "be 0).")
    known = [n for n in est if n in gt]
    if not known:
        raise UnknownNameError(f"The results file {results} names none of the {len(gt)} "
                               f"images of the ground truth {poses_gt}, e.g. {list(est)[:3]}")
    recall = pose_recall(*pose_errors(est, gt))
    report = {"results": str(results), "ground_truth": str(poses_gt), "num_queries": len(gt),
              "num_estimated": len(known), "recall": recall}
    print(f"{len(known)} of {len(gt)} queries estimated; recall "
          + ", ".join(f"{k}: {100 * v:.1f}%" for k, v in recall.items()))
    if output is not None:
        with atomic_path(output) as tmp:
            tmp.write_text(json.dumps(report, indent=2))
    return report


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return key, value


def _device(name: str | None) -> str | None:
    """`name` if torch knows the device and it is available here; UserError naming --device."""
    if name is None:
        return None
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UserError(f"--device: unknown torch device {name!r} (e.g. cpu, cuda, cuda:0).") \
            from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device: {name} asked for, but CUDA is not available here.")
    return name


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
    from .rerank import RERANKERS

    positive("--batch_size", args.batch_size)
    device = _device(args.device)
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
