"""The privileged expert on real scenarios."""

import numpy as np

from planner.expert import ExpertPolicy
from planner.registry import POLICY_NAMES, make_policy
from sim.runner import run_episode


def test_expert_passes_the_stalled_car_and_returns_to_its_lane():
    result = run_episode(make_policy("expert"), "hydranext/overtake-stalled-v0", 100000)
    assert result.metrics.termination == "arrived"
    assert result.metrics.success
    ys = result.trace.states[:, 1]
    # it left the route lane to pass, and finished back in it
    assert np.abs(ys - ys[0]).max() > 3.0
    assert abs(ys[-1] - ys[0]) < 0.5


def test_expert_brakes_for_a_hard_braking_lead():
    result = run_episode(make_policy("expert"), "hydranext/brake-lead-v0", 100001)
    assert result.metrics.termination == "arrived"
    assert (result.trace.controls[:, 0] == 1).any()  # it used the brake


def test_proposals_are_consistent_and_deterministic():
    from sim.observation import ObservationBuilder
    from sim.policy import EpisodeContext
    from sim.scenarios import make_env

    plans = []
    for _ in range(2):
        env = make_env("hydranext/merge-ramp-cut-in-v0")
        env.reset(seed=100002)
        core = env.unwrapped
        expert = ExpertPolicy()
        context = EpisodeContext("m", core.route, 0.1, 100002, env=core)
        expert.reset(context)
        obs = ObservationBuilder().build(core.road, core.ego, core.route)
        out = expert.act(obs, context)
        plans.append((expert.last, out))
        env.close()
    (a, out_a), (b, out_b) = plans
    n = len(a.profiles)
    assert a.reference.shape == a.rollout.shape == (n, 41, 4)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert out_a.control == out_b.control
    assert 0 <= a.best < n and a.scores[a.best] == a.scores.max()
    # the rollouts start at the ego's state
    np.testing.assert_allclose(a.rollout[:, 0], np.broadcast_to(obs.ego_state, (n, 4)))


def test_policy_registry_names():
    assert {"idm", "lane-pid", "lane-lqr", "lane-mpc", "expert"} <= set(POLICY_NAMES)
