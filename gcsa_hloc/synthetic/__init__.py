"""Synthetic LaMAR-format scene: a multi-floor office building where side information matters.

Rooms on different floors reuse the same interior designs (textures, furniture), with only a few
distinctive posters per room, so visual retrieval confuses floors, while WiFi/BT radios (strong
floor attenuation) and poses separate them. Each copy of a design is turned by a different
multiple of 90 degrees about its room's vertical axis: identical views of two copies then differ
by a rotation, so their matches fail the true epipolar geometry (a pure translation would satisfy
it for x' = x, and ground-truth labels and localization would accept the wrong room). Images are
rendered by a vectorised numpy ray caster of textured axis-aligned boxes; everything is written
in LaMAR's Capture layout (as scantools reads it): `map`, `query_val_phone`,
`query_val_hololens`.

Modules: params (defaults, presets, checks), layout (textures, designs, rooms, radio sources),
render (ray caster, image rendering), walks (cameras, views, walks, odometry), radio (RSSI
model), scene (sessions, writing, generate, CLI: `python -m gcsa_hloc.synthetic`).
"""
from .layout import Building, Design, Room, build, design_turns
from .params import PRESETS, check_params, resolve_params
from .render import render
from .scene import (SCENE_FILE, cli, generate, is_scene, load_image_rooms,
                    load_scene_description)
from .walks import look_rotation

__all__ = [
    "Building", "Design", "Room", "build", "design_turns", "PRESETS", "check_params",
    "resolve_params", "render", "SCENE_FILE", "cli", "generate", "is_scene", "load_image_rooms",
    "load_scene_description", "look_rotation",
]
