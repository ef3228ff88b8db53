"""Tables, JSON and plots of the localization pipeline's results."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gcsa_hloc.io import atomic_path

THRESHOLDS = {"1deg_10cm": (1.0, 0.1), "5deg_1m": (5.0, 1.0)}


COUNTING = {
    "lamar": "LaMAR's counting (every queries.txt key, a rig expanded to every camera of "
             "rigs.txt)",
    "per query image": "per query image present (--recall_per_image)",
}


def format_table(results: dict) -> str:
    """Paper-style text table: per re-ranker and device, top 1 / top 10 recall and the retrieval
    metrics of that device's queries; a pooled `all` row of retrieval metrics per re-ranker."""
    header = (
        f"{'re-ranker':<13}{'device':<10}{'#q':>5}"
        f"{'top1 1°/10cm':>14}{'top1 5°/1m':>12}{'top10 1°/10cm':>15}{'top10 5°/1m':>13}"
        f"{'mAP@10':>9}{'R@10':>8}"
    )
    lines = [header, "-" * len(header)]
    for name, res in results["rerankers"].items():
        retrieval = res.get("retrieval") or {}
        rows = dict(res["localization"])
        if "all" in retrieval:
            rows["all"] = {"num_queries": None}
        for device, loc in rows.items():
            cells = [loc.get(top, {}).get(th) for top in ("top1", "top10") for th in THRESHOLDS]
            r = retrieval.get(device, {})
            cells += [r.get("map@10"), r.get("recall@10")]
            cells = [f"{c:.1f}" if c is not None else "-" for c in cells]
            count = "-" if loc["num_queries"] is None else loc["num_queries"]
            widths = (14, 12, 15, 13, 9, 8)
            lines.append(f"{name:<13}{device:<10}{count:>5}"
                         + "".join(f"{c:>{w}}" for c, w in zip(cells, widths)))
    counting = COUNTING.get(results.get("pose_counting"))
    if counting:
        lines += [f"#q, recall: {counting}.",
                  "mAP@10, R@10: the query_val images with a relevant map image; all = pooled."]
    return "\n".join(lines)


def write_json(path: Path, results: dict) -> None:
    """Write the results dict atomically as indented JSON."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(results, indent=2, sort_keys=False) + "\n")


def read_json(path: Path) -> dict | None:
    """The JSON object `write_json` wrote to `path`, or None if the file holds none (emptied,
    truncated, not JSON, not an object): callers say what they expected."""
    try:
        results = json.loads(Path(path).read_text())
    except ValueError:  # not JSON, or not UTF-8 text
        return None
    return results if isinstance(results, dict) else None


def plot_recall_curves(path: Path, errors: dict, max_translation: float = 5.0) -> None:
    """PNG of recall (rotation < 5°) against the translation threshold (log scale, 1 cm up to
    `max_translation`), per device and top-k.

    `errors[reranker][device][topk] = (rotation_deg (Q,), translation_m (Q,))`, inf = failure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    devices = sorted({d for per in errors.values() for d in per})
    tops = sorted({t for per in errors.values() for d in per.values() for t in d})
    fig, axes = plt.subplots(
        len(tops), len(devices), figsize=(5 * len(devices), 3.6 * len(tops)), squeeze=False
    )
    ths = np.geomspace(0.01, max_translation, 201)
    for i, top in enumerate(tops):
        for j, device in enumerate(devices):
            ax = axes[i, j]
            for name, per in errors.items():
                if device not in per or top not in per[device]:
                    continue
                rot, trans = per[device][top]
                ok = (rot[None] < 5.0) & (trans[None] < ths[:, None])
                ax.plot(ths, 100 * ok.mean(1) if len(rot) else 0 * ths, label=name)
            ax.set_title(f"{device}, {top}")
            ax.set_xscale("log")
            ax.set_xlabel("translation threshold [m] (rotation < 5°)")
            ax.set_ylabel("recall [%]")
            ax.set_ylim(0, 100)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
