"""Images of the synthetic building: a vectorised numpy ray caster of textured axis-aligned boxes,
and the rendering of a scene's images (exposure, noise, JPEG) by a pool of forked workers."""
from __future__ import annotations

import multiprocessing
import signal
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from .layout import Building, Design, Room


def _max3(a: np.ndarray) -> np.ndarray:
    """Row maxima of (N, 3): two elementwise maxima, ~20x faster than numpy's reduction over a
    3-long axis, the same values."""
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _min3(a: np.ndarray) -> np.ndarray:
    """Row minima of (N, 3), as `_max3`."""
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), a[:, 2])


def cast_rays(origins: np.ndarray, dirs: np.ndarray, room: Room, design: Design,
               candidates: list[np.ndarray | None] | None = None):
    """Nearest hit (t, surface, face axis) of rays (N, 3) in a room's local frame.

    `candidates[b]` optionally restricts the rays tested against furniture box b.
    """
    d = np.where(np.abs(dirs) < 1e-9, dirs.dtype.type(1e-9), dirs)
    inv = 1.0 / d
    o = origins
    t_wall = (np.where(d > 0, room.size.astype(d.dtype), d.dtype.type(0)) - o) * inv  # exits
    axis = np.argmin(t_wall, 1)
    ar = np.arange(len(d))
    t = t_wall[ar, axis]
    surf = 2 * axis + (d[ar, axis] > 0)
    for b, (lo, hi) in enumerate(zip(design.boxes_min.astype(d.dtype),
                                     design.boxes_max.astype(d.dtype))):
        idx = ar if candidates is None or candidates[b] is None else candidates[b]
        if not len(idx):
            continue
        oi, ii = o[idx], inv[idx]
        t1, t2 = (lo - oi) * ii, (hi - oi) * ii
        tmin = np.minimum(t1, t2)
        tnear = _max3(tmin)
        hit = (tnear <= _min3(np.maximum(t1, t2))) & (tnear > 1e-6) & (tnear < t[idx])
        idx, tnear, baxis = idx[hit], tnear[hit], np.argmax(tmin[hit], 1)
        t[idx] = tnear
        axis[idx] = baxis
        surf[idx] = 6 + 6 * b + 2 * baxis + (d[idx, baxis] < 0)
    return t, surf, axis


def _box_candidates(design: Design, K: np.ndarray, cam_to_local: np.ndarray,
                    width: int, height: int) -> list[np.ndarray | None]:
    """Per furniture box, the pixel indices inside its projected bounding rectangle
    (`cam_to_local`: the camera pose in the design's frame, `Room.local_pose`)."""
    out = []
    R, c = cam_to_local[:3, :3], cam_to_local[:3, 3]
    for lo, hi in zip(design.boxes_min, design.boxes_max):
        corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
        x = (corners - c) @ R
        if np.any(x[:, 2] < 0.05):
            out.append(None if np.any(x[:, 2] > 0) else np.zeros(0, np.int64))
            continue
        u = K[0, 0] * x[:, 0] / x[:, 2] + K[0, 2]
        v = K[1, 1] * x[:, 1] / x[:, 2] + K[1, 2]
        c0, c1 = max(int(u.min()) - 1, 0), min(int(np.ceil(u.max())) + 1, width)
        r0, r1 = max(int(v.min()) - 1, 0), min(int(np.ceil(v.max())) + 1, height)
        if c0 >= c1 or r0 >= r1:
            out.append(np.zeros(0, np.int64))
            continue
        out.append((np.arange(r0, r1)[:, None] * width + np.arange(c0, c1)[None]).ravel())
    return out


def pixel_rays(K: np.ndarray, width: int, height: int, step: int = 1) -> np.ndarray:
    """Camera-frame rays (N, 3) with z = 1 through pixel centres (COLMAP convention)."""
    u, v = np.meshgrid(np.arange(0, width, step) + 0.5, np.arange(0, height, step) + 0.5)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3)


def render(building: Building, room_id: int, K: np.ndarray, cam_to_world: np.ndarray,
           width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free linear RGB (H, W, 3) float32 in [0, 1] and z-depth (H, W) of one camera."""
    room = building.rooms[room_id]
    design = building.designs[room.design]
    local = room.local_pose(cam_to_world)
    rays = (pixel_rays(K, width, height) @ local[:3, :3].T).astype(np.float32)
    o = np.broadcast_to(local[:3, 3].astype(np.float32), rays.shape)
    cand = _box_candidates(design, K, local, width, height)
    t, surf, axis = cast_rays(o, rays, room, design, cand)
    p = o + rays * t[:, None]
    uv = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]), np.where(axis == 2, p[:, 1], p[:, 2])],
                  -1)
    d_axis = np.where(axis == 0, rays[:, 0], np.where(axis == 1, rays[:, 1], rays[:, 2]))
    ray_len = np.sqrt(np.einsum("ij,ij->i", rays, rays))
    cos = np.maximum(np.abs(d_axis) / ray_len, 0.2)
    footprint = t * ray_len * np.float32(building.params["texture_res"] / K[0, 0]) / np.sqrt(cos)
    lod = np.log2(np.maximum(footprint, 1e-6))
    rgb = design.textures.sample(surf, uv, lod)
    if room.posters is not None:
        for k, face in enumerate(room.poster_surface):
            o_u, o_v = room.posters.origin[k]
            ext_u = room.posters.width[0, k] / room.posters.scale_u[0, k]
            ext_v = room.posters.height[0, k] / room.posters.scale_v[0, k]
            m = np.nonzero((surf == face) & (uv[:, 0] >= o_u) & (uv[:, 0] < o_u + ext_u)
                           & (uv[:, 1] >= o_v) & (uv[:, 1] < o_v + ext_v))[0]
            if len(m):
                rgb[m] = room.posters.sample(np.full(len(m), k), uv[m], lod[m])
    rgb *= design.shade[surf][:, None]
    return rgb.reshape(height, width, 3), t.reshape(height, width)


# ----------------------------------------------------------------------------------------------
# Images of a scene


@dataclass
class RenderJob:
    """One image to render and write: camera, exposure and the seed of its sensor noise."""

    path: Path
    room: int
    K: np.ndarray
    cam_to_world: np.ndarray
    width: int
    height: int
    gray: bool
    look: tuple  # (gain, gamma, cast (3,), noise sigma)
    seed: list


def look(rng: np.random.Generator, query: bool) -> tuple:
    """Per-subsession exposure: gain, gamma, colour cast and noise; queries vary more."""
    s = 2.0 if query else 1.0
    gain = float(np.exp(rng.normal(0, 0.12 * s)))
    gamma = float(np.exp(rng.normal(0, 0.1 * s)))
    cast = np.exp(rng.normal(0, 0.04 * s, 3))
    sigma = float(rng.uniform(0.006, 0.015) * s)
    return gain, gamma, cast, sigma


def _finish_image(rgb: np.ndarray, job: RenderJob) -> np.ndarray:
    """Apply exposure, colour cast, sensor noise and quantisation; BGR or gray uint8."""
    gain, gamma, cast, sigma = job.look
    rng = np.random.default_rng(job.seed)
    img = np.clip(rgb * gain * cast[None, None].astype(np.float32), 0, 1) ** gamma
    if job.gray:
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = img + np.float32(sigma) * rng.standard_normal(img.shape, dtype=np.float32)
    img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return img if job.gray else img[..., ::-1]


def _render_job(building: Building, job: RenderJob) -> None:
    """Render `job`'s image and write it as JPEG."""
    rgb, _ = render(building, job.room, job.K, job.cam_to_world, job.width, job.height)
    job.path.parent.mkdir(parents=True, exist_ok=True)
    ok = cv2.imwrite(str(job.path), _finish_image(rgb, job),
                     [cv2.IMWRITE_JPEG_QUALITY, building.params["jpeg_quality"]])
    if not ok:
        raise OSError(f"Could not write image {job.path}.")


def render_images(building: Building, jobs: list[RenderJob], num_workers: int) -> None:
    """Render and write every job's image, by up to `num_workers` forked processes; the bytes
    do not depend on their number."""
    workers = max(1, min(num_workers, len(jobs)))
    if workers == 1:
        for job in tqdm(jobs, desc="render", disable=len(jobs) < 100):
            _render_job(building, job)
        return
    # fork: the workers get the building from the parent's memory through `initargs`, without
    # pickling it (its textures are megabytes)
    # the workers are forked ignoring Ctrl-C (the parent reports it, in one line) and with
    # SIGTERM blocked until _init_worker has made it quiet
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        pool = multiprocessing.get_context("fork").Pool(workers, _init_worker, (building,))
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        signal.signal(signal.SIGINT, handler)
    try:
        for _ in tqdm(pool.imap_unordered(_render_in_worker, jobs, chunksize=4),
                      total=len(jobs), desc="render", disable=len(jobs) < 100):
            pass
        pool.close()  # let the workers exit: terminating them makes pycolmap's
        pool.join()  # signal handler print a stack trace
    finally:
        pool.terminate()  # only has workers left to stop after an error


# A render worker's building: written by _init_worker in each forked worker, never by the parent.
_worker_building: Building | None = None


def _init_worker(building: Building) -> None:
    """Keep the building, and run numpy's BLAS on the worker's own thread: the workers already
    use every core, and BLAS threads of each on top made 2 workers slower than 1 (24.7 vs 21.4 s
    for the default scene's 467 images; 11.4 s so limited, the same bytes)."""
    global _worker_building
    _worker_building = building
    threadpool_limits(1, "blas")
    # `pool.terminate()` ends the worker quietly, without the stack dump of the SIGTERM
    # handler that pycolmap's glog installed
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})


def _render_in_worker(job: RenderJob) -> None:
    _render_job(_worker_building, job)
