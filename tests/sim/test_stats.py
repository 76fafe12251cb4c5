"""Confidence intervals against hand computations and independent approximations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.metrics import EpisodeMetrics, aggregate
from sim.stats import bootstrap_mean_ci, paired_comparison, wilson_interval


def test_wilson_interval_matches_the_hand_computation():
    # 8 of 10 at 95 %: z = 1.959964, centre 0.99207, spread 0.31362, scale 1.38415
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.49016, abs=1e-4) and high == pytest.approx(0.94331, abs=1e-4)
    # the closed form at the edges: 0 of n gives [0, z^2 / (n + z^2)]
    z2 = 1.959964**2
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)), abs=1e-6)
    assert wilson_interval(20, 20) == pytest.approx((20 / (20 + z2), 1.0), abs=1e-6)


def test_bootstrap_interval_of_two_values_is_their_range():
    # resampled means of [0, 100] are 0, 50, 100 with probabilities 1/4, 1/2, 1/4
    assert bootstrap_mean_ci([0.0, 100.0]) == (0.0, 100.0)
    assert bootstrap_mean_ci([42.0]) == (42.0, 42.0)


def test_bootstrap_interval_agrees_with_the_normal_approximation():
    values = np.random.default_rng(3).normal(80.0, 15.0, size=400)
    low, high = bootstrap_mean_ci(values)
    half = 1.959964 * values.std(ddof=1) / math.sqrt(values.size)
    assert (high - low) / 2 == pytest.approx(half, rel=0.08)
    assert low < values.mean() < high
    assert bootstrap_mean_ci(values) == (low, high)  # seeded: the same episodes, the same CI


def test_paired_comparison_counts_and_resolves():
    first = np.array([90.0, 80.0, 70.0, 60.0])
    shifted = paired_comparison(first, first - 2.0)
    assert shifted["mean_difference"] == pytest.approx(2.0)
    assert shifted["ci"] == pytest.approx([2.0, 2.0]) and shifted["resolved"]
    assert (shifted["won"], shifted["lost"], shifted["tied"]) == (4, 0, 0)
    mixed = paired_comparison([10.0, 0.0, 5.0], [0.0, 10.0, 5.0])
    assert (mixed["won"], mixed["lost"], mixed["tied"], mixed["episodes"]) == (1, 1, 1, 3)
    assert mixed["mean_difference"] == 0.0 and not mixed["resolved"]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: bootstrap_mean_ci([]), "no values"),
        (lambda: bootstrap_mean_ci([1.0, math.nan]), "finite"),
        (lambda: bootstrap_mean_ci([1.0], level=1.5), "level"),
        (lambda: wilson_interval(3, 2), "successes <= trials"),
        (lambda: paired_comparison([1.0, 2.0], [1.0]), "aligned"),
    ],
)
def test_bad_input_is_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def _episode(group: str, ds: float, success: bool) -> EpisodeMetrics:
    return EpisodeMetrics(
        scenario_id=f"hydranext/{group}",
        group=group,
        policy="p",
        seed=0,
        route_completion=100.0,
        penalty=ds / 100.0,
        driving_score=ds,
        success=success,
        efficiency=100.0,
        comfort=1.0,
        termination="arrived",
        infractions=[],
        steps=100,
    )


def test_aggregate_reports_intervals_per_policy_and_group():
    episodes = [_episode("merging", 100.0, True)] * 8 + [_episode("give_way", 60.0, False)] * 2
    res = aggregate(episodes)
    assert res["success_rate"] == 80.0
    assert res["success_rate_ci"] == pytest.approx([49.016, 94.331], abs=1e-2)
    low, high = res["driving_score_ci"]
    assert low <= res["driving_score"] == 92.0 <= high
    merging, give_way = res["groups"]["merging"], res["groups"]["give_way"]
    assert merging["driving_score_ci"] == [100.0, 100.0] and merging["episodes"] == 8
    assert give_way["success_rate"] == 0.0 and give_way["success_rate_ci"][0] == 0.0
