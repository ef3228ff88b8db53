"""`--reranker none` retrieval against a faithful reimplementation of hloc's, and peak memory.

hloc's `pairs_from_retrieval` (hloc 1.5):
one float32 Q x M similarity matrix (einsum), a Q x M boolean self-match mask from comparing
the name arrays, scores < 0 and self-matches set to -inf in place, torch.topk per row, and the
finite entries kept. Ours: `gcsa_hloc.retrieval.topk_similar` with the same rules, computed in
(query chunk x database chunk) blocks. Every measurement runs in a fresh subprocess so that its
peak RSS (resource.getrusage ru_maxrss) is its own; "extra" = peak minus the RSS after the
inputs were built.

    python -m benchmarks.retrieval_memory [--queries 10000 --db 100000 --dim 128]
        [--big_db 1000000 --big_dim 32 --big_queries 1000]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def hloc_style(q: torch.Tensor, db: torch.Tensor, q_names: np.ndarray, db_names: np.ndarray, k: int):
    """hloc's recipe, reimplemented from its description (not its code)."""
    sim = torch.einsum("id,jd->ij", q, db)
    invalid = torch.from_numpy(q_names[:, None] == db_names[None])
    invalid |= sim < 0
    sim.masked_fill_(invalid, float("-inf"))
    top = torch.topk(sim, k, dim=1)
    valid = torch.isfinite(top.values)
    return [row[ok].tolist() for row, ok in zip(top.indices, valid)]


def ours(q: torch.Tensor, db: torch.Tensor, q_names, db_names, k: int):
    from gcsa_hloc.retrieval import self_match_index, topk_similar

    _, idx = topk_similar(q, db, k, exclude=self_match_index(list(q_names), list(db_names)))
    return [[j for j in row if j >= 0] for row in idx.tolist()]


def worker(method: str, num_q: int, num_db: int, dim: int, k: int, out: str) -> None:
    g = torch.Generator().manual_seed(0)
    db = torch.nn.functional.normalize(torch.randn(num_db, dim, generator=g), dim=1)
    q = torch.nn.functional.normalize(torch.randn(num_q, dim, generator=g), dim=1)
    db_names = np.array([f"db/{i:07d}.jpg" for i in range(num_db)])
    q_names = np.array([f"q/{i:07d}.jpg" for i in range(num_q)])
    base = rss_mib()
    start = time.perf_counter()
    result = (hloc_style if method == "hloc" else ours)(q, db, q_names, db_names, k)
    elapsed = time.perf_counter() - start
    extra, peak = rss_mib() - base, rss_mib()
    lists = np.full((num_q, k), -1, np.int64)
    for i, r in enumerate(result):
        lists[i, : len(r)] = r
    np.save(out, lists)
    print(json.dumps(dict(method=method, seconds=elapsed, extra_mib=extra, peak_mib=peak)))


def run(method: str, num_q: int, num_db: int, dim: int, k: int, tmp: str) -> dict:
    path = f"{tmp}/{method}-{num_db}.npy"
    cmd = [sys.executable, "-m", "benchmarks.retrieval_memory", "--worker", method,
           *map(str, (num_q, num_db, dim, k)), path]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        return dict(method=method, error=(out.stderr.strip().splitlines() or ["killed"])[-1])
    return dict(json.loads(out.stdout.strip().splitlines()[-1]), lists=np.load(path))


def main(queries: int, db: int, dim: int, big_db: int, big_dim: int, big_queries: int, k: int = 50) -> None:
    print(f"CPU, torch {torch.__version__}, {torch.get_num_threads()} threads, top-{k}")
    tmp = tempfile.mkdtemp()
    res = {m: run(m, queries, db, dim, k, tmp) for m in ("hloc", "ours")}
    print(f"{queries} queries x {db} database images, D={dim}:")
    for m, r in res.items():
        if "error" in r:
            print(f"  {m:<5} failed: {r['error']}")
        else:
            print(f"  {m:<5} {r['seconds']:7.2f} s   extra memory {r['extra_mib']:8.0f} MiB")
    if all("error" not in r for r in res.values()):
        a, b = res["hloc"]["lists"], res["ours"]["lists"]
        same = int((a == b).all(1).sum())
        same_set = int(sum(set(x) == set(y) for x, y in zip(a.tolist(), b.tolist())))
        print(f"  time ours / hloc {res['ours']['seconds'] / res['hloc']['seconds']:.2f}x, memory "
              f"ours / hloc {res['ours']['extra_mib'] / max(res['hloc']['extra_mib'], 1):.3f}x; "
              f"identical lists {same}/{queries}, identical sets {same_set}/{queries} (order "
              "differences: adjacent scores equal to float32 rounding of another matmul blocking)")
    big = run("ours", big_queries, big_db, big_dim, k, tmp)
    need = big_queries * big_db * 5 / 2**20  # float32 scores + bool mask, hloc's two Q x M arrays
    print(f"{big_queries} queries x {big_db} database images, D={big_dim}: ours "
          + (f"{big['seconds']:.1f} s, extra memory {big['extra_mib']:.0f} MiB (peak RSS "
             f"{big['peak_mib']:.0f} MiB)" if "error" not in big else f"failed: {big['error']}")
          + f"; hloc's recipe would need >= {need:.0f} MiB for its Q x M matrices")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(sys.argv[2], *map(int, sys.argv[3:7]), sys.argv[7])
        sys.exit(0)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=10000)
    parser.add_argument("--db", type=int, default=100000)
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--big_db", type=int, default=1000000)
    parser.add_argument("--big_dim", type=int, default=32)
    parser.add_argument("--big_queries", type=int, default=1000)
    args = parser.parse_args()
    main(args.queries, args.db, args.dim, args.big_db, args.big_dim, args.big_queries)
