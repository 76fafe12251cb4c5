"""The batched closed loop: several episodes in lock-step give each episode as it is alone."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import sim.runner
import sim.scenarios
from planner.registry import make_policy
from sim.runner import run_batch, run_episode

EPISODES = [
    ("hydranext/brake-lead-v0", 100_000),
    ("hydranext/signs-yield-v0", 100_001),
    ("hydranext/overtake-slow-v0", 100_002),
    ("hydranext/merge-onramp-v0", 100_003),
    ("hydranext/brake-cut-in-v0", 100_004),
]
CONTROL_TOLERANCE = 1e-5
"""Batched networks sum in another order than a batch of one: float32 rounding, about 2e-7 in
the control tuples; a tuple that crossed a decision boundary would differ by far more."""


@pytest.fixture(autouse=True)
def short_episodes(monkeypatch):
    torch.set_num_threads(1)
    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=3.0)
    )


def _single(name: str) -> list:
    return [run_episode(make_policy(name), s, seed) for s, seed in EPISODES]


@pytest.mark.parametrize("name", ["idm", "lane-pid", "expert"])
def test_rule_based_policies_give_identical_episodes(name):
    alone = _single(name)
    together = dict(run_batch(EPISODES, lambda: make_policy(name), 3))
    assert sorted(together) == list(range(len(EPISODES)))
    for k, result in enumerate(alone):
        other = together[k]
        np.testing.assert_array_equal(result.trace.controls, other.trace.controls)
        np.testing.assert_array_equal(result.trace.states, other.trace.states)
        assert result.metrics == other.metrics


def test_learned_planner_matches_within_float_rounding():
    alone = _single("hydranext")
    together = dict(run_batch(EPISODES, lambda: make_policy("hydranext"), 4))
    for k, result in enumerate(alone):
        other = together[k]
        assert result.trace.controls.shape == other.trace.controls.shape
        np.testing.assert_allclose(
            result.trace.controls, other.trace.controls, rtol=0, atol=CONTROL_TOLERANCE
        )
        assert result.metrics.termination == other.metrics.termination
        assert result.metrics.driving_score == pytest.approx(other.metrics.driving_score, abs=1e-4)


def test_episodes_leave_and_join_and_the_batch_checks_its_size():
    lengths = {}
    for index, result in run_batch(EPISODES, lambda: make_policy("idm"), 2):
        lengths[index] = result.trace.controls.shape[0]
    assert len(lengths) == len(EPISODES)
    with pytest.raises(ValueError, match="batch must be a positive integer, got 0"):
        list(run_batch(EPISODES, lambda: make_policy("idm"), 0))
