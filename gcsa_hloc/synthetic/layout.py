"""The synthetic building: textures, interior designs, rooms and radio sources.

Rooms on different floors reuse the same designs (textures, furniture), turned by a different
multiple of 90 degrees per floor, with only a few distinctive posters per room.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_UV_AXES = np.array([[1, 2], [0, 2], [0, 1]])  # texture (u, v) axes of a face by normal axis
_LIGHT = np.array([0.35, 0.2, 0.9]) / np.linalg.norm([0.35, 0.2, 0.9])
_WIFI_CHANNELS_KHZ = (2412000, 2437000, 2462000)
_WIFI5_CHANNELS_KHZ = (5180000, 5200000, 5220000, 5240000, 5745000, 5785000)
_SSIDS = ("synth-office", "synth-guest", "synth-lab", "eduroam")


def design_turns(params: dict, floor: int) -> int:
    """Quarter turns of the designs on `floor`: a different one per floor (up to 4 floors in
    square rooms, 2 otherwise, where only half turns keep the room's footprint)."""
    square = params["room_width"] == params["room_depth"]
    return floor % 4 if square else 2 * (floor % 2)


def rot_z(a: float) -> np.ndarray:
    """R (3, 3) turning by `a` radians counter-clockwise about the vertical (z) axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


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
            # all four bytes cast, then RGB kept: a contiguous cast, 3x faster than the strided one
            return self.pool[i].view(np.uint8).reshape(-1, 4).astype(np.float32)[:, :3]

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
        T[:3, :3] = rot_z(a)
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


