"""Non-visual affinity matrices of re-ranking batches (batched torch, on the side info's device).

Names as in the GCSA checkpoints: "positional-db" (FoV sector overlap of database poses,
(B, N, N)), "radio" (with the query, (B, 1+N, 1+N)), "radio-db" ((B, N, N)), "heading" (with the
query). The visual affinity is computed inside the model. An image lacking the information
(no pose, no radio measurement, no heading) gets an all-zero row and column: a constant that
cannot help, and no crash. A scene without any radio (an empty radio vocabulary) thus gets
all-zero radio affinities. Each affinity is many small element-wise ops, run on the calling
thread (`gcsa_hloc.threads`).

The reference implementation differs in three ways (spec: gcsa-method.md), kept as switches for
its checkpoints (`official_conf`): the positional early-out at r and mirrored headings, and an
image without radio measurement keeps its all-unseen descriptor (every entry DELTA_MAX) in the
radio formula, which gives it 1 - beta * ||DELTA_MAX - delta_j|| (about 0.33..1) against the
others instead of a zero row.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from .errors import UnknownNameError, UserError, is_number
from .geometry import camera_heading, fov_may_overlap, fov_overlap_views
from .side_info import DELTA_MAX
from .threads import single_threaded, spread_batch

AFFINITIES = ("positional-db", "radio", "radio-db", "heading")
WITH_QUERY = ("radio", "heading")
# What each affinity reads from the side information, and for which images.
NEEDS = {"positional-db": ("pose", "db"), "radio": ("radio", "all"),
         "radio-db": ("radio", "db"), "heading": ("heading", "all")}
DEFAULT_CONF = dict(
    radius=10.0,  # FoV sector radius, metres (LaMAR; MSLS uses 50)
    angle_deg=90.0,  # FoV opening angle
    max_dz=3.0,  # positional affinity 0 beyond this height difference (None: no cut)
    radio_beta=2.5e-4,  # s_rad = 1 - beta * ||delta_i - delta_j||
    early_out_defect=False,  # reproduce the reference: 0 beyond `radius` (not 2 * radius)
    mirror_defect=False,  # reproduce the reference's heading mix-up (mirrors about y = x)
    empty_radio_defect=False,  # reproduce the reference: no radio = all-unseen, not a zero row
)
SWITCHES = ("early_out_defect", "mirror_defect", "empty_radio_defect")
# The conventions the reference implementation trained its checkpoints with: LaMAR's defects;
# MSLS (the heading affinity) has its own FoV radius, no height cut, and a correct heading.
OFFICIAL_CONVENTIONS = dict.fromkeys(SWITCHES, True)
OFFICIAL_MSLS = dict(radius=50.0, max_dz=None, early_out_defect=True)


def official_conf(names: Sequence[str]) -> dict:
    """The affinity options of the reference implementation for a checkpoint of these affinities
    (MSLS if it uses "heading", else LaMAR): what its official checkpoints were trained with."""
    return dict(OFFICIAL_MSLS if "heading" in names else OFFICIAL_CONVENTIONS)


def check_names(names: Sequence[str]) -> None:
    """UnknownNameError (a KeyError) for affinity names this package cannot compute."""
    unknown = [n for n in names if n not in AFFINITIES]
    if unknown:
        raise UnknownNameError(f"Unknown affinities {unknown}; known: {list(AFFINITIES)}.")


def check_conf(conf: dict) -> None:
    """UnknownNameError for an option not in DEFAULT_CONF, UserError for a value out of range;
    both name the option."""
    unknown = sorted(set(conf) - set(DEFAULT_CONF))
    if unknown:
        raise UnknownNameError(
            f"Unknown affinity option(s) {unknown}; options: {sorted(DEFAULT_CONF)}.")
    checks = {
        "radius": (lambda v: v > 0, "a number > 0"),
        "angle_deg": (lambda v: 0 < v < 180, "a number in (0, 180)"),
        "max_dz": (lambda v: v >= 0, "null or a number >= 0"),
        "radio_beta": (lambda v: v > 0, "a number > 0"),
    }
    for key, (valid, what) in checks.items():
        value = conf.get(key, DEFAULT_CONF[key])
        if value is None and key == "max_dz":
            continue
        if not (is_number(value) and valid(value)):
            raise UserError(f"Affinity option {key!r} must be {what}, not {value!r}.")
    for key in SWITCHES:
        if not isinstance(conf.get(key, False), bool):
            raise UserError(f"Affinity option {key!r} must be true or false, not {conf[key]!r}.")


# Most candidate pairs (blocks x N x N) per chunk of `positional_db`: bounded temporaries.
_BLOCK_PAIRS = 1 << 20


@single_threaded()
def positional_db(cam_to_world: Tensor, has_pose: Tensor, conf: dict | None = None) -> Tensor:
    """FoV overlap (B, N, N) of cameras (B, N, 4, 4); exact, symmetric, 1 on the diagonal.

    Only pairs i < j that are both posed and that `fov_may_overlap` keeps (apexes within 2 r,
    enclosing circles meeting, within max_dz in height; a float32 filter with margins) are
    evaluated (in float64, relative to each block's centre: ~1e-7 from exact), then mirrored:
    the rest are 0 anyway. Chunks of blocks run on the torch threads, each op serially.
    """
    conf = {**DEFAULT_CONF, **(conf or {})}
    return spread_batch(lambda part: _positional_blocks(cam_to_world[part], has_pose[part], conf),
                        len(has_pose), has_pose.device, _BLOCK_PAIRS // has_pose.shape[1] ** 2)


def _positional_blocks(cam_to_world: Tensor, has_pose: Tensor, conf: dict) -> Tensor:
    """`positional_db` of a chunk of blocks."""
    B, N = has_pose.shape
    T = cam_to_world.to(torch.float64)
    pos = torch.nan_to_num(T[..., :3, 3])
    pos = pos - pos.mean(1, keepdim=True)
    heading = torch.nan_to_num(camera_heading(T))
    geometry = (math.radians(conf["angle_deg"]), conf["max_dz"], conf["early_out_defect"],
                conf["mirror_defect"])
    p32, h32 = pos.to(torch.float32), heading.to(torch.float32)  # a filter: float32 is enough
    keep = fov_may_overlap(p32[:, :, None], h32[:, :, None], p32[:, None], h32[:, None],
                           conf["radius"], *geometry)  # per-camera trig, broadcast
    keep &= torch.ones(N, N, dtype=torch.bool, device=T.device).triu(1)
    keep &= has_pose[:, :, None] & has_pose[:, None]
    flat = torch.nonzero(keep.flatten()).flatten()  # b * N * N + i * N + j
    i, j = flat // N, flat // (N * N) * N + flat % N  # rows of the flattened (B * N) cameras
    out = torch.zeros(B, N, N, dtype=torch.float32, device=T.device)
    if len(flat):
        pos, heading = pos.reshape(B * N, 3), heading.flatten()
        values = fov_overlap_views(pos.index_select(0, i), heading.index_select(0, i),
                                   pos.index_select(0, j), heading.index_select(0, j),
                                   conf["radius"], *geometry, torch.float64).to(torch.float32)
        mirrored = j * N + i % N  # (b * N + j) * N + i: the transposed entry
        out.view(-1).index_copy_(0, flat, values).index_copy_(0, mirrored, values)
    out.diagonal(dim1=1, dim2=2).copy_(has_pose)
    return out


@single_threaded()
def radio_affinity(
    radio: Tensor, has_radio: Tensor, beta: float = 2.5e-4, empty_radio_defect: bool = False
) -> Tensor:
    """s = 1 - beta * ||delta_i - delta_j|| (B, n, n) of radio descriptors (B, n, V).

    Distances in float64 (exact 1 for identical descriptors); rows/columns without radio are 0,
    and so is everything for an empty vocabulary (V = 0, a scene without radio). With
    `empty_radio_defect` (the reference) the formula holds everywhere, `has_radio` unused.
    Chunks of the batch run on the torch threads, each op serially.
    """
    def blocks(part: slice) -> Tensor:
        x = radio[part].to(torch.float64)
        if x.shape[-1]:
            # smaller norms, less cancellation
            x = x - x.amax(dim=(1, 2), keepdim=True).clamp(min=0)
        sq = (x * x).sum(-1)
        d2 = sq[:, :, None] + sq[:, None, :] - 2 * x @ x.transpose(1, 2)
        s = 1 - beta * d2.clamp(min=0).sqrt()
        if empty_radio_defect:
            return s.to(torch.float32)
        has = has_radio[part]
        return torch.where(has[:, :, None] & has[:, None, :], s, 0.0).to(torch.float32)

    return spread_batch(blocks, len(radio), radio.device)


@single_threaded()
def heading_affinity(heading: Tensor, has_heading: Tensor) -> Tensor:
    """s = 1 - 2 min(|a - b|, 2 pi - |a - b|) / pi (B, n, n); 0 rows/columns where unknown.
    Chunks of the batch run on the torch threads, each op serially."""
    def blocks(part: slice) -> Tensor:
        h = heading[part].to(torch.float64)
        diff = torch.remainder(h[:, :, None] - h[:, None, :], 2 * math.pi)
        s = 1 - 2 * torch.minimum(diff, 2 * math.pi - diff) / math.pi
        has = has_heading[part]
        valid = has[:, :, None] & has[:, None, :]
        return torch.where(valid, torch.nan_to_num(s), 0.0).to(torch.float32)

    return spread_batch(blocks, len(heading), heading.device)


def apply_radio_dropout(radio: Tensor, p: float, generator: torch.Generator | None = None) -> Tensor:
    """Training augmentation: every observed entry reset to 500 (unseen) with probability p."""
    if p <= 0:
        return radio
    drop = torch.rand(radio.shape, generator=generator, device=radio.device) < p
    return torch.where(drop & (radio < DELTA_MAX), DELTA_MAX, radio)


def drop_query_radio(radio: Tensor, p: float, generator: torch.Generator | None = None) -> Tensor:
    """Training augmentation: the whole radio descriptor of each query (column 0 of (B, 1+N, V))
    reset to unseen with probability p, so that a model also learns to rank queries that have
    no measurement at all (per-entry dropout almost never empties a descriptor)."""
    if p <= 0:
        return radio
    drop = torch.rand(radio.shape[0], generator=generator, device=radio.device) < p
    out = radio.clone()
    out[drop, 0] = DELTA_MAX
    return out


@single_threaded()
def batch_affinities(
    names: Sequence[str],
    side,
    index: Tensor,
    radio_dropout: float = 0.0,
    conf: dict | None = None,
    generator: torch.Generator | None = None,
    query_radio_dropout: float = 0.0,
) -> list[Tensor]:
    """Affinities `names` of a batch: index (B, 1+N) rows of `side` (column 0 the query).

    Database-only affinities are (B, N, N), with-query ones (B, 1+N, 1+N), in `names` order.
    The dropouts are training augmentations (per radio entry, and per query descriptor).
    """
    check_names(names)
    conf = {**DEFAULT_CONF, **(conf or {})}
    index = index.to(side.has_pose.device)
    radio = has_radio = None
    if any(n.startswith("radio") for n in names):
        radio = apply_radio_dropout(side.radio[index], radio_dropout, generator)
        radio = drop_query_radio(radio, query_radio_dropout, generator)
        has_radio = (radio < DELTA_MAX).any(-1) if radio.shape[-1] else side.has_radio[index]
    radio_args = conf["radio_beta"], conf["empty_radio_defect"]
    out = []
    for name in names:
        if name == "positional-db":
            db = index[:, 1:]
            out.append(positional_db(side.cam_to_world[db], side.has_pose[db], conf))
        elif name == "radio":
            out.append(radio_affinity(radio, has_radio, *radio_args))
        elif name == "radio-db":
            out.append(radio_affinity(radio[:, 1:], has_radio[:, 1:], *radio_args))
        elif name == "heading":
            out.append(heading_affinity(side.heading[index], side.has_heading[index]))
    return out
