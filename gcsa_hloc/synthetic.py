"""Synthetic LaMAR-format scene: a multi-floor office building where side information matters.

Rooms on different floors reuse the same interior designs (textures, furniture), with only a few
distinctive posters per room, so visual retrieval confuses floors, while WiFi/BT radios (strong
floor attenuation) and poses separate them. Each copy of a design is turned by a different
multiple of 90 degrees about its room's vertical axis: identical views of two copies then differ
by a rotation, so their matches fail the true epipolar geometry (a pure translation would satisfy
it for x' = x, and ground-truth labels and localization would accept the wrong room). Images are
rendered by a vectorised numpy ray caster of textured axis-aligned boxes; everything is written
in LaMAR's Capture layout (shared/spec/lamar-capture.md): `map`, `query_val_phone`,
`query_val_hololens`.
"""
from __future__ import annotations

import argparse
import errno
import json
import multiprocessing
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from gcsa_hloc import logger
from gcsa_hloc.errors import (FormatError, UnknownNameError, UserError, command, output_dir,
                              positive)
from gcsa_hloc.geometry import pose_to_qvec_tvec
from gcsa_hloc.io import atomic_path, text_lines

_DEFAULT = dict(
    # building
    floors=3,
    rooms_per_floor=4,
    designs=4,  # room r of floor f uses design (r + f) % designs, turned by f quarter turns
    room_width=5.5,  # along x (rooms side by side along the corridor)
    room_depth=5.5,  # along y; square rooms allow quarter turns (else half turns only)
    room_height=2.8,
    floor_height=3.5,
    corridor_width=2.0,
    furniture_per_room=6,
    posters_per_room=2,  # the only per-room distinctive details
    poster_size=0.5,  # longer side, metres
    texture_res=100.0,  # texels per metre
    # cameras
    image_size=320,  # longer image side in pixels
    phone_focal=0.85,  # focal / longer side
    rig_focal=0.6,
    rig_baseline=0.1,  # metres between the two rig cameras
    rig_yaw_deg=10.0,  # each rig camera yawed outwards by this much
    camera_height_min=1.2,
    camera_height_max=1.7,
    min_view_distance=1.0,  # minimum depth seen in a coarse ray grid
    max_pitch_deg=8.0,
    max_roll_deg=4.0,
    frame_interval_s=0.75,  # mean time between images of a walk
    # sessions
    map_phone_subsessions=2,
    map_hololens_subsessions=1,
    map_phone_frames_per_room=10,  # per map phone subsession
    map_rig_frames_per_room=5,  # per map rig subsession (2 images each)
    query_phone_subsessions=4,
    query_hololens_subsessions=3,
    phone_queries=60,
    hololens_queries=24,
    query_rooms_per_subsession=4,
    radioless_query_subsessions=1,  # per query session, the last ones carry no radios
    query_overlap_max_angle_deg=35.0,  # a query needs a map view within this heading change
    query_overlap_max_distance=3.0,  # and this distance
    # radios
    wifi_aps_per_floor=3,
    bt_beacons_per_floor=4,
    wifi_scan_interval_s=4.0,
    bt_interval_s=1.0,
    path_loss_exponent=2.5,
    wall_attenuation_db=4.0,
    floor_attenuation_db=18.0,
    shadowing_db=3.0,
    detection_floor_dbm=-90.0,
    miss_probability=0.1,
    # odometry of query sessions
    drift_m_per_s=0.01,
    drift_deg_per_s=0.05,
    # images
    jpeg_quality=95,
)

PRESETS: dict[str, dict] = {
    "tiny": dict(
        _DEFAULT,
        floors=2,
        rooms_per_floor=2,
        designs=2,
        furniture_per_room=4,
        map_phone_frames_per_room=4,
        map_rig_frames_per_room=2,
        query_phone_subsessions=2,
        query_hololens_subsessions=2,
        phone_queries=8,
        hololens_queries=4,
        query_rooms_per_subsession=2,
    ),
    "default": dict(_DEFAULT),
    "large": dict(
        _DEFAULT,
        floors=4,
        rooms_per_floor=6,
        designs=6,
        map_phone_subsessions=3,
        map_hololens_subsessions=2,
        query_phone_subsessions=6,
        query_hololens_subsessions=4,
        phone_queries=150,
        hololens_queries=60,
        query_rooms_per_subsession=6,
    ),
}

_RIG_CAMERAS = ("hetlf", "hetrf")
_UV_AXES = np.array([[1, 2], [0, 2], [0, 1]])  # texture (u, v) axes of a face by normal axis
_LIGHT = np.array([0.35, 0.2, 0.9]) / np.linalg.norm([0.35, 0.2, 0.9])
_WIFI_CHANNELS_KHZ = (2412000, 2437000, 2462000)
_WIFI5_CHANNELS_KHZ = (5180000, 5200000, 5220000, 5240000, 5745000, 5785000)
_SSIDS = ("synth-office", "synth-guest", "synth-lab", "eduroam")
_SPEED = 1.0  # walking speed, m/s
SCENE_FILE = "synthetic_scene.json"  # the generator's description beside sessions/


# Parameters that may be 0 (every other one must be > 0); detection_floor_dbm has any sign.
_MAY_BE_ZERO = {
    "furniture_per_room", "posters_per_room", "rig_baseline", "rig_yaw_deg",
    "min_view_distance", "max_pitch_deg", "max_roll_deg", "map_phone_subsessions",
    "map_hololens_subsessions", "query_phone_subsessions", "query_hololens_subsessions",
    "phone_queries", "hololens_queries", "radioless_query_subsessions", "wifi_aps_per_floor",
    "bt_beacons_per_floor", "wall_attenuation_db", "floor_attenuation_db", "shadowing_db",
    "miss_probability", "drift_m_per_s", "drift_deg_per_s", "jpeg_quality",
}
_ANY_SIGN = {"detection_floor_dbm"}


def check_params(params: dict) -> None:
    """Refuse parameters that make no scene, naming the CLI flag (`--<name>`)."""
    for k, v in params.items():
        if k not in _ANY_SIGN:
            positive(f"--{k}", v, zero=k in _MAY_BE_ZERO)
    for k, top in (("miss_probability", 1), ("jpeg_quality", 100), ("max_pitch_deg", 90),
                   ("max_roll_deg", 90)):
        if params[k] > top:
            raise UserError(f"--{k} must be <= {top}, not {params[k]}.")
    if params["map_phone_subsessions"] + params["map_hololens_subsessions"] < 1:
        raise UserError("The map needs at least one subsession: --map_phone_subsessions + "
                        "--map_hololens_subsessions must be >= 1.")
    if min(params["room_width"], params["room_depth"]) < 3.0:
        raise UserError("--room_width and --room_depth must be >= 3 m to leave room for cameras.")
    if params["floor_height"] < params["room_height"]:
        raise UserError(f"--floor_height ({params['floor_height']}) must be >= --room_height "
                        f"({params['room_height']}).")
    if not params["camera_height_min"] <= params["camera_height_max"] < params["room_height"]:
        raise UserError("Cameras must fit the rooms: --camera_height_min <= "
                        "--camera_height_max < --room_height.")
    for device in ("phone", "hololens"):
        if params[f"{device}_queries"] and not params[f"query_{device}_subsessions"]:
            raise UserError(f"--{device}_queries {params[f'{device}_queries']} needs "
                            f"--query_{device}_subsessions >= 1.")


def resolve_params(preset: str = "default", **overrides) -> dict:
    """The preset's parameters updated by `overrides`, checked; unknown names or presets and
    values that make no scene raise a UserError naming the flag."""
    if preset not in PRESETS:
        raise UnknownNameError(f"--preset: unknown preset {preset!r}; choose from "
                               f"{sorted(PRESETS)}.")
    params = dict(PRESETS[preset])
    unknown = sorted(set(overrides) - set(params))
    if unknown:
        raise UnknownNameError(
            f"Unknown synthetic scene parameter(s) {unknown}; known: {sorted(params)}.")
    for k, v in overrides.items():
        try:
            params[k] = type(params[k])(v)
        except (TypeError, ValueError):
            raise UserError(f"--{k}: expected a {type(params[k]).__name__}, got {v!r}.") from None
    check_params(params)
    return params


def design_turns(params: dict, floor: int) -> int:
    """Quarter turns of the designs on `floor`: a different one per floor (up to 4 floors in
    square rooms, 2 otherwise, where only half turns keep the room's footprint)."""
    square = params["room_width"] == params["room_depth"]
    return floor % 4 if square else 2 * (floor % 2)


# ----------------------------------------------------------------------------------------------
# Textures


def _noise(rng: np.random.Generator, h: int, w: int, cells: float, amp: float) -> np.ndarray:
    """Smooth colour noise (h, w, 3) with about `cells` cells across the longer side."""
    gh = max(2, int(round(cells * h / max(h, w))) + 2)
    gw = max(2, int(round(cells * w / max(h, w))) + 2)
    g = rng.standard_normal((gh, gw, 3)).astype(np.float32)
    g = g * 0.3 + g.mean(-1, keepdims=True) * 0.7  # mostly luminance
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) * amp


def _texture(rng: np.random.Generator, h: int, w: int, res: float, busy: float) -> np.ndarray:
    """A procedural surface texture (h, w, 3) uint8: multi-scale noise plus random shapes."""
    base = rng.uniform(0.25, 0.8, 3).astype(np.float32)
    img = np.broadcast_to(base, (h, w, 3)).copy()
    ext = max(h, w) / res  # metres
    for scale_m, amp in ((1.5, 0.12), (0.3, 0.1), (0.06, 0.08), (0.015, 0.06)):
        img += _noise(rng, h, w, ext / scale_m, amp)
    area = h * w / res**2
    for _ in range(int(area * 6 * busy)):  # rectangles: papers, panels, labels
        sw, sh = rng.uniform(0.04, 0.5, 2) * res
        x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
        col = tuple(float(c) for c in rng.uniform(0, 1, 3))
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + sw), int(y0 + sh)), col, -1)
    for _ in range(int(area * 4 * busy)):  # blobs
        r = rng.uniform(0.02, 0.15) * res
        col = tuple(float(c) for c in rng.uniform(0, 1, 3))
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.circle(img, c, int(r) + 1, col, -1)
    for _ in range(int(area * 4 * busy)):  # lines
        p0 = rng.uniform(0, 1, 2) * (w, h)
        p1 = p0 + rng.normal(0, 0.3 * res, 2)
        col = tuple(float(c) for c in rng.uniform(0, 1, 3))
        cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), col,
                 int(rng.integers(1, 4)))
    img += _noise(rng, h, w, ext / 0.02, 0.04)  # fine grain on top of shapes
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


@dataclass
class _TexturePool:
    """Mip-mapped textures of many surfaces, flattened into one pool for vectorised lookups."""

    pool: np.ndarray  # (P,) uint32, RGB packed little-endian
    base: np.ndarray  # (L, S) offsets into the pool
    width: np.ndarray  # (L, S)
    height: np.ndarray  # (L, S)
    scale_u: np.ndarray  # (L, S) texels per metre along u
    scale_v: np.ndarray  # (L, S)
    origin: np.ndarray  # (S, 2) metric (u, v) of texel (0, 0)

    @classmethod
    def build(cls, textures: list[np.ndarray], extents: np.ndarray, origin: np.ndarray,
              levels: int = 4) -> "_TexturePool":
        """Pool of `textures` (h, w, 3) covering `extents` (S, 2) metres (u, v) from `origin`."""
        chunks, base, width, height = [], [], [], []
        offset = 0
        mips = [[t] for t in textures]
        for m in mips:
            for _ in range(levels - 1):
                t = m[-1]
                m.append(cv2.pyrDown(t) if min(t.shape[:2]) >= 4 else t)
        for lvl in range(levels):
            b, w, h = [], [], []
            for m in mips:
                t = m[lvl]
                chunks.append(t.reshape(-1, 3))
                b.append(offset)
                w.append(t.shape[1])
                h.append(t.shape[0])
                offset += t.shape[0] * t.shape[1]
            base.append(b)
            width.append(w)
            height.append(h)
        width, height = np.array(width), np.array(height)
        ext = np.asarray(extents, np.float64)
        rgb = np.concatenate(chunks)
        packed = np.zeros((len(rgb), 4), np.uint8)
        packed[:, :3] = rgb
        return cls(
            pool=packed.view("<u4")[:, 0].copy(),
            base=np.array(base, np.int64),
            width=width,
            height=height,
            scale_u=(width / ext[None, :, 0]).astype(np.float32),
            scale_v=(height / ext[None, :, 1]).astype(np.float32),
            origin=np.asarray(origin, np.float32),
        )

    def sample(self, surf: np.ndarray, uv: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear colours (M, 3) float32 in [0, 1] at metric coordinates uv (M, 2)."""
        levels = self.base.shape[0]
        lod = np.clip(lod, 0, levels - 1 - 1e-6)
        l0 = np.floor(lod).astype(np.int64)
        frac = (lod - l0)[:, None]
        c0 = self._bilinear(l0, surf, uv)
        c1 = self._bilinear(np.minimum(l0 + 1, levels - 1), surf, uv)
        return (c0 * (1 - frac) + c1 * frac) / 255.0

    def _bilinear(self, lvl: np.ndarray, surf: np.ndarray, uv: np.ndarray) -> np.ndarray:
        w, h = self.width[lvl, surf], self.height[lvl, surf]
        fu = (uv[:, 0] - self.origin[surf, 0]) * self.scale_u[lvl, surf] - 0.5
        fv = (uv[:, 1] - self.origin[surf, 1]) * self.scale_v[lvl, surf] - 0.5
        fu = np.clip(fu, 0, w - 1.001)
        fv = np.clip(fv, 0, h - 1.001)
        u0, v0 = fu.astype(np.int64), fv.astype(np.int64)
        au, av = (fu - u0)[:, None], (fv - v0)[:, None]
        u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
        row0 = self.base[lvl, surf] + v0 * w
        row1 = row0 + (v1 - v0) * w

        def tap(i: np.ndarray) -> np.ndarray:
            return self.pool[i].view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32)

        c00, c01, c10, c11 = tap(row0 + u0), tap(row0 + u1), tap(row1 + u0), tap(row1 + u1)
        return (c00 * (1 - au) + c01 * au) * (1 - av) + (c10 * (1 - au) + c11 * au) * av


# ----------------------------------------------------------------------------------------------
# Building


@dataclass
class Design:
    """An interior design: furniture boxes (room-local) and the textures of all surfaces."""

    boxes_min: np.ndarray  # (B, 3)
    boxes_max: np.ndarray  # (B, 3)
    textures: _TexturePool  # surfaces: 6 room faces, then 6 faces per box (2 * axis + side)
    shade: np.ndarray  # (S,) brightness factor by surface orientation


@dataclass
class Room:
    """One room of the building: world box, its design and its distinctive posters."""

    floor: int
    index: int
    design: int
    origin: np.ndarray  # (3,) world coordinates of the room's min corner
    size: np.ndarray  # (3,)
    poster_surface: np.ndarray  # (P,) room face (0..5) that holds each poster
    posters: _TexturePool | None  # poster textures placed on those faces
    turns: int = 0  # quarter turns (ccw) of the design about the room's vertical centre axis

    def world_from_local(self) -> np.ndarray:
        """T (4, 4) mapping design-frame (room-local) coordinates to world coordinates."""
        a = self.turns * np.pi / 2
        T = np.eye(4)
        T[:3, :3] = _rot_z(a)
        half = np.array([self.size[0] / 2, self.size[1] / 2, 0.0])
        T[:3, 3] = self.origin + half - T[:3, :3] @ half
        return T

    def local_pose(self, cam_to_world: np.ndarray) -> np.ndarray:
        """A camera-to-world pose as camera-to-design-frame pose."""
        return np.linalg.inv(self.world_from_local()) @ cam_to_world


@dataclass
class Building:
    """Rooms, designs and radio sources of a synthetic scene."""

    params: dict
    designs: list[Design]
    rooms: list[Room]
    radio_kind: list[str]  # "wifi" | "bt"
    radio_id: list[str]  # MAC or "<uuid>:<major>:<minor>"
    radio_name: list[str]  # SSID ("" for BT)
    radio_freq_khz: np.ndarray  # (R,) int
    radio_pos: np.ndarray  # (R, 3)
    radio_p0: np.ndarray  # (R,) dBm at 1 m
    radio_floor: np.ndarray  # (R,)


def _face_shade(axis: int, side: int, inward: bool) -> float:
    """Lambert-like brightness of a face from its normal (room faces look inwards)."""
    n = np.zeros(3)
    n[axis] = 1.0 if side == 1 else -1.0
    if inward:
        n = -n
    return float(0.72 + 0.28 * n @ _LIGHT)


def _surface_layout(size: np.ndarray, bmin: np.ndarray, bmax: np.ndarray):
    """Extents (S, 2) and uv origins (S, 2) of the room faces then the box faces."""
    extents, origins, shade = [], [], []
    for axis in range(3):
        ua, va = _UV_AXES[axis]
        for side in (0, 1):
            extents.append((size[ua], size[va]))
            origins.append((0.0, 0.0))
            shade.append(_face_shade(axis, side, inward=True))
    for lo, hi in zip(bmin, bmax):
        for axis in range(3):
            ua, va = _UV_AXES[axis]
            for side in (0, 1):
                extents.append((hi[ua] - lo[ua], hi[va] - lo[va]))
                origins.append((lo[ua], lo[va]))
                shade.append(_face_shade(axis, side, inward=False))
    return np.array(extents), np.array(origins), np.array(shade, np.float32)


def _furniture(rng: np.random.Generator, size: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping furniture boxes (room-local): desks in the room, cabinets at walls."""
    kinds = [  # (dx range, dy range, height range, against a wall)
        ((1.2, 1.6), (0.6, 0.8), (0.72, 0.76), False),
        ((0.4, 0.6), (0.8, 1.2), (1.2, 2.0), True),
        ((0.3, 0.45), (1.0, 1.6), (1.8, 2.2), True),
        ((0.4, 0.8), (0.4, 0.8), (0.4, 1.1), False),
    ]
    lo_all, hi_all = [], []
    for i in range(n):
        (dx0, dx1), (dy0, dy1), (dz0, dz1), wall = kinds[i % len(kinds)]
        for _ in range(200):
            d = np.array([rng.uniform(dx0, dx1), rng.uniform(dy0, dy1), rng.uniform(dz0, dz1)])
            if rng.random() < 0.5:
                d[:2] = d[1::-1]
            if wall:
                side = int(rng.integers(4))
                axis = side // 2
                if d[axis] > d[1 - axis]:
                    d[:2] = d[1::-1]
                lo = np.array([rng.uniform(0.2, size[0] - d[0] - 0.2),
                               rng.uniform(0.2, size[1] - d[1] - 0.2), 0.0])
                lo[axis] = 0.02 if side % 2 == 0 else size[axis] - d[axis] - 0.02
            else:
                lo = np.array([rng.uniform(0.8, size[0] - d[0] - 0.8),
                               rng.uniform(0.8, size[1] - d[1] - 0.8), 0.0])
            hi = lo + d
            ok = all(
                np.any((lo[:2] > h[:2] + 0.5) | (hi[:2] < l[:2] - 0.5))
                for l, h in zip(lo_all, hi_all)
            )
            if ok:
                lo_all.append(lo)
                hi_all.append(hi)
                break
    if not lo_all:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.array(lo_all), np.array(hi_all)


def _design(rng: np.random.Generator, p: dict) -> Design:
    size = np.array([p["room_width"], p["room_depth"], p["room_height"]])
    bmin, bmax = _furniture(rng, size, p["furniture_per_room"])
    extents, origins, shade = _surface_layout(size, bmin, bmax)
    res = p["texture_res"]
    textures = []
    for k, (eu, ev) in enumerate(extents):
        w, h = max(4, int(np.ceil(eu * res))), max(4, int(np.ceil(ev * res)))
        busy = 1.0 if k >= 6 or k < 4 else 0.6  # walls and furniture busier than floor/ceiling
        textures.append(_texture(rng, h, w, res, busy))
    return Design(bmin, bmax, _TexturePool.build(textures, extents, origins), shade)


def _poster(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A bold, high-contrast poster texture: big coloured shapes and stripes."""
    img = np.broadcast_to(rng.uniform(0, 1, 3).astype(np.float32), (h, w, 3)).copy()
    for _ in range(12):
        col = tuple(float(c) for c in rng.uniform(0, 1, 3))
        if rng.random() < 0.5:
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            x1 = x0 + int(rng.integers(4, w // 2 + 5))
            y1 = y0 + int(rng.integers(4, h // 2 + 5))
            cv2.rectangle(img, (x0, y0), (x1, y1), col, -1)
        else:
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                       int(rng.integers(3, max(h, w) // 3 + 4)), col, -1)
    img += _noise(rng, h, w, 8, 0.08)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _room(rng: np.random.Generator, p: dict, floor: int, index: int, design: Design,
          design_id: int, turns: int) -> Room:
    size = np.array([p["room_width"], p["room_depth"], p["room_height"]])
    origin = np.array([index * p["room_width"], 0.0, floor * p["floor_height"]])
    res = p["texture_res"]
    surfaces, textures, extents, origins = [], [], [], []
    for _ in range(p["posters_per_room"]):
        face = int(rng.choice([0, 1, 2, 3]))  # walls only
        ua, va = _UV_AXES[face // 2]
        pw = p["poster_size"] * rng.uniform(0.7, 1.0)
        ph = p["poster_size"] * rng.uniform(0.7, 1.0)
        u0 = rng.uniform(0.3, size[ua] - pw - 0.3)
        v0 = rng.uniform(1.1, min(2.0, size[va] - ph - 0.1))
        surfaces.append(face)
        textures.append(_poster(rng, max(4, int(ph * res)), max(4, int(pw * res))))
        extents.append((pw, ph))
        origins.append((u0, v0))
    posters = None
    if textures:
        posters = _TexturePool.build(textures, np.array(extents), np.array(origins))
    return Room(floor, index, design_id, origin, size, np.array(surfaces, np.int64), posters, turns)


def _radio_sources(rng: np.random.Generator, p: dict) -> dict:
    """WiFi access points (2.4 + 5 GHz BSSIDs) and BT beacons on every floor (Building fields)."""
    kinds, ids, names, freqs, pos, p0, floors = [], [], [], [], [], [], []
    length = p["rooms_per_floor"] * p["room_width"]
    for f in range(p["floors"]):
        z0 = f * p["floor_height"]
        for _ in range(p["wifi_aps_per_floor"]):
            xyz = (rng.uniform(0, length), rng.uniform(-p["corridor_width"], p["room_depth"]),
                   z0 + p["room_height"] - 0.2)
            mac = rng.integers(0, 256, 6)
            mac[0] &= 0xFC  # unicast, globally administered
            ssid = _SSIDS[int(rng.integers(len(_SSIDS)))]
            for band, (chans, dp) in enumerate(((_WIFI_CHANNELS_KHZ, -38.0),
                                                (_WIFI5_CHANNELS_KHZ, -44.0))):
                m = mac.copy()
                m[5] = (m[5] + band) % 256
                kinds.append("wifi")
                ids.append(":".join(f"{v:02x}" for v in m))
                names.append(ssid)
                freqs.append(int(chans[int(rng.integers(len(chans)))]))
                pos.append(xyz)
                p0.append(dp + rng.normal(0, 2))
                floors.append(f)
        for k in range(p["bt_beacons_per_floor"]):
            room = k % p["rooms_per_floor"]
            xyz = (rng.uniform(room * p["room_width"] + 0.3, (room + 1) * p["room_width"] - 0.3),
                   rng.uniform(0.3, p["room_depth"] - 0.3), z0 + rng.uniform(1.0, 2.5))
            h = "".join(f"{v:02x}" for v in rng.integers(0, 256, 16))
            uuid = f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"
            kinds.append("bt")
            ids.append(f"{uuid}:{f + 1}:{k + 1}")
            names.append("")
            freqs.append(2400000)
            pos.append(xyz)
            p0.append(-62.0 + rng.normal(0, 2))
            floors.append(f)
    return dict(
        radio_kind=kinds,
        radio_id=ids,
        radio_name=names,
        radio_freq_khz=np.array(freqs, np.int64),
        radio_pos=np.array(pos, np.float64).reshape(-1, 3),
        radio_p0=np.array(p0, np.float64),
        radio_floor=np.array(floors, np.int64),
    )


def build(params: dict, seed: int) -> Building:
    """Rooms, designs (textures, furniture) and radio sources for `params` and `seed`."""
    designs = [_design(np.random.default_rng([seed, 1, d]), params)
               for d in range(params["designs"])]
    rooms = []
    for f in range(params["floors"]):
        for r in range(params["rooms_per_floor"]):
            # shifted and turned per floor: identical views of two copies of a design differ by
            # a rotation, which the true epipolar geometry of their matches does not allow
            d = (r + f) % params["designs"]
            rooms.append(_room(np.random.default_rng([seed, 2, f, r]), params, f, r, designs[d], d,
                               design_turns(params, f)))
    radios = _radio_sources(np.random.default_rng([seed, 3]), params)
    return Building(params, designs, rooms, **radios)


# ----------------------------------------------------------------------------------------------
# Ray casting


def _cast(origins: np.ndarray, dirs: np.ndarray, room: Room, design: Design,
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
        tnear = tmin.max(1)
        hit = (tnear <= np.maximum(t1, t2).min(1)) & (tnear > 1e-6) & (tnear < t[idx])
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


def _rays(K: np.ndarray, width: int, height: int, step: int = 1) -> np.ndarray:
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
    rays = (_rays(K, width, height) @ local[:3, :3].T).astype(np.float32)
    o = np.broadcast_to(local[:3, 3].astype(np.float32), rays.shape)
    cand = _box_candidates(design, K, local, width, height)
    t, surf, axis = _cast(o, rays, room, design, cand)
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
# Cameras and walks


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def look_rotation(heading: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """R_world<-cam (x right, y down, z forward) for a heading (CCW from +x), pitch up, roll."""
    f = np.array([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), np.sin(pitch)])
    r = np.array([np.sin(heading), -np.cos(heading), 0.0])
    d = np.cross(f, r)
    r, d = np.cos(roll) * r + np.sin(roll) * d, -np.sin(roll) * r + np.cos(roll) * d
    return np.stack([r, d, f], 1)


def _rig_from_cameras(p: dict) -> dict[str, np.ndarray]:
    """T_rig<-cam of the two rig cameras: a small baseline, yawed outwards."""
    out = {}
    for name, sign in zip(_RIG_CAMERAS, (-1.0, 1.0)):
        a = np.deg2rad(p["rig_yaw_deg"]) * sign
        T = np.eye(4)
        T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        T[:3, 3] = (sign * p["rig_baseline"] / 2, 0.0, 0.0)
        out[name] = T
    return out


def _intrinsics(p: dict, kind: str) -> tuple[np.ndarray, int, int]:
    """Nominal K, width, height of the phone (landscape) or a rig camera (portrait)."""
    s = p["image_size"]
    short = int(round(s * 3 / 4))
    if kind == "phone":
        w, h, f = s, short, p["phone_focal"] * s
    else:
        w, h, f = short, s, p["rig_focal"] * s
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), w, h


def _valid_view(building: Building, room_id: int, T: np.ndarray, K: np.ndarray, w: int,
                h: int) -> bool:
    """Whether a camera sees only surfaces farther than min_view_distance (coarse ray grid)."""
    room = building.rooms[room_id]
    local = room.local_pose(T)
    rays = _rays(K, w, h, step=max(1, min(w, h) // 6)) @ local[:3, :3].T
    o = np.broadcast_to(local[:3, 3], rays.shape)
    t, _, _ = _cast(o, rays, room, building.designs[room.design])
    return bool(t.min() >= building.params["min_view_distance"] and np.median(t) >= 1.5)


def _free_position(rng: np.random.Generator, building: Building, room_id: int) -> np.ndarray:
    """A world camera centre in a room, away from walls and furniture."""
    p = building.params
    room = building.rooms[room_id]
    design = building.designs[room.design]
    for _ in range(1000):
        xy = rng.uniform(0.5, room.size[:2] - 0.5)
        inside = (xy > design.boxes_min[:, :2] - 0.4) & (xy < design.boxes_max[:, :2] + 0.4)
        if np.any(np.all(inside, axis=1)):
            continue
        z = rng.uniform(p["camera_height_min"], p["camera_height_max"])
        return (room.world_from_local() @ np.array([xy[0], xy[1], z, 1.0]))[:3]
    raise UserError(f"No free camera position in room {room_id}: too much furniture "
                    "(lower --furniture_per_room or enlarge the rooms).")


def _sample_view(rng: np.random.Generator, building: Building, room_id: int, heading: float,
                 device_K: np.ndarray, w: int, h: int, jitter: float) -> np.ndarray:
    """A valid device-to-world pose in a room looking near `heading`."""
    p = building.params
    for attempt in range(400):
        c = _free_position(rng, building, room_id)
        hd = heading + rng.normal(0, jitter + 0.01 * attempt)
        pitch = np.deg2rad(np.clip(rng.normal(0, p["max_pitch_deg"] / 2), -p["max_pitch_deg"],
                                   p["max_pitch_deg"]))
        roll = np.deg2rad(np.clip(rng.normal(0, p["max_roll_deg"] / 2), -p["max_roll_deg"],
                                  p["max_roll_deg"]))
        T = np.eye(4)
        T[:3, :3] = look_rotation(hd, pitch, roll)
        T[:3, 3] = c
        if _valid_view(building, room_id, T, device_K, w, h):
            return T
    raise UserError(f"Could not place a camera in room {room_id}: enlarge the rooms "
                    "(--room_width, --room_depth) or lower --min_view_distance.")


@dataclass
class _Frame:
    t: float  # seconds since the start of the subsession
    room: int
    pose: np.ndarray  # T_world<-device


def _heading(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 2], T[0, 2]))


def _walk_order(poses: list[np.ndarray]) -> list[np.ndarray]:
    """Greedy nearest-neighbour order (position + heading change) so a walk moves smoothly."""
    if not poses:
        return poses
    c = np.array([T[:3, 3] for T in poses])
    h = np.array([_heading(T) for T in poses])
    order, left = [int(np.argmin(h))], set(range(len(poses))) - {int(np.argmin(h))}
    while left:
        i = order[-1]
        cand = sorted(left)
        cost = (np.linalg.norm(c[cand] - c[i], axis=1)
                + 0.5 * np.abs(np.angle(np.exp(1j * (h[cand] - h[i])))))
        order.append(cand[int(np.argmin(cost))])
        left.remove(order[-1])
    return [poses[i] for i in order]


def _walk(rng: np.random.Generator, building: Building, visits: list[tuple[int, list[np.ndarray]]],
          ) -> tuple[list[_Frame], np.ndarray, np.ndarray]:
    """Frames with times along a walk through rooms, and the path (times, positions) for radios."""
    p = building.params
    zc = 1.4

    def door(room: Room) -> np.ndarray:
        return np.array([room.origin[0] + room.size[0] / 2, -p["corridor_width"] / 2,
                         room.origin[2] + zc])

    def stairs(floor: int) -> np.ndarray:
        return np.array([-1.0, -p["corridor_width"] / 2, floor * p["floor_height"] + zc])
    first = building.rooms[visits[0][0]]
    pos = stairs(first.floor)
    times, path = [0.0, 10.0], [pos, pos]  # the device starts tracking standing still
    t, floor = 10.0, first.floor
    frames = []

    def go(to: np.ndarray, dt: float | None = None):
        nonlocal t, pos
        t += np.linalg.norm(to - pos) / _SPEED + 0.5 if dt is None else dt
        pos = to
        times.append(t)
        path.append(to)

    for room_id, poses in visits:
        room = building.rooms[room_id]
        if room.floor != floor:
            go(stairs(floor))
            go(stairs(room.floor), 8.0 * abs(room.floor - floor))
            floor = room.floor
        go(door(room))
        for k, T in enumerate(poses):
            step = max(rng.uniform(0.6, 1.4) * p["frame_interval_s"],
                       np.linalg.norm(T[:3, 3] - pos) / (1.5 * _SPEED))
            go(T[:3, 3], None if k == 0 else step)
            frames.append(_Frame(t, room_id, T))
        go(door(room))
    go(pos, 3.0)
    return frames, np.array(times), np.array(path)


def _map_visits(rng: np.random.Generator, building: Building, n: int, K, w, h,
                ) -> list[tuple[int, list[np.ndarray]]]:
    """Every room, floor by floor, n views with headings spread around the room."""
    visits = []
    order = list(range(len(building.rooms)))
    if rng.random() < 0.5:
        order = order[::-1]
    for room_id in order:
        start = rng.uniform(0, 2 * np.pi)
        heads = start + 2 * np.pi * np.arange(n) / n
        poses = [_sample_view(rng, building, room_id, hd, K, w, h, 0.15) for hd in heads]
        visits.append((room_id, _walk_order(poses)))
    return visits


def _query_visits(rng: np.random.Generator, building: Building, n_queries: int, n_rooms: int,
                  map_poses: dict[int, np.ndarray], K, w, h) -> list[tuple[int, list[np.ndarray]]]:
    """Views in a random subset of rooms that overlap a map view but differ from all of them."""
    p = building.params
    n_rooms = max(1, min(n_rooms, len(building.rooms), n_queries))
    rooms = sorted(rng.choice(len(building.rooms), n_rooms, replace=False).tolist())
    per_room = np.full(n_rooms, n_queries // n_rooms)
    per_room[: n_queries % n_rooms] += 1
    max_angle = np.deg2rad(p["query_overlap_max_angle_deg"])
    visits = []
    for room_id, n in zip(rooms, per_room):
        mp = map_poses[room_id]
        map_heads = np.arctan2(mp[:, 1, 2], mp[:, 0, 2])
        if not len(mp):
            raise UserError(f"Room {room_id} has no map views to overlap with queries.")
        poses = []
        for _ in range(100 * n):
            if len(poses) == n:
                break
            T = _sample_view(rng, building, room_id, rng.uniform(0, 2 * np.pi), K, w, h, 0.0)
            dh = np.abs(np.angle(np.exp(1j * (map_heads - _heading(T)))))
            dc = np.linalg.norm(mp[:, :3, 3] - T[:3, 3], axis=1)
            near = (dh < max_angle) & (dc < p["query_overlap_max_distance"])
            same = (dh < np.deg2rad(5)) & (dc < 0.3)
            if near.any() and not same.any():
                poses.append(T)
        if len(poses) < n:
            raise UserError(f"Could not place queries overlapping the map in room {room_id}: raise "
                            "--query_overlap_max_angle_deg or --query_overlap_max_distance.")
        visits.append((room_id, _walk_order(poses)))
    return visits


# ----------------------------------------------------------------------------------------------
# Radios


def _walls_between(p: dict, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Approximate number of walls crossed between positions a (T, 1, 3) and b (1, S, 3)."""
    W, R = p["room_width"], p["rooms_per_floor"]
    ia = np.clip(np.floor(a[..., 0] / W), 0, R - 1)
    ib = np.clip(np.floor(b[..., 0] / W), 0, R - 1)
    ra, rb = a[..., 1] > 0, b[..., 1] > 0
    both = ra & rb
    one = ra ^ rb
    rooms_apart = np.abs(ia - ib)
    return np.where(both, rooms_apart, 0.0) + np.where(one, 1.0 + rooms_apart / 2, 0.0)


def _rssi(rng: np.random.Generator, building: Building, pos: np.ndarray,
          idx: np.ndarray | None = None) -> np.ndarray:
    """RSSI (T, S) in dBm of sources `idx` at positions (T, 3); NaN where not detected."""
    p = building.params
    idx = np.arange(len(building.radio_id)) if idx is None else idx
    src = building.radio_pos[idx][None]
    dev = pos[:, None]
    d = np.maximum(np.linalg.norm(dev - src, axis=-1), 0.5)
    floors_dev = np.clip(np.floor((pos[:, 2] + 0.5) / p["floor_height"]), 0, p["floors"] - 1)
    dfloor = np.abs(floors_dev[:, None] - building.radio_floor[idx][None])
    rssi = (building.radio_p0[idx][None] - 10 * p["path_loss_exponent"] * np.log10(d)
            - p["wall_attenuation_db"] * _walls_between(p, dev, src)
            - p["floor_attenuation_db"] * dfloor
            + rng.normal(0, p["shadowing_db"], d.shape))
    rssi = np.round(rssi)
    lost = (rssi < p["detection_floor_dbm"]) | (rng.random(d.shape) < p["miss_probability"])
    return np.where(lost, np.nan, rssi)


def _interp_path(times: np.ndarray, path: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, times, path[:, k]) for k in range(3)], -1)


def _radio_rows(rng: np.random.Generator, building: Building, sub: str, clock0: int,
                times: np.ndarray, path: np.ndarray) -> tuple[list[tuple], list[tuple]]:
    """WiFi scans and BT measurements of a walk, as LaMAR rows on the device clock."""
    p = building.params
    kinds = np.array(building.radio_kind)
    wifi_idx, bt_idx = np.nonzero(kinds == "wifi")[0], np.nonzero(kinds == "bt")[0]
    wifi_rows, bt_rows = [], []
    t_end = times[-1]
    if len(wifi_idx):
        ts = np.arange(rng.uniform(0.5, 2.0), t_end, p["wifi_scan_interval_s"])
        ts = ts + rng.uniform(-0.3, 0.3, len(ts))
        rssi = _rssi(rng, building, _interp_path(times, path, ts), wifi_idx)
        for k, t in enumerate(ts):
            end = clock0 + int(round(t * 1e6))
            start = end - int(rng.integers(200_000, 600_000))
            for j in np.nonzero(~np.isnan(rssi[k]))[0]:
                s = wifi_idx[j]
                wifi_rows.append((end, f"{sub}/wifi_sensor", building.radio_id[s],
                                  int(building.radio_freq_khz[s]), float(rssi[k, j]),
                                  building.radio_name[s], start, end))
    if len(bt_idx):
        ts = np.arange(rng.uniform(0.1, 1.0), t_end, p["bt_interval_s"])
        ts = ts + rng.uniform(-0.1, 0.1, len(ts))
        rssi = _rssi(rng, building, _interp_path(times, path, ts), bt_idx)
        for k, t in enumerate(ts):
            us = clock0 + int(round(t * 1e6))
            for j in np.nonzero(~np.isnan(rssi[k]))[0]:
                bt_rows.append((us, f"{sub}/bt_sensor", building.radio_id[bt_idx[j]],
                                float(rssi[k, j]), building.radio_name[bt_idx[j]]))
    return wifi_rows, bt_rows


# ----------------------------------------------------------------------------------------------
# Sessions


def _fmt(x) -> str:
    """Deterministic number formatting; integer-valued numbers without '.0'."""
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, str):
        return x
    s = format(float(x), ".10g")
    return "0" if s == "-0" else s


def _pose_fields(T: np.ndarray) -> list[str]:
    q, t = pose_to_qvec_tvec(T)
    return [_fmt(v) for v in (*q, *t)]


@dataclass
class _Session:
    """Rows of every file of one LaMAR session, filled while walks are generated."""

    sid: str
    sensors: list[tuple] = field(default_factory=list)
    rigs: list[tuple] = field(default_factory=list)
    trajectories: list[tuple] = field(default_factory=list)  # (ts, id, T)
    alignment: list[tuple] = field(default_factory=list)
    images: list[tuple] = field(default_factory=list)  # (ts, sensor, path)
    queries: list[tuple] = field(default_factory=list)
    wifi: list[tuple] = field(default_factory=list)
    bt: list[tuple] = field(default_factory=list)
    subsessions: list[str] = field(default_factory=list)
    rooms: list[tuple] = field(default_factory=list)  # (image name, floor, room)

    def write(self, root: Path) -> None:
        d = root / "sessions" / self.sid
        (d / "proc").mkdir(parents=True, exist_ok=True)

        def lines(path: Path, header: str | None, rows) -> None:
            body = [", ".join(_fmt(v) for v in r) for r in rows]
            text = ([f"# {header}"] if header else []) + body
            path.write_text("".join(s + "\n" for s in text))

        lines(d / "sensors.txt", "sensor_id, name, sensor_type, [sensor_params]+", self.sensors)
        if self.rigs:
            lines(d / "rigs.txt", "rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz",
                  [(r, s, *_pose_fields(T)) for r, s, T in self.rigs])
        traj_header = "timestamp, device_id, qw, qx, qy, qz, tx, ty, tz"
        lines(d / "trajectories.txt", traj_header,
              [(ts, i, *_pose_fields(T)) for ts, i, T in sorted(self.trajectories, key=_key)])
        lines(d / "images.txt", "timestamp, sensor_id, image_path", sorted(self.images))
        lines(d / "wifi.txt", "timestamp, sensor_id, mac_addr, frequency_khz, rssi_dbm, name, "
              "scan_time_start_us, scan_time_end_us", sorted(self.wifi))
        lines(d / "bt.txt", "timestamp, sensor_id, id, rssi_dbm, name", sorted(self.bt))
        if self.alignment:
            lines(d / "proc" / "alignment_trajectories.txt", traj_header,
                  [(ts, i, *_pose_fields(T)) for ts, i, T in sorted(self.alignment, key=_key)])
        if self.queries:
            lines(d / "queries.txt", None, sorted(self.queries))
        lines(d / "proc" / "subsessions.txt", None, [(s,) for s in self.subsessions])
        lines(d / "proc" / "synthetic_rooms.txt", "image_name, floor, room", sorted(self.rooms))


def _key(row: tuple) -> tuple:
    return row[0], row[1]


def _odometry(rng: np.random.Generator, p: dict, frames: list[_Frame]) -> list[np.ndarray]:
    """Device poses in a drifting local frame: a random gravity-aligned frame plus drift."""
    c0 = frames[0].pose[:3, 3]
    A = np.eye(4)
    A[:3, :3] = _rot_z(rng.uniform(-np.pi, np.pi))
    A[:3, 3] = -A[:3, :3] @ c0 + rng.normal(0, 0.5, 3) * (1, 1, 0.1)
    omega = np.deg2rad(p["drift_deg_per_s"]) * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.5)
    v = rng.normal(0, 1, 3) * (1, 1, 0.2)
    v *= p["drift_m_per_s"] / max(np.linalg.norm(v), 1e-9)
    out = []
    for fr in frames:
        tau = fr.t - frames[0].t
        D = np.eye(4)
        D[:3, :3] = _rot_z(omega * tau)
        D[:3, 3] = c0 - D[:3, :3] @ c0 + v * tau
        out.append(A @ D @ fr.pose)
    return out


@dataclass
class _RenderJob:
    path: Path
    room: int
    K: np.ndarray
    cam_to_world: np.ndarray
    width: int
    height: int
    gray: bool
    look: tuple  # (gain, gamma, cast (3,), noise sigma)
    seed: list


def _subsession_id(kind: str, month: int, day: int, chunk: int) -> str:
    if kind == "phone":
        return f"ios_2023-{month:02d}-{day:02d}_10.00.00_{chunk:03d}"
    return f"hl_2023-{month:02d}-{day:02d}-10-00-00-000.{chunk:03d}"


def _look(rng: np.random.Generator, query: bool) -> tuple:
    """Per-subsession exposure: gain, gamma, colour cast and noise; queries vary more."""
    s = 2.0 if query else 1.0
    gain = float(np.exp(rng.normal(0, 0.12 * s)))
    gamma = float(np.exp(rng.normal(0, 0.1 * s)))
    cast = np.exp(rng.normal(0, 0.04 * s, 3))
    sigma = float(rng.uniform(0.006, 0.015) * s)
    return gain, gamma, cast, sigma


def _add_subsession(sess: _Session, building: Building, seed: int, kind: str, sub: str,
                    visits, with_radio: bool, query: bool, per_frame_sensors: bool,
                    partial_rig: bool, jobs: list[_RenderJob], root: Path,
                    rng: np.random.Generator) -> list[_Frame]:
    """Add one device walk to a session: sensors, poses, images, radios, queries."""
    p = building.params
    frames, times, path = _walk(rng, building, visits)
    clock0 = int(rng.integers(10**11, 9 * 10**11)) if kind == "phone" else int(
        rng.integers(10**7, 9 * 10**8))
    look = _look(rng, query)
    sess.subsessions.append(sub)
    odo = _odometry(rng, p, frames) if query else [f.pose for f in frames]
    K0, w, h = _intrinsics(p, kind)
    rig_T = _rig_from_cameras(p)
    if kind == "rig":
        for cam in _RIG_CAMERAS:
            sess.sensors.append((f"{sub}/{cam}", cam, "camera", "PINHOLE", w, h,
                                 K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]))
            sess.rigs.append((f"{sub}/hetrig", f"{sub}/{cam}", rig_T[cam]))
    elif not per_frame_sensors:
        sess.sensors.append((f"{sub}/cam_phone", "phone", "camera", "PINHOLE", w, h,
                             K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]))
    if with_radio:
        sess.sensors.append((f"{sub}/wifi_sensor", "wifi", "wifi"))
        sess.sensors.append((f"{sub}/bt_sensor", "bt", "bluetooth"))
        wifi, bt = _radio_rows(rng, building, sub, clock0, times, path)
        sess.wifi += wifi
        sess.bt += bt
    for k, (fr, T_odo) in enumerate(zip(frames, odo)):
        ts = clock0 + int(round(fr.t * 1e6))
        room = building.rooms[fr.room]
        if kind == "phone":
            K = K0.copy()
            cam = f"{sub}/cam_phone"
            if per_frame_sensors:
                cam = f"{sub}/cam_phone_{ts}"
                K[0, 0] = K[1, 1] = round(K0[0, 0] * rng.uniform(0.98, 1.02), 3)
                K[:2, 2] += np.round(rng.uniform(-2, 2, 2), 3)
                sess.sensors.append((cam, "phone", "camera", "PINHOLE", w, h,
                                     K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
            cams = [(cam, f"{sub}/images/{ts}.jpg", K, np.eye(4))]
            device = cam
        else:
            device = f"{sub}/hetrig"
            names = _RIG_CAMERAS[:1] if partial_rig and k == 1 else _RIG_CAMERAS
            cams = [(f"{sub}/{c}", f"{sub}/images/{c}/{ts}.jpg", K0, rig_T[c]) for c in names]
        sess.trajectories.append((ts, device, T_odo))
        if query:
            sess.alignment.append((ts, device, fr.pose))
            sess.queries.append((ts, device))
        for cam, rel, K, T_dev_cam in cams:
            sess.images.append((ts, cam, rel))
            sess.rooms.append((f"{sess.sid}/raw_data/{rel}", room.floor, room.index))
            jobs.append(_RenderJob(root / "sessions" / sess.sid / "raw_data" / rel, fr.room, K,
                                   fr.pose @ T_dev_cam, w, h, kind == "rig", look,
                                   [seed, 9, len(jobs)]))
    return frames


def _finish_image(rgb: np.ndarray, job: _RenderJob) -> np.ndarray:
    """Apply exposure, colour cast, sensor noise and quantisation; BGR or gray uint8."""
    gain, gamma, cast, sigma = job.look
    rng = np.random.default_rng(job.seed)
    img = np.clip(rgb * gain * cast[None, None].astype(np.float32), 0, 1) ** gamma
    if job.gray:
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = img + np.float32(sigma) * rng.standard_normal(img.shape, dtype=np.float32)
    img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return img if job.gray else img[..., ::-1]


def _render_job(building: Building, job: _RenderJob) -> None:
    rgb, _ = render(building, job.room, job.K, job.cam_to_world, job.width, job.height)
    job.path.parent.mkdir(parents=True, exist_ok=True)
    ok = cv2.imwrite(str(job.path), _finish_image(rgb, job),
                     [cv2.IMWRITE_JPEG_QUALITY, building.params["jpeg_quality"]])
    if not ok:
        raise OSError(f"Could not write image {job.path}.")


def _scene_description(building: Building, preset: str, seed: int) -> dict:
    return {
        "preset": preset,
        "seed": seed,
        "params": building.params,
        "rooms": [dict(floor=r.floor, room=r.index, design=r.design, origin=r.origin.tolist(),
                       size=r.size.tolist(), turns=r.turns) for r in building.rooms],
        "radios": [dict(id=i, kind=k, floor=int(f), position=pos.tolist(), frequency_khz=int(fq))
                   for i, k, f, pos, fq in zip(building.radio_id, building.radio_kind,
                                               building.radio_floor, building.radio_pos,
                                               building.radio_freq_khz)],
    }


def _write_scene(root: Path, building: Building, preset: str, seed: int, num_workers: int) -> int:
    """Write all sessions and render their images; returns the number of images."""
    p = building.params
    jobs: list[_RenderJob] = []
    Kp, wp, hp = _intrinsics(p, "phone")
    Kr, wr, hr = _intrinsics(p, "rig")
    day = 0

    # map: every subsession walks through every room
    sess = _Session("map")
    map_poses: dict[int, list[np.ndarray]] = {i: [] for i in range(len(building.rooms))}
    specs = [("phone", k) for k in range(p["map_phone_subsessions"])] + [
        ("rig", k) for k in range(p["map_hololens_subsessions"])]
    for kind, k in specs:
        day += 1
        rng = np.random.default_rng([seed, 4, day])
        K, w, h, n = (Kp, wp, hp, p["map_phone_frames_per_room"]) if kind == "phone" else (
            Kr, wr, hr, p["map_rig_frames_per_room"])
        visits = _map_visits(rng, building, n, K, w, h)
        frames = _add_subsession(sess, building, seed, kind, _subsession_id(kind, 1, day, 0),
                                 visits, True, False, kind == "phone" and k % 2 == 1, False,
                                 jobs, root, rng)
        for fr in frames:
            map_poses[fr.room].append(fr.pose)
    sessions = [sess]
    map_arr = {r: np.array(v) for r, v in map_poses.items()}

    for sid, kind, n_subs, n_q, (K, w, h) in (
        ("query_val_phone", "phone", p["query_phone_subsessions"], p["phone_queries"],
         (Kp, wp, hp)),
        ("query_val_hololens", "rig", p["query_hololens_subsessions"], p["hololens_queries"],
         (Kr, wr, hr)),
    ):
        sess = _Session(sid)
        counts = np.full(max(n_subs, 0), n_q // max(n_subs, 1))
        counts[: n_q % max(n_subs, 1)] += 1
        for k, n in enumerate(counts):
            if n == 0:
                continue
            day += 1
            rng = np.random.default_rng([seed, 5, day])
            visits = _query_visits(rng, building, int(n), p["query_rooms_per_subsession"],
                                   map_arr, K, w, h)
            with_radio = k < n_subs - p["radioless_query_subsessions"]
            _add_subsession(sess, building, seed, kind, _subsession_id(kind, 2, day, k % 3),
                            visits, with_radio, True, kind == "phone" and k % 2 == 0,
                            kind == "rig" and k == 0, jobs, root, rng)
        sessions.append(sess)

    for s in sessions:
        s.write(root)
    (root / SCENE_FILE).write_text(
        json.dumps(_scene_description(building, preset, seed), indent=1, sort_keys=True) + "\n")
    workers = max(1, min(num_workers, len(jobs)))
    if workers == 1:
        for job in tqdm(jobs, desc="render", disable=len(jobs) < 100):
            _render_job(building, job)
    else:
        global _POOL_BUILDING
        _POOL_BUILDING = building  # inherited by the forked workers
        pool = multiprocessing.get_context("fork").Pool(workers)
        try:
            for _ in tqdm(pool.imap_unordered(_render_in_worker, jobs, chunksize=4),
                          total=len(jobs), desc="render", disable=len(jobs) < 100):
                pass
            pool.close()  # let the workers exit: terminating them makes pycolmap's
            pool.join()  # signal handler print a stack trace
        finally:
            pool.terminate()  # only has workers left to stop after an error
            _POOL_BUILDING = None
    return len(jobs)


_POOL_BUILDING: Building | None = None


def _render_in_worker(job: _RenderJob) -> None:
    _render_job(_POOL_BUILDING, job)


def is_scene(root: Path) -> bool:
    """Whether `root` holds a scene of this generator and nothing else (sessions/ and
    synthetic_scene.json), so that `overwrite` may delete it."""
    root = Path(root)
    return ({p.name for p in root.iterdir()} == {"sessions", SCENE_FILE}
            and (root / "sessions").is_dir() and (root / SCENE_FILE).is_file())


def generate(root: Path, preset: str = "default", seed: int = 0, overwrite: bool = False,
             num_workers: int | None = None, **overrides) -> Path:
    """Generate a synthetic LaMAR scene under `root` (which will hold `sessions/`).

    `overrides` replace preset parameters (see PRESETS); every parameter is checked before
    anything is built. The scene is written to a temporary folder and renamed onto `root` only
    when complete; images are rendered by `num_workers` processes (default: up to 2); the bytes
    do not depend on it. `overwrite` replaces an existing scene of this generator, and refuses
    any other non-empty folder.
    """
    root = Path(root)
    positive("--seed", seed, zero=True)
    positive("--num_workers", num_workers)
    if num_workers is None:
        num_workers = min(2, os.cpu_count() or 1)
    params = resolve_params(preset, **overrides)
    output_dir("--output", root)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(errno.EEXIST, "exists and is not empty; pass --overwrite to "
                                  "replace the synthetic scene there", str(root))
        if not is_scene(root):
            raise UserError(f"--overwrite: {root} is not a synthetic scene (it holds more than "
                            f"sessions/ and {SCENE_FILE}): refusing to delete it; pass another "
                            "--output.")
    building = build(params, seed)
    with atomic_path(root) as tmp:
        try:
            tmp.mkdir()
            n = _write_scene(tmp, building, preset, seed, num_workers)
            if root.exists():
                shutil.rmtree(root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    logger.info("Synthetic scene (%s, seed %d): %d images in %s.", preset, seed, n, root)
    return root


def load_image_rooms(root: Path) -> dict[str, tuple[int, int]]:
    """{image name: (floor, room index on the floor)} from every session's synthetic_rooms.txt;
    a malformed line is a FormatError naming file:line."""
    out = {}
    for f in sorted((Path(root) / "sessions").glob("*/proc/synthetic_rooms.txt")):
        for lineno, line in text_lines(f):
            if not line.strip() or line.startswith("#"):
                continue
            parts = [s.strip() for s in line.split(",")]
            if len(parts) != 3 or not all(x.lstrip("-").isdigit() for x in parts[1:]):
                raise FormatError(f"{f}:{lineno}: expected 'image_name, floor, room', got "
                                  f"{line.rstrip()!r}")
            out[parts[0]] = (int(parts[1]), int(parts[2]))
    return out


def load_scene_description(root: Path) -> dict:
    """The generator's parameters, room boxes and radio sources (synthetic_scene.json)."""
    path = Path(root) / SCENE_FILE
    text = "".join(line for _, line in text_lines(path))
    try:
        scene = json.loads(text)
    except ValueError as err:
        raise FormatError(f"{path} is not valid JSON (emptied or truncated?): {err}") from None
    if not isinstance(scene, dict) or not {"params", "rooms"} <= set(scene):
        raise FormatError(f"{path} is not the description of a synthetic scene (no 'params' "
                          "and 'rooms').")
    return scene


@command
def cli(argv: list[str] | None = None) -> Path:
    """CLI: `python -m gcsa_hloc.synthetic --output DIR --preset P --seed N [--<param> V ...]`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, required=True, help="scene root to create")
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing synthetic scene (never another folder)")
    parser.add_argument("--num_workers", type=int, default=None, help="render processes")
    for k, v in _DEFAULT.items():
        parser.add_argument(f"--{k}", type=type(v), default=None, help=f"(default preset: {v})")
    args = parser.parse_args(argv)
    overrides = {k: getattr(args, k) for k in _DEFAULT if getattr(args, k) is not None}
    return generate(args.output, args.preset, args.seed, overwrite=args.overwrite,
                    num_workers=args.num_workers, **overrides)


if __name__ == "__main__":
    cli()
