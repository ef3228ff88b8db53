"""hloc's Aachen pipeline on a dataset in hloc's layout, with GCSA pair generation.

Written as hloc's `pipelines/Aachen/pipeline.py` is: extract local and global features, map
pairs, triangulation with the known poses, then localization pairs, matching and localization.
Map pairs: the top `--num_map_pairs` by retrieval whose frustums intersect (Aachen takes the
covisibility of its SIFT model, which a reference model without points lacks).
The only change from the hloc original is the localization pair generation
(`pairs_from_retrieval.main(...)` -> `pairs_from_gcsa.main(..., reranker="gcsa", ...)`), plus
training GCSA on the reference model first (`pipelines.train_from_sfm`). When `hloc` is
importable its own `triangulation`, `localize_sfm` (writing camera/basename, which the recall
table maps to the full names) and `pairs_from_retrieval` run; otherwise ours, with the same
signatures (`gcsa_hloc.hloc_compat`). Features and matches go through `gcsa_hloc.features` and
`gcsa_hloc.matching`, so that a conf name means one conf in both cases: ours (e.g. `aliked-n16`,
`mnn`) always, hloc's other local-feature and matcher confs (e.g. `superpoint_aachen`,
`superglue`) by hloc's own extract_features / match_features, and hloc's conf of a name we
define too as `hloc:<name>` (e.g. `hloc:aliked-n16`).
Global descriptors are our offline VLAD (hloc's NetVLAD would download weights). Outputs are cached as hloc does:
features and matches skip what is stored, the triangulated model is built once. The recall
table is also written as `results.json` (`--json`) in the main job's layout, with the held-out
place's mAP@10 of the training: `python -m pipelines.seed_spread A/results.json B/results.json
...` gives the spread of the drop-in over datasets or training seeds.

Dataset layout (`python -m gcsa_hloc.hloc_export` writes it from a LaMAR/synthetic scene):
`images/`, `reference_model/` (posed database images, COLMAP), `queries/queries_with_intrinsics.txt`
and, for the recall table, `queries/queries_gt.txt` (hloc results format).

    python -m pipelines.hloc_example --dataset datasets/hloc-synth --outputs outputs/hloc-synth \
        --reranker none gcsa
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from gcsa_hloc import (features, global_features, logger, matching, pairs_from_gcsa, side_info,
                       train_conf)
from gcsa_hloc.environment import numeric_environment
from gcsa_hloc.errors import (MissingInputError, UserError, about, command, existing_dir,
                              existing_file, output_dir, output_file, positive)
from gcsa_hloc.evaluate import (POSE_THRESHOLDS, frame_units, match_names, pose_errors,
                                pose_successes)
from gcsa_hloc.hloc_compat import localize_sfm, pairs_from_retrieval, triangulation
from gcsa_hloc.hloc_export import QUERY_GT, QUERY_LIST, REFERENCE
from gcsa_hloc.intervals import mean_interval
from gcsa_hloc.triangulation import quiet_colmap
from gcsa_hloc.io import read_image_list, read_model, read_results, write_top_pairs
from gcsa_hloc.model import read_checkpoint
from gcsa_hloc.report import Column, format_header, format_row, with_interval, write_json
from pipelines import train_from_sfm

# the recall table, printed a row at a time as the query sessions are localized
COLUMNS = (Column("re-ranker", 14, "<"), Column("session", 22, "<"), Column("#q", 4),
           *(Column(f"({deg:g}°, {m:g}m)", 14) for deg, m in POSE_THRESHOLDS.values()))


def recall_table(results: Path, gt: dict, label: str) -> dict:
    """Pose recall per query session (first name component) at LaMAR's thresholds, in percent,
    with its 95 % bootstrap interval under "ci95" (query frames resampled, `frame_units`)."""
    est = match_names(read_results(results), list(gt), str(results))
    table = {}
    for session in sorted({n.split("/")[0] for n in gt}):
        sub = {n: T for n, T in gt.items() if n.split("/")[0] == session}
        units = frame_units(list(sub))
        recall = {th: mean_interval(ok, units).scaled(100)
                  for th, ok in pose_successes(*pose_errors(est, sub)).items()}
        table[session] = {"num_queries": len(sub), **{th: r.value for th, r in recall.items()},
                          "ci95": {th: r.bounds for th, r in recall.items()}}
        print(format_row(COLUMNS, [label, session, str(len(sub)),
                                   *(with_interval(r.value, r.bounds) for r in recall.values())]))
    return table


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="hloc-layout dataset folder")
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--reranker", nargs="+", default=["gcsa"], choices=["none", "gcsa"])
    parser.add_argument("--checkpoint", type=Path, help="GCSA checkpoint (skips training)")
    parser.add_argument("--local_features", default=features.DEFAULT_CONF,
                        choices=features.names(),
                        help="local feature conf: ours, or hloc's where installed (hloc:NAME: "
                             "hloc's conf of a name we define too)")
    parser.add_argument("--matcher", default=matching.DEFAULT_CONF, choices=matching.names(),
                        help="matcher conf: ours (mnn always), or hloc's where installed "
                             "(hloc:NAME as for --local_features)")
    parser.add_argument("--label_matcher",
                        help="matcher of the GCSA labels (default: LightGlue on CUDA, else mnn)")
    parser.add_argument("--train_conf", choices=sorted(train_conf.CONFS),
                        help="GCSA training conf (default: by size and device)")
    parser.add_argument("--train_seed", type=int, default=0, help="GCSA training's seed")
    parser.add_argument("--num_map_pairs", type=int, default=5)
    parser.add_argument("--num_loc", type=int, nargs="+", default=[10],
                        help="retrieved images per query (several: one localization each)")
    parser.add_argument("--num_candidates", type=int, default=100)
    parser.add_argument("--json", type=Path,
                        help="recall as JSON in the main job's results.json layout, which "
                             "pipelines.seed_spread reads (default: <outputs>/results.json)")
    return parser.parse_args(argv)


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Run the script; returns {reranker: {num_loc: {session: recall}}}."""
    return run(parse_args(argv))


def check_args(args: argparse.Namespace) -> tuple[list[str], list[str], dict | None]:
    """Refuse bad flags and a dataset not in hloc's layout before any step runs; returns the
    database (posed reference model) and query image names, and the query ground truth (None
    without queries_gt.txt)."""
    positive("--num_map_pairs", args.num_map_pairs)
    positive("--num_candidates", args.num_candidates)
    positive("--train_seed", args.train_seed, zero=True)
    for k in args.num_loc:
        positive("--num_loc", k)
    if args.label_matcher is not None:
        matching.check_conf(args.label_matcher, "--label_matcher")
    existing_file("--checkpoint", args.checkpoint)
    if args.checkpoint is not None:
        with about("--checkpoint"):
            read_checkpoint(args.checkpoint)
    existing_dir("--dataset", args.dataset)
    for path in (args.dataset / "images", args.dataset / REFERENCE, args.dataset / QUERY_LIST):
        if not path.exists():
            raise MissingInputError(f"--dataset: {path} does not exist: is {args.dataset} in "
                                    "hloc's layout (python -m gcsa_hloc.hloc_export)?")
    output_dir("--outputs", args.outputs, [args.dataset])
    output_file("--json", args.json, [args.dataset, args.checkpoint], [args.outputs])
    with about("--dataset"):
        db_names = sorted(im.name for im in read_model(args.dataset / REFERENCE).images.values())
        query_names = read_image_list(args.dataset / QUERY_LIST)
        gt = read_results(args.dataset / QUERY_GT) if (
            args.dataset / QUERY_GT).exists() else None
    if not db_names or not query_names:
        raise UserError(f"--dataset: {args.dataset} has no "
                        f"{'database' if not db_names else 'query'} image.")
    return db_names, query_names, gt


def run(args: argparse.Namespace) -> dict:
    """The script's steps for parsed arguments (module docstring)."""
    db_names, query_names, gt = check_args(args)
    dataset, outputs = args.dataset, args.outputs
    images = dataset / "images"
    reference = dataset / REFERENCE  # posed database images, no points (hloc's sfm_empty)
    queries = dataset / QUERY_LIST
    outputs.mkdir(parents=True, exist_ok=True)
    quiet_colmap()
    feature_conf, _ = features.resolve(args.local_features)  # its output name
    num_loc = sorted(set(args.num_loc))
    sfm_pairs = outputs / f"pairs-db-retrieval{args.num_map_pairs}.txt"
    reference_sfm = outputs / f"sfm_{args.local_features}+{args.matcher}".replace(":", "-")

    feature_path = features.main(args.local_features, images, outputs,
                                 image_list=db_names + query_names)
    global_descriptors = global_features.main(
        global_features.DEFAULT_CONF, feature_path, outputs, image_list=db_names + query_names,
        fit_list=db_names)
    side = outputs / "side_info.h5"  # database poses: the frustum filter, GCSA's affinities
    if not side.exists():
        side_info.main(None, side, db_model=reference)

    pairs_from_gcsa.main(global_descriptors, sfm_pairs, args.num_map_pairs, query_list=db_names,
                         db_list=db_names, reranker="none", side_info=side,
                         conf={"frustum_filter": True})
    sfm_matches = matching.main(args.matcher, sfm_pairs, feature_conf["output"], outputs)
    if not (reference_sfm / "points3D.bin").exists():
        triangulation.main(reference_sfm, reference, images, sfm_pairs, feature_path, sfm_matches)

    print(format_header(COLUMNS))
    report: dict = {}
    heldout = None  # the trained checkpoint's held-out place (train_from_sfm)
    for reranker in args.reranker:
        loc_pairs = outputs / f"pairs-query-{reranker}{max(num_loc)}.txt"
        if reranker == "none":  # the hloc original
            pairs_from_retrieval.main(global_descriptors, loc_pairs, max(num_loc),
                                      query_prefix="query", db_model=reference_sfm)
        else:
            checkpoint = args.checkpoint
            if reranker == "gcsa" and checkpoint is None:
                checkpoint = train_from_sfm.main(
                    reference_sfm, feature_path, global_descriptors, outputs / "gcsa",
                    side_info_path=side, train_conf=args.train_conf,
                    matcher=args.label_matcher, train_seed=args.train_seed)["checkpoint"]
            # the one changed line: pairs_from_retrieval.main -> pairs_from_gcsa.main
            pairs_from_gcsa.main(global_descriptors, loc_pairs, max(num_loc),
                                 query_prefix="query", db_model=reference_sfm,
                                 reranker=reranker, num_candidates=args.num_candidates,
                                 checkpoint=checkpoint, side_info=side)
            heldout = read_checkpoint(checkpoint).get("heldout")
        loc_matches = matching.main(args.matcher, loc_pairs, feature_conf["output"], outputs)
        for k, pairs_k in write_top_pairs(loc_pairs, num_loc).items():
            results = outputs / f"results-{reranker}{k}.txt"
            localize_sfm.main(reference_sfm, queries, pairs_k, feature_path, loc_matches, results)
            if gt is not None:
                report.setdefault(reranker, {})[k] = recall_table(results, gt, f"{reranker} top{k}")
    if gt is not None:
        path = args.json or outputs / "results.json"
        write_json(path, results_json(args, report, heldout))
        logger.info("Recall in %s.", path)
    logger.info("Results in %s.", outputs)
    return report


def results_json(args: argparse.Namespace, report: dict, heldout: dict | None) -> dict:
    """The recall `report` in the main job's results.json layout (re-ranker -> localization ->
    query session -> top<k> -> threshold), so that `pipelines.seed_spread` takes the runs of
    several datasets or training seeds; with a held-out place, its mAP@10 without and with
    GCSA as the retrieval of a "heldout" device (their difference is the held-out gain)."""
    out: dict = {"dataset": str(args.dataset), "train_seed": args.train_seed,
                 "matcher": args.matcher, "environment": numeric_environment(), "rerankers": {}}
    for reranker, tops in report.items():
        localization: dict = {}
        for k, sessions in tops.items():
            for session, table in sessions.items():
                entry = localization.setdefault(session, {"num_queries": table["num_queries"]})
                entry[f"top{k}"] = {th: table[th] for th in POSE_THRESHOLDS}
                entry[f"top{k}_ci95"] = table["ci95"]
        out["rerankers"][reranker] = {"localization": localization}
        if heldout is not None:
            out["rerankers"][reranker]["retrieval"] = {
                "heldout": {"map@10": heldout[f"map10_{reranker}"],
                            "num_queries": heldout["queries"]}}
    return out


if __name__ == "__main__":
    cli()
