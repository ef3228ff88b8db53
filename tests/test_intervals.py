"""Bootstrap intervals over query frames and t intervals over seeds (gcsa_hloc.intervals)."""
import numpy as np
import pytest

from gcsa_hloc.intervals import (DRAWS, bootstrap_means, difference_interval,
                                 lowest_difference_if_equal, lowest_mean_difference_if_equal,
                                 mean_difference_interval, mean_interval, paired_differences,
                                 paired_interval, prediction_interval, resample_counts,
                                 seed_interval, unit_codes)


def width(interval) -> float:
    return interval.high - interval.low


def test_interval_covers_the_mean_and_shrinks_with_more_units():
    rng = np.random.default_rng(0)
    small, large = rng.random(30) < 0.6, rng.random(300) < 0.6
    a, b = mean_interval(small, np.arange(30)), mean_interval(large, np.arange(300))
    assert a.value == small.mean() and b.value == large.mean()
    assert a.low < a.value < a.high and b.low < b.value < b.high
    assert width(b) < width(a) / 2  # ~ 1 / sqrt(10) as wide
    assert mean_interval(small, np.arange(30)) == a  # a fixed seed: the same interval
    draws = bootstrap_means(small, np.arange(30))
    np.testing.assert_array_equal(draws, bootstrap_means(small, np.arange(30)))
    assert not np.array_equal(draws, bootstrap_means(small, np.arange(30), seed=1))


def test_interval_covers_the_true_share_about_95_times_in_100():
    rng = np.random.default_rng(1)
    hits = [(iv.low <= 0.3 <= iv.high)
            for iv in (mean_interval(rng.random(60) < 0.3, np.arange(60), seed=s)
                       for s in range(200))]
    assert 0.88 <= np.mean(hits) <= 0.99


def test_rig_cameras_are_resampled_together():
    """Two cameras per rig frame that succeed or fail together: resampling frames is resampling
    the frame outcomes (exactly, the same draws), and wider than resampling the cameras as if
    they were independent queries."""
    frames = np.random.default_rng(2).random(20) < 0.5
    cameras = np.repeat(frames, 2)
    by_frame = mean_interval(cameras, np.repeat(np.arange(20), 2))
    assert by_frame == mean_interval(frames, np.arange(20))
    by_camera = mean_interval(cameras, np.arange(40))
    assert by_camera.value == by_frame.value
    assert width(by_frame) > 1.2 * width(by_camera)


def test_units_given_as_rows_of_ids():
    """(session, timestamp, rig) rows are units as integer codes are, in any item order."""
    rows = np.array([("hl", "100", "rig"), ("phone", "7", "cam"), ("hl", "100", "rig"),
                     ("hl", "200", "rig")])
    codes, count = unit_codes(rows)
    assert count == 3 and codes[0] == codes[2] and len(set(codes[[0, 1, 3]])) == 3
    values = np.array([1.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(bootstrap_means(values, rows), bootstrap_means(values, codes))


def test_resample_counts_draw_every_unit_set_alike():
    counts = resample_counts(7)
    assert counts.shape == (DRAWS, 7) and (counts.sum(1) == 7).all()
    assert resample_counts(7) is counts and not counts.flags.writeable
    assert counts.mean() == pytest.approx(1.0, abs=0.02)


def test_interval_contains_its_value_where_percentiles_alone_would_not():
    """A constant whose resampled means round differently, and a ratio of unequal units."""
    third = np.full(9, 1 / 3)
    iv = mean_interval(third, np.arange(9))
    assert iv.low <= iv.value <= iv.high
    values, units = np.array([1, 1, 1, 1, 1, 0, 0, 0.0]), np.array([0, 0, 0, 0, 0, 1, 2, 3])
    iv = mean_interval(values, units)
    assert iv.low <= iv.value == 5 / 8 <= iv.high
    assert np.isnan(mean_interval(np.zeros(0), np.zeros(0)).value)


def test_paired_difference_is_narrower_than_unpaired_for_correlated_methods():
    """Two methods that agree on most queries: the paired bootstrap sees only their
    disagreements; resampling each on its own sees the spread between queries too."""
    rng = np.random.default_rng(3)
    none = rng.random(200) < 0.5
    better = none | (rng.random(200) < 0.1)
    units = np.arange(200)
    paired = paired_interval(better, none, units)
    assert paired.value == pytest.approx(better.mean() - none.mean())
    assert 0 < paired.low <= paired.value <= paired.high
    unpaired = np.quantile(bootstrap_means(better, units, seed=1) - bootstrap_means(none, units),
                           [0.025, 0.975])
    assert width(paired) < 0.6 * (unpaired[1] - unpaired[0])
    assert unpaired[0] < 0  # the unpaired interval cannot tell them apart
    with pytest.raises(ValueError, match="shape"):
        paired_interval(better, none[:-1], units)


def test_paired_differences_of_nested_results():
    units = np.arange(4)
    a = {"phone": {"top1": {"5deg_1m": (np.array([1, 1, 1, 0.0]), units)},
                   "map@10": (np.array([0.5, 0.5, 1, 1]), units)}, "extra": {}}
    b = {"phone": {"top1": {"5deg_1m": (np.array([0, 1, 1, 0.0]), units)}}}
    out = paired_differences(a, b, 100)
    assert set(out) == {"phone"} and set(out["phone"]) == {"top1"}  # shared leaves only
    cell = out["phone"]["top1"]["5deg_1m"]
    assert cell["value"] == pytest.approx(25.0)
    assert 0 <= cell["ci95"][0] <= 25.0 <= cell["ci95"][1] <= 75.0
    b["phone"]["top1"]["5deg_1m"] = (b["phone"]["top1"]["5deg_1m"][0], units[::-1])
    with pytest.raises(ValueError, match="different items"):
        paired_differences(a, b)


def test_seed_interval_is_students_t():
    iv = seed_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    half = 2.776 * np.std([1, 2, 3, 4, 5], ddof=1) / np.sqrt(5)
    assert iv.value == 3.0 and iv.low == pytest.approx(3 - half) and iv.high == pytest.approx(
        3 + half)
    many = np.random.default_rng(4).normal(size=40)
    assert width(seed_interval(many)) == pytest.approx(2 * 1.96 * many.std(ddof=1) / np.sqrt(40))
    assert width(seed_interval([1.0, 3.0])) == pytest.approx(2 * 12.706)  # sd sqrt(2), n 2
    one = seed_interval([7.0])
    assert one.value == 7.0 and np.isnan(one.low) and np.isnan(one.high)


def test_prediction_interval_holds_one_more_run():
    """mean ± t sd sqrt(1 + 1/n): wider than the mean's by sqrt(n + 1), and over many trials it
    holds one more draw of the same distribution 95 % of the time (the mean's interval far
    less often)."""
    values = [1.0, 2.0, 3.0, 4.0, 5.0]
    iv = prediction_interval(values)
    half = 2.776 * np.std(values, ddof=1) * np.sqrt(1 + 1 / 5)
    assert iv.value == 3.0 and iv.low == pytest.approx(3 - half) and iv.high == pytest.approx(
        3 + half)
    assert width(iv) == pytest.approx(width(seed_interval(values)) * np.sqrt(6))
    draws = np.random.default_rng(0).normal(10.0, 3.0, size=(4000, 6))
    held = [prediction_interval(d[:5]).low <= d[5] <= prediction_interval(d[:5]).high
            for d in draws]
    of_mean = [seed_interval(d[:5]).low <= d[5] <= seed_interval(d[:5]).high for d in draws]
    assert 0.935 < np.mean(held) < 0.965
    assert np.mean(of_mean) < 0.7
    one = prediction_interval([7.0])
    assert one.value == 7.0 and np.isnan(one.low) and np.isnan(one.high)


def test_difference_interval_is_welchs():
    """mean(a) - mean(b) of two independent sets of runs: Welch's t interval, whose degrees of
    freedom fall to those of the noisier set when its variance dominates; over many trials of
    equal means it holds 0 95 % of the time, also when one set is 4 times as noisy."""
    a, b = [1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    iv = difference_interval(a, b)
    va, vb = 2.5 / 5, 10.0 / 5
    dof = (va + vb) ** 2 / (va ** 2 / 4 + vb ** 2 / 4)  # 5.88: t of 5 degrees of freedom
    assert 5 < dof < 6
    assert iv.value == -3.0 and width(iv) == pytest.approx(2 * 2.571 * np.sqrt(va + vb))
    same = difference_interval([1.0, 3.0, 5.0], [0.0, 2.0, 4.0])  # equal variances: 2n - 2
    assert width(same) == pytest.approx(2 * 2.776 * np.sqrt(2 * 4.0 / 3))
    rng = np.random.default_rng(1)
    quiet, noisy = rng.normal(5.0, 1.0, size=(4000, 5)), rng.normal(5.0, 4.0, size=(4000, 5))
    held = [difference_interval(q, n).low <= 0 <= difference_interval(q, n).high
            for q, n in zip(quiet, noisy)]
    assert 0.935 < np.mean(held) < 0.975  # Welch's is slightly conservative
    assert difference_interval([2.0, 2.0], [1.0, 1.0]).bounds == [1.0, 1.0]
    one = difference_interval([7.0], [1.0, 2.0])
    assert one.value == 5.5 and np.isnan(one.low) and np.isnan(one.high)


def test_lowest_difference_if_equal_keeps_the_cells_correlation():
    """The lowest of several cells' mean differences of two equally good confs: one cell's is
    normal (5 % of draws below -1.645 sd); two uncorrelated cells' lowest falls further
    (-1.955 sd: both must stay above), two identical cells' no further than one's."""
    x, y = np.array([1.0, -1.0, 1.0, -1.0, 0.0]), np.array([1.0, 1.0, -1.0, -1.0, 0.0])
    sd = np.sqrt(2 * x.var(ddof=1) / 5)  # of the difference of two 5-run means, x.var == y.var
    one = lowest_difference_if_equal(x[:, None], x[:, None])
    assert np.quantile(-one, 0.95) == pytest.approx(1.645 * sd, rel=0.03)
    same = lowest_difference_if_equal(np.c_[x, x], np.c_[x, x])
    assert np.quantile(-same, 0.95) == pytest.approx(1.645 * sd, rel=0.03)
    apart = lowest_difference_if_equal(np.c_[x, y], np.c_[x, y])  # sample correlation 0
    assert np.quantile(-apart, 0.95) == pytest.approx(1.955 * sd, rel=0.03)
    assert (lowest_difference_if_equal(np.ones((3, 2)), np.zeros((4, 2))) == 0).all()
    with pytest.raises(ValueError, match=">= 2 runs"):
        lowest_difference_if_equal(np.ones((1, 2)), np.ones((3, 2)))


def test_mean_difference_over_groups_pools_their_welch_variances():
    """The mean over groups (scenes) of mean(a) - mean(b): the variance of the mean of G
    differences is the sum of every set's s^2/n over G^2, its degrees of freedom
    Welch-Satterthwaite's over all the sets; one group is `difference_interval`; over many
    trials of equal means the interval holds 0 95 % of the time."""
    a1, b1 = [1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    a2, b2 = [3.0, 3.0, 5.0, 5.0, 4.0], [1.0, 2.0, 3.0, 2.0, 2.0]
    iv = mean_difference_interval([(a1, b1), (a2, b2)])
    parts = np.array([2.5, 10.0, 1.0, 0.5]) / 5 / 4
    dof = parts.sum() ** 2 / (parts ** 2 / 4).sum()  # 7.6: t of 7 degrees of freedom
    assert 7 < dof < 8
    assert iv.value == pytest.approx((-3.0 + 2.0) / 2)
    assert width(iv) == pytest.approx(2 * 2.365 * np.sqrt(parts.sum()))
    assert mean_difference_interval([(a1, b1)]) == difference_interval(a1, b1)
    rng = np.random.default_rng(2)
    sets = [rng.normal(m, s, size=(3000, 5)) for m, s in ((5, 1), (5, 4), (60, 2), (60, 0.5))]
    held = [(lambda iv: iv.low <= 0 <= iv.high)(mean_difference_interval([(p, q), (r, u)]))
            for p, q, r, u in zip(*sets)]
    assert 0.935 < np.mean(held) < 0.975
    assert np.isnan(mean_difference_interval([(a1, b1), ([1.0], b2)]).low)


def test_lowest_mean_difference_over_groups_shrinks_with_their_number():
    """Over two groups of the same spreads the mean difference's sd is 1/sqrt(2) of one
    group's, and so is the margin an equally good conf meets 95 % of the time."""
    x = np.array([1.0, -1.0, 1.0, -1.0, 0.0])
    one = lowest_difference_if_equal(x[:, None], x[:, None])
    two = lowest_mean_difference_if_equal([(x[:, None], x[:, None])] * 2)
    assert np.quantile(-two, 0.95) == pytest.approx(np.quantile(-one, 0.95) / np.sqrt(2),
                                                    rel=0.03)
    with pytest.raises(ValueError, match="same cells"):
        lowest_mean_difference_if_equal([(np.ones((3, 2)), np.ones((3, 2))),
                                         (np.ones((3, 1)), np.ones((3, 1)))])
