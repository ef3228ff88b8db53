"""Parameters of the synthetic scene: defaults, presets and their checks (named by CLI flag)."""
from __future__ import annotations

from gcsa_hloc.errors import UnknownNameError, UserError, positive

DEFAULT_PARAMS = dict(  # the default preset; one CLI flag each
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
        DEFAULT_PARAMS,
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
    "default": dict(DEFAULT_PARAMS),
    "large": dict(
        DEFAULT_PARAMS,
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

