"""Localize LaMAR queries with GCSA-re-ranked retrieval, end to end (the main job).

Without `--scene_dir` it generates (once, cached) the synthetic default scene and runs on it;
with `--scene_dir` it runs on a real LaMAR scene (e.g. datasets/lamar/CAB). Steps, each an
hloc-style module talking through hloc/LaMAR files:
features + global descriptors -> side information -> map-map pairs (top 100 ∩ frustums, 20 m)
-> matching -> triangulation with the known map poses -> ground-truth labels + two-stage training
(unless `--checkpoint`) -> per re-ranker: query pairs (top `--num_candidates` re-ranked), matching,
pycolmap localization with the top 1 and top 10 -> recall table, JSON, LaMAR poses, PNGs
(recall curves; unless `--no_pictures`, re-ranking examples, matches and floor maps).

Every step has its own folder in `--outputs` (`<step>/<label>-<key>/`, see gcsa_hloc.steps),
keyed by its conf and by the identity of what it reads: the content of the scene's images and
session files, and the keys of the steps before it. A re-run with the same inputs recomputes
nothing, a changed input recomputes what depends on it, and h5 outputs are appended in place
(locked, resumable), so concurrent runs into one `--outputs` share their work safely. The
report goes to `--outputs/results/<scene folder name>/`, with the wall time of each step that ran
(`results-timings.json` beside `results.json`: the printed "Time per step", and the numeric
libraries' versions, SIMD levels and threads, `environment.numeric_environment`).

`--device` (default: CUDA when available) is passed to every step that runs a network. On CUDA
the labels are matched with LightGlue (`--matcher`, the mission's ground truth) and GCSA trains
with the paper's `lamar` conf; on the CPU with the ~100x faster `mnn` and the `cpu` conf;
`--label_matcher` / `--train_conf` override either (`device_defaults`).
"""
from __future__ import annotations

import argparse
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import numpy as np
import torch

from gcsa_hloc import (
    features,
    global_features,
    ground_truth,
    localize,
    logger,
    matching,
    pairs_from_gcsa,
    report,
    side_info,
    synthetic,
    train,
    train_conf,
    triangulation,
    visualization,
)
from gcsa_hloc.backends import resolve_device
from gcsa_hloc.capture import Capture, ImageRecord, read_trajectories
from gcsa_hloc.distributed import init_distributed, on_first_rank
from gcsa_hloc.environment import numeric_environment
from gcsa_hloc.evaluate import (POSE_THRESHOLDS, expanded_frames, lamar_pose_errors, pose_errors,
                                pose_successes, ranked_relevance, retrieval_per_query)
from gcsa_hloc.errors import (MAX_COUNT, FormatError, UnknownNameError, UserError, about,
                              command, existing_dir, existing_file, output_dir, output_file,
                              positive)
from gcsa_hloc.intervals import mean_interval, paired_differences
from gcsa_hloc.io import (pairs_to_retrieval, read_pairs, read_results, write_results,
                          write_top_pairs)
from gcsa_hloc.labels import load_labels
from gcsa_hloc.model import read_checkpoint
from gcsa_hloc.rerank import LEARNED, RERANKERS
from gcsa_hloc.steps import Step, Steps, stable_hash
from gcsa_hloc.threads import network_seconds

if TYPE_CHECKING:  # importing pycolmap before numpy breaks Pillow's PNG writer (a zlib clash)
    import pycolmap

SELECT_FRACTION = 0.15  # map training queries held out for model selection
CLUSTERING = ("off", "inliers", "rank")  # --covisibility_clustering


def seconds_since_start() -> float | None:
    """Wall seconds since this process started (interpreter and imports: torch alone takes
    seconds), from Linux's /proc; None elsewhere."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # starttime, in ticks since boot
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - started)
    except (OSError, IndexError, ValueError, AttributeError):
        return None


class Timer:
    """Wall time per pipeline step, printed as a summary at the end."""

    def __init__(self, started: float | None = None) -> None:
        """`started`: the seconds before the job, where it is the process (`main()`)."""
        self.times: dict[str, float] = {} if started is None else {"process start": started}
        self.network: dict[str, float] = {}  # of which network arithmetic (ALIKED, LightGlue)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start, network = time.perf_counter(), network_seconds()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start
            network = network_seconds() - network
            if network > 0:
                self.network[name] = self.network.get(name, 0.0) + network

    def summary(self) -> str:
        total, network = sum(self.times.values()), sum(self.network.values())
        rows = [f"  {k:<28}{v:8.1f} s" + (f"  ({self.network[k]:.1f} s network arithmetic)"
                                          if k in self.network else "")
                for k, v in self.times.items()]
        rest = (f"  everything but the networks' arithmetic: {total - network:.1f} s = "
                f"{(total - network) / network:.2f}x their {network:.1f} s" if network else None)
        return "\n".join(["Time per step:", *rows, f"  {'total':<28}{total:8.1f} s",
                          *([rest] if rest else [])])


def device_of(session_id: str) -> str:
    """LaMAR device name of a query session (hololens sessions are rig queries)."""
    return "hololens" if "hololens" in session_id else "phone"


def prepare_scene(args: argparse.Namespace) -> Path:
    """The scene root: `--scene_dir`, or the synthetic scene of `--preset`, generated once."""
    if args.scene_dir is not None:
        root = Path(args.scene_dir)
        Capture(root)  # raises a FormatError if this is not a LaMAR scene
        return root
    root = args.outputs / "scenes" / f"synthetic-{args.preset}-seed{args.seed}"
    if (root / "sessions").is_dir():
        logger.info("Using the cached synthetic scene %s.", root)
        return root
    logger.info("Generating the synthetic %s scene into %s.", args.preset, root)
    return synthetic.generate(root, preset=args.preset, seed=args.seed)


def select_query_sessions(capture: Capture, requested: Sequence[str] | None) -> list[str]:
    """The requested query sessions, or every query_val session of the scene."""
    if requested:
        missing = [s for s in requested if s not in capture.session_ids]
        if missing:
            raise UnknownNameError(
                f"--queries: session(s) {missing} are not in {capture.root}/sessions "
                f"(found {capture.session_ids})."
            )
        return list(dict.fromkeys(requested))
    found = [s for s in capture.session_ids if s.startswith("query_val")]
    if not found:
        raise UserError(f"{capture.root} has no query_val_* session; pass --queries.")
    return found


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene_dir", type=Path, help="LaMAR scene root (holds sessions/)")
    parser.add_argument("--queries", nargs="+", help="query sessions (default: query_val_*)")
    parser.add_argument("--map_session", default="map")
    parser.add_argument("--outputs", type=Path, default=Path("outputs"))
    parser.add_argument("--preset", default="default", choices=sorted(synthetic.PRESETS),
                        help="synthetic scene when no --scene_dir is given")
    parser.add_argument("--seed", type=int, default=0,
                        help="the synthetic scene, label split and RANSAC")
    parser.add_argument("--train_seed", type=int, default=0,
                        help="GCSA/CSA training (initialisation, batches, dropout)")
    parser.add_argument("--reranker", nargs="+", default=["gcsa"],
                        help=f"one or several of {sorted(RERANKERS)}, or all")
    parser.add_argument("--checkpoint", type=Path, help="GCSA checkpoint (skips training)")
    parser.add_argument("--csa_checkpoint", type=Path, help="CSA checkpoint (skips its training)")
    parser.add_argument("--local_features", default=features.DEFAULT_CONF)
    parser.add_argument("--max_keypoints", type=int, help="override the local feature conf's")
    parser.add_argument("--global_features", default=global_features.DEFAULT_CONF)
    parser.add_argument("--matcher", default=matching.DEFAULT_CONF)
    parser.add_argument("--label_matcher",
                        help="matcher of the ground-truth labelling (default: --matcher on CUDA, "
                             "mnn on the CPU: LightGlue is exact but slow there)")
    parser.add_argument("--train_conf", choices=sorted(train_conf.CONFS),
                        help="default: lamar on CUDA, cpu on the CPU")
    parser.add_argument("--device", help="cpu, cuda or cuda:N for every step that runs a "
                                         "network (default: cuda if available)")
    parser.add_argument("--num_candidates", type=int, default=100)
    parser.add_argument("--num_pairs_map", type=int, default=5)
    parser.add_argument("--num_loc", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--num_label_candidates", type=int, default=64,
                        help="labelled candidates per training query (>= the train conf's K1)")
    parser.add_argument("--max_train_queries", type=int, default=None,
                        help="subsample the map images used as training queries")
    parser.add_argument("--per_camera", action="store_true",
                        help="localize rig (HoloLens) queries camera by camera instead of as rigs (LaMAR)")
    parser.add_argument("--covisibility_clustering", default="rank", choices=CLUSTERING,
                        help="top-k localization: all retrieved images together (off), each "
                             "covisibility cluster on its own keeping the pose with the most "
                             "inliers (inliers: hloc's localize_sfm), or the first cluster by "
                             "the rank of its best image that gives a pose (rank)")
    parser.add_argument("--recall_per_image", action="store_true",
                        help="count pose recall per query image present, not as LaMAR does "
                             "(rig poses expanded to every camera of rigs.txt)")
    parser.add_argument("--oracle", action="store_true",
                        help="also localize with pairs from the true poses (checks localization)")
    parser.add_argument("--shuffle_query_radio", action="store_true",
                        help="negative control: permute the query images' radio among them "
                             "(seeded by --seed); GCSA's radio gain should vanish")
    parser.add_argument("--json", type=Path, help="results JSON (default: in the outputs folder)")
    parser.add_argument("--no_pictures", action="store_true",
                        help="skip the example, matches and floor-map PNGs beside the JSON")
    return parser.parse_args(argv)


def device_defaults(device: torch.device, label_matcher: str | None, train_conf_name: str | None,
                    matcher: str) -> tuple[str, str]:
    """(label matcher, train conf) where the flags leave them None: on CUDA LightGlue labels
    (`matcher`, that of the local features) and the paper's `lamar` conf, on the CPU the fast
    `mnn` and the `cpu` conf; the choice and its reason are logged."""
    cuda = device.type == "cuda"
    chosen = (label_matcher or (matcher if cuda else "mnn"),
              train_conf_name or ("lamar" if cuda else "cpu"))
    if label_matcher is None or train_conf_name is None:
        logger.info("%s: labelling with %s and training with the %s conf (give --label_matcher "
                    "/ --train_conf to change).", f"CUDA ({device})" if cuda else "No CUDA",
                    *chosen)
    return chosen


def resolve_rerankers(names: Sequence[str]) -> list[str]:
    """The re-rankers to run, `all` expanded, unknown names rejected."""
    if "all" in names:
        return list(RERANKERS)
    unknown = [n for n in names if n not in RERANKERS]
    if unknown:
        raise UnknownNameError(f"--reranker: unknown re-ranker(s) {unknown}; choose from "
                               f"{sorted(RERANKERS)} or all")
    return list(dict.fromkeys(names))


@dataclass
class Run:
    """What the steps of one run share: arguments, step layer, scene and its images."""

    args: argparse.Namespace
    steps: Steps
    timer: Timer
    scene: Path
    capture: Capture
    map_images: list[ImageRecord]
    queries: dict[str, list[ImageRecord]]  # per query session
    evaluated: list[str]  # query sessions with ground truth

    @property
    def device(self) -> str:
        """The kind of device the networks run on (cpu, cuda): in the keys of their steps,
        whose outputs it changes."""
        return self.steps.dist.device.type

    @property
    def image_dir(self) -> Path:
        return self.scene / "sessions"

    @property
    def map_names(self) -> list[str]:
        return [r.name for r in self.map_images]

    @property
    def query_names(self) -> list[str]:
        return sorted(r.name for recs in self.queries.values() for r in recs)

    def session(self, sid: str) -> str:
        return self.steps.session(self.scene, sid)

    def sessions(self, ids: Sequence[str]) -> dict[str, str]:
        return {sid: self.session(sid) for sid in ids}


def local_conf(args: argparse.Namespace) -> dict | str:
    """The local feature conf, with `--max_keypoints` applied."""
    conf = features.confs.get(args.local_features, args.local_features)
    if args.max_keypoints is None:
        return conf
    if not isinstance(conf, dict):
        raise UserError("--max_keypoints applies to our own local feature confs only")
    return {**conf, "model": {**conf["model"], "max_num_keypoints": args.max_keypoints}}


def extract_features(run: Run, conf: dict | str) -> Step:
    """Local features of the map and query images (appended: other queries add to it)."""
    return run.steps.run(
        "features", run.args.local_features, features.main, {"conf": conf, "as_half": True},
        conf_as=None, what="local features", append=True, sharded=True,
        inputs={"images": run.steps.images(run.image_dir), "device": run.device},
        outputs={"feature_path": "features.h5"},
        given={"image_dir": run.image_dir, "image_list": run.map_names + run.query_names,
               "overwrite": False, "device": run.args.device})


def describe_globally(run: Run, feats: Step, conf: dict | str) -> Step:
    """Global descriptors of map and queries, the vocabulary fitted on the map (appended)."""
    return run.steps.run(
        "global", run.args.global_features, global_features.main,
        {"conf": conf, "as_half": False}, conf_as=None, what="global descriptors", append=True,
        inputs={"features": feats, "fit": stable_hash(run.map_names),  # the images it reads
                "device": run.device},
        outputs={"global_path": "global-feats.h5"},
        given={"features": feats / "features.h5", "image_list": run.map_names + run.query_names,
               "fit_list": run.map_names, "image_dir": run.image_dir, "overwrite": False,
               "device": run.args.device})


def side_information(run: Run) -> Step:
    """Database poses and radio descriptors (past-only window for queries)."""
    sessions = [run.args.map_session, *run.queries]
    shuffle = run.args.seed if run.args.shuffle_query_radio else None
    conf = {"sessions": sessions, "shuffle_query_radio": shuffle, "window_s": side_info.WINDOW_S,
            "query_poses": "none"}
    return run.steps.run(
        "side_info", "lamar" if shuffle is None else "lamar-shuffled", side_info.main, conf,
        conf_as=None, what="side information", inputs=run.sessions(sessions),
        outputs={"output": "side_info.h5"}, given={"scene_dir": run.scene})


def match(run: Run, feats: Step, conf_name: str, pairs: Path, what: str) -> Step:
    """Match a pairs file into the matches file of (matcher conf, features): appended."""
    return run.steps.run(
        "matches", conf_name, matching.main, matching.confs.get(conf_name, conf_name), what=what,
        append=True, sharded=True, inputs={"features": feats, "device": run.device},
        outputs={"matches": "matches.h5"},
        given={"pairs": pairs, "features": feats / "features.h5", "overwrite": False,
               "device": run.args.device})


def build_map(run: Run, feats: Step, glob: Step, side: Step) -> tuple[Step, Step]:
    """Map-map pairs (top 100 whose frustums intersect), their matches, triangulation.

    The pairs read only the map poses of the side information: they are keyed by the map
    session, so other query sessions do not rebuild the map."""
    n = run.args.num_pairs_map
    map_id = run.session(run.args.map_session)
    pairs = run.steps.run(
        "pairs", f"map-top{n}", pairs_from_gcsa.main,
        {"num_matched": n, "reranker": "none", "num_candidates": 100,
         "conf": {"frustum_filter": True}},
        conf_as=None, what="map pairs",
        inputs={"descriptors": glob, "map": map_id, "device": run.device},
        outputs={"output": "pairs.txt"},
        given={"descriptors": glob / "global-feats.h5", "query_list": run.map_names,
               "db_list": run.map_names, "side_info": side / "side_info.h5",
               "device": run.args.device})
    matches = match(run, feats, run.args.matcher, pairs / "pairs.txt", "map matching")
    sfm = run.steps.run(
        "sfm", "triangulation", triangulation.triangulate,
        {"max_error": triangulation.MAX_ERROR, "seed": run.args.seed}, conf_as=None,
        what="triangulation", inputs={"pairs": pairs, "matches": matches, "map": map_id},
        outputs={"sfm_dir": "model"},
        given={"reference": triangulation.reconstruction_from_images(run.map_images),
               "image_dir": run.image_dir, "pairs": pairs / "pairs.txt",
               "features": feats / "features.h5", "matches": matches / "matches.h5"})
    return matches, sfm


def write_labels(scene: Path, global_descriptors: Path, features: Path, output: Path, *,
                 mode: str, matcher: str, matches: Path | None, num_candidates: int,
                 max_queries: int | None, select_fraction: float | None, seed: int,
                 tau2: float, min_score: float, map_session: str, query_sessions: Sequence[str],
                 device: str | None) -> None:
    """The labels step: ground_truth.main into `output` (sharded under torchrun); in `train`
    mode rank 0 splits the map's training queries into fit and select beside it."""
    ground_truth.main(scene, global_descriptors, features, output, mode=mode,
                      num_candidates=num_candidates, max_queries=max_queries, matcher=matcher,
                      matches=matches, seed=seed, map_session=map_session,
                      query_sessions=query_sessions, tau2=tau2, min_score=min_score,
                      device=device)
    if select_fraction is not None and init_distributed(device).rank == 0:
        ground_truth.split_labels(output, output.with_name("labels-fit.npz"),
                                  output.with_name("labels-select.npz"), select_fraction, seed)


def label(run: Run, feats: Step, glob: Step, mode: str) -> Step:
    """Sampson-score labels: the query_val images (`val`) or every map image (`train`,
    then split off the model-selection queries) against their top candidates."""
    args = run.args
    val = mode == "val"
    conf = {"mode": mode, "matcher": args.label_matcher, "seed": args.seed,
            "num_candidates": args.num_candidates if val else args.num_label_candidates,
            "max_queries": None if val else args.max_train_queries,
            "select_fraction": None if val else SELECT_FRACTION,
            "tau2": ground_truth.TAU2, "min_score": ground_truth.MIN_SCORE}
    # mnn matches stay in memory (`ground_truth.held_in_memory`; under torchrun they pass
    # through a file in the labels' folder); LightGlue's are a matches step of their own
    label_matches = None if ground_truth.held_in_memory(args.label_matcher, None, 1) else (
        run.steps.step("matches", args.label_matcher,
                       matching.confs.get(args.label_matcher, args.label_matcher),
                       features=feats, device=run.device))
    sessions = [args.map_session, *(run.evaluated if val else [])]
    return run.steps.run(
        "labels", f"{mode}-{args.label_matcher}", write_labels, conf, conf_as=None,
        what=f"labels ({mode})", also_writes=[label_matches] if label_matches else [],
        sharded=True, inputs={"features": feats, "descriptors": glob, "matches": label_matches,
                              "device": run.device, **run.sessions(sessions)},
        outputs={"output": "labels.npz"},
        given={"scene": run.scene, "global_descriptors": glob / "global-feats.h5",
               "features": feats / "features.h5",
               "matches": label_matches / "matches.h5" if label_matches else None,
               "map_session": args.map_session, "query_sessions": run.evaluated,
               "device": args.device})


def train_reranker(run: Run, method: str, labels: Step, glob: Step, side: Step,
                   descriptor_conf: dict) -> Step:
    """A CSA or GCSA checkpoint trained on the map labels (resumes an interrupted training)."""
    conf = train.fit_to_labels({**train_conf.CONFS[run.args.train_conf], "seed": run.args.train_seed},
                               labels / "labels-fit.npz")
    return run.steps.run(
        "train", f"{method}-{run.args.train_conf}", train.main, {"conf": conf, "method": method},
        conf_as=None, step_as="step", what=f"training ({method})",
        inputs={"labels": labels, "descriptors": glob, "side": side, "device": run.device},
        outputs={"output": "."},
        given={"train": labels / "labels-fit.npz", "val": [labels / "labels-select.npz"],
               "global_descriptors": [glob / "global-feats.h5"],
               "side_info": side / "side_info.h5", "descriptor_conf": descriptor_conf,
               "overwrite": False, "resume": False, "device": run.args.device})


def rank_pairs(descriptors: Path, output: Path, *, reranker: str, num: int, num_loc: list[int],
               query_list: list[str], db_list: list[str], checkpoint: Path | None,
               side_info: Path, device: str | None) -> None:
    """The query pairs step: the top `num` re-ranked into `output`, and its top-k files."""
    pairs_from_gcsa.main(descriptors, output, num, query_list=query_list, db_list=db_list,
                         reranker=reranker, num_candidates=num, checkpoint=checkpoint,
                         side_info=side_info, device=device)
    write_top_pairs(output, num_loc)


def rank(run: Run, name: str, glob: Step, side: Step, checkpoint: str | None,
         checkpoint_path: Path | None) -> Step:
    """Query pairs: the top `--num_candidates` re-ranked by `name`, and their top-k files."""
    args = run.args
    return run.steps.run(
        "pairs", f"query-{name}", rank_pairs,
        {"reranker": name, "num": args.num_candidates, "num_loc": sorted(set(args.num_loc))},
        conf_as=None, what=f"re-ranking ({name})",
        inputs={"descriptors": glob, "side": side, "checkpoint": checkpoint,
                "queries": run.sessions(list(run.queries)), "map": run.session(args.map_session),
                "device": run.device},
        outputs={"output": "pairs.txt"},
        given={"descriptors": glob / "global-feats.h5", "query_list": run.query_names,
               "db_list": run.map_names, "checkpoint": checkpoint_path,
               "side_info": side / "side_info.h5", "device": args.device})


def oracle_pairs(labels: Path, poses: dict[str, np.ndarray], output: Path, *,
                 num_loc: list[int]) -> None:
    """The oracle pairs step: each query's best-scoring overlapping candidates by the labels."""
    ground_truth.oracle_pairs(output, load_labels(labels), poses, max(num_loc))
    write_top_pairs(output, num_loc)


def oracle(run: Run, labels: Step) -> Step:
    """Pairs from the true poses (the best-scoring overlapping candidates of each query)."""
    poses = {r.name: r.cam_to_world for r in run.map_images}
    poses.update({r.name: r.cam_to_world for sid in run.evaluated for r in run.queries[sid]})
    return run.steps.run(
        "pairs", "query-oracle", oracle_pairs, {"num_loc": sorted(set(run.args.num_loc))},
        conf_as=None, what="re-ranking (oracle)", inputs={"labels": labels},
        outputs={"output": "pairs.txt"},
        given={"labels": labels / "labels.npz", "poses": poses})


def localize_pairs(reconstruction: pycolmap.Reconstruction, queries: list[localize.Query],
                   pairs: Path, features: Path, matches: Path, results: Path, poses: Path, *,
                   k: int, rig: bool, seed: int, covisibility_clustering: str) -> None:
    """The localization step: poses of the queries from a top-k pairs file, as hloc results
    and LaMAR poses files (`poses_<session>.txt`, keyed names)."""
    res = localize.localize(reconstruction, queries, pairs_to_retrieval(read_pairs(pairs)),
                            features, matches, rig=rig, seed=seed,
                            covisibility_clustering=covisibility_clustering != "off",
                            cluster_by_rank=covisibility_clustering == "rank")
    write_results(results, res)
    localize.write_session_poses(poses, res, queries)


def localize_queries(run: Run, ranking: Step, k: int, feats: Step, matches: Step, sfm: Step,
                     reconstruction: pycolmap.Reconstruction, loc_queries: list[localize.Query]
                     ) -> Step:
    """Poses of the queries from their top-k pairs: hloc results and LaMAR poses files."""
    return run.steps.run(
        "localization", f"{ranking.label}-top{k}", localize_pairs,
        {"k": k, "rig": not run.args.per_camera, "seed": run.args.seed,
         "covisibility_clustering": run.args.covisibility_clustering},
        conf_as=None, what="localization",
        inputs={"pairs": ranking, "matches": matches, "sfm": sfm, "features": feats,
                "queries": run.sessions(list(run.queries))},
        outputs={"results": "results.txt", "poses": "poses"},
        given={"reconstruction": reconstruction, "queries": loc_queries,
               "pairs": ranking / f"pairs-top{k}.txt", "features": feats / "features.h5",
               "matches": matches / "matches.h5"})


def pose_errors_of(run: Run, step: Step, sid: str
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors of a localization step's poses of one query session, and the frame (session,
    timestamp, rig or camera: the bootstrap unit) of each: counted as LaMAR counts them (its
    poses file, rigs expanded to every camera of rigs.txt), or per query image present with
    `--recall_per_image`."""
    if run.args.recall_per_image:
        records = run.queries[sid]
        gt = {r.name: r.cam_to_world for r in records}
        frames = [(sid, r.timestamp, r.key_id) for r in records]
        return (*pose_errors(read_results(step / "results.txt"), gt), np.array(frames, str))
    session = run.capture.session(sid)
    poses = read_trajectories(step / f"poses_{sid}.txt")
    estimates = {key: poses[key] for key in poses.keys()}
    gt = session.query_ground_truth()
    frames = [(sid, ts, device) for ts, device in expanded_frames(gt, session.rigs)]
    return (*lamar_pose_errors(estimates, gt, session.rigs), np.array(frames, str))


def retrieval_per_device(run: Run, pairs: Path, labels: dict
                         ) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per-query AP@10 and hit@10 of a ranking by the query_val labels, with the frame of each
    query (the cameras of a rig frame share one), per device and pooled: {device: {"map@10" /
    "recall@10": (values, frames)}} of the queries with a relevant map image."""
    retrieval = pairs_to_retrieval(read_pairs(pairs))
    rel, num_pos = ranked_relevance(retrieval, labels, run.args.num_candidates)
    keep, values = retrieval_per_query(rel, num_pos, map_ks=(10,), recall_ks=(10,))
    devices = np.array([device_of(str(q).split("/", 1)[0]) for q in labels["query_names"]])
    records = {r.name: r for recs in run.queries.values() for r in recs}
    kept = [records[str(q)] for q in labels["query_names"][keep]]
    frames = np.array([(r.session, r.timestamp, r.key_id) for r in kept], str)
    out = {}
    for device in [*sorted(set(devices.tolist())), "all"]:
        rows = devices[keep] == device if device != "all" else np.ones(len(kept), bool)
        out[device] = {"map@10": (values["mAP@10"][rows], frames[rows]),
                       "recall@10": (values["Recall@10"][rows], frames[rows])}
    return out


def evaluate(run: Run, rankings: dict[str, Step], localized: dict[tuple[str, int], Step],
             labels: dict | None) -> tuple[dict, dict]:
    """Pose recall per device and top-k, retrieval metrics per re-ranker and device, each with
    its 95 % bootstrap interval over query frames, and each re-ranker's paired difference to
    `none` (`minus_none`); and the errors."""
    counting = "per query image" if run.args.recall_per_image else "lamar"
    results: dict[str, Any] = {"scene": str(run.scene), "seed": run.args.seed,
                               "train_seed": run.args.train_seed, "pose_counting": counting,
                               "rerankers": {}}
    errors: dict[str, dict] = {}
    outcomes: dict[str, dict] = {}  # name -> device -> metric (-> threshold) -> (values, frames)
    for (name, k), step in localized.items():
        entry = results["rerankers"].setdefault(name, {"localization": {}, "retrieval": None})
        entry.setdefault("poses", {})[f"top{k}"] = step.identity
        for sid in run.evaluated:
            device = device_of(sid)
            rot, trans, frames = pose_errors_of(run, step, sid)
            ok = {th: (v, frames) for th, v in pose_successes(rot, trans).items()}
            outcomes.setdefault(name, {}).setdefault(device, {})[f"top{k}"] = ok
            cis = {th: mean_interval(*v).scaled(100) for th, v in ok.items()}
            loc = entry["localization"].setdefault(device, {"num_queries": len(rot)})
            loc[f"top{k}"] = {th: ci.value for th, ci in cis.items()}
            loc[f"top{k}_ci95"] = {th: ci.bounds for th, ci in cis.items()}
            errors.setdefault(name, {}).setdefault(device, {})[f"top{k}"] = (rot, trans)
        if labels is not None and name != "oracle" and entry["retrieval"] is None:
            per_device = retrieval_per_device(run, rankings[name] / "pairs.txt", labels)
            entry["retrieval"] = {}
            for device, metrics in per_device.items():
                outcomes[name].setdefault(device, {}).update(metrics)
                cis = {key: mean_interval(*v).scaled(100) for key, v in metrics.items()}
                entry["retrieval"][device] = {
                    "num_queries": len(metrics["map@10"][0]),
                    **{key: ci.value for key, ci in cis.items()},
                    **{f"{key}_ci95": ci.bounds for key, ci in cis.items()}}
    for name, entry in results["rerankers"].items():
        if name != "none" and "none" in outcomes:
            entry["minus_none"] = paired_differences(outcomes[name], outcomes["none"], 100)
    return results, errors


def start(args: argparse.Namespace, started: float | None = None) -> Run:
    """Join the torchrun group if there is one, read the scene (rank 0 generates it) and check
    every name and session before the first step runs."""
    timer = Timer(started)
    d = init_distributed(args.device)
    with timer("scene"):
        scene = on_first_rank(d, lambda: prepare_scene(args))
    capture = Capture(scene)
    query_sessions = select_query_sessions(capture, args.queries)
    if args.map_session not in capture.session_ids:
        raise UnknownNameError(f"--map_session: {args.map_session} is not in {scene}/sessions "
                               f"(found {capture.session_ids}).")
    with timer("read capture"):
        map_images = [r for r in capture.session(args.map_session).images()
                      if r.cam_to_world is not None]
        queries = {sid: capture.session(sid).query_images() for sid in query_sessions}
    if not map_images:
        raise FormatError(f"--map_session: the session {args.map_session} of {scene} has no "
                          f"image with a known pose.")
    empty = [sid for sid, recs in queries.items() if not recs]
    if empty:
        raise UserError(f"--queries: the session(s) {empty} of {scene} hold no query image.")
    evaluated = [sid for sid in query_sessions if capture.session(sid).ground_truth_available()]
    for sid in sorted(set(query_sessions) - set(evaluated)):
        logger.warning("Session %s has no ground truth: its poses are written, not evaluated.", sid)
    return Run(args, Steps(args.outputs, timer, d), timer, scene, capture, map_images, queries,
               evaluated)


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad flags before any work: counts, conf and re-ranker names, paths, checkpoints."""
    for flag in ("num_candidates", "num_pairs_map", "num_label_candidates", "max_train_queries",
                 "max_keypoints"):
        positive(f"--{flag}", getattr(args, flag), at_most=MAX_COUNT)
    for k in args.num_loc:
        positive("--num_loc", k, at_most=MAX_COUNT)
    positive("--seed", args.seed, zero=True)
    positive("--train_seed", args.train_seed, zero=True)
    resolve_rerankers(args.reranker)
    features.check_conf(args.local_features, "--local_features")
    global_features.check_conf(args.global_features, "--global_features")
    matching.check_conf(args.matcher, "--matcher")
    matching.check_conf(args.label_matcher, "--label_matcher")
    local_conf(args)
    existing_dir("--scene_dir", args.scene_dir)
    output_dir("--outputs", args.outputs, [args.scene_dir])
    output_file("--json", args.json, [args.scene_dir, args.checkpoint, args.csa_checkpoint],
                [args.outputs])
    for flag in ("checkpoint", "csa_checkpoint"):
        existing_file(f"--{flag}", getattr(args, flag))
        if getattr(args, flag) is not None:
            with about(f"--{flag}"):
                read_checkpoint(getattr(args, flag))


@command
def main(argv: Sequence[str] | None = None) -> dict:
    """Run the whole pipeline; returns the results dict written to the JSON file.

    Bad input (a flag, not a LaMAR scene, a malformed file, a checkpoint for other
    descriptors, ...) is checked as early as it can be and ends in one `error:` line and exit 1
    (see gcsa_hloc.errors); Ctrl-C ends in one line, and a re-run resumes."""
    started = seconds_since_start() if argv is None else None  # the program: count its start
    args = parse_args(argv)
    args.label_matcher, args.train_conf = device_defaults(
        resolve_device(args.device), args.label_matcher, args.train_conf, args.matcher)
    check_args(args)
    return run(args, started)


def run(args: argparse.Namespace, started: float | None = None) -> dict:
    """The pipeline steps for parsed arguments (see the module docstring); `started`: the
    seconds the process took to get here, counted as its first step."""
    rerankers = resolve_rerankers(args.reranker)
    triangulation.quiet_colmap()
    r = start(args, started)
    local, glob_conf = local_conf(args), global_features.confs.get(args.global_features,
                                                                   args.global_features)
    feats = extract_features(r, local)
    glob = describe_globally(r, feats, glob_conf)
    side = side_information(r)
    matches, sfm = build_map(r, feats, glob, side)
    labels_val = label(r, feats, glob, "val") if r.evaluated else None

    checkpoints = {"gcsa": args.checkpoint, "csa": args.csa_checkpoint}
    identities = {m: r.steps.file(p) for m, p in checkpoints.items()}
    to_train = [m for m in LEARNED if m in rerankers and checkpoints[m] is None]
    labels_train = None
    if to_train:
        labels_train = label(r, feats, glob, "train")
        for method in to_train:
            trained = train_reranker(r, method, labels_train, glob, side,
                                     {"local": local, "global": glob_conf})
            checkpoints[method], identities[method] = trained / f"{method}.pt", trained.identity
    rankings = {name: rank(r, name, glob, side, identities.get(name), checkpoints.get(name))
                for name in rerankers}
    if args.oracle and labels_val is not None:
        rankings["oracle"] = oracle(r, labels_val)
    for name, ranking in rankings.items():
        match(r, feats, args.matcher, ranking / f"pairs-top{max(args.num_loc)}.txt",
              "query matching")

    reconstruction = triangulation.load_model(sfm / "model")
    loc_queries = localize.queries_from_capture(r.capture, list(r.queries))
    localized = {(name, k): localize_queries(r, ranking, k, feats, matches, sfm, reconstruction,
                                             loc_queries)
                 for name, ranking in rankings.items() for k in sorted(set(args.num_loc))}
    used = {"features": feats, "global": glob, "side_info": side, "matches": matches, "sfm": sfm,
            "labels_val": labels_val, "labels_train": labels_train}
    return on_first_rank(r.steps.dist, lambda: write_report(r, rankings, localized, used,
                                                            reconstruction))


def write_report(r: Run, rankings: dict[str, Step], localized: dict[tuple[str, int], Step],
                 used: dict[str, Step | None], reconstruction: pycolmap.Reconstruction) -> dict:
    """Evaluate the localized queries and write the results JSON, the recall curves and the
    pictures (on rank 0 under torchrun); returns the results."""
    args, labels_val = r.args, used["labels_val"]
    labels = load_labels(labels_val / "labels.npz") if labels_val is not None else None
    results, errors = evaluate(r, rankings, localized, labels)
    results["steps"] = {k: v.identity for k, v in used.items() if v is not None}
    json_path = args.json or args.outputs / "results" / r.scene.name / "results.json"
    report.write_json(json_path, results)
    if errors:
        report.plot_recall_curves(json_path.with_suffix(".png"), errors)
    if errors and not args.no_pictures:
        k = min(args.num_loc)
        with r.timer("pictures"):
            visualization.write_pictures(
                json_path.parent, r.scene, r.map_images,
                [q for sid in r.evaluated for q in r.queries[sid]],
                {n: s / "pairs.txt" for n, s in rankings.items()},
                {n: s / "results.txt" for (n, top), s in localized.items() if top == k}, labels,
                reconstruction, used["features"] / "features.h5",
                used["matches"] / "matches.h5", used["global"] / "global-feats.h5", k)
    print(report.localization_table(results, POSE_THRESHOLDS))
    print(r.timer.summary())
    report.write_json(json_path.with_name(f"{json_path.stem}-timings.json"),
                      {"seconds": r.timer.times, "network_seconds": r.timer.network,
                       "environment": numeric_environment()})
    logger.info("Results in %s.", json_path)
    return results


if __name__ == "__main__":
    main()
