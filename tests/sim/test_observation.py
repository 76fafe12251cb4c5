"""The vectorised observation builder against direct per-object computations."""

import math

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest

from dynamics.frames import ego_to_world, world_to_ego
from sim.observation import AGENT_FEATURES, ObservationBuilder, ObservationConfig


@pytest.fixture(scope="module")
def highway():
    env = gym.make(
        "highway-v0", config={"vehicles_count": 50, "action": {"type": "ContinuousAction"}}
    )
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(2))
    yield env.unwrapped
    env.close()


def test_frames_are_rotations_and_inverse():
    pose = np.array([3.0, -2.0, 0.7])
    pts = np.random.default_rng(0).normal(size=(5, 2)) * 10
    ego = world_to_ego(pts, pose)
    np.testing.assert_allclose(ego_to_world(ego, pose), pts, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(ego - world_to_ego(pose[:2], pose), axis=1),
        np.linalg.norm(pts - pose[:2], axis=1),
        atol=1e-12,
    )
    # a point ahead along the heading is at +x; a point to the heading's right (+y) is at +y
    ahead = pose[:2] + 2 * np.array([math.cos(0.7), math.sin(0.7)])
    right = pose[:2] + 2 * np.array([-math.sin(0.7), math.cos(0.7)])
    np.testing.assert_allclose(world_to_ego(ahead, pose), [2, 0], atol=1e-12)
    np.testing.assert_allclose(world_to_ego(right, pose), [0, 2], atol=1e-12)


def test_agents_match_direct_computation(highway):
    builder = ObservationBuilder(ObservationConfig(num_agents=8, agent_radius=200.0))
    ego = highway.vehicle
    obs = builder.build(highway.road, ego)
    others = [v for v in highway.road.vehicles if v is not ego]
    dists = [np.linalg.norm(v.position - ego.position) for v in others]
    nearest = [others[i] for i in np.argsort(dists)[:8]]
    assert obs.agent_mask.sum() == min(8, len(others))
    for row, v in zip(obs.agents, nearest, strict=True):
        dx, dy = v.position - ego.position
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        dyaw = v.heading - ego.heading
        expected = [
            c * dx + s * dy,
            -s * dx + c * dy,
            math.cos(dyaw),
            math.sin(dyaw),
            v.speed * math.cos(dyaw),
            v.speed * math.sin(dyaw),
            v.LENGTH,
            v.WIDTH,
            0.0,
        ]
        np.testing.assert_allclose(row, expected, atol=1e-9)
    assert len(AGENT_FEATURES) == obs.agents.shape[1]


def test_lane_points_lie_on_their_lanes(highway):
    builder = ObservationBuilder()
    ego = highway.vehicle
    obs = builder.build(highway.road, ego)
    pose = np.array([*ego.position, ego.heading])
    pts = ego_to_world(obs.lanes[..., :2][obs.lane_mask], pose)
    assert len(pts) > 0
    for p in pts[::7]:
        lane = highway.road.network.get_lane(highway.road.network.get_closest_lane_index(p))
        _, lat = lane.local_coordinates(p)
        assert abs(lat) < 1e-6


def test_masked_rows_are_zero_and_config_is_validated(highway):
    builder = ObservationBuilder(ObservationConfig(num_agents=60, agent_radius=30.0))
    obs = builder.build(highway.road, highway.vehicle)
    assert not obs.agents[~obs.agent_mask].any()
    assert (obs.agent_ids[~obs.agent_mask] == -1).all()
    with pytest.raises(ValueError, match="num_agents"):
        ObservationConfig(num_agents=0)
    with pytest.raises(ValueError, match="lane_behind_points"):
        ObservationConfig(lane_points=4, lane_behind_points=4)
