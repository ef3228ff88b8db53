"""The synthetic scene on disk: its sessions assembled from walks, written in LaMAR's Capture
layout (as scantools reads it) with the generator's own files beside them, and the CLI.

Sessions: `map` (every subsession walks through every room), `query_val_phone` and
`query_val_hololens` (walks through a few rooms, odometry in a drifting local frame, the true
poses in proc/alignment_trajectories.txt). Beside them: proc/synthetic_rooms.txt (the room of
every image) per session and synthetic_scene.json (parameters, rooms, radio sources).
"""
from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gcsa_hloc import logger
from gcsa_hloc.capture import (RadioMeasurements, Rigs, Sensor, Trajectories, write_bt,
                               write_images, write_queries, write_rigs, write_rows,
                               write_sensors, write_subsessions, write_trajectories, write_wifi)
from gcsa_hloc.errors import (FormatError, UserError, command, finite_float, output_dir,
                              positive)
from gcsa_hloc.io import atomic_path, text_lines

from .layout import Building, build
from .params import DEFAULT_PARAMS, PRESETS, resolve_params
from .radio import radio_rows
from .render import RenderJob, look, render_images
from .walks import (RIG_CAMERAS, Frame, intrinsics, map_visits, odometry, query_visits,
                    rig_from_cameras, walk)

SCENE_FILE = "synthetic_scene.json"  # the generator's description beside sessions/


@dataclass
class _Session:
    """What one LaMAR session records, filled while walks are generated, then written."""

    sid: str
    sensors: dict[str, Sensor] = field(default_factory=dict)
    rigs: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # {rig: {cam: T}}
    trajectories: list[tuple] = field(default_factory=list)  # (ts, id, T)
    alignment: list[tuple] = field(default_factory=list)
    images: list[tuple] = field(default_factory=list)  # (ts, sensor, path)
    queries: list[tuple] = field(default_factory=list)
    wifi: list[tuple] = field(default_factory=list)
    bt: list[tuple] = field(default_factory=list)
    subsessions: list[str] = field(default_factory=list)
    rooms: list[tuple] = field(default_factory=list)  # (image name, floor, room)

    def add_sensor(self, sensor_id: str, name: str, sensor_type: str, *params) -> None:
        """A line of sensors.txt; `params` typed (formatted as the Capture writer does)."""
        self.sensors[sensor_id] = Sensor.from_values(sensor_id, name, sensor_type, params)

    def write(self, root: Path) -> None:
        """The session's Capture files, rows sorted by key, and proc/synthetic_rooms.txt."""
        d = root / "sessions" / self.sid
        write_sensors(d / "sensors.txt", self.sensors)
        if self.rigs:
            write_rigs(d / "rigs.txt", Rigs.from_poses(self.rigs))
        write_trajectories(d / "trajectories.txt",
                           Trajectories.from_rows(sorted(self.trajectories, key=_key)))
        write_images(d / "images.txt", {(ts, s): p for ts, s, p in sorted(self.images)})
        write_wifi(d / "wifi.txt", RadioMeasurements.from_wifi_rows(sorted(self.wifi)))
        write_bt(d / "bt.txt", RadioMeasurements.from_bt_rows(sorted(self.bt)))
        if self.alignment:
            write_trajectories(d / "proc" / "alignment_trajectories.txt",
                               Trajectories.from_rows(sorted(self.alignment, key=_key)))
        if self.queries:
            write_queries(d / "queries.txt", sorted(self.queries))
        write_subsessions(d / "proc" / "subsessions.txt", self.subsessions)
        write_rows(d / "proc" / "synthetic_rooms.txt", "image_name, floor, room",
                   sorted(self.rooms))


def _key(row: tuple) -> tuple:
    """(timestamp, device id) of a pose row: its sort key (the poses do not compare)."""
    return row[0], row[1]


@dataclass(frozen=True)
class SubsessionSpec:
    """One device walk of a session: its device, id, random stream and what it records."""

    kind: str  # "phone" | "rig" (HoloLens)
    subsession_id: str
    day: int  # the walk's random stream (and the day in its id)
    views: int  # map: views per room; query: query images of the walk
    query: bool = False  # odometry in a drifting frame, true poses as alignment, queries.txt
    with_radio: bool = True  # WiFi and Bluetooth sensors and measurements
    per_frame_sensors: bool = False  # phone: one camera (own intrinsics) per image
    partial_rig: bool = False  # rig: the second frame has one camera image only


def _subsession_id(kind: str, month: int, day: int, chunk: int) -> str:
    if kind == "phone":
        return f"ios_2023-{month:02d}-{day:02d}_10.00.00_{chunk:03d}"
    return f"hl_2023-{month:02d}-{day:02d}-10-00-00-000.{chunk:03d}"


def _subsession_specs(p: dict) -> dict[str, list[SubsessionSpec]]:
    """{session id: its subsessions}, one day (random stream) each, in the order of the days."""
    day = 0
    specs: dict[str, list[SubsessionSpec]] = {"map": []}
    for kind, n_subs, views in (
            ("phone", p["map_phone_subsessions"], p["map_phone_frames_per_room"]),
            ("rig", p["map_hololens_subsessions"], p["map_rig_frames_per_room"])):
        for k in range(n_subs):
            day += 1
            specs["map"].append(SubsessionSpec(
                kind=kind, subsession_id=_subsession_id(kind, 1, day, 0), day=day, views=views,
                per_frame_sensors=kind == "phone" and k % 2 == 1))
    for sid, kind, n_subs, n_q in (
            ("query_val_phone", "phone", p["query_phone_subsessions"], p["phone_queries"]),
            ("query_val_hololens", "rig", p["query_hololens_subsessions"], p["hololens_queries"])):
        specs[sid] = []
        counts = np.full(max(n_subs, 0), n_q // max(n_subs, 1))
        counts[: n_q % max(n_subs, 1)] += 1
        for k, n in enumerate(counts):
            if n == 0:
                continue
            day += 1
            specs[sid].append(SubsessionSpec(
                kind=kind, subsession_id=_subsession_id(kind, 2, day, k % 3), day=day,
                views=int(n), query=True,
                with_radio=k < n_subs - p["radioless_query_subsessions"],
                per_frame_sensors=kind == "phone" and k % 2 == 0,
                partial_rig=kind == "rig" and k == 0))
    return specs


def _add_subsession(sess: _Session, spec: SubsessionSpec, *, building: Building,
                    visits: list[tuple[int, list[np.ndarray]]], rng: np.random.Generator,
                    seed: int, jobs: list[RenderJob], root: Path) -> list[Frame]:
    """Add one device walk to a session: sensors, poses, images, radios, queries; its images
    are appended to `jobs` (to be rendered under `root`)."""
    p = building.params
    kind, sub = spec.kind, spec.subsession_id
    frames, times, path = walk(rng, building, visits)
    clock0 = int(rng.integers(10**11, 9 * 10**11)) if kind == "phone" else int(
        rng.integers(10**7, 9 * 10**8))
    exposure = look(rng, spec.query)
    sess.subsessions.append(sub)
    odo = odometry(rng, p, frames) if spec.query else [f.pose for f in frames]
    K0, w, h = intrinsics(p, kind)
    rig_T = rig_from_cameras(p)
    if kind == "rig":
        for cam in RIG_CAMERAS:
            sess.add_sensor(f"{sub}/{cam}", cam, "camera", "PINHOLE", w, h,
                            K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
            sess.rigs.setdefault(f"{sub}/hetrig", {})[f"{sub}/{cam}"] = rig_T[cam]
    elif not spec.per_frame_sensors:
        sess.add_sensor(f"{sub}/cam_phone", "phone", "camera", "PINHOLE", w, h,
                        K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    if spec.with_radio:
        sess.add_sensor(f"{sub}/wifi_sensor", "wifi", "wifi")
        sess.add_sensor(f"{sub}/bt_sensor", "bt", "bluetooth")
        wifi, bt = radio_rows(rng, building, sub, clock0, times, path)
        sess.wifi += wifi
        sess.bt += bt
    for k, (fr, T_odo) in enumerate(zip(frames, odo)):
        ts = clock0 + int(round(fr.t * 1e6))
        room = building.rooms[fr.room]
        if kind == "phone":
            K = K0.copy()
            cam = f"{sub}/cam_phone"
            if spec.per_frame_sensors:
                cam = f"{sub}/cam_phone_{ts}"
                K[0, 0] = K[1, 1] = round(K0[0, 0] * rng.uniform(0.98, 1.02), 3)
                K[:2, 2] += np.round(rng.uniform(-2, 2, 2), 3)
                sess.add_sensor(cam, "phone", "camera", "PINHOLE", w, h,
                                K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            cams = [(cam, f"{sub}/images/{ts}.jpg", K, np.eye(4))]
            device = cam
        else:
            device = f"{sub}/hetrig"
            names = RIG_CAMERAS[:1] if spec.partial_rig and k == 1 else RIG_CAMERAS
            cams = [(f"{sub}/{c}", f"{sub}/images/{c}/{ts}.jpg", K0, rig_T[c]) for c in names]
        sess.trajectories.append((ts, device, T_odo))
        if spec.query:
            sess.alignment.append((ts, device, fr.pose))
            sess.queries.append((ts, device))
        for cam, rel, K, T_dev_cam in cams:
            sess.images.append((ts, cam, rel))
            sess.rooms.append((f"{sess.sid}/raw_data/{rel}", room.floor, room.index))
            jobs.append(RenderJob(root / "sessions" / sess.sid / "raw_data" / rel, fr.room, K,
                                  fr.pose @ T_dev_cam, w, h, kind == "rig", exposure,
                                  [seed, 9, len(jobs)]))
    return frames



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
    jobs: list[RenderJob] = []
    map_poses: dict[int, list[np.ndarray]] = {i: [] for i in range(len(building.rooms))}
    for sid, specs in _subsession_specs(p).items():
        sess = _Session(sid)
        for spec in specs:
            rng = np.random.default_rng([seed, 5 if spec.query else 4, spec.day])
            K, w, h = intrinsics(p, spec.kind)
            if spec.query:  # near the map's views (the map's subsessions come first)
                map_arr = {r: np.array(v) for r, v in map_poses.items()}
                visits = query_visits(rng, building, spec.views, p["query_rooms_per_subsession"],
                                      map_arr, K, w, h)
            else:
                visits = map_visits(rng, building, spec.views, K, w, h)
            frames = _add_subsession(sess, spec, building=building, visits=visits, rng=rng,
                                     seed=seed, jobs=jobs, root=root)
            if not spec.query:
                for fr in frames:
                    map_poses[fr.room].append(fr.pose)
        sess.write(root)
    (root / SCENE_FILE).write_text(
        json.dumps(_scene_description(building, preset, seed), indent=1, sort_keys=True) + "\n")
    render_images(building, jobs, num_workers)
    return len(jobs)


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
    parser = argparse.ArgumentParser(prog="python -m gcsa_hloc.synthetic", description="Synthetic LaMAR-format scene: a multi-floor "
                                     "office building where side information matters.")
    parser.add_argument("--output", type=Path, required=True, help="scene root to create")
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing synthetic scene (never another folder)")
    parser.add_argument("--num_workers", type=int, default=None, help="render processes")
    for k, v in DEFAULT_PARAMS.items():
        parser.add_argument(f"--{k}", type=finite_float if isinstance(v, float) else type(v),
                            default=None, help=f"(default preset: {v})")
    args = parser.parse_args(argv)
    overrides = {k: getattr(args, k) for k in DEFAULT_PARAMS if getattr(args, k) is not None}
    return generate(args.output, args.preset, args.seed, overwrite=args.overwrite,
                    num_workers=args.num_workers, **overrides)
