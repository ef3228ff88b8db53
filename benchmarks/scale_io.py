"""Time and peak memory of every file-touching stage at LaMAR scale.

Builds hloc-format files (hloc 1.5's layouts) with h5py, at 1/4, 1/2 and
full size (default full size: 50 000 map + 5 000 query images): global descriptors (NetVLAD,
4096-D float16), local features (512 keypoints, 128-D float16 descriptors: several GB), the
top-10 matches of every query (int16 / float16), side information in `side_info`'s layout
and, stage by stage, measures in a fresh subprocess each (peak = resource.getrusage
ru_maxrss; extra = peak minus the RSS once the stage's inputs were built):

- listing names: `io.list_h5_names` of the global descriptors and of features.h5;
- writing pairs: `io.write_pairs` of 100 candidates per query;
- `pairs_from_gcsa.main(..., reranker="none", num_matched=100)` against a re-implementation
  of hloc 1.5's `pairs_from_retrieval` from its description (spec §1/§5: visititems name
  listing, per-name descriptor reads, one dense float32 similarity, self/negative masking,
  topk, write), with the ratio ours / hloc;
- reading the keypoints and matches of the matched pairs for labels
  (`io.read_keypoints` + `io.read_matches_flat`, as `ground_truth.score_pairs`);
- side information: `side_info.load_side_info` of every image;
- appending N new pairs with `io.H5Appender` to a matches file holding M pairs (M grows with
  the size, N does not): opening it (one pass over its names) and adding; the file keeps its
  inode (appended in place, not copied).

Files go to a work folder (default: a new one in /tmp), one size at a time, deleted after
each size unless --keep (a kept folder is reused by the next run with the same --workdir).
Page cache: warm, each stage's input files are read once just before it (as for a pipeline's
next step, which reads what the previous one wrote).

    python -m benchmarks.scale_io [--scale 1.0] [--fractions 0.25 0.5 1] [--workdir DIR]
        [--keep] [--stages list_global list_features write_pairs pairs_ours pairs_hloc
        labels side_info append]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from gcsa_hloc import io, pairs_from_gcsa
from gcsa_hloc.io import (H5Appender, names_to_pair, pairs_to_retrieval, read_keypoints,
                          read_matches_flat, read_pairs)
from gcsa_hloc.side_info import DELTA_MAX, load_side_info, write_side_info
from benchmarks.retrieval_memory import hloc_style

NUM_DB, NUM_QUERIES = 50000, 5000
DIM, NUM_KP, KP_DIM = 4096, 512, 128
NUM_CANDIDATES, NUM_MATCHED_PAIRS, NUM_APPEND = 100, 10, 2000
RADIO_SOURCES = 1000
IMAGE_SIZE = np.array([1920, 1440], np.int64)
STAGES = ("list_global", "list_features", "write_pairs", "pairs_ours", "pairs_hloc", "labels",
          "side_info", "append")


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def image_names(num_db: int, num_q: int) -> tuple[list[str], list[str]]:
    """LaMAR-like nested names: 1000 map / 500 query images per capture subsession."""
    db = [f"map/raw_data/ios_2022-01-12_{i // 1000:04d}/images/cam_phone_{i:010d}.jpg"
          for i in range(num_db)]
    q = [f"query_phone/raw_data/ios_2023-02-01_{i // 500:04d}/images/cam_phone_{i:010d}.jpg"
         for i in range(num_q)]
    return db, q


def matched_pairs(db: list[str], q: list[str], num: int, first: int = 0) -> list[tuple[str, str]]:
    """`num` pseudo-random database images per query (ranks first..first+num)."""
    cols = (np.arange(len(q))[:, None] * 7919 + np.arange(first, first + num)[None] * 104729) % len(db)
    return [(q[i], db[j]) for i, row in enumerate(cols.tolist()) for j in row]


# ---------------------------------------------------------------------------------------------
# Building the files
# ---------------------------------------------------------------------------------------------


def build(folder: Path, num_db: int, num_q: int) -> dict:
    """Write global-feats.h5, features.h5, matches.h5 and side.h5 into `folder`."""
    db, q = image_names(num_db, num_q)
    names = db + q
    rng = np.random.default_rng(0)
    times = {}
    start = time.perf_counter()
    with h5py.File(folder / "global-feats.h5", "w", libver="latest") as fd:
        for c0 in range(0, len(names), 4096):
            chunk = rng.standard_normal((min(4096, len(names) - c0), DIM), np.float32)
            chunk = (chunk / np.linalg.norm(chunk, axis=1, keepdims=True)).astype(np.float16)
            for name, desc in zip(names[c0 : c0 + 4096], chunk):
                grp = fd.create_group(name)
                grp.create_dataset("global_descriptor", data=desc)
                grp.create_dataset("image_size", data=IMAGE_SIZE)
    times["global"] = time.perf_counter() - start

    start = time.perf_counter()  # a pool of random contents: only the layout and sizes matter
    pool = [dict(keypoints=(rng.random((NUM_KP, 2)) * (IMAGE_SIZE - 1)).astype(np.float32),
                 descriptors=rng.standard_normal((KP_DIM, NUM_KP)).astype(np.float16),
                 keypoint_scores=rng.random(NUM_KP).astype(np.float16)) for _ in range(16)]
    with h5py.File(folder / "features.h5", "w", libver="latest") as fd:
        for i, name in enumerate(names):
            grp = fd.create_group(name)
            for key, value in pool[i % len(pool)].items():
                grp.create_dataset(key, data=value)
            grp.create_dataset("image_size", data=IMAGE_SIZE)
            grp["keypoints"].attrs["uncertainty"] = 2.0
    times["features"] = time.perf_counter() - start

    start = time.perf_counter()  # H5Appender's format (HDF5's default), as matching writes it
    m_pool = [(rng.integers(-1, NUM_KP, NUM_KP).astype(np.int16), rng.random(NUM_KP).astype(np.float16))
              for _ in range(16)]
    with h5py.File(folder / "matches.h5", "w") as fd:
        for i, (a, b) in enumerate(matched_pairs(db, q, NUM_MATCHED_PAIRS)):
            grp = fd.create_group(names_to_pair(a, b))
            grp.create_dataset("matches0", data=m_pool[i % 16][0])
            grp.create_dataset("matching_scores0", data=m_pool[i % 16][1])
    times["matches"] = time.perf_counter() - start

    start = time.perf_counter()
    radio = np.full((16, RADIO_SOURCES), DELTA_MAX, np.float32)
    seen = rng.random(radio.shape) < 0.05
    radio[seen] = rng.random(int(seen.sum())) * 50
    camera = dict(intrinsics=np.array([1500.0, 1500.0, 960.0, 720.0]), image_size=IMAGE_SIZE,
                  camera_model="PINHOLE", camera_params=np.array([1500.0, 1500.0, 960.0, 720.0]))
    entries = {}
    for i, name in enumerate(names):
        pose = dict(cam_to_world=np.eye(4), heading=np.asarray(0.5)) if i < num_db else {}
        entries[name] = {**camera, **pose, "radio": radio[i % 16], "session": name.split("/")[0],
                         "subsession": name.split("/")[2], "timestamp": i}
    write_side_info(folder / "side.h5", entries, [f"wifi:{i:05d}" for i in range(RADIO_SOURCES)],
                    10.0)
    times["side"] = time.perf_counter() - start
    sizes = {p.name: p.stat().st_size for p in folder.glob("*.h5")}
    return dict(times=times, sizes=sizes)


# ---------------------------------------------------------------------------------------------
# hloc's pairs_from_retrieval, re-implemented from the spec (hloc is not installed)
# ---------------------------------------------------------------------------------------------


def hloc_list_h5_names(path: Path) -> list[str]:
    """hloc's listing: visititems (a Python object per entry), parent group of each dataset."""
    names = []

    def visit(_, obj):
        if isinstance(obj, h5py.Dataset):
            names.append(obj.parent.name.strip("/"))

    with h5py.File(str(path), "r", libver="latest") as fd:
        fd.visititems(visit)
    return list(set(names))


def hloc_get_descriptors(names: list[str], path: Path) -> torch.Tensor:
    """hloc's get_descriptors: one high-level h5py read per name, stacked, float32."""
    with h5py.File(str(path), "r", libver="latest") as fd:
        desc = [fd[n]["global_descriptor"].__array__() for n in names]
    return torch.from_numpy(np.stack(desc)).float()


def hloc_pairs_from_retrieval(descriptors: Path, output: Path, num_matched: int,
                              query_prefix: str, db_prefix: str) -> None:
    """Spec §5: db and query names listed (db files, then the query file), prefix selection,
    descriptors read, dense Q x M similarity with the self/negative mask, topk, write."""
    db_names = [n for n in hloc_list_h5_names(descriptors) if n.startswith(db_prefix)]
    query_names = [n for n in hloc_list_h5_names(descriptors) if n.startswith(query_prefix)]
    db_desc = hloc_get_descriptors(db_names, descriptors)
    query_desc = hloc_get_descriptors(query_names, descriptors)
    lists = hloc_style(query_desc, db_desc, np.array(query_names), np.array(db_names), num_matched)
    pairs = [(query_names[i], db_names[j]) for i, row in enumerate(lists) for j in row]
    with open(output, "w") as fd:
        fd.write("\n".join(f"{a} {b}" for a, b in pairs))


# ---------------------------------------------------------------------------------------------
# Stages, one per subprocess
# ---------------------------------------------------------------------------------------------


def stage(name: str, folder: Path, num_db: int, num_q: int) -> dict:
    """Run one stage on the files in `folder`; its seconds, items and memory."""
    db, q = image_names(num_db, num_q)
    info: dict = {}
    if name in ("list_global", "list_features"):
        path = folder / ("global-feats.h5" if name == "list_global" else "features.h5")
        items, run = num_db + num_q, lambda: io.list_h5_names(path)
    elif name == "write_pairs":
        pairs = matched_pairs(db, q, NUM_CANDIDATES)
        items, run = len(pairs), lambda: io.write_pairs(folder / "pairs-write.txt", pairs)
    elif name == "pairs_ours":
        items = num_db * num_q
        run = lambda: pairs_from_gcsa.main(folder / "global-feats.h5", folder / "pairs-ours.txt",
                                           NUM_CANDIDATES, query_prefix="query_phone/",
                                           db_prefix="map/", reranker="none")
    elif name == "pairs_hloc":
        items = num_db * num_q
        run = lambda: hloc_pairs_from_retrieval(folder / "global-feats.h5", folder / "pairs-hloc.txt",
                                                NUM_CANDIDATES, "query_phone/", "map/")
    elif name == "labels":
        pairs = matched_pairs(db, q, NUM_MATCHED_PAIRS)
        images = sorted({n for p in pairs for n in p})
        items, info["images"] = len(pairs), len(images)
        run = lambda: (read_keypoints(folder / "features.h5", images),
                       read_matches_flat(folder / "matches.h5", pairs))
    elif name == "side_info":
        items, run = num_db + num_q, lambda: load_side_info(folder / "side.h5", db + q)
    elif name == "append":
        return append_stage(folder / "matches.h5", db, q)
    else:
        raise ValueError(f"Unknown stage {name}.")
    base = rss_mib()
    start = time.perf_counter()
    run()
    seconds = time.perf_counter() - start
    return dict(info, seconds=seconds, items=items, peak_mib=rss_mib(), extra_mib=rss_mib() - base)


def append_stage(path: Path, db: list[str], q: list[str]) -> dict:
    """Open an H5Appender on a matches file of M pairs and add NUM_APPEND new ones."""
    rng = np.random.default_rng(1)
    candidates = matched_pairs(db, q, 10 * NUM_APPEND // len(q) + 1, first=NUM_MATCHED_PAIRS)
    m0 = rng.integers(-1, NUM_KP, NUM_KP).astype(np.int16)
    s0 = rng.random(NUM_KP).astype(np.float16)
    inode, size = path.stat().st_ino, path.stat().st_size
    base = rss_mib()
    start = time.perf_counter()
    with H5Appender(path, ("matches0", "matching_scores0")) as out:
        opened = time.perf_counter()  # pairs not held yet (a kept file holds earlier runs')
        new = [p for p in candidates if names_to_pair(*p) not in out.done][:NUM_APPEND]
        for a, b in new:
            out.add(names_to_pair(a, b), {"matches0": m0, "matching_scores0": s0})
    end = time.perf_counter()
    return dict(seconds=end - start, open_seconds=opened - start, add_seconds=end - opened,
                items=len(new), held=len(out.done), peak_mib=rss_mib(), extra_mib=rss_mib() - base,
                same_inode=path.stat().st_ino == inode, grown_mib=(path.stat().st_size - size) / 2**20)


INPUTS = dict(list_global=["global-feats.h5"], list_features=["features.h5"], write_pairs=[],
              pairs_ours=["global-feats.h5"], pairs_hloc=["global-feats.h5"],
              labels=["features.h5", "matches.h5"], side_info=["side.h5"], append=["matches.h5"])


def warm(paths: list[Path]) -> None:
    """Read files once so that every stage starts from a warm page cache (not only the one
    that happens to run second)."""
    buffer = bytearray(64 << 20)
    for path in paths:
        with open(path, "rb", buffering=0) as fd:
            while fd.readinto(buffer):
                pass


def run_worker(what: str, folder: Path, num_db: int, num_q: int) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.scale_io", "--worker", what, str(folder),
           str(num_db), str(num_q)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        return dict(error=(out.stderr.strip().splitlines() or ["killed"])[-1])
    return json.loads(out.stdout.strip().splitlines()[-1])


def same_lists(a: Path, b: Path) -> tuple[int, int]:
    """(queries whose lists are identical, queries) between two pairs files."""
    ra, rb = pairs_to_retrieval(read_pairs(a)), pairs_to_retrieval(read_pairs(b))
    return sum(ra[k] == rb.get(k) for k in ra), len(ra)


# ---------------------------------------------------------------------------------------------
# Driver and table
# ---------------------------------------------------------------------------------------------

LABELS = dict(
    list_global="list names: global feats", list_features="list names: features.h5",
    write_pairs="write pairs (100/query)", pairs_ours="pairs_from_gcsa none",
    pairs_hloc="hloc pairs_from_retrieval", labels="labels: kp + matches",
    side_info="side info: load all", append="append matches",
)
UNITS = dict(list_global="name", list_features="name", write_pairs="pair", pairs_ours="q*db",
             pairs_hloc="q*db", labels="pair", side_info="name", append="new pair")


def row(stage_name: str, size: str, r: dict) -> str:
    if "error" in r:
        return f"{LABELS[stage_name]:<27} {size:>13}  failed: {r['error']}"
    per = r["seconds"] / r["items"] * 1e6
    per = f"{per * 1e3:8.2f} ns" if per < 0.1 else f"{per:8.2f} us"
    return (f"{LABELS[stage_name]:<27} {size:>13} {r['items']:>11} {r['seconds']:9.2f} "
            f"{per}/{UNITS[stage_name]:<8} {r['peak_mib']:9.0f} {r['extra_mib']:9.0f}")


def main(scale: float, fractions: list[float], workdir: Path | None, keep: bool,
         stages: list[str]) -> None:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"CPU x{os.cpu_count()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
          f"h5py {h5py.__version__} / HDF5 {h5py.version.hdf5_version}, load average {load}")
    root = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="scale_io-", dir="/tmp"))
    results: dict[str, list[tuple[str, dict]]] = {s: [] for s in stages}
    ratios = []
    for frac in fractions:
        num_db, num_q = round(NUM_DB * scale * frac), round(NUM_QUERIES * scale * frac)
        folder = root / f"db{num_db}-q{num_q}"
        size = f"{num_q}x{num_db}"
        if not (folder / "built.json").exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
            built = run_worker("build", folder, num_db, num_q)
            if "error" in built:
                raise SystemExit(f"building {folder} failed: {built['error']}")
            (folder / "built.json").write_text(json.dumps(built))
        built = json.loads((folder / "built.json").read_text())
        print(f"{size} (queries x map): built in {sum(built['times'].values()):.0f} s "
              f"({', '.join(f'{k} {v:.0f} s' for k, v in built['times'].items())}); "
              + ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in built["sizes"].items()), flush=True)
        for s in stages:
            warm([folder / f for f in INPUTS[s]])
            r = run_worker(s, folder, num_db, num_q)
            results[s].append((size, r))
            print("  " + row(s, size, r), flush=True)
        if {"pairs_ours", "pairs_hloc"} <= set(stages):
            ours, hloc = results["pairs_ours"][-1][1], results["pairs_hloc"][-1][1]
            if "error" not in ours and "error" not in hloc:
                same, total = same_lists(folder / "pairs-ours.txt", folder / "pairs-hloc.txt")
                ratios.append((size, ours["seconds"], hloc["seconds"], same, total))
        if not keep:
            shutil.rmtree(folder)
    if not keep and not workdir:
        shutil.rmtree(root, ignore_errors=True)

    print(f"\n{'stage':<27} {'queries x map':>13} {'items':>11} {'wall s':>9} {'per item':>20} "
          f"{'peak MiB':>9} {'extra MiB':>9}")
    for s in stages:
        for size, r in results[s]:
            print(row(s, size, r))
        if s == "labels":
            print(f"{'':<27} (the top-{NUM_MATCHED_PAIRS} pairs of every query, keypoints of "
                  f"{', '.join(str(r.get('images')) for _, r in results[s])} images)")
        if s == "append":
            for size, r in results[s]:
                if "error" not in r:
                    print(f"{'':<27} {size:>13}: file held M={r['held']} pairs; open (reads its "
                          f"names) {r['open_seconds']:.2f} s, add+flush {r['add_seconds']:.2f} s "
                          f"({r['add_seconds'] / r['items'] * 1e6:.0f} us/pair); same inode "
                          f"{r['same_inode']}, grew {r['grown_mib']:.1f} MiB")
    for size, ours, hloc, same, total in ratios:
        print(f"--reranker none vs hloc at {size}: ours {ours:.1f} s, hloc {hloc:.1f} s, "
              f"ours/hloc {ours / hloc:.2f}x; identical per-query lists {same}/{total}")
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        what, folder, num_db, num_q = sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
        result = build(folder, num_db, num_q) if what == "build" else stage(what, folder, num_db, num_q)
        print(json.dumps(result))
        sys.exit(0)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiplies 50 000 map + 5 000 queries")
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--workdir", type=Path, help="folder for the files (default: new in /tmp)")
    parser.add_argument("--keep", action="store_true", help="keep (and reuse) the built files")
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    args = parser.parse_args()
    main(args.scale, args.fractions, args.workdir, args.keep, args.stages)
