"""View geometry (batched torch): viewing direction, 2D field-of-view (FoV) sector overlap and
3D frustum intersection.

The FoV overlap is GCL / GCSA's positional affinity, computed in closed form for whole blocks of
pairs; the frustums are LaMAR's test of which map images may see a common part of the scene.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..threads import single_threaded, spread


def camera_heading(cam_to_world: Tensor) -> Tensor:
    """Heading (yaw) (...,) in radians, counter-clockwise from +x, of camera-to-world (..., 4, 4).

    The viewing direction (third column of R_w<-c) projected on the xy plane, atan2(d_y, d_x).
    """
    T = torch.as_tensor(cam_to_world)
    return torch.atan2(T[..., 1, 2], T[..., 0, 2])


# Pairs per chunk of `sector_overlap`: bounded temporaries (a few MB) whatever the number of
# pairs, and large enough that spreading chunks over threads pays (smaller ones lose to the GIL).
_PAIR_CHUNK = 16384
# Signs of the ends (hi, lo) of the 4 arc pieces of `_arc_pieces`: the allowed arc, minus the
# two cut arcs, plus their intersection (inclusion-exclusion).
_END_SIGNS = (1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0, -1.0)
_PI = torch.tensor(math.pi, dtype=torch.float64)


def _select_scales(dtype: torch.dtype) -> tuple[float, float, float]:
    """(tiny, huge, below_ulp) of `dtype` for selects by arithmetic (a mask costs several times an
    arithmetic op on the CPU): huge times any non-zero difference here is beyond every bound,
    tiny makes an exact zero non-zero and leaves any other value as it is, below_ulp is less
    than an ulp of pi / 2."""
    info = torch.finfo(dtype)
    return info.tiny, 1 / info.tiny, info.eps / 16


def _wrap(angle: Tensor) -> Tensor:
    """Angles wrapped to [-pi, pi] (float ops only: fast on CPU)."""
    return angle - 2 * math.pi * torch.round(angle / (2 * math.pi))


def _pairwise(x: Tensor, op) -> Tensor:
    """`op` of the two entries of dimension -2 (size 2): faster than a reduction over it."""
    return op(x[..., 0, :], x[..., 1, :])


def _arc_pieces(h: float, allowed_c: Tensor, allowed_half: Tensor, forbid_c: Tensor,
                forbid_half: Tensor) -> list[Tensor]:
    """Ends [hi, lo, cut hi, cut lo, both hi, both lo] of the pieces of {t in [-h, h] :
    |t - allowed_c| <= allowed_half} (..., P) minus the open arcs |t - c| < half of `forbid_c`,
    `forbid_half` (..., 2, P) (angles modulo 2 pi, h < pi/2, allowed_half <= pi/2): the allowed
    interval I, the two arcs cut out of it (..., 2, P) and their intersection; weighted by
    `_END_SIGNS` they integrate over the set.

    I (centre wrapped to [-pi, pi]) is narrower than pi, so of each arc (half-width <= pi/2)
    only the copy nearest I's middle can meet it. A forbidden arc wider than pi is replaced by
    its complement, an arc narrower than pi that I is intersected with; the others are cut out
    of I by inclusion-exclusion: I - C1 - C2 + C1 ∩ C2. An empty piece has lo == hi (no boolean
    indexing, no branches). Pairs are the last, contiguous dimension.
    """
    lo = (allowed_c - allowed_half).clamp(min=-h)
    hi = torch.maximum((allowed_c + allowed_half).clamp(max=h), lo)
    mid = (0.5 * (lo + hi))[..., None, :]
    near = mid + _wrap(forbid_c - mid)  # nearest copy of each forbidden centre
    kept_c = near - torch.copysign(_PI.to(near), near - mid)  # complement
    # huge for an arc up to pi wide (exactly pi too), -huge beyond: `_select_scales`
    _, huge, below_ulp = _select_scales(forbid_half.dtype)
    narrow = ((math.pi / 2 - forbid_half) + below_ulp) * huge
    kept_half = torch.maximum(math.pi - forbid_half, narrow)  # huge: no constraint
    lo = torch.maximum(lo, _pairwise(kept_c - kept_half, torch.maximum))
    hi = torch.maximum(torch.minimum(hi, _pairwise(kept_c + kept_half, torch.minimum)), lo)
    cut_half = torch.minimum(forbid_half, narrow).clamp_(min=-math.pi)  # negative: no cut
    cut_lo = torch.maximum(lo[..., None, :], near - cut_half)
    cut_hi = torch.maximum(torch.minimum(hi[..., None, :], near + cut_half), cut_lo)
    both_lo = _pairwise(cut_lo, torch.maximum)
    both_hi = torch.maximum(_pairwise(cut_hi, torch.minimum), both_lo)
    return [hi, lo, cut_hi, cut_lo, both_hi, both_lo]


def _signed_lengths(ends: list[Tensor]) -> Tensor:
    """Measure (..., P) of the set whose pieces `_arc_pieces` gives."""
    hi, lo, cut_hi, cut_lo, both_hi, both_lo = ends
    cut = cut_hi - cut_lo
    return (hi - lo) - cut[..., 0, :] - cut[..., 1, :] + (both_hi - both_lo)


def _overlap_in_frame_of_a(
    wx: Tensor, wy: Tensor, gamma: Tensor, cg: Tensor, sg: Tensor, r: float, h: float
) -> Tensor:
    """Intersection area / sector area for b at apex (wx, wy), heading gamma (cos cg, sin sg)
    in the frame of a (apex at the origin, heading +x); 1-D tensors.

    Green's theorem, area = 1/2 oint x dy - y dx: a's arc inside b contributes r^2/2 dt; b's arc
    inside a (parameter t = theta - gamma) r^2/2 dt + r/2 d(wx sin(theta) - wy cos(theta)), that
    is r |w| / 2 d sin(theta - omega); b's edges inside a (w + s e, s in [t0, t1])
    (w x e) (t1 - t0) / 2. a's edges contribute nothing.
    """
    kw = dict(dtype=wx.dtype, device=wx.device)
    d2 = wx * wx + wy * wy
    d = d2.sqrt()
    omega = torch.atan2(wy, wx)
    kappa = torch.acos((d / (2 * r)).clamp(max=1.0))
    ch, sh = math.cos(h), math.sin(h)
    # a's edge lines n_a . x = 0 (outward normals at angles psi_a), one per row; b's lines
    # n_b . x = n_b . w (n_a rotated by gamma).
    na_x, na_y = torch.tensor([[-sh], [-sh]], **kw), torch.tensor([[ch], [-ch]], **kw)
    psi_a = torch.tensor([[h + math.pi / 2], [-h - math.pi / 2]], **kw)
    c_b = (cg * na_x - sg * na_y) * wx + (sg * na_x + cg * na_y) * wy  # (2, P)
    c_a = na_x * wx + na_y * wy

    # Row 0, a's arc inside b: |phi - omega| <= kappa (b's disk), cos(phi - psi_b) <= c_b / r.
    # Row 1, b's arc inside a: |t - (omega + pi - gamma)| <= kappa, cos(t + gamma - psi_a) <= -c_a / r.
    ends = _arc_pieces(
        h, torch.stack([omega, _wrap(omega + math.pi - gamma)]), kappa,
        torch.stack([_wrap(gamma + psi_a), _wrap(psi_a - gamma)]),
        torch.acos((torch.stack([c_b, -c_a]) / r).clamp(-1.0, 1.0)))
    lengths = _signed_lengths(ends)  # (2 rows, P)
    area = (r * r / 2) * (lengths[0] + lengths[1])
    b_ends = torch.cat([e[1].reshape(-1, len(wx)) for e in ends])  # b's arc ends (8, P)
    sines = torch.tensor(_END_SIGNS, **kw) @ torch.sin(b_ends + (gamma - omega))
    area = area + (r / 2) * d * sines

    # b's edges inside a: w + t e, t in [0, r], clipped by a's disk and a's two half-planes;
    # e at gamma - h (row 0) is traversed outward (+), e at gamma + h (row 1) inward (-).
    ex = torch.stack([cg * ch + sg * sh, cg * ch - sg * sh])  # (2 edges, P)
    ey = torch.stack([sg * ch - cg * sh, sg * ch + cg * sh])
    we = wx * ex + wy * ey
    root = (we * we - d2 + r * r).clamp(min=0).sqrt()
    t0, t1 = (-we - root).clamp(min=0), (root - we).clamp(max=r)
    ne = ex[:, None] * na_x + ey[:, None] * na_y  # (edge, line, P)
    # c_a + t ne <= 0: t <= bound where ne > 0, t >= bound where ne < 0, selected by the sign
    # of -ne * huge (`_select_scales`). Parallel (ne = +0, + tiny): bound -huge (beyond the line:
    # empty) or +huge (inside); an edge along the line itself comes out empty, and its cross
    # product below is 0 anyway.
    tiny, huge, _ = _select_scales(wx.dtype)
    ne = ne + tiny
    bound, side = -c_a / ne, ne * -huge
    t1 = torch.minimum(t1, _pairwise(torch.maximum(bound, side), torch.minimum))
    t0 = torch.maximum(t0, _pairwise(torch.minimum(bound, side), torch.maximum))
    length = (t1 - t0).clamp(min=0)
    cross = (wx * ey - wy * ex) * length
    area = area + (cross[0] - cross[1]) / 2
    return (area / (h * r * r)).clamp(0.0, 1.0)


def _enclosing_circle(radius: float, angle: float) -> tuple[float, float]:
    """(Distance from the apex along the heading, radius) of the smallest circle holding a
    sector of `radius` and opening `angle` (< pi): the circumcircle of apex and arc ends up to
    90 degrees, the circle on the chord beyond."""
    h = angle / 2
    if h <= math.pi / 4:
        return radius / (2 * math.cos(h)), radius / (2 * math.cos(h))
    return radius * math.cos(h), radius * math.sin(h)


def _separated(wx: Tensor, wy: Tensor, cg: Tensor, sg: Tensor, r: float, h: float) -> Tensor:
    """Cheap sufficient test that sectors a (frame origin, heading +x) and b (apex w, heading
    gamma) are disjoint: farther than 2 r apart, enclosing circles apart, or one lies beyond an
    edge line of the other."""
    kw = dict(dtype=wx.dtype, device=wx.device)
    ch, sh = math.cos(h), math.sin(h)
    offset, rc = _enclosing_circle(r, 2 * h)
    cx, cy = wx + offset * (cg - 1), wy + offset * sg  # b's circle centre minus a's
    # each test as a value > 0 when it separates, one comparison of their maximum
    apart = torch.maximum(wx * wx + wy * wy - 4 * r * r, cx * cx + cy * cy - 4 * rc * rc)
    n_x, n_y = torch.tensor([[-sh], [-sh]], **kw), torch.tensor([[ch], [-ch]], **kw)  # n . x = 0
    # b beyond a's line: n . w + r min over b's arc of n . u (its ends, or -1 where the arc
    # holds -n) > 0; a beyond b's line likewise with b's normals (n rotated by gamma).
    ends = torch.minimum((cg * ch + sg * sh) * n_x + (sg * ch - cg * sh) * n_y,
                         (cg * ch - sg * sh) * n_x + (sg * ch + cg * sh) * n_y)
    reach = torch.where(-(n_x * cg + n_y * sg) >= ch, -1.0, ends).clamp(max=0)
    beyond_a = n_x * wx + n_y * wy + r * reach
    b_x, b_y = cg * n_x - sg * n_y, sg * n_x + cg * n_y
    ends = torch.minimum(b_x * ch + b_y * sh, b_x * ch - b_y * sh)
    reach = torch.where(-b_x >= ch, -1.0, ends).clamp(max=0)
    beyond_b = r * reach - (b_x * wx + b_y * wy)
    beyond = torch.maximum(_pairwise(beyond_a, torch.maximum), _pairwise(beyond_b, torch.maximum))
    return torch.maximum(apart, beyond) > 0


def _overlap_of_pairs(wx: Tensor, wy: Tensor, gamma: Tensor, r: float, h: float) -> Tensor:
    """`_overlap_in_frame_of_a` of 1-D pairs in chunks spread over the threads
    (`gcsa_hloc.threads.spread`), skipping those `_separated` proves disjoint (0)."""
    def chunk(part: slice) -> Tensor:
        x, y, g = wx[part], wy[part], gamma[part]
        cg, sg = torch.cos(g), torch.sin(g)
        out = torch.zeros_like(x)
        todo = torch.nonzero(~_separated(x, y, cg, sg, r, h)).flatten()
        if len(todo):
            x, y, g, cg, sg = (v.index_select(0, todo) for v in (x, y, g, cg, sg))
            out.index_copy_(0, todo, _overlap_in_frame_of_a(x, y, g, cg, sg, r, h))
        return out

    if len(wx) == 0:
        return torch.zeros_like(wx)
    return torch.cat(spread(chunk, [slice(c0, c0 + _PAIR_CHUNK)
                                    for c0 in range(0, len(wx), _PAIR_CHUNK)]))


@single_threaded()  # many small element-wise ops: gcsa_hloc.threads
def sector_overlap(
    center_a: Tensor, heading_a: Tensor, center_b: Tensor, heading_b: Tensor,
    radius: float, angle: float = math.pi / 2, dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Exact area(sector_a ∩ sector_b) / area(sector), in [0, 1], for broadcastable batches.

    A sector has `radius`, opening `angle` (< pi), apex `center` (..., 2) and is centred on
    `heading` (...,) (radians, counter-clockwise from +x). Closed form by Green's theorem,
    area = 1/2 ∮ x dy - y dx over the boundary of the intersection, in the frame of a (apex at
    the origin, heading +x): a's straight edges then contribute nothing, a's arc inside b and
    b's arc inside a are unions of arcs (intersections of angle intervals), and b's edges
    inside a are single segments (a is convex). Arcs that coincide (same apex) are counted
    once: the disk tests then select a's arc or b's arc, never both. Pairs that cheap tests
    (enclosing circles, separating lines) prove disjoint are skipped (no distance early-out:
    sectors overlap up to 2 * radius apart). Computed in `dtype` (float32 agrees with float64
    to ~1e-5).
    """
    if not 0 < angle < math.pi:
        raise ValueError(f"The sector angle must be in (0, pi), got {angle}.")
    ca = torch.as_tensor(center_a, dtype=dtype)
    cb = torch.as_tensor(center_b, dtype=dtype, device=ca.device)
    ha = torch.as_tensor(heading_a, dtype=dtype, device=ca.device)
    hb = torch.as_tensor(heading_b, dtype=dtype, device=ca.device)
    dx, dy = cb[..., 0] - ca[..., 0], cb[..., 1] - ca[..., 1]
    cos_a, sin_a = torch.cos(ha), torch.sin(ha)
    wx, wy = cos_a * dx + sin_a * dy, cos_a * dy - sin_a * dx  # apex of b in a's frame
    wx, wy, gamma = torch.broadcast_tensors(wx, wy, _wrap(hb - ha))  # gamma: b's heading
    out = _overlap_of_pairs(wx.flatten(), wy.flatten(), gamma.flatten(), float(radius), angle / 2)
    return out.reshape(wx.shape)


def _effective_headings(heading: Tensor, mirror_defect: bool) -> Tensor:
    """The headings the sectors are built along: mirrored about y = x by the reference's
    heading mix-up (`mirror_defect`)."""
    heading = torch.as_tensor(heading)
    return math.pi / 2 - heading if mirror_defect else heading


def fov_may_overlap(
    position_a: Tensor, heading_a: Tensor, position_b: Tensor, heading_b: Tensor,
    radius: float = 10.0, angle: float = math.pi / 2, max_dz: float | None = 3.0,
    early_out_defect: bool = False, mirror_defect: bool = False,
) -> Tensor:
    """Which pairs `fov_overlap_views` (same arguments) may give a non-zero overlap: a cheap,
    conservative filter (apexes within 2 r, enclosing circles meeting, the height cut), to
    evaluate only those. In the inputs' dtype, with margins (1e-4 of the squared distances)
    that keep float32 conservative for coordinates up to ~1 km from the origin."""
    pa, pb = torch.as_tensor(position_a), torch.as_tensor(position_b)
    ha = _effective_headings(heading_a, mirror_defect)
    hb = _effective_headings(heading_b, mirror_defect)
    offset, rc = _enclosing_circle(radius, angle)
    reach = radius if early_out_defect else 2 * radius
    # Apexes and circle centres per camera, before broadcasting; then each test as a ratio to
    # its limit, one comparison of their maximum (comparisons cost ~2 arithmetic ops on the CPU).
    ax, ay, bx, by = pa[..., 0], pa[..., 1], pb[..., 0], pb[..., 1]
    dx, dy = bx - ax, by - ay
    cx = (bx + offset * torch.cos(hb)) - (ax + offset * torch.cos(ha))
    cy = (by + offset * torch.sin(hb)) - (ay + offset * torch.sin(ha))
    worst = torch.maximum(torch.addcmul(dx * dx, dy, dy) * (1 / (reach * reach * (1 + 1e-4))),
                          torch.addcmul(cx * cx, cy, cy) * (1 / (4 * rc * rc * (1 + 1e-4))))
    if max_dz is not None:
        dz = (pa[..., 2] - pb[..., 2]).abs_() * (1 / (max_dz * (1 + 1e-4)))
        worst = torch.maximum(worst, dz)
    return worst <= 1


@single_threaded()  # many small element-wise ops: gcsa_hloc.threads
def fov_overlap_views(
    position_a: Tensor, heading_a: Tensor, position_b: Tensor, heading_b: Tensor,
    radius: float = 10.0, angle: float = math.pi / 2, max_dz: float | None = 3.0,
    early_out_defect: bool = False, mirror_defect: bool = False,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """2D field-of-view overlap (GCL / GCSA positional affinity) from camera centres (..., 3)
    and headings (...,), broadcast.

    Sectors at the xy positions along the headings; 0 where the height difference exceeds
    `max_dz` (LaMAR: 3 m, None: no cut). The two defect switches reproduce the reference
    implementation, for comparison only: `early_out_defect` zeroes pairs more than `radius`
    apart (they can overlap up to 2 * radius), `mirror_defect` feeds the counter-clockwise-from-+x
    heading to a builder expecting clockwise-from-+y angles, which mirrors the sector
    directions about y = x.
    """
    pa, pb = torch.as_tensor(position_a), torch.as_tensor(position_b)
    ha = _effective_headings(heading_a, mirror_defect)
    hb = _effective_headings(heading_b, mirror_defect)
    overlap = sector_overlap(pa[..., :2], ha, pb[..., :2], hb, radius, angle, dtype)
    if max_dz is not None:
        overlap = torch.where((pa[..., 2] - pb[..., 2]).abs() > max_dz, 0.0, overlap)
    if early_out_defect:
        far = torch.linalg.norm((pa[..., :2] - pb[..., :2]).to(dtype), dim=-1) > radius
        overlap = torch.where(far, 0.0, overlap)
    return overlap


@single_threaded()  # many small element-wise ops: gcsa_hloc.threads
def fov_overlap(
    cam_to_world_a: Tensor, cam_to_world_b: Tensor, radius: float = 10.0,
    angle: float = math.pi / 2, max_dz: float | None = 3.0,
    early_out_defect: bool = False, mirror_defect: bool = False,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """`fov_overlap_views` of camera-to-world poses (..., 4, 4), broadcast."""
    Ta = torch.as_tensor(cam_to_world_a, dtype=torch.float64)
    Tb = torch.as_tensor(cam_to_world_b, dtype=torch.float64)
    return fov_overlap_views(
        Ta[..., :3, 3], camera_heading(Ta), Tb[..., :3, 3], camera_heading(Tb), radius, angle,
        max_dz, early_out_defect, mirror_defect, dtype,
    )


def frustum_vertices(
    cam_to_world: Tensor, intrinsics: Tensor, image_size: Tensor, max_depth: float = 20.0
) -> Tensor:
    """World vertices (..., 5, 3) of viewing pyramids: the camera centre, then the image corners
    (0,0), (0,h), (w,h), (w,0) back-projected to `max_depth` (LaMAR's frustum, distortion ignored).

    `intrinsics` (..., 4) = fx, fy, cx, cy and `image_size` (..., 2) = w, h, both in COLMAP
    pixel coordinates (image corner at 0).
    """
    T = torch.as_tensor(cam_to_world, dtype=torch.float64)
    K = torch.as_tensor(intrinsics, dtype=torch.float64)
    wh = torch.as_tensor(image_size, dtype=torch.float64)
    w, h = wh[..., 0], wh[..., 1]
    zero = torch.zeros_like(w)
    u = torch.stack([zero, zero, w, w], -1)
    v = torch.stack([zero, h, h, zero], -1)
    x = (u - K[..., 2, None]) / K[..., 0, None]
    y = (v - K[..., 3, None]) / K[..., 1, None]
    corners = torch.stack([x, y, torch.ones_like(x)], -1) * max_depth  # (..., 4, 3) camera frame
    corners = corners @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    return torch.cat([T[..., None, :3, 3], corners], -2)


_FRUSTUM_FACES = ((0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 1), (1, 4, 3))  # sides, then base


def frustum_planes(vertices: Tensor) -> tuple[Tensor, Tensor]:
    """Unit outward normals (..., 5, 3) and offsets (..., 5) (n . x + o = signed distance) of the
    four sides and the base of pyramids given by `frustum_vertices`."""
    V = torch.as_tensor(vertices, dtype=torch.float64)
    idx = torch.tensor(_FRUSTUM_FACES)
    p0, p1, p2 = V[..., idx[:, 0], :], V[..., idx[:, 1], :], V[..., idx[:, 2], :]
    n = torch.linalg.cross(p1 - p0, p2 - p0)
    n = n / torch.linalg.norm(n, dim=-1, keepdim=True).clamp(min=1e-300)
    inward = (n * (V.mean(-2, keepdim=True) - p0)).sum(-1, keepdim=True) > 0
    n = torch.where(inward, -n, n)  # outward whatever the handedness of the intrinsics
    return n, -(n * p0).sum(-1)


def frustums_intersect(vertices_a: Tensor, vertices_b: Tensor, eps: float = 1e-6) -> Tensor:
    """Whether pyramids (M, 5, 3) and (N, 5, 3) may intersect, as an (M, N) bool matrix.

    LaMAR's test: disjoint iff, for some face of either pyramid, all 5 vertices of the other
    lie at signed distance > eps (a face-only separating-axis test, so conservative).
    """
    Va = torch.as_tensor(vertices_a, dtype=torch.float64)
    Vb = torch.as_tensor(vertices_b, dtype=torch.float64)
    na, oa = frustum_planes(Va)
    nb, ob = frustum_planes(Vb)
    out = torch.ones(Va.shape[0], Vb.shape[0], dtype=torch.bool)
    step = max(1, (1 << 22) // max(1, 5 * Vb.shape[0]))  # bounded memory per row chunk
    for m0 in range(0, Va.shape[0], step):
        m1 = min(m0 + step, Va.shape[0])
        separated = torch.zeros(m1 - m0, Vb.shape[0], dtype=torch.bool)
        for f in range(5):  # min over the other's 5 vertices of the distances to face f
            dist_ab = torch.einsum("mc,nvc->mnv", na[m0:m1, f], Vb) + oa[m0:m1, f, None, None]
            dist_ba = torch.einsum("nc,mvc->mnv", nb[:, f], Va[m0:m1]) + ob[None, :, f, None]
            separated |= (dist_ab.amin(-1) > eps) | (dist_ba.amin(-1) > eps)
        out[m0:m1] = ~separated
    return out
