"""Confidence intervals for closed-loop figures: bootstrap means, Wilson proportions, pairs.

Every figure of an evaluation is a mean over episodes, so its interval comes from the episodes:

- the driving score (a mean of per-episode scores, 0-100): percentile bootstrap over episodes
  (:func:`bootstrap_mean_ci`), with a fixed seed so that the same episodes give the same
  interval;
- the success rate (a proportion): the Wilson score interval (:func:`wilson_interval`), which
  behaves at 0 % and 100 % where the normal approximation does not;
- the difference between two policies driven on the same episodes: the paired bootstrap of the
  per-episode differences (:func:`paired_comparison`), which removes the variation between
  episodes that both policies share, with the counts of episodes won, lost and tied.

A difference whose interval contains 0 is not resolved by these episodes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm

LEVEL = 0.95
"""Coverage of every interval."""

RESAMPLES = 10_000
"""Bootstrap resamples."""

SEED = 0
"""Seed of the bootstrap resampling (the same episodes give the same interval)."""


def _values(values: object, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.size == 0:
        raise ValueError(f"{name}: no values")
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: values must be finite, got {array[~np.isfinite(array)][:3]}")
    return array


def _check_level(level: float) -> float:
    if not (isinstance(level, int | float) and 0.0 < level < 1.0):
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    return float(level)


def bootstrap_mean_ci(
    values: object, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = SEED
) -> tuple[float, float]:
    """Return the percentile-bootstrap interval of the mean of ``values``.

    Parameters
    ----------
    values : array_like
        One value per episode (finite).
    level : float
        Coverage, in (0, 1).
    resamples : int
        Bootstrap resamples (at least 1).
    seed : int
        Seed of the resampling.

    Returns
    -------
    (low, high) : tuple of float
        The ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles of the resampled means;
        ``(v, v)`` for a single value.
    """
    array = _values(values, "bootstrap_mean_ci")
    level = _check_level(level)
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples must be a positive integer, got {resamples!r}")
    if array.size == 1:
        return float(array[0]), float(array[0])
    rng = np.random.default_rng(seed)
    means = array[rng.integers(0, array.size, size=(resamples, array.size))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(low), float(high)


def wilson_interval(successes: int, trials: int, level: float = LEVEL) -> tuple[float, float]:
    """Return the Wilson score interval of a proportion, as fractions in [0, 1].

    Parameters
    ----------
    successes : int
        Successful trials, ``0 <= successes <= trials``.
    trials : int
        Trials, at least 1.
    level : float
        Coverage, in (0, 1).

    Returns
    -------
    (low, high) : tuple of float
        ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p`` the observed
        proportion and ``z`` the normal quantile of ``(1 + level) / 2``.
    """
    for name, value in (("successes", successes), ("trials", trials)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ValueError(f"{name} must be an integer, got {value!r}")
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes}/{trials}")
    z = float(norm.ppf((1.0 + _check_level(level)) / 2.0))
    n, p = float(trials), successes / trials
    centre = p + z * z / (2.0 * n)
    spread = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    scale = 1.0 + z * z / n
    return max(0.0, (centre - spread) / scale), min(1.0, (centre + spread) / scale)


def paired_comparison(
    first: object,
    second: object,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = SEED,
    tie: float = 1e-9,
) -> dict:
    """Compare two policies' per-episode scores on the same episodes, in the same order.

    Parameters
    ----------
    first, second : array_like
        Per-episode scores (the same episodes, aligned).
    level, resamples, seed
        As for :func:`bootstrap_mean_ci`.
    tie : float
        Differences within this are ties.

    Returns
    -------
    dict
        ``mean_difference`` (first minus second), ``ci`` (its paired-bootstrap interval),
        ``won`` / ``lost`` / ``tied`` (episodes where first is higher / lower / within
        ``tie``), ``episodes`` and ``resolved`` (whether the interval excludes 0).
    """
    a, b = _values(first, "first"), _values(second, "second")
    if a.shape != b.shape:
        raise ValueError(f"first and second must be aligned, got {a.size} and {b.size} values")
    diff = a - b
    low, high = bootstrap_mean_ci(diff, level, resamples, seed)
    return {
        "mean_difference": float(diff.mean()),
        "ci": [low, high],
        "won": int((diff > tie).sum()),
        "lost": int((diff < -tie).sum()),
        "tied": int((np.abs(diff) <= tie).sum()),
        "episodes": int(diff.size),
        "resolved": bool(low > 0.0 or high < 0.0),
    }
