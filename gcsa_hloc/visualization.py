"""Pictures of a localization run: re-ranking examples, PnP matches, floor maps of the errors.

- `examples`: queries that re-ranker B fixes (a relevant image at rank 1 where A has none) and
  breaks (the reverse), picked from the ground-truth labels, ordered by the change of AP@5
  (ties by name); each query beside its top-5 of A and of B, every candidate framed by its
  label (green relevant, red not) and captioned with its floor/room and its global-descriptor
  similarity to the query (the visual score, the same for A and B).
- `matches`: a correctly and a wrongly localized query beside its best retrieved map image, with
  the 2D-2D matches whose map keypoint has a 3D point that the estimated pose reprojects within
  `localize.MULTIPLIER_SINGLE` x the keypoint uncertainty of the query keypoint (the inliers
  of that pose; the other matches faint). It reads the estimated pose from the results file
  instead of re-running PnP, so rig queries show the pose the rig solver found.
- `floormap`: per floor, a top-down plot of the map camera centres, the true query positions
  and the estimated ones, a line from each estimate to its truth coloured by the error;
  estimates on another floor than the truth are triangles, unlocalized queries red squares.

Floors: from `synthetic_rooms.txt` for the images of synthetic scenes; otherwise (real LaMAR
scenes, and every estimate) from the height of the camera centre, z up:
`floor = round((z - z_lowest_map_camera) / floor_height)` with the scene's floor height
(synthetic_scene.json) or `FLOOR_HEIGHT`. Real scenes are captioned without rooms.

PNGs at 100 dpi, written atomically; `python -m gcsa_hloc.visualization {examples,matches,
floormap} --help`. The main job writes them beside its results JSON (`write_pictures`).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

# importing pycolmap (capture, localize) before numpy breaks Pillow's PNG writer (a zlib clash)
from . import logger, synthetic  # noqa: E402
from .capture import Capture, ImageRecord  # noqa: E402
from .errors import (  # noqa: E402
    UnknownNameError, about, UserError, command, existing_dir, existing_file, output_file, positive)
from .evaluate import pose_errors, ranked_relevance, retrieval_per_query  # noqa: E402
from .features import read_image  # noqa: E402
from .io import (atomic_path, pairs_to_retrieval, read_global_descriptors, read_keypoints,
                 read_matches, read_pairs, read_results)  # noqa: E402
from .labels import load_labels  # noqa: E402
from .localize import MULTIPLIER_SINGLE, point3D_ids  # noqa: E402
from .triangulation import load_model  # noqa: E402

if TYPE_CHECKING:
    import pycolmap

DPI = 100
FLOOR_HEIGHT = 3.5  # m, floor-to-floor height assumed for scenes without synthetic_scene.json
CELL = 1.7  # inches per thumbnail of the examples figure
RELEVANT, IRRELEVANT = "#1a9641", "#d7191c"
ERROR_NORM = LogNorm(0.01, 10.0)  # colour scale of the translation errors [m]
MAX_LINES = 60  # match lines drawn per kind (inlier / not), so that the images stay visible


# ----------------------------------------------------------------------------- selection
def ap_at_k(rel: np.ndarray, num_pos: np.ndarray, k: int) -> np.ndarray:
    """Per-query AP@k (Q,) of ranked relevance (Q, >= k), as `evaluate.retrieval_metrics`;
    0 for a query without any relevant image."""
    keep, values = retrieval_per_query(rel[:, :k], num_pos, map_ks=(k,), recall_ks=())
    ap = np.zeros(len(rel))
    ap[keep] = values[f"mAP@{k}"]
    return ap


def select_examples(labels: Mapping[str, np.ndarray], ranked_a: Mapping[str, Sequence[str]],
                    ranked_b: Mapping[str, Sequence[str]], k: int = 5, n: int | None = None
                    ) -> tuple[list[str], list[str]]:
    """Labelled queries that B fixes (relevant at rank 1 for B, not for A) and breaks (the
    reverse), the largest AP@k change first, ties by name; at most `n` of each."""
    rel_a, num_pos = ranked_relevance(ranked_a, labels, k)
    rel_b, _ = ranked_relevance(ranked_b, labels, k)
    gain = ap_at_k(rel_b, num_pos, k) - ap_at_k(rel_a, num_pos, k)
    names = np.asarray(labels["query_names"])
    fixed, broken = rel_b[:, 0] & ~rel_a[:, 0], rel_a[:, 0] & ~rel_b[:, 0]
    by_gain, by_loss = np.lexsort((names, -gain)), np.lexsort((names, gain))
    return (names[by_gain[fixed[by_gain]]][:n].tolist(),
            names[by_loss[broken[by_loss]]][:n].tolist())


def select_localized(names: Sequence[str], rot: np.ndarray, trans: np.ndarray,
                     support: np.ndarray, max_deg: float = 5.0, max_m: float = 1.0
                     ) -> tuple[str | None, str | None]:
    """A correctly localized query and a failed one: the correct / the wrongly localized query
    with the most `support` (pose inliers; ties by name), else the first unlocalized by name."""
    names, support = np.asarray(names), np.asarray(support)
    correct = (rot < max_deg) & (trans < max_m)

    def best(mask: np.ndarray) -> str | None:
        idx = np.flatnonzero(mask)
        return str(names[idx[np.lexsort((names[idx], -support[idx]))][0]]) if len(idx) else None

    lost = np.sort(names[~np.isfinite(trans)])
    failed = best(~correct & np.isfinite(trans)) or (str(lost[0]) if len(lost) else None)
    return best(correct), failed


def floor_of_height(z: np.ndarray, z0: float, floor_height: float) -> np.ndarray:
    """Floor index of camera heights `z`, counted from the floor of the height `z0`."""
    return np.floor((np.asarray(z, np.float64) - z0) / floor_height + 0.5).astype(np.int64)


def scene_floor_height(scene: Path) -> float:
    """The synthetic scene's floor-to-floor height, else `FLOOR_HEIGHT`."""
    if (Path(scene) / synthetic.SCENE_FILE).exists():
        return float(synthetic.load_scene_description(scene)["params"]["floor_height"])
    return FLOOR_HEIGHT


def image_places(scene: Path, centres: Mapping[str, np.ndarray], z0: float
                 ) -> dict[str, tuple[int, int | None]]:
    """{image: (floor, room or None)}: the synthetic rooms where known, else from the height."""
    rooms = synthetic.load_image_rooms(scene)
    names = list(centres)
    z = np.array([centres[n][2] for n in names]).reshape(-1)
    floors = floor_of_height(z, z0, scene_floor_height(scene))
    return {n: rooms.get(n, (int(f), None)) for n, f in zip(names, floors.tolist())}


def place_text(place: tuple[int, int | None] | None) -> str:
    """`F1 R2` (floor, room), `F1` without room, `?` when unknown."""
    if place is None:
        return "?"
    return f"F{place[0]}" + ("" if place[1] is None else f" R{place[1]}")


def centre(cam_to_world: np.ndarray) -> np.ndarray:
    """Camera centre (3,) of a camera-to-world pose."""
    return np.asarray(cam_to_world, np.float64)[:3, 3]


# ----------------------------------------------------------------------------- drawing helpers
def save(fig: plt.Figure, path: Path) -> Path:
    """Write `fig` as a PNG at `DPI` atomically and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    plt.close(fig)
    logger.info("Wrote %s.", path)
    return Path(path)


def show_image(ax: plt.Axes, image: np.ndarray, frame: str | None = None) -> None:
    """An image without ticks; a thick coloured frame when `frame` is given."""
    ax.imshow(image)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(frame is not None)
        if frame is not None:
            spine.set_edgecolor(frame)
            spine.set_linewidth(4)


def figsize(pixels: tuple[int, int]) -> tuple[float, float]:
    """Inches of a figure of `pixels` at `DPI` (half a pixel more: matplotlib truncates)."""
    return (pixels[0] + 0.5) / DPI, (pixels[1] + 0.5) / DPI


def examples_size(num_queries: int, k: int) -> tuple[int, int]:
    """Pixels of the examples figure: the query and k columns, two rows (A, B) per query."""
    return round(DPI * CELL * (k + 1.12)), round(DPI * (CELL * 1.64 * max(num_queries, 1) + 0.6))


# ----------------------------------------------------------------------------- examples
def plot_examples(path: Path, names: tuple[str, str], ranked: tuple[Mapping, Mapping],
                  labels: Mapping[str, np.ndarray], image_dir: Path,
                  places: Mapping[str, tuple[int, int | None]], descriptors: Path | None = None,
                  k: int = 5, n: int = 3) -> tuple[list[str], list[str]]:
    """PNG of the queries B fixes and breaks (`select_examples`), each beside the top-k of A
    and of B; returns (fixed, broken), all of them."""
    fixed, broken = select_examples(labels, ranked[0], ranked[1], k)
    shown = [(q, "fixed") for q in fixed[:n]] + [(q, "broken") for q in broken[:n]]
    fig = plt.figure(figsize=figsize(examples_size(len(shown), k)))
    fig.suptitle(f"{names[1]} vs {names[0]}: {len(fixed)} queries fixed, {len(broken)} broken at "
                 f"rank 1 (by the labels). Frame: green relevant, red not. Caption: rank, floor "
                 f"F / room R, global similarity", fontsize=9, y=1 - 0.1 / fig.get_figheight(),
                 va="top")
    if not shown:
        fig.text(0.5, 0.5, "no query changes its rank-1 relevance", ha="center", fontsize=10)
        save(fig, path)
        return fixed, broken
    grid = fig.add_gridspec(2 * len(shown), k + 2, width_ratios=[1, 0.12] + [1] * k, left=0.01,
                            right=0.99, bottom=0.01, top=1 - 0.6 / fig.get_figheight(),
                            hspace=0.3, wspace=0.05)
    row_of = {q: i for i, q in enumerate(labels["query_names"])}
    lists = {(q, j): list(ranked[j].get(q, []))[:k] for q, _ in shown for j in (0, 1)}
    sims = similarities(descriptors, lists)
    for i, (q, kind) in enumerate(shown):
        known = dict(zip(labels["db_names"][labels["topk"][row_of[q]]].tolist(),
                         labels["labels"][row_of[q]].tolist()))
        ax = fig.add_subplot(grid[2 * i:2 * i + 2, 0])
        show_image(ax, read_image(image_dir / q, q))
        ax.set_title(f"{kind} by {names[1]}\nquery {place_text(places.get(q))}", fontsize=9)
        ax.set_xlabel(short_name(q), fontsize=6)
        for j in (0, 1):
            for r, d in enumerate(lists[(q, j)]):
                ax = fig.add_subplot(grid[2 * i + j, r + 2])
                show_image(ax, read_image(image_dir / d, d),
                           RELEVANT if known.get(d, False) else IRRELEVANT)
                sim = sims.get((q, d))
                ax.set_title(f"{r + 1}. {place_text(places.get(d))}"
                             + ("" if sim is None else f"  sim {sim:.2f}"), fontsize=8, pad=2)
                if r == 0:
                    ax.set_ylabel(names[j], fontsize=10, fontweight="bold")
    save(fig, path)
    return fixed, broken


def short_name(name: str) -> str:
    """Session and file name of an image, for captions."""
    parts = name.split("/")
    return f"{parts[0]}/…/{parts[-1]}" if len(parts) > 2 else name


def similarities(descriptors: Path | None, lists: Mapping[tuple[str, int], list[str]]
                 ) -> dict[tuple[str, str], float]:
    """{(query, db): global-descriptor dot product} of the listed pairs (none without a file)."""
    if descriptors is None:
        return {}
    names = sorted({q for q, _ in lists} | {d for ds in lists.values() for d in ds})
    _, desc = read_global_descriptors(descriptors, names)
    row = {n: i for i, n in enumerate(names)}
    pairs = sorted({(q, d) for (q, _), ds in lists.items() for d in ds})
    if not pairs:
        return {}
    qi, di = np.array([[row[q], row[d]] for q, d in pairs]).T
    return dict(zip(pairs, np.einsum("nd,nd->n", desc[qi], desc[di]).tolist()))


# ----------------------------------------------------------------------------- matches
def pose_inliers(reconstruction: pycolmap.Reconstruction, query: ImageRecord, db: str,
                 cam_to_world: np.ndarray | None, features: Path, matches: Path
                 ) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """(db, query keypoints (M, 2), map keypoints (M, 2) of the matches, inlier (M,)): a match
    is an inlier of the estimated pose if the map keypoint's 3D point reprojects within
    `MULTIPLIER_SINGLE` x the keypoint uncertainty of the query keypoint."""
    kps = read_keypoints(features, [query.name, db])
    m, _ = read_matches(matches, query.name, db)
    pids = point3D_ids(reconstruction.find_image_with_name(db))[m[:, 1]]
    inlier = np.zeros(len(m), bool)
    if cam_to_world is not None and (pids >= 0).any():
        xyz = np.array([reconstruction.points3D[p].xyz for p in pids[pids >= 0].tolist()])
        world_to_cam = np.linalg.inv(cam_to_world)
        cam = xyz @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        front = cam[:, 2] > 1e-6
        uv = np.full((len(cam), 2), np.inf)
        uv[front] = query.camera.img_from_cam(cam[front])
        err = np.linalg.norm(uv - (kps[query.name][0][m[pids >= 0, 0]] + 0.5), axis=1)
        inlier[pids >= 0] = err < MULTIPLIER_SINGLE * kps[query.name][1]
    return db, kps[query.name][0][m[:, 0]], kps[db][0][m[:, 1]], inlier


def best_view(reconstruction: pycolmap.Reconstruction, query: ImageRecord, retrieved: Sequence[str],
              cam_to_world: np.ndarray | None, features: Path, matches: Path
              ) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """`pose_inliers` of the retrieved map image with the most inliers (the first on ties)."""
    views = [pose_inliers(reconstruction, query, d, cam_to_world, features, matches)
             for d in retrieved]
    return views[int(np.argmax([v[3].sum() for v in views]))]


def matches_size() -> tuple[int, int]:
    """Pixels of the matches figure: two rows (correct, failed) of query | map image."""
    return 1000, 860


def plot_localized_matches(path: Path, name: str, queries: Sequence[ImageRecord],
                           retrieval: Mapping[str, Sequence[str]],
                           estimates: Mapping[str, np.ndarray],
                           reconstruction: pycolmap.Reconstruction, image_dir: Path,
                           features: Path, matches: Path,
                           places: Mapping[str, tuple[int, int | None]], k: int = 1) -> Path:
    """PNG of a correct and a failed query (`select_localized`, support = inliers in the best of
    its top-k map images) beside that map image: inlier matches green, the others faint red."""
    queries = [q for q in queries if retrieval.get(q.name)]
    rot, trans = pose_errors(estimates, {q.name: q.cam_to_world for q in queries})
    views = {q.name: best_view(reconstruction, q, list(retrieval[q.name])[:k],
                               estimates[q.name], features, matches)
             for q in queries if q.name in estimates}
    support = np.array([views[q.name][3].sum() if q.name in views else 0 for q in queries])
    picked = select_localized([q.name for q in queries], rot, trans, support)
    by_name = {q.name: q for q in queries}
    fig, axes = plt.subplots(2, 2, figsize=figsize(matches_size()), squeeze=False)
    fig.suptitle(f"{name}: query and its top-{k} map image; matches explained by the estimated "
                 f"pose (green) and not (red), at most {MAX_LINES} lines of each", fontsize=10)
    drawn = []
    for caption, q, row in zip(("correct", "failed"), picked, axes):
        if q is None:
            for ax in row:
                ax.axis("off")
            row[0].text(0.5, 0.5, f"no {caption} query", ha="center", transform=row[0].transAxes)
            continue
        db, kq, kd, inlier = views.get(q) or best_view(reconstruction, by_name[q],
                                                       list(retrieval[q])[:k], None, features,
                                                       matches)
        show_image(row[0], read_image(image_dir / q, q))
        show_image(row[1], read_image(image_dir / db, db))
        i = [x.name for x in queries].index(q)
        err = f"error {trans[i]:.2f} m, {rot[i]:.1f}°" if np.isfinite(trans[i]) else "not localized"
        row[0].set_title(f"{caption}: query {place_text(places.get(q))}, {err}", fontsize=9)
        row[1].set_title(f"map image {place_text(places.get(db))}: {int(inlier.sum())} inliers "
                         f"of {len(inlier)} matches", fontsize=9)
        row[0].set_xlabel(short_name(q), fontsize=7)
        row[1].set_xlabel(short_name(db), fontsize=7)
        drawn.append((row, kq, kd, inlier))
    fig.tight_layout(w_pad=4.0)
    for row, kq, kd, inlier in drawn:  # after the layout: the lines are in figure coordinates
        draw_matches(fig, row, kq, kd, inlier)
    return save(fig, path)


def draw_matches(fig: plt.Figure, axes: Sequence[plt.Axes], p0: np.ndarray, p1: np.ndarray,
                 inlier: np.ndarray, max_lines: int = MAX_LINES) -> None:
    """Keypoints of all matches and lines between (at most `max_lines`, evenly spread, per
    kind) matched keypoints of two image axes (hloc's plot_matches style)."""
    kinds = ((~inlier, IRRELEVANT, 0.35, 0.6), (inlier, RELEVANT, 0.8, 0.7))
    for (mask, color, alpha, _), (ax, p) in ((k, a) for k in kinds for a in zip(axes, (p0, p1))):
        ax.autoscale(False)
        ax.scatter(p[mask, 0], p[mask, 1], s=4, c=color, alpha=alpha, linewidths=0)
    fig.canvas.draw()
    to_fig = fig.transFigure.inverted()
    f0 = to_fig.transform(axes[0].transData.transform(p0)).reshape(-1, 2)
    f1 = to_fig.transform(axes[1].transData.transform(p1)).reshape(-1, 2)
    for mask, color, alpha, width in kinds:
        idx = np.flatnonzero(mask)
        idx = idx[np.unique(np.linspace(0, len(idx) - 1, min(len(idx), max_lines)).astype(int))]
        fig.add_artist(LineCollection(np.stack([f0[idx], f1[idx]], 1), colors=color, alpha=alpha,
                                      linewidths=width, transform=fig.transFigure))


# ----------------------------------------------------------------------------- floor map
def panel_box(xyz: np.ndarray, margin: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) box of the floor-map panels: map cameras and query truth, `margin` around."""
    return xyz[:, :2].min(0) - margin, xyz[:, :2].max(0) + margin


def floormap_size(num_floors: int, extent: tuple[float, float]) -> tuple[int, int]:
    """Pixels of the floor map: one row per floor, the plotted (x, y) extent to scale."""
    panel = (1100 - 160) * extent[1] / extent[0] + 100
    return 1100, round(min(num_floors * panel, 3000))


def plot_floormap(path: Path, name: str, map_centres: np.ndarray, truth: Mapping[str, np.ndarray],
                  estimates: Mapping[str, np.ndarray], places: Mapping[str, tuple[int, int | None]],
                  z0: float, floor_height: float, rooms: Sequence[dict] = ()) -> Path:
    """PNG, one panel per floor (top floor first): map cameras, true and estimated query
    positions, estimate->truth lines coloured by error, wrong-floor estimates as triangles
    (the error is measured before estimates outside the panel are moved to its border)."""
    qnames = sorted(truth)
    gt = np.array([centre(truth[q]) for q in qnames]).reshape(-1, 3)
    has = np.array([q in estimates for q in qnames], bool)
    est = np.array([centre(estimates[q]) if h else np.full(3, np.nan) for q, h in zip(qnames, has)])
    est = est.reshape(-1, 3)
    err = np.linalg.norm(est - gt, axis=1)
    floor_gt = np.array([places[q][0] for q in qnames], np.int64)
    floor_est = np.where(has, floor_of_height(np.nan_to_num(est[:, 2]), z0, floor_height), -999)
    map_floor = floor_of_height(map_centres[:, 2], z0, floor_height)
    floors = np.unique(np.concatenate([map_floor, floor_gt]))[::-1]
    lo, hi = panel_box(np.concatenate([map_centres, gt]))
    est[:, :2] = np.clip(est[:, :2], lo, hi)  # estimates outside the building: at the border
    size = floormap_size(len(floors), tuple(hi - lo))
    fig, axes = plt.subplots(len(floors), 1, figsize=figsize(size), squeeze=False,
                             layout="constrained")
    ok = has & (err < 1.0)
    fig.suptitle(f"{name}: localization of {len(qnames)} queries, {int(ok.sum())} within "
                 f"1 m, {int((has & (floor_est != floor_gt)).sum())} on a wrong floor, "
                 f"{int((~has).sum())} not localized", fontsize=10)
    cmap = plt.get_cmap("plasma")
    for f, ax in zip(floors.tolist(), axes[:, 0]):
        for r in rooms:
            if r["floor"] == f:
                ax.add_patch(Rectangle(r["origin"][:2], *r["size"][:2], fill=False, lw=0.8,
                                       ec="0.6"))
        mine = floor_gt == f
        ax.scatter(*map_centres[map_floor == f, :2].T, s=4, c="0.75", label="map cameras")
        ax.scatter(*gt[mine, :2].T, s=22, facecolors="none", edgecolors="k", lw=0.8,
                   label="query truth")
        right, wrong, lost = mine & has & (floor_est == f), mine & has & (floor_est != f), mine & ~has
        segments = np.stack([est[mine & has, :2], gt[mine & has, :2]], 1)
        ax.add_collection(LineCollection(segments, colors=cmap(ERROR_NORM(err[mine & has])),
                                         linewidths=1.0))
        ax.scatter(*est[right, :2].T, s=14, c=err[right], cmap=cmap, norm=ERROR_NORM,
                   label="estimate")
        ax.scatter(*est[wrong, :2].T, s=40, marker="^", c=err[wrong], cmap=cmap, norm=ERROR_NORM,
                   edgecolors="k", lw=0.6, label="estimate on another floor")
        ax.scatter(*gt[lost, :2].T, s=30, marker="s", facecolors="none", edgecolors=IRRELEVANT,
                   lw=1.0, label="not localized")
        ax.set_title(f"floor {f}: {int(mine.sum())} queries, {int((mine & ok).sum())} within 1 m, "
                     f"{int(wrong.sum())} estimated on another floor, {int(lost.sum())} not "
                     "localized", fontsize=9)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.set_ylabel("y [m]", fontsize=8)
    axes[-1, 0].set_xlabel("x [m]", fontsize=8)
    handles, texts = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=5, fontsize=8, frameon=False)
    bar = fig.colorbar(plt.cm.ScalarMappable(ERROR_NORM, cmap), ax=axes[:, 0].tolist(),
                       fraction=0.03, pad=0.01, aspect=40)
    bar.set_label("translation error [m]", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    return save(fig, path)


# ----------------------------------------------------------------------------- the main job
def write_pictures(output_dir: Path, scene: Path, map_images: Sequence[ImageRecord],
                   queries: Sequence[ImageRecord], pairs: Mapping[str, Path],
                   results: Mapping[str, Path], labels: Mapping[str, np.ndarray] | None,
                   reconstruction: pycolmap.Reconstruction, features: Path, matches: Path,
                   descriptors: Path | None = None, k: int = 1) -> list[Path]:
    """The main job's pictures of queries with ground truth: `examples-none-vs-<name>.png`
    for every re-ranker beside `none`, `matches-<gcsa or first>.png`, `floormap-<name>.png`
    per re-ranker (`results` are its top-`k` localization results files)."""
    image_dir = Path(scene) / "sessions"
    queries = [q for q in queries if q.cam_to_world is not None]
    centres = {r.name: centre(r.cam_to_world) for r in [*map_images, *queries]}
    map_xyz = np.array([centres[r.name] for r in map_images]).reshape(-1, 3)
    z0 = float(map_xyz[:, 2].min())
    places = image_places(scene, centres, z0)
    retrieval = {n: pairs_to_retrieval(read_pairs(p)) for n, p in pairs.items()}
    estimates = {n: read_results(p) for n, p in results.items()}
    written = []
    if labels is not None and "none" in retrieval:
        for name in [n for n in retrieval if n not in ("none", "oracle")]:
            fixed, broken = plot_examples(
                output_dir / f"examples-none-vs-{name}.png", ("none", name),
                (retrieval["none"], retrieval[name]), labels, image_dir, places, descriptors)
            logger.info("%s vs none: %d queries fixed, %d broken at rank 1.", name, len(fixed),
                        len(broken))
            written.append(output_dir / f"examples-none-vs-{name}.png")
    truth = {q.name: q.cam_to_world for q in queries}
    if truth and results:
        name = "gcsa" if "gcsa" in results else next(iter(results))
        written.append(plot_localized_matches(
            output_dir / f"matches-{name}.png", name, queries, retrieval[name], estimates[name],
            reconstruction, image_dir, features, matches, places, k))
    rooms = synthetic.load_scene_description(scene)["rooms"] if (
        Path(scene) / synthetic.SCENE_FILE).exists() else ()
    for name in results if truth else ():
        written.append(plot_floormap(output_dir / f"floormap-{name}.png", f"{name} (top-{k} pairs)",
                                     map_xyz, truth, estimates[name], places, z0,
                                     scene_floor_height(scene), rooms))
    return written


# ----------------------------------------------------------------------------- CLI
def scene_records(scene: Path, map_session: str, query_sessions: Sequence[str] | None
                  ) -> tuple[list[ImageRecord], list[ImageRecord]]:
    """Posed map images and the query images with ground truth of a LaMAR scene."""
    capture = Capture(scene)
    sessions = query_sessions or [s for s in capture.session_ids if s.startswith("query")]
    for flag, names in (("--map_session", [map_session]), ("--queries", sessions)):
        unknown = sorted(set(names) - set(capture.session_ids))
        if unknown:
            raise UnknownNameError(f"{flag}: sessions {unknown} are not in {scene}/sessions "
                                   f"(it has {capture.session_ids}).")
    maps = [r for r in capture.session(map_session).images() if r.cam_to_world is not None]
    queries = [r for s in sessions for r in capture.session(s).query_images()
               if r.cam_to_world is not None]
    return maps, queries


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, what in (("examples", "queries a re-ranker fixes and breaks, top-5 of both"),
                       ("matches", "a correct and a failed query with its PnP inlier matches"),
                       ("floormap", "per floor: map cameras, true and estimated positions")):
        p = sub.add_parser(name, help=what)
        p.add_argument("--scene", type=Path, required=True, help="LaMAR scene root (sessions/)")
        p.add_argument("--map_session", default="map")
        p.add_argument("--queries", nargs="+", help="query sessions (default: query*)")
        p.add_argument("--output", type=Path, required=True, help="PNG to write")
    ex = sub.choices["examples"]
    ex.add_argument("--pairs", type=Path, nargs=2, required=True, help="pairs of re-rankers A, B")
    ex.add_argument("--names", nargs=2, help="names of A and B (default: the pairs' folders)")
    ex.add_argument("--labels", type=Path, required=True, help="ground-truth .npz of the queries")
    ex.add_argument("--global_descriptors", type=Path, help="for the similarity captions")
    ex.add_argument("--num", type=int, default=3, help="fixed and broken queries shown")
    for name in ("matches", "floormap"):
        sub.choices[name].add_argument("--results", type=Path, required=True,
                                       help="hloc localization results file")
        sub.choices[name].add_argument("--name", default="", help="re-ranker, for the title")
    mt = sub.choices["matches"]
    mt.add_argument("--reference_sfm", type=Path, required=True)
    mt.add_argument("--pairs", type=Path, required=True, help="pairs the localization used")
    mt.add_argument("--features", type=Path, required=True)
    mt.add_argument("--matches", type=Path, required=True)
    mt.add_argument("--num_loc", type=int, default=1)
    return parser.parse_args(argv)


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """CLI: one picture per call (see the module docstring); bad input ends in one line."""
    return draw(parse_args(argv))


INPUT_FILES = ("pairs", "labels", "global_descriptors", "results", "features", "matches")


def check_args(args: argparse.Namespace) -> None:
    """Refuse missing inputs, bad counts and an --output that is a folder or an input, before
    anything is read."""
    existing_dir("--scene", args.scene)
    existing_dir("--reference_sfm", getattr(args, "reference_sfm", None))
    inputs = []
    for key in INPUT_FILES:
        value = getattr(args, key, None)
        for path in value if isinstance(value, list) else [value]:
            existing_file(f"--{key}", path)
            inputs.append(path)
    positive("--num", getattr(args, "num", None))
    positive("--num_loc", getattr(args, "num_loc", None))
    folders = [getattr(args, "scene", None), getattr(args, "reference_sfm", None)]
    output_file("--output", args.output, inputs + folders)


def read_estimates(args: argparse.Namespace, truth: Mapping[str, np.ndarray]
                   ) -> dict[str, np.ndarray]:
    """The poses of --results, refused if none is of a query with ground truth (an emptied
    file, or another scene's)."""
    with about("--results"):
        estimates = read_results(args.results)
    if not any(n in truth for n in estimates):
        raise UserError(f"--results: {args.results} holds no pose of the {len(truth)} queries "
                        "with ground truth: empty, or the results of another scene?")
    return estimates


def draw(args: argparse.Namespace) -> Path:
    """The picture of parsed CLI arguments."""
    check_args(args)
    maps, queries = scene_records(args.scene, args.map_session, args.queries)
    if not maps:
        raise UserError(f"--map_session: the session {args.map_session} has no posed image.")
    centres = {r.name: centre(r.cam_to_world) for r in [*maps, *queries]}
    map_xyz = np.array([centres[r.name] for r in maps])
    z0 = float(map_xyz[:, 2].min())
    places = image_places(args.scene, centres, z0)
    truth = {q.name: q.cam_to_world for q in queries}
    if args.command == "examples":
        names = args.names or [p.parent.name for p in args.pairs]
        with about("--pairs"):
            ranked = tuple(pairs_to_retrieval(read_pairs(p)) for p in args.pairs)
        with about("--labels"):
            labels = load_labels(args.labels)
        plot_examples(args.output, tuple(names), ranked, labels, args.scene / "sessions", places,
                      args.global_descriptors, n=args.num)
    elif args.command == "matches":
        estimates = read_estimates(args, truth)
        with about("--pairs"):
            retrieval = pairs_to_retrieval(read_pairs(args.pairs))
        with about("--reference_sfm"):
            reconstruction = load_model(args.reference_sfm)
        plot_localized_matches(args.output, args.name, queries, retrieval, estimates,
                               reconstruction, args.scene / "sessions", args.features,
                               args.matches, places, args.num_loc)
    else:
        estimates = read_estimates(args, truth)
        rooms = synthetic.load_scene_description(args.scene)["rooms"] if (
            args.scene / synthetic.SCENE_FILE).exists() else ()
        plot_floormap(args.output, args.name, map_xyz, truth, estimates, places, z0,
                      scene_floor_height(args.scene), rooms)
    return args.output


if __name__ == "__main__":
    cli()
