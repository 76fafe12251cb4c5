"""The baseline policies: highway-env's IDM/MOBIL ego and the constant-speed follower."""

import numpy as np
import pytest

from planner.idm import ConstantSpeedPolicy, IDMEgoPolicy
from sim.scenarios import make_env


def _episode(scenario_id, seed, policy, steps=400):
    env = make_env(scenario_id)
    env.reset(seed=seed)
    policy.reset(env)
    actions, lanes, info = [], [], {}
    for _ in range(steps):
        vehicles = list(env.unwrapped.road.vehicles)
        action = policy.act(env)
        assert env.unwrapped.road.vehicles == vehicles  # the shadow was swapped back out
        actions.append(action)
        _, _, terminated, truncated, info = env.step(action)
        lanes.append(env.unwrapped.ego.lane_index[2])
        if terminated or truncated:
            break
    env.close()
    info["lanes"] = lanes
    return np.array(actions), info


def test_idm_ego_drives_the_route_and_stays_in_the_action_box():
    actions, info = _episode("brake-lead-v0", 100_000, IDMEgoPolicy())
    assert info["termination"] == "arrived"
    assert actions.shape[1] == 2 and np.abs(actions).max() <= 1.0
    assert actions[:, 0].min() < -0.5  # it braked hard for the lead


def test_idm_ego_returns_to_its_lane_after_overtaking():
    _, info = _episode("overtake-slow-v0", 100_000, IDMEgoPolicy())
    assert info["termination"] == "arrived"
    assert 0 in info["lanes"] and info["lanes"][-1] == 1


def test_idm_ego_is_deterministic_and_does_not_touch_the_env_random_stream():
    first, _ = _episode("giveway-left-turn-v0", 100_003, IDMEgoPolicy(), steps=60)
    second, _ = _episode("giveway-left-turn-v0", 100_003, IDMEgoPolicy(), steps=60)
    np.testing.assert_array_equal(first, second)


def test_constant_speed_follower_hits_the_braking_lead():
    actions, info = _episode("brake-lead-v0", 100_000, ConstantSpeedPolicy())
    assert info["termination"] == "crashed"
    np.testing.assert_allclose(actions[:, 0], 0.0)


def test_policies_need_a_reset():
    env = make_env("brake-lead-v0")
    env.reset(seed=0)
    for policy in (IDMEgoPolicy(), ConstantSpeedPolicy()):
        with pytest.raises(RuntimeError, match="reset"):
            policy.act(env)
    env.close()
