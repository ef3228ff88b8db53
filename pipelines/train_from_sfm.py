"""Train GCSA on an hloc reference model alone: COLMAP model + features + global descriptors
-> checkpoint (no LaMAR Capture, no radio needed).

    python -m pipelines.train_from_sfm --reference_sfm sfm/ --features feats.h5 \
        --global_descriptors global.h5 --output outputs/gcsa

Steps, each in its own folder of `--output` keyed by its conf and the content of what it read
(`gcsa_hloc.steps`: a rerun with the same inputs recomputes nothing, changed inputs recompute):
1. side information of the database from the model (`side_info.main(None, ..., db_model=)`:
   poses, headings), unless `--side_info` gives a file (which may add radio / query headings);
2. database-database labels (`ground_truth.main_from_model`: each model image a training
   query against its top candidates, its own neighbouring frames excluded; Sampson rule);
3. a split by query into test (15 %, held out: a place, i.e. a contiguous block of the map
   along its main horizontal axis, with 5 % of the images on either side dropped, so that the
   test queries' place was never a training query; a test query's candidates come from the
   other sequences of the model only, as a real query's come from other recordings), then the
   rest at random into fit (85 %) and select (15 %, model selection);
4. `train.main` with the affinities the data supports: `positional-db` always, `radio` only
   if the side-info file has radio for the database, `heading` only if it has headings of
   images outside the model (a query compass; model images always have one, queries of an
   hloc dataset do not). Conf: `lamar` on CUDA, else `tiny` below 100 images, else `cpu`;
5. prints the test part's mAP@10 without re-ranking (`none`) and with the trained model, and
   the gain with its 95 % paired bootstrap interval; the gain is stored in the checkpoint
   ("heldout"), and every re-ranking with it logs the gain and warns where it is not shown
   to be positive.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from gcsa_hloc import evaluate, ground_truth, logger, side_info, train
from gcsa_hloc.affinity import AFFINITIES, check_names
from gcsa_hloc.errors import (UnknownNameError, UserError, about, command, existing_dir,
                              existing_file, output_dir, positive)
from gcsa_hloc.intervals import paired_interval
from gcsa_hloc.io import atomic_path, list_h5_names
from gcsa_hloc.labels import load_table
from gcsa_hloc.matching import check_conf as check_matcher
from gcsa_hloc.model import read_checkpoint, update_checkpoint
from gcsa_hloc.rerank import get_reranker
from gcsa_hloc.steps import Step, Steps
from gcsa_hloc.train_conf import CONFS as TRAIN_CONFS
from gcsa_hloc.train_inputs import check_h5_images

SMALL_MAP = 100  # posed images below which the CPU default conf is `tiny`
TEST_FRACTION = 0.15
TEST_GAP = 0.05  # fraction of the images on either side of the held-out place, left out
SELECT_FRACTION = 0.15


def choose_conf(num_images: int, cuda: bool) -> str:
    """The paper's `lamar` conf on CUDA; on CPU `tiny` for small maps, else `cpu`."""
    if cuda:
        return "lamar"
    return "tiny" if num_images < SMALL_MAP else "cpu"


def supported_affinities(side_path: Path, model_names: Sequence[str]) -> list[str]:
    """The side affinities a side-info file supports for a model (see the module docstring)."""
    side = side_info.load_side_info(side_path, list(model_names))
    if not bool(side.has_pose.all()):
        raise UserError(f"--side_info: {side_path} lacks the pose of some model images: write it "
                        "with `python -m gcsa_hloc.side_info --db_model <reference_sfm>`.")
    affinities = ["positional-db"]
    if bool(side.has_radio.any()):
        affinities.append("radio")
    others = sorted(set(list_h5_names(side_path)) - set(model_names))
    if others and bool(side_info.load_side_info(side_path, others).has_heading.any()):
        affinities.append("heading")
    return affinities


def check_inputs(reference_sfm: Path, features: Path, global_descriptors: Path, output: Path,
                 side_info_path: Path | None, train_conf: str | None,
                 affinities: Sequence[str] | None, num_candidates: int | None,
                 matcher: str | None, matches: Path | None, exclude_frames: int,
                 max_queries: int | None, seed: int, train_seed: int = 0
                 ) -> tuple[list[str], dict[str, np.ndarray]]:
    """Refuse bad flags, paths and files before the first step runs; returns the names of the
    posed model images and their camera-to-world poses."""
    if train_conf is not None and train_conf not in TRAIN_CONFS:
        raise UnknownNameError(f"--train_conf: unknown conf {train_conf!r}; choose from "
                               f"{sorted(TRAIN_CONFS)}.")
    with about("--affinities"):
        check_names(affinities or [])
    if matcher is not None:
        check_matcher(matcher, "--matcher")
    positive("--num_candidates", num_candidates)
    positive("--exclude_frames", exclude_frames, zero=True)
    positive("--max_queries", max_queries)
    positive("--seed", seed, zero=True)
    positive("--train_seed", train_seed, zero=True)
    existing_dir("--reference_sfm", reference_sfm)
    output_dir("--output", output, [reference_sfm])
    with about("--reference_sfm"):
        names, _, poses = ground_truth.posed_model_images(Path(reference_sfm))
    model = f"the model {reference_sfm}"
    check_h5_images("--features", [features], names, "keypoints", model)
    check_h5_images("--global_descriptors", [global_descriptors], names, "global_descriptor",
                    model)
    if side_info_path is not None:
        check_h5_images("--side_info", [side_info_path], names, of=model)
    existing_file("--matches", matches)
    return names, poses


def main(
    reference_sfm: Path,
    features: Path,
    global_descriptors: Path,
    output: Path,
    side_info_path: Path | None = None,
    train_conf: str | None = None,
    affinities: Sequence[str] | None = None,
    num_candidates: int | None = None,
    matcher: str | None = None,
    matches: Path | None = None,
    exclude_frames: int = ground_truth.EXCLUDE_FRAMES,
    max_queries: int | None = None,
    seed: int = 0,
    train_seed: int = 0,
) -> dict:
    """Train GCSA on the model; returns {checkpoint, side_info, conf, affinities, test mAP@10 of
    none and gcsa, ...} (also written to `output/result.json`)."""
    start = time.perf_counter()
    output = Path(output)
    names, poses = check_inputs(reference_sfm, features, global_descriptors, output, side_info_path,
                         train_conf, affinities, num_candidates, matcher, matches,
                         exclude_frames, max_queries, seed, train_seed)
    steps = Steps(output)  # every file keyed by the content of what it read
    model_id = steps.digests.tree(reference_sfm, sorted(p for p in Path(reference_sfm).iterdir()
                                                        if p.is_file()))
    if side_info_path is None:
        side_path = steps.run(
            "side_info", "model", side_info.main,
            {"window_s": side_info.WINDOW_S, "query_poses": "none"}, conf_as=None,
            what="side information", inputs={"model": model_id},
            outputs={"output": "side_info.h5"},
            given={"scene_dir": None, "db_model": Path(reference_sfm)}) / "side_info.h5"
    else:
        side_path = Path(side_info_path)
    if affinities is None:
        affinities = supported_affinities(side_path, names)
    conf_name = train_conf or choose_conf(len(names), torch.cuda.is_available())
    conf = {**TRAIN_CONFS[conf_name], "affinities": list(affinities), "seed": train_seed}
    logger.info("Training conf %s with affinities %s (%d model images).", conf_name,
                conf["affinities"], len(names))
    if num_candidates is None:
        num_candidates = max(conf["K"], conf["K1"])
    label_conf = dict(num_candidates=num_candidates, matcher=matcher, seed=seed,
                      exclude_frames=exclude_frames, max_queries=max_queries,
                      test_fraction=TEST_FRACTION, test_gap=TEST_GAP,
                      test_split="place-other-sequences", select_fraction=SELECT_FRACTION)
    labels = steps.run(
        "labels", "model", model_labels, label_conf, what="labels",
        inputs={"model": model_id, "features": steps.file(features),
                "descriptors": steps.file(global_descriptors), "matches": steps.file(matches)},
        outputs={"output": "labels.npz"},
        given={"reference_sfm": reference_sfm, "global_descriptors": global_descriptors,
               "features": features, "matches": matches, "names": names, "poses": poses})
    fit = labels / "labels-fit.npz"
    conf = train.fit_to_labels(conf, fit)
    trained = steps.run(
        "train", f"gcsa-{conf_name}", train_and_test, conf, step_as="step", what="training",
        inputs={"labels": labels, "descriptors": steps.file(global_descriptors),
                "side": steps.file(side_path)},
        outputs={"output": "."},
        given={"labels": labels.dir, "global_descriptors": global_descriptors,
               "side_info": side_path})
    checkpoint = trained / "gcsa.pt"
    heldout = read_checkpoint(checkpoint)["heldout"]
    result = dict(checkpoint=str(checkpoint), side_info=str(side_path), conf=conf_name,
                  affinities=conf["affinities"], test_queries=heldout["queries"],
                  map10_none=heldout["map10_none"], map10_gcsa=heldout["map10_gcsa"],
                  gain=heldout["gain"], gain_ci95=heldout["gain_ci95"],
                  seconds=time.perf_counter() - start)
    low, high = heldout["gain_ci95"]
    print(f"held-out place ({heldout['queries']} queries with a relevant candidate): mAP@10 "
          f"none {heldout['map10_none']:.1f} -> gcsa {heldout['map10_gcsa']:.1f}, gain "
          f"{heldout['gain']:+.1f} [{low:+.1f}, {high:+.1f}] (95 % paired bootstrap); "
          f"checkpoint {checkpoint}")
    with atomic_path(output / "result.json") as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n")
    return result


def model_labels(conf: dict, reference_sfm: Path, global_descriptors: Path, features: Path,
                 matches: Path | None, names: Sequence[str], poses: dict, output: Path) -> None:
    """The labels step: the model's images labelled against each other, a contiguous place
    held out for the test (`conf["test_fraction"]`, gap `test_gap`), the rest split into fit
    and select."""
    queries = ground_truth.model_queries(names, conf["max_queries"], conf["seed"])
    held, dropped = ground_truth.place_block(np.stack([poses[q][:3, 3] for q in queries]),
                                             conf["test_fraction"], conf["test_gap"], conf["seed"])
    held_out = [q for q, h in zip(queries, held) if h]
    ground_truth.main_from_model(reference_sfm, global_descriptors, features, output,
                                 conf["num_candidates"], conf["max_queries"], conf["matcher"],
                                 matches, conf["seed"], conf["exclude_frames"], isolated=held_out)
    rest, test = output.with_name("labels-rest.npz"), output.with_name("labels-test.npz")
    ground_truth.split_labels(output, rest, test, conf["test_fraction"], conf["seed"],
                              held=held_out, dropped=[q for q, d in zip(queries, dropped) if d])
    ground_truth.split_labels(rest, output.with_name("labels-fit.npz"),
                              output.with_name("labels-select.npz"), conf["select_fraction"],
                              conf["seed"])


def train_and_test(conf: dict, step: Step, labels: Path, global_descriptors: Path, side_info: Path,
                   output: Path) -> None:
    """The training step: GCSA on the fit labels, selected on the select labels, and its
    held-out gain stored in the checkpoint (`heldout`)."""
    checkpoint = train.main(conf, labels / "labels-fit.npz", [labels / "labels-select.npz"],
                            [global_descriptors], output, side_info=side_info, method="gcsa",
                            descriptor_conf={"name": Path(global_descriptors).stem},
                            step=step)
    update_checkpoint(checkpoint, heldout=heldout_gain(labels / "labels-test.npz",
                                                       global_descriptors, side_info, checkpoint))


def heldout_gain(test: Path, global_descriptors: Path, side_path: Path, checkpoint: Path
                 ) -> dict:
    """mAP@10 of none and gcsa on the held-out place, and gcsa's gain with its 95 % paired
    bootstrap interval (units: query frames where the names tell them, else images)."""
    table, splits = load_table([test], [global_descriptors], side_path)
    split = splits[0]
    rerankers = {"none": get_reranker("none"),
                 "gcsa": get_reranker("gcsa", {"device": "cpu"}, checkpoint)}
    ap, keep = {}, None
    for name, reranker in rerankers.items():
        labels, _ = evaluate.ranked_labels(table, split, reranker, label=name)
        keep, values = evaluate.retrieval_per_query(labels, split.num_pos)
        ap[name] = values["mAP@10"]
    units = evaluate.frame_units([table.names[i] for i in split.query[torch.from_numpy(keep)]])
    gain = paired_interval(ap["gcsa"], ap["none"], units).scaled(100)
    return {"split": "place", "queries": int(keep.sum()),
            "map10_none": 100 * float(ap["none"].mean()),
            "map10_gcsa": 100 * float(ap["gcsa"].mean()),
            "gain": gain.value, "gain_ci95": gain.bounds}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference_sfm", type=Path, required=True,
                        help="COLMAP model with the database poses (binary or text)")
    parser.add_argument("--features", type=Path, required=True, help="local features h5")
    parser.add_argument("--global_descriptors", type=Path, required=True, help="global-feats h5")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--side_info", type=Path,
                        help="side-info file with database poses (and radio / query headings)")
    parser.add_argument("--train_conf", choices=sorted(TRAIN_CONFS),
                        help="default: lamar on CUDA, else tiny (< 100 images) or cpu")
    parser.add_argument("--affinities", nargs="*", choices=AFFINITIES,
                        help="override the supported affinities")
    parser.add_argument("--num_candidates", type=int, help="labelled candidates per query")
    parser.add_argument("--matcher", help="label matcher (default: LightGlue on CUDA, else mnn)")
    parser.add_argument("--matches", type=Path, help="existing matches of the labelled pairs")
    parser.add_argument("--exclude_frames", type=int, default=ground_truth.EXCLUDE_FRAMES)
    parser.add_argument("--max_queries", type=int, help="subsample the training queries")
    parser.add_argument("--seed", type=int, default=0, help="the label splits")
    parser.add_argument("--train_seed", type=int, default=0,
                        help="GCSA training (initialisation, batches, dropout)")
    return parser.parse_args(argv)


@command
def cli(argv: Sequence[str] | None = None) -> dict:
    """Entry point of `python -m pipelines.train_from_sfm`."""
    args = parse_args(argv)
    return main(args.reference_sfm, args.features, args.global_descriptors, args.output,
                args.side_info, args.train_conf, args.affinities, args.num_candidates,
                args.matcher, args.matches, args.exclude_frames, args.max_queries, args.seed,
                args.train_seed)


if __name__ == "__main__":
    cli()
