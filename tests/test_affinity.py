"""Side-information affinities: FoV sector overlap (exact, heading convention, reference
defects), radio, heading and the batched assembly used by the re-rankers."""
import math

import numpy as np
import pytest
import torch

from gcsa_hloc.affinity import (
    OFFICIAL_CONVENTIONS, apply_radio_dropout, batch_affinities, check_conf, drop_query_radio,
    heading_affinity, official_conf, positional_db, radio_affinity,
)
from gcsa_hloc.geometry import camera_heading, fov_overlap, sector_overlap
from gcsa_hloc.side_info import DELTA_MAX, SideInfo, radio_distance

QUARTER = math.pi / 4 * 100  # area of a 90 degree sector of radius 10


def look(x, y, z, yaw) -> np.ndarray:
    """Camera-to-world pose looking horizontally along yaw (ccw from +x), z up."""
    f = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.cross(f, [0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
    T[:3, 3] = [x, y, z]
    return T


def sampled_overlap(ca, ha, cb, hb, r=10.0, n=500) -> float:
    """Brute-force reference: midpoint polar grid over sector a, membership test in sector b."""
    rho = (np.arange(n) + 0.5) / n * r
    phi = ha - math.pi / 4 + (np.arange(n) + 0.5) / n * math.pi / 2
    R, P = np.meshgrid(rho, phi)
    x, y = ca[0] + R * np.cos(P), ca[1] + R * np.sin(P)
    dx, dy = x - cb[0], y - cb[1]
    ang = np.abs((np.arctan2(dy, dx) - hb + math.pi) % (2 * math.pi) - math.pi)
    inside = (dx**2 + dy**2 <= r * r) & (ang <= math.pi / 4)
    area = (inside * R).sum() * (r / n) * (math.pi / 2 / n)
    return area / QUARTER


def overlap(ca, ha, cb, hb, **kw) -> float:
    f64 = dict(dtype=torch.float64)
    return float(sector_overlap(torch.tensor(ca, **f64), torch.tensor(ha, **f64),
                                torch.tensor(cb, **f64), torch.tensor(hb, **f64), 10.0, **kw))


def test_heading_convention():
    assert float(camera_heading(torch.tensor(look(0, 0, 0, 0.3)))) == pytest.approx(0.3)
    assert float(camera_heading(torch.tensor(look(0, 0, 0, -2.0)))) == pytest.approx(-2.0)


def test_facing_each_other_overlap_back_to_back_do_not():
    a, b = look(0, 0, 1.5, 0.0), look(10, 0, 1.5, math.pi)
    # the intersection is the square (0,0), (5,5), (10,0), (5,-5): area 50
    assert float(fov_overlap(torch.tensor(a), torch.tensor(b))) == pytest.approx(50 / QUARTER, abs=1e-9)
    back = fov_overlap(torch.tensor(look(0, 0, 1.5, math.pi)), torch.tensor(look(1, 0, 1.5, 0.0)))
    assert float(back) == 0.0
    # the same facing pair rotated off the axes (the mirrored-heading defect breaks this)
    c, s = math.cos(1.0), math.sin(1.0)
    a2, b2 = look(0, 0, 0, 1.0), look(10 * c, 10 * s, 0, 1.0 + math.pi)
    assert float(fov_overlap(torch.tensor(a2), torch.tensor(b2))) == pytest.approx(50 / QUARTER, abs=1e-9)


def test_elevation_gap_cuts():
    a, b = torch.tensor(look(0, 0, 1.5, 0.0)), torch.tensor(look(0, 0, 4.6, 0.0))
    assert float(fov_overlap(a, b)) == 0.0
    assert float(fov_overlap(a, torch.tensor(look(0, 0, 4.4, 0.0)))) == pytest.approx(1.0)
    assert float(fov_overlap(a, b, max_dz=None)) == pytest.approx(1.0)


def test_exact_special_cases():
    assert overlap([0, 0], 0.0, [0, 0], 0.0) == pytest.approx(1.0, abs=1e-12)
    assert overlap([0, 0], 0.0, [0, 0], math.pi / 4) == pytest.approx(0.5, abs=1e-12)
    assert overlap([0, 0], 0.0, [0, 0], math.pi / 2) == pytest.approx(0.0, abs=1e-12)
    assert overlap([0, 0], 0.0, [0, 0], math.pi) == pytest.approx(0.0, abs=1e-12)
    assert overlap([0, 0], 0.0, [20.5, 0], math.pi) == 0.0


def test_matches_dense_sampling_reference():
    rng = np.random.default_rng(0)
    ca = rng.uniform(-3, 3, (60, 2))
    cb = ca + rng.uniform(-19, 19, (60, 2))
    cb[:6] = ca[:6] + rng.uniform(-0.5, 0.5, (6, 2))  # near-coincident apexes
    ha, hb = rng.uniform(-math.pi, math.pi, (2, 60))
    got = sector_overlap(torch.tensor(ca), torch.tensor(ha), torch.tensor(cb), torch.tensor(hb), 10.0)
    ref = np.array([sampled_overlap(ca[i], ha[i], cb[i], hb[i]) for i in range(60)])
    assert np.abs(got.numpy() - ref).max() < 4e-3  # the sampling error, not ours
    assert (ref > 0.05).sum() >= 10  # the random cases include real overlaps
    swapped = sector_overlap(torch.tensor(cb), torch.tensor(hb), torch.tensor(ca), torch.tensor(ha), 10.0)
    assert torch.allclose(got, swapped, atol=1e-12)
    assert torch.allclose(got.float(), sector_overlap(
        torch.tensor(ca), torch.tensor(ha), torch.tensor(cb), torch.tensor(hb), 10.0, dtype=torch.float32
    ), atol=1e-4)


def test_no_early_out_and_reference_defects():
    a, b = torch.tensor(look(0, 0, 0, 0.0)), torch.tensor(look(15, 0, 0, math.pi))
    correct = float(fov_overlap(a, b))
    assert correct > 0.01  # 15 m apart (more than r), still overlapping
    assert float(fov_overlap(a, b, early_out_defect=True)) == 0.0
    facing = torch.tensor(look(10, 0, 0, math.pi))
    assert float(fov_overlap(a, facing, mirror_defect=True)) == 0.0  # the reference's bug
    assert float(fov_overlap(a, facing)) > 0.6


def test_positional_db_block_equals_pairwise():
    rng = np.random.default_rng(1)
    poses = [look(*rng.uniform(0, 15, 2), rng.choice([1.5, 5.0]), rng.uniform(-math.pi, math.pi))
             for _ in range(2 * 9)]
    T = torch.tensor(np.stack(poses)).reshape(2, 9, 4, 4).float()
    has = torch.ones(2, 9, dtype=torch.bool)
    has[1, 3] = False
    A = positional_db(T, has)
    assert A.shape == (2, 9, 9)
    ref = fov_overlap(T[:, :, None].double(), T[:, None].double())
    ref[1, 3, :] = 0
    ref[1, :, 3] = 0
    assert torch.allclose(A.double(), ref, atol=1e-4)
    assert torch.equal(A, A.transpose(1, 2))
    assert A[0].diagonal().eq(1).all() and A[1, 3, 3] == 0
    assert (A > 0).sum() > 2 * 9 + 4  # some off-diagonal overlap in the layout


def test_radio_affinity():
    delta = torch.full((1, 4, 3), DELTA_MAX)
    delta[0, 0, :2] = torch.tensor([10.0, 20.0])
    delta[0, 1, :2] = torch.tensor([10.0, 20.0])  # identical scan
    delta[0, 2, :2] = torch.tensor([13.0, 24.0])  # 5 m away in descriptor space
    has = (delta < DELTA_MAX).any(-1)  # image 3 observed nothing
    s = radio_affinity(delta, has)
    assert s[0, 0, 1] == 1.0 and s[0, 0, 0] == 1.0
    assert float(s[0, 0, 2]) == pytest.approx(1 - 2.5e-4 * 5)
    assert s[0, 3].eq(0).all() and s[0, :, 3].eq(0).all()  # no radio: constant, no help
    assert torch.equal(s, s.transpose(1, 2))


def test_empty_radio_defect_applies_the_formula_to_all_unseen_descriptors():
    """The reference's convention: an image without radio keeps its all-DELTA_MAX descriptor."""
    rng = np.random.default_rng(3)
    delta = np.full((1, 40, 60), DELTA_MAX)
    for i in range(2, 40):  # typical images: 1 to 25 sources at -90..-40 dBm
        seen = rng.choice(60, rng.integers(1, 26), replace=False)
        delta[0, i, seen] = radio_distance(rng.uniform(-90, -40, len(seen)), 2400.0)
    radio = torch.tensor(delta, dtype=torch.float32)  # images 0 and 1 observed nothing
    has = (radio < DELTA_MAX).any(-1)
    s = radio_affinity(radio, has, empty_radio_defect=True)
    formula = 1 - 2.5e-4 * np.linalg.norm(delta[0, :, None] - delta[0, None], axis=-1)
    np.testing.assert_allclose(s[0].numpy(), formula, rtol=0, atol=1e-6)
    empty = s[0, 0, 2:]
    assert float(empty.min()) >= 0.33 and float(empty.max()) < 1 and s[0, 0, 1] == 1
    ours = radio_affinity(radio, has)
    assert ours[0, :2].eq(0).all() and torch.equal(ours[0, 2:, 2:], s[0, 2:, 2:])
    # an empty vocabulary (a scene without radio): every descriptor is the same, s = 1
    none = torch.zeros(1, 3, 0)
    assert radio_affinity(none, torch.zeros(1, 3, dtype=torch.bool), empty_radio_defect=True).eq(1).all()


def test_official_conventions_switch_the_reference_defects_on():
    side = make_side()
    side.radio[2], side.has_radio[2] = DELTA_MAX, False
    index = torch.tensor([[0, 1, 2, 3]])
    ours, official = (batch_affinities(["radio"], side, index, conf=c)[0]
                      for c in (None, OFFICIAL_CONVENTIONS))
    assert ours[0, 2].eq(0).all() and (official[0, 2] > 0.33).all()
    assert official_conf(["positional-db", "radio"]) == OFFICIAL_CONVENTIONS
    assert official_conf(["positional-db", "heading"]) == dict(radius=50.0, max_dz=None,
                                                               early_out_defect=True)
    with pytest.raises(ValueError, match="empty_radio_defect"):
        check_conf({"empty_radio_defect": 1})


def test_radio_dropout():
    delta = torch.tensor([[[10.0, DELTA_MAX, 30.0]]])
    assert torch.equal(apply_radio_dropout(delta, 0.0), delta)
    assert apply_radio_dropout(delta, 1.0).eq(DELTA_MAX).all()
    gen = torch.Generator().manual_seed(0)
    many = apply_radio_dropout(torch.full((1, 1000, 1), 5.0), 0.3, gen)
    assert 0.25 < float(many.eq(DELTA_MAX).float().mean()) < 0.35


def test_query_radio_dropout_empties_whole_query_descriptors():
    radio = torch.full((2000, 3, 4), 20.0)
    gen = torch.Generator().manual_seed(0)
    out = drop_query_radio(radio, 0.15, gen)
    dropped = out[:, 0].eq(DELTA_MAX).all(-1)
    assert 0.12 < float(dropped.float().mean()) < 0.18
    assert out[:, 0].eq(DELTA_MAX).any(-1).eq(dropped).all()  # all or nothing per query
    assert torch.equal(out[:, 1:], radio[:, 1:]) and radio.eq(20.0).all()  # candidates, input kept
    assert torch.equal(drop_query_radio(radio, 0.0), radio)


def test_heading_affinity():
    h = torch.tensor([[0.0, math.pi, math.pi / 2, 2 * math.pi - 0.1, 1.0]])
    has = torch.tensor([[True, True, True, True, False]])
    s = heading_affinity(h, has)
    assert float(s[0, 0, 0]) == 1.0 and float(s[0, 0, 1]) == pytest.approx(-1.0)
    assert float(s[0, 0, 2]) == pytest.approx(0.0, abs=1e-6)
    assert float(s[0, 0, 3]) == pytest.approx(1 - 2 * 0.1 / math.pi)
    assert s[0, 4].eq(0).all()


def make_side(n: int = 6) -> SideInfo:
    rng = np.random.default_rng(2)
    T = torch.tensor(np.stack([look(*rng.uniform(0, 8, 2), 1.5, rng.uniform(-3, 3)) for _ in range(n)])).float()
    radio = torch.full((n, 5), DELTA_MAX)
    radio[:, :3] = torch.tensor(rng.uniform(1, 50, (n, 3))).float()
    return SideInfo(
        names=[f"im{i}" for i in range(n)], cam_to_world=T, has_pose=torch.ones(n, dtype=torch.bool),
        heading=camera_heading(T), has_heading=torch.ones(n, dtype=torch.bool), radio=radio,
        has_radio=torch.ones(n, dtype=torch.bool), intrinsics=torch.full((n, 4), float("nan")),
        image_size=torch.full((n, 2), float("nan")), vocabulary=list("abcde"),
    )


def test_batch_affinities_shapes_and_order():
    side = make_side()
    index = torch.tensor([[0, 1, 2, 3], [5, 4, 3, 2]])
    pos, rad, rad_db, hdg = batch_affinities(["positional-db", "radio", "radio-db", "heading"], side, index)
    assert pos.shape == (2, 3, 3) and rad_db.shape == (2, 3, 3)
    assert rad.shape == (2, 4, 4) and hdg.shape == (2, 4, 4)
    assert torch.allclose(rad[:, 1:, 1:], rad_db)
    assert torch.allclose(pos[1], positional_db(side.cam_to_world[[4, 3, 2]][None], side.has_pose[[4, 3, 2]][None])[0])
    [only] = batch_affinities(["radio"], side, index)
    assert torch.equal(only, rad)
    with pytest.raises(ValueError, match="Unknown affinities"):
        batch_affinities(["gps"], side, index)



def polygon_sector(c, heading, angle, points: int, r=10.0) -> np.ndarray:
    t = np.linspace(heading - angle / 2, heading + angle / 2, points)
    return np.concatenate([[c], np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)], 1)])


def clipped_area(subject: np.ndarray, clip: np.ndarray) -> float:
    """Area of convex `subject` ∩ convex `clip` (both counter-clockwise): Sutherland-Hodgman,
    each clip edge vectorised over the vertices."""
    poly = subject
    for a, b in zip(clip, np.roll(clip, -1, 0)):
        if len(poly) < 3:
            return 0.0
        side = (b[0] - a[0]) * (poly[:, 1] - a[1]) - (b[1] - a[1]) * (poly[:, 0] - a[0])
        nxt, side_n = np.roll(poly, -1, 0), np.roll(side, -1)
        crossing = (side >= 0) != (side_n >= 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = poly + (nxt - poly) * (side / (side - side_n))[:, None]
        both = np.stack([poly, hit], 1).reshape(-1, 2)  # vertex i, then its edge's crossing
        poly = both[np.stack([side >= 0, crossing], 1).reshape(-1)]
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) if len(poly) > 2 else 0.0


def polygon_overlap(ca, ha, cb, hb, angle) -> float:
    """Sector overlap by polygons of 256 and 512 arc points, Richardson-extrapolated (the
    polygons' error falls as 1/n^2): ~1e-9 from exact."""
    area = [clipped_area(polygon_sector(ca, ha, angle, n), polygon_sector(cb, hb, angle, n))
            for n in (257, 513)]
    return (4 * area[1] - area[0]) / 3 / (angle / 2 * 100)


@pytest.mark.parametrize("angle", [math.pi / 2, 0.5, 2.5])
def test_matches_fine_polygon_clipping_to_1e6(angle):
    rng = np.random.default_rng(3)
    ca = rng.uniform(-2, 2, (40, 2))
    cb = ca + rng.uniform(-14, 14, (40, 2))
    cb[:4] = ca[:4] + rng.uniform(-1e-3, 1e-3, (4, 2))
    ha, hb = rng.uniform(-math.pi, math.pi, (2, 40))
    got = sector_overlap(torch.tensor(ca), torch.tensor(ha), torch.tensor(cb), torch.tensor(hb),
                         10.0, angle).numpy()
    ref = np.array([polygon_overlap(ca[i], ha[i], cb[i], hb[i], angle) for i in range(40)])
    assert (ref > 0.05).sum() >= 5  # real overlaps among the random pairs
    assert np.abs(got - ref).max() < 1e-6


def test_degenerate_pairs_take_the_right_branch_in_both_dtypes():
    """Pairs that hit the kernel's selects by arithmetic exactly: coincident apexes, an edge of
    b along an edge line of a (parallel on, beyond and inside it), apexes on the other's edge
    line (a forbidden arc of exactly pi); float64 against extrapolated polygons, float32 close."""
    q = math.pi / 4
    cases = [([0, 0], 0.0), ([0, 0], math.pi / 2), ([0, 0], -math.pi / 2), ([3, 3], 0.0),
             ([3, 3], math.pi / 2), ([3, -3], 0.0), ([0, 4], 0.0), ([4, 0], 0.0), ([0, -4], 0.0),
             ([-3, -3], q), ([5, 5], math.pi), ([6, 0], math.pi), ([10, 0], math.pi),
             ([2, 0], q), ([7, 7], -3 * q), ([0, 0], math.pi)]
    ca, ha = np.zeros((len(cases), 2)), np.zeros(len(cases))
    cb = np.array([c for c, _ in cases], np.float64)
    hb = np.array([h for _, h in cases])
    ref = np.array([polygon_overlap(ca[i], ha[i], cb[i], hb[i], math.pi / 2) for i in range(len(cases))])
    args = [torch.tensor(v) for v in (ca, ha, cb, hb)]
    got = sector_overlap(*args, 10.0).numpy()
    assert np.isfinite(got).all() and np.abs(got - ref).max() < 1e-6
    assert (ref > 0.05).sum() >= 6 and (ref < 1e-9).sum() >= 3  # overlaps and disjoint pairs
    got32 = sector_overlap(*args, 10.0, dtype=torch.float32).numpy()
    assert np.isfinite(got32).all() and np.abs(got32 - ref).max() < 1e-4
