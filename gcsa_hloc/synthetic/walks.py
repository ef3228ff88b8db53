"""Cameras and walks of the synthetic scene: valid views in a room, map and query visits, walks
through the building with their times, and the drifting odometry of query sessions."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcsa_hloc.errors import UserError

from .layout import Building, Room, rot_z
from .render import cast_rays, pixel_rays

RIG_CAMERAS = ("hetlf", "hetrf")
_SPEED = 1.0  # walking speed, m/s


def look_rotation(heading: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """R_world<-cam (x right, y down, z forward) for a heading (CCW from +x), pitch up, roll."""
    f = np.array([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), np.sin(pitch)])
    r = np.array([np.sin(heading), -np.cos(heading), 0.0])
    d = np.cross(f, r)
    r, d = np.cos(roll) * r + np.sin(roll) * d, -np.sin(roll) * r + np.cos(roll) * d
    return np.stack([r, d, f], 1)


def rig_from_cameras(p: dict) -> dict[str, np.ndarray]:
    """T_rig<-cam of the two rig cameras: a small baseline, yawed outwards."""
    out = {}
    for name, sign in zip(RIG_CAMERAS, (-1.0, 1.0)):
        a = np.deg2rad(p["rig_yaw_deg"]) * sign
        T = np.eye(4)
        T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        T[:3, 3] = (sign * p["rig_baseline"] / 2, 0.0, 0.0)
        out[name] = T
    return out


def intrinsics(p: dict, kind: str) -> tuple[np.ndarray, int, int]:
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
    rays = pixel_rays(K, w, h, step=max(1, min(w, h) // 6)) @ local[:3, :3].T
    o = np.broadcast_to(local[:3, 3], rays.shape)
    t, _, _ = cast_rays(o, rays, room, building.designs[room.design])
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
class Frame:
    """One image time of a walk: when, in which room, the device pose."""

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


def walk(rng: np.random.Generator, building: Building, visits: list[tuple[int, list[np.ndarray]]],
         ) -> tuple[list[Frame], np.ndarray, np.ndarray]:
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
            frames.append(Frame(t, room_id, T))
        go(door(room))
    go(pos, 3.0)
    return frames, np.array(times), np.array(path)


def map_visits(rng: np.random.Generator, building: Building, n: int, K, w, h,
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


def query_visits(rng: np.random.Generator, building: Building, n_queries: int, n_rooms: int,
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


def odometry(rng: np.random.Generator, p: dict, frames: list[Frame]) -> list[np.ndarray]:
    """Device poses in a drifting local frame: a random gravity-aligned frame plus drift."""
    c0 = frames[0].pose[:3, 3]
    A = np.eye(4)
    A[:3, :3] = rot_z(rng.uniform(-np.pi, np.pi))
    A[:3, 3] = -A[:3, :3] @ c0 + rng.normal(0, 0.5, 3) * (1, 1, 0.1)
    omega = np.deg2rad(p["drift_deg_per_s"]) * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.5)
    v = rng.normal(0, 1, 3) * (1, 1, 0.2)
    v *= p["drift_m_per_s"] / max(np.linalg.norm(v), 1e-9)
    out = []
    for fr in frames:
        tau = fr.t - frames[0].t
        D = np.eye(4)
        D[:3, :3] = rot_z(omega * tau)
        D[:3, 3] = c0 - D[:3, :3] @ c0 + v * tau
        out.append(A @ D @ fr.pose)
    return out
