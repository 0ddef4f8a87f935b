"""The intervals every table and claim of a run uses: confidence, the percentile bootstrap's
resamples and fixed seed (the same CSVs always give the same numbers), and the bootstrap over seeds
itself. A module of its own so that eval.report (the tables), eval.claims (the verdicts) and
eval.scaling (the team-size curves) share them without importing each other."""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


class Estimate(NamedTuple):
    """A statistic over seeds and its interval; ``lo = hi = NaN`` when there is no interval."""

    mean: float
    lo: float
    hi: float
    n: int


def finite_values(values: Sequence[float]) -> np.ndarray:
    return np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)


def iqm(values: Sequence[float] | np.ndarray, axis: int = -1) -> float | np.ndarray:
    """Interquartile mean (as rliable) along ``axis``: the mean of the middle 50%, after dropping
    ``floor(n / 4)`` values from each end (``scipy.stats.trim_mean(x, 0.25)``); the plain mean for
    fewer than 4 values, NaN for none."""
    x = np.sort(np.asarray(values, dtype=float), axis=axis)
    n = x.shape[axis]
    if n == 0:
        return math.nan
    cut = n // 4
    return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_interval(values: Sequence[float], statistic: str = "mean", confidence: float = CONFIDENCE,
                       resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """The ``statistic`` (``"mean"`` or ``"iqm"``) of the values (one per seed) and its percentile
    bootstrap interval: ``resamples`` resamples of the seeds with replacement, the interval between
    the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the resampled statistic
    (rliable's percentile bootstrap). It lies within the values' range, so never outside the
    metric's (a rate in [0, 1], a count >= 0). One value: no interval; none: NaN."""
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be 'mean' or 'iqm', got {statistic!r}")
    x = finite_values(values)
    n = len(x)
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    point = float(x.mean() if statistic == "mean" else iqm(x))
    if n == 1:
        return Estimate(point, math.nan, math.nan, 1)
    samples = x[np.random.default_rng(seed).integers(0, n, size=(resamples, n))]
    stats = samples.mean(axis=1) if statistic == "mean" else iqm(samples, axis=1)
    lo, hi = np.clip(np.quantile(stats, [(1 - confidence) / 2, (1 + confidence) / 2]), x.min(), x.max())
    return Estimate(point, float(lo), float(hi), n)
