"""The numpy bicycle against highway-env's own ego vehicle."""

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
import pytest

from dynamics import ActuationMap, KinematicBicycle, VehicleParams


def _ego_state(vehicle) -> np.ndarray:
    return np.array([*vehicle.position, vehicle.heading, vehicle.speed], dtype=float)


@pytest.mark.parametrize("sim_freq", [10, 20])
def test_bicycle_reproduces_highway_env_ego(sim_freq):
    env = gym.make(
        "highway-v0",
        config={
            "action": {"type": "ContinuousAction"},
            "vehicles_count": 0,
            "simulation_frequency": sim_freq,
            "policy_frequency": 10,
            "duration": 100,
        },
    )
    env.reset(seed=3)
    ego = env.unwrapped.vehicle
    rng = np.random.default_rng(0)
    model = KinematicBicycle(VehicleParams.highway_env())
    substeps = sim_freq // 10
    dt = 1.0 / sim_freq

    trace = [_ego_state(ego)]
    applied = []
    for _ in range(200):
        action = rng.uniform(-1.0, 1.0, size=2) * np.array([1.0, 0.2])
        _, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
        applied.append((ego.action["acceleration"], ego.action["steering"]))
        trace.append(_ego_state(ego))
    trace = np.array(trace)
    env.close()

    # One policy step at a time, from the simulator's state, with its applied action.
    for k, (accel, steer) in enumerate(applied):
        state = trace[k]
        for _ in range(substeps):
            state = model.step(state, accel, steer, dt)
        np.testing.assert_allclose(state, trace[k + 1], rtol=0, atol=1e-9)

    # The whole episode open loop: the same numbers, no drift.
    controls = np.repeat(np.array(applied), substeps, axis=0)
    rollout = model.rollout(trace[0], controls, dt)
    np.testing.assert_allclose(rollout[::substeps], trace, rtol=0, atol=1e-9)


def test_actuation_env_action_matches_continuous_action():
    env = gym.make("highway-v0", config={"action": {"type": "ContinuousAction"}})
    env.reset(seed=0)
    action_type = env.unwrapped.action_type
    amap = ActuationMap(VehicleParams.highway_env())
    rng = np.random.default_rng(1)
    for _ in range(50):
        accel = rng.uniform(-5, 5)
        wheel = rng.uniform(-np.pi / 4, np.pi / 4)
        action = amap.to_env_action(accel, wheel)
        applied = action_type.get_action(action)
        assert applied["acceleration"] == pytest.approx(accel, abs=1e-12)
        assert applied["steering"] == pytest.approx(wheel, abs=1e-12)
        np.testing.assert_allclose(amap.from_env_action(action), [accel, wheel], atol=1e-12)
    env.close()
