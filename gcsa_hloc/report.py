"""Tables, JSON and plots of results: the localization pipeline's and the re-ranker comparison's.

Every printed table is laid out by one formatter (`Column`, `format_row`, `format_table`). The
metrics and thresholds themselves are defined in `gcsa_hloc.evaluate` (which prints through
this module), so they are passed in: this module knows how results look, not what they mean.
Plots are drawn on a bare matplotlib `Figure` (no pyplot), so writing one neither needs nor
changes a GUI backend.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from .io import atomic_path

COUNTING = {
    "lamar": "LaMAR's counting (every queries.txt key, a rig expanded to every camera of "
             "rigs.txt)",
    "per query image": "per query image present (--recall_per_image)",
}
TOPS = ("top1", "top10")  # the localization table's retrieved-image counts


@dataclass(frozen=True)
class Column:
    """A column of a text table: title, width, alignment ("<" or ">"), the text before it."""

    title: str
    width: int = 0
    align: str = ">"
    before: str = ""


def format_row(columns: Sequence[Column], cells: Sequence[str]) -> str:
    """One line of `cells` (text) laid out by `columns`."""
    return "".join(f"{c.before}{cell:{c.align}{c.width}}" for c, cell in zip(columns, cells))


def format_header(columns: Sequence[Column]) -> str:
    """The line of column titles."""
    return format_row(columns, [c.title for c in columns])


def format_table(columns: Sequence[Column], rows: Sequence[Sequence[str]],
                 notes: Sequence[str] = ()) -> str:
    """Header, a rule as long as it, one line per row, then the `notes` lines."""
    header = format_header(columns)
    return "\n".join([header, "-" * len(header), *(format_row(columns, r) for r in rows), *notes])


def pose_label(deg: float, m: float) -> str:
    """Short label of a pose threshold, e.g. "1°/10cm", "5°/1m"."""
    return f"{deg:g}°/" + (f"{100 * m:g}cm" if m < 1 else f"{m:g}m")


def format_number(value: float, sign: bool = False) -> str:
    """`value` with one decimal (signed with `sign`); one that rounds to zero shows no sign of
    its rounding error."""
    text = f"{value:+.1f}" if sign else f"{value:.1f}"
    return ("+0.0" if sign else "0.0") if float(text) == 0 else text


def with_interval(value: float | None, interval: Sequence[float] | None = None,
                  sign: bool = False) -> str:
    """A number and its interval compactly, as the value ± half the interval's width (e.g.
    `70.8 ±9.1`); the plain value without an interval, `-` without a value."""
    if value is None:
        return "-"
    text = format_number(value, sign)
    return text if interval is None else f"{text} ±{(interval[1] - interval[0]) / 2:.1f}"


def fit_widths(columns: Sequence[Column], rows: Sequence[Sequence[str]], pad: int = 2
             ) -> list[Column]:
    """`columns`, each widened to its widest cell plus `pad` spaces where that is wider."""
    return [Column(c.title, max([c.width, *(len(r[i]) + pad for r in rows)]), c.align, c.before)
            for i, c in enumerate(columns)]


def _pose_columns(first: str, thresholds: Mapping[str, tuple[float, float]]) -> list[Column]:
    pose = [f"{top} {pose_label(*thresholds[th])}" for top in TOPS for th in thresholds]
    return [Column(first, 13, "<"), Column("device", 10, "<"), Column("#q", 5),
            *(Column(title, len(title) + 2) for title in pose), Column("mAP@10", 9),
            Column("R@10", 8)]


def localization_table(results: dict, thresholds: Mapping[str, tuple[float, float]]) -> str:
    """Paper-style text table of a `pipelines.lamar_localize` results dict: per re-ranker and
    device, top 1 / top 10 recall at `thresholds` (name -> (deg, m), as the results are keyed)
    and the retrieval metrics of that device's queries; a pooled `all` row of retrieval metrics
    per re-ranker. Cells show their 95 % interval as ± where the results hold one, and the
    paired differences to `none` follow in a table of their own."""
    rows = []
    for name, res in results["rerankers"].items():
        retrieval = res.get("retrieval") or {}
        per_device = dict(res["localization"])
        if "all" in retrieval:
            per_device["all"] = {"num_queries": None}
        for device, loc in per_device.items():
            r = retrieval.get(device, {})
            cells = [with_interval(loc.get(top, {}).get(th), loc.get(f"{top}_ci95", {}).get(th))
                     for top in TOPS for th in thresholds]
            count = "-" if loc["num_queries"] is None else str(loc["num_queries"])
            rows.append([name, device, count, *cells,
                         *(with_interval(r.get(m), r.get(f"{m}_ci95"))
                           for m in ("map@10", "recall@10"))])
    counting = COUNTING.get(results.get("pose_counting"))
    notes = [f"#q, recall: {counting}.",
             "mAP@10, R@10: the query_val images with a relevant map image; all = pooled."
             ] if counting else []
    if any("±" in cell for row in rows for cell in row):
        notes.append("±: half the 95 % bootstrap interval (query frames resampled, the cameras "
                     "of a rig frame together).")
    table = format_table(fit_widths(_pose_columns("re-ranker", thresholds), rows), rows, notes)
    differences = differences_table(results, thresholds)
    return table if differences is None else f"{table}\n\n{differences}"


def differences_table(results: dict, thresholds: Mapping[str, tuple[float, float]]
                      ) -> str | None:
    """Each re-ranker's paired difference to `none` (`minus_none` of the results) with its
    95 % interval as ±, in points, per device; None when the results hold none."""
    rows = []
    for name, res in results["rerankers"].items():
        for device, diff in res.get("minus_none", {}).items():
            cells = [diff.get(top, {}).get(th) for top in TOPS for th in thresholds]
            cells += [diff.get(m) for m in ("map@10", "recall@10")]
            count = res["localization"].get(device, {}).get("num_queries", "-")
            rows.append([f"{name} - none", device, str(count),
                         *(with_interval(c["value"], c["ci95"], sign=True) if c else "-"
                           for c in cells)])
    if not rows:
        return None
    note = "Paired differences (same query frames resampled for both), 95 % interval as ±."
    return format_table(fit_widths(_pose_columns("difference", thresholds), rows), rows, [note])


def retrieval_table(results: Mapping[str, Mapping[str, float]], metrics: Sequence[str]) -> str:
    """The paper's re-ranker comparison: `metrics` (fractions) in percent, with their 95 %
    interval as ± where the results hold one (`<metric>_ci95`), and the time per query, one
    row per method."""
    width = max([len("Method"), *map(len, results)])
    rows = [[label, *(with_interval(100 * m[k], [100 * v for v in m[f"{k}_ci95"]]
                                    if f"{k}_ci95" in m else None) for k in metrics),
             f"{m.get('ms_per_query', float('nan')):.2f}"] for label, m in results.items()]
    cells = [Column(m, 9, before=" | " if i == 0 else " ") for i, m in enumerate(metrics)]
    columns = [Column("Method", width, "<"), *fit_widths(cells, [r[1:-1] for r in rows], pad=1),
               Column("ms/query", 8, before=" | ")]
    return format_table(columns, rows)


def write_json(path: Path, results: dict) -> None:
    """Write the results dict atomically as indented JSON."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(results, indent=2) + "\n")


def read_json(path: Path) -> dict | None:
    """The JSON object `write_json` wrote to `path`, or None if the file holds none (emptied,
    truncated, not JSON, not an object): callers say what they expected."""
    try:
        results = json.loads(Path(path).read_text())
    except ValueError:  # not JSON, or not UTF-8 text
        return None
    return results if isinstance(results, dict) else None


def _write_png(fig: Figure, path: Path, dpi: int) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def plot_retrieval(path: Path, results: Mapping[str, Mapping[str, float]],
                   metrics: Sequence[str], title: str = "") -> None:
    """Grouped bar chart of `metrics` (percent) per method, written atomically as PNG."""
    fig = Figure(figsize=(11, 4.5))
    ax = fig.subplots()
    width = 0.8 / max(len(results), 1)
    x = np.arange(len(metrics))
    for i, (label, m) in enumerate(results.items()):
        ax.bar(x + (i - (len(results) - 1) / 2) * width, [100 * m[k] for k in metrics],
               width, label=label)
    ax.set_xticks(x, metrics)
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=min(len(results), 6), loc="upper center",
              bbox_to_anchor=(0.5, -0.08), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _write_png(fig, path, 120)


def plot_recall_curves(path: Path, errors: dict, max_translation: float = 5.0) -> None:
    """PNG of recall (rotation < 5°) against the translation threshold (log scale, 1 cm up to
    `max_translation`), per device and top-k.

    `errors[reranker][device][topk] = (rotation_deg (Q,), translation_m (Q,))`, inf = failure.
    """
    devices = sorted({d for per in errors.values() for d in per})
    tops = sorted({t for per in errors.values() for d in per.values() for t in d})
    fig = Figure(figsize=(5 * len(devices), 3.6 * len(tops)))
    axes = fig.subplots(len(tops), len(devices), squeeze=False)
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
    _write_png(fig, path, 110)


def plot_spread(path: Path, table: Mapping[str, Mapping[str, Mapping[str, Mapping]]],
                cells: Sequence[str]) -> None:
    """PNG of a spread over runs (`pipelines.seed_spread`), one panel per device: per method
    and cell, the mean with its 95 % interval (thick) and the 95 % prediction interval of one
    more run (thin). `table[method][device][cell]` holds mean, ci95 and predict95."""
    devices = list(dict.fromkeys(d for per in table.values() for d in per))  # the table's order
    fig = Figure(figsize=(11, 3.2 * len(devices)))
    axes = fig.subplots(len(devices), 1, squeeze=False)[:, 0]
    width = 0.8 / max(len(table), 1)
    for ax, device in zip(axes, devices):
        for i, (name, per) in enumerate(table.items()):
            stats = per.get(device, {})
            shown = [k for k, cell in enumerate(cells) if cell in stats]
            if not shown:
                continue
            x = np.array(shown) + (i - (len(table) - 1) / 2) * width
            values = [stats[cells[k]] for k in shown]
            mean = np.array([v["mean"] for v in values])
            ci, pi = (np.array([v[key] for v in values]).T for key in ("ci95", "predict95"))
            ax.errorbar(x, mean, yerr=[mean - pi[0], pi[1] - mean], fmt="none", elinewidth=1,
                        capsize=2, color=f"C{i}")
            ax.errorbar(x, mean, yerr=[mean - ci[0], ci[1] - mean], fmt="o", markersize=4,
                        elinewidth=4, color=f"C{i}", label=name)
        ax.set_xticks(np.arange(len(cells)), cells)
        ax.set_ylabel("%")
        ax.set_title(f"{device}: mean, its 95 % interval (thick), one more run's (thin)",
                     fontsize="small")
        ax.axhline(0, color="black", linewidth=0.5)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize="small", loc="best")
    fig.tight_layout()
    _write_png(fig, path, 110)
