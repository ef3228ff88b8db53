"""95 % intervals of the reported numbers: a bootstrap over query frames, and t intervals over
seeds (of their mean, and where one more run falls).

A recall or mAP is a mean over items (query images, or LaMAR's rig cameras), but the items of
one query frame (every camera of a HoloLens rig at one timestamp) succeed or fail together, so
the bootstrap resamples frames, not items: each item carries the id of its unit, and a resample
draws units with replacement. The draws depend only on the number of units and the seed, so
every number over the same units is resampled alike, and a difference of two methods over the
same items is a paired bootstrap. Fully vectorised: with per-unit counts W (draws, units) of a
resample, the resampled means are (W @ per-unit sums) / (W @ per-unit item counts).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

DRAWS = 2000  # bootstrap resamples
LEVEL = 0.95
# Student t 97.5 % quantiles for 1..30 degrees of freedom; the normal one beyond
T975 = np.array([12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201,
                 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074,
                 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042])
Z975 = 1.960


class Interval(NamedTuple):
    """An estimate and its interval [low, high]."""

    value: float
    low: float
    high: float

    @property
    def bounds(self) -> list[float]:
        """[low, high], as the JSON files store it."""
        return [self.low, self.high]

    def scaled(self, factor: float) -> Interval:
        """The same interval in other units, e.g. percent (factor 100)."""
        return Interval(factor * self.value, factor * self.low, factor * self.high)


NAN = Interval(float("nan"), float("nan"), float("nan"))


def unit_codes(units: np.ndarray) -> tuple[np.ndarray, int]:
    """Code in 0..U-1 of each item's unit, and U; `units` is (N,) ids or (N, F) id rows, e.g.
    (session, timestamp, rig) tuples."""
    _, codes = np.unique(np.asarray(units), axis=0, return_inverse=True)
    codes = codes.reshape(-1)
    return codes, int(codes.max()) + 1 if len(codes) else 0


@lru_cache(maxsize=4)
def resample_counts(num_units: int, draws: int = DRAWS, seed: int = 0) -> np.ndarray:
    """(draws, num_units) times each unit is drawn in each bootstrap resample of `num_units`
    units with replacement; drawn once per (num_units, draws, seed) and read-only."""
    index = np.random.default_rng(seed).integers(0, num_units, (draws, num_units))
    flat = index + num_units * np.arange(draws)[:, None]
    counts = np.bincount(flat.ravel(), minlength=draws * num_units).reshape(draws, num_units)
    counts.flags.writeable = False
    return counts


def bootstrap_means(values: np.ndarray, units: np.ndarray, draws: int = DRAWS, seed: int = 0
                    ) -> np.ndarray:
    """(draws,) means of the per-item `values` (N,) over the resamples of their `units`."""
    codes, num_units = unit_codes(units)
    values = np.asarray(values, np.float64)
    if len(codes) != len(values):
        raise ValueError(f"{len(values)} values but {len(codes)} unit ids.")
    sums = np.bincount(codes, weights=values, minlength=num_units)
    sizes = np.bincount(codes, minlength=num_units).astype(np.float64)
    counts = resample_counts(num_units, draws, seed)
    return (counts @ sums) / (counts @ sizes)


def percentile_interval(value: float, samples: np.ndarray, level: float = LEVEL) -> Interval:
    """The central `level` percentile interval of `samples`, widened to contain `value` (a
    float rounding, or a ratio's bias on a handful of units, could leave it just outside)."""
    low, high = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(value), float(min(low, value)), float(max(high, value)))


def mean_interval(values: np.ndarray, units: np.ndarray, draws: int = DRAWS, seed: int = 0,
                  level: float = LEVEL) -> Interval:
    """Mean of per-item `values` with its bootstrap interval, the items' `units` resampled."""
    values = np.asarray(values, np.float64)
    if not len(values):
        return NAN
    return percentile_interval(values.mean(), bootstrap_means(values, units, draws, seed), level)


def paired_interval(a: np.ndarray, b: np.ndarray, units: np.ndarray, draws: int = DRAWS,
                    seed: int = 0, level: float = LEVEL) -> Interval:
    """mean(a) - mean(b) of two methods' per-item values on the same items, with its paired
    bootstrap interval: both resampled by the same draws of the items' `units`."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"Paired values differ in shape: {a.shape} and {b.shape}.")
    if not len(a):
        return NAN
    return percentile_interval(a.mean() - b.mean(), bootstrap_means(a - b, units, draws, seed),
                               level)


def seed_interval(values: np.ndarray) -> Interval:
    """Mean over runs (e.g. seeds) with its 95 % Student t interval; NaN bounds for one run."""
    values = np.asarray(values, np.float64)
    n = len(values)
    if n < 2:
        return Interval(float(values.mean()) if n else float("nan"), float("nan"), float("nan"))
    half = float(t975(n - 1) * values.std(ddof=1) / np.sqrt(n))
    mean = float(values.mean())
    return Interval(mean, mean - half, mean + half)


def t975(dof: float) -> float:
    """Student t 97.5 % quantile for `dof` degrees of freedom, rounded down to a whole number
    (the wider interval; at least 1)."""
    whole = max(int(np.floor(dof)), 1)
    return float(T975[whole - 1]) if whole <= len(T975) else Z975


def difference_interval(a: np.ndarray, b: np.ndarray) -> Interval:
    """mean(a) - mean(b) of two independent sets of runs (e.g. two training confs over their
    own seeds) with Welch's 95 % t interval; NaN bounds with fewer than two runs in either."""
    return mean_difference_interval([(a, b)])


def mean_difference_interval(groups: Sequence[tuple[np.ndarray, np.ndarray]]) -> Interval:
    """The mean over groups (e.g. scenes) of mean(a) - mean(b), every set of runs independent
    of the others, with Welch's 95 % t interval (Welch-Satterthwaite degrees of freedom over
    all the sets); NaN bounds where a set has fewer than two runs."""
    pairs = [(np.asarray(a, np.float64), np.asarray(b, np.float64)) for a, b in groups]
    sets = [x for pair in pairs for x in pair]
    if not sets or any(len(x) == 0 for x in sets):
        return NAN
    value = float(np.mean([a.mean() - b.mean() for a, b in pairs]))
    if any(len(x) < 2 for x in sets):
        return Interval(value, float("nan"), float("nan"))
    parts = np.array([x.var(ddof=1) / len(x) for x in sets]) / len(groups) ** 2
    if parts.sum() == 0:
        return Interval(value, value, value)
    dof = parts.sum() ** 2 / sum(v ** 2 / (len(x) - 1) for v, x in zip(parts, sets))
    half = t975(dof) * float(np.sqrt(parts.sum()))
    return Interval(value, value - half, value + half)


def lowest_difference_if_equal(a: np.ndarray, b: np.ndarray, draws: int = 20_000, seed: int = 0
                               ) -> np.ndarray:
    """(draws,) lowest over cells of mean(a) - mean(b), were the two sets of runs (runs, cells)
    drawn with equal means: normal with each set's covariance over its runs, so the cells'
    correlation is kept. Says how far below the other conf the worst of many cells falls by
    chance alone (with 5 runs a few points), i.e. what a test "every cell at least the other's
    mean - margin" can tell apart."""
    return lowest_mean_difference_if_equal([(a, b)], draws, seed)


def lowest_mean_difference_if_equal(groups: Sequence[tuple[np.ndarray, np.ndarray]],
                                    draws: int = 20_000, seed: int = 0) -> np.ndarray:
    """`lowest_difference_if_equal` of the mean over groups (e.g. scenes) of mean(a) - mean(b),
    each set of runs (runs, cells) of the same cells."""
    sets = [np.atleast_2d(np.asarray(x, np.float64)) for pair in groups for x in pair]
    if not sets or any(len(x) < 2 for x in sets) or len({x.shape[1] for x in sets}) > 1:
        raise ValueError(f"Need >= 2 runs of the same cells in each set, got "
                         f"{[x.shape for x in sets]}.")
    cov = sum(np.atleast_2d(np.cov(x, rowvar=False)) / len(x) for x in sets) / len(groups) ** 2
    rng = np.random.default_rng(seed)
    return rng.multivariate_normal(np.zeros(len(cov)), cov, draws, method="eigh").min(1)


def prediction_interval(values: np.ndarray) -> Interval:
    """Mean over runs with the 95 % Student t prediction interval of one more run of the same
    kind: mean ± t sd sqrt(1 + 1/n) (where a new scene seed, training or machine lands, unlike
    the interval of the mean); NaN bounds for one run."""
    values = np.asarray(values, np.float64)
    mean = seed_interval(values)
    n = len(values)
    if n < 2:
        return mean
    half = (mean.high - mean.value) * np.sqrt(n + 1)  # t sd / sqrt(n) -> t sd sqrt(1 + 1/n)
    return Interval(mean.value, mean.value - half, mean.value + half)


def paired_differences(a: Mapping[str, Any], b: Mapping[str, Any], factor: float = 1.0
                       ) -> dict[str, Any]:
    """Paired intervals of mean(a) - mean(b), times `factor`, at every leaf that the nested
    dicts `a` and `b` share: leaves are (per-item values, units) of the same items, results
    {"value": d, "ci95": [low, high]}."""
    out = {}
    for key in (k for k in a if k in b):
        if isinstance(a[key], Mapping):
            out[key] = paired_differences(a[key], b[key], factor)
            continue
        (values_a, units), (values_b, units_b) = a[key], b[key]
        if not np.array_equal(units, units_b):
            raise ValueError(f"{key}: paired values of different items.")
        iv = paired_interval(values_a, values_b, units).scaled(factor)
        out[key] = {"value": iv.value, "ci95": iv.bounds}
    return out
