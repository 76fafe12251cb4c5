"""Forecasts, lane geometry and the local route window against highway-env's own methods."""

import numpy as np
import pytest

from planner.forecast import forecast_agents, lane_poses
from planner.local_path import LocalPath
from sim.scenarios import make_env

SCENARIOS = [
    "hydranext/merge-onramp-v0",
    "hydranext/giveway-roundabout-v0",
    "hydranext/giveway-left-turn-v0",
]


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_vectorised_lane_poses_equal_lane_methods(scenario):
    env = make_env(scenario)
    env.reset(seed=100000)
    for lane in env.unwrapped.road.network.lanes_list():
        s = np.linspace(0.0, lane.length, 9)
        d = np.linspace(-1.5, 1.5, 9)
        pos, head = lane_poses(lane, s, d)
        expected = np.array([lane.position(a, b) for a, b in zip(s, d, strict=True)])
        np.testing.assert_allclose(pos, expected, atol=1e-9)
        np.testing.assert_allclose(head, [lane.heading_at(a) for a in s], atol=1e-9)
    env.close()


def test_forecast_of_a_cruising_vehicle_matches_the_simulator():
    env = make_env("hydranext/overtake-slow-v0")
    env.reset(seed=100000)
    core = env.unwrapped
    forecast = forecast_agents(core.road, core.ego, horizon_s=2.0, dt=0.1)
    # the slow car ahead cruises on a straight lane: the forecast is where it will be
    slow = min(
        (v for v in core.road.vehicles if v is not core.ego),
        key=lambda v: abs(v.position[1] - core.ego.position[1]) + 1e-3 * v.position[0],
    )
    index = [i for i, p in enumerate(forecast.positions[:, 0]) if np.allclose(p, slow.position)]
    assert index, "the slow vehicle is forecast"
    for _ in range(20):
        env.step(np.zeros(2))
    np.testing.assert_allclose(forecast.positions[index[0], -1], slow.position, atol=0.5)
    assert forecast.speeds.shape == forecast.headings.shape
    env.close()


def test_local_path_projection_matches_route_projection():
    env = make_env("hydranext/giveway-roundabout-v0")
    env.reset(seed=100001)
    route = env.unwrapped.route
    window = LocalPath(route, 10.0, 90.0, spacing=0.5)
    rng = np.random.default_rng(0)
    s_true = rng.uniform(20.0, 80.0, 50)
    heading = route.heading_at(s_true)
    lateral = rng.uniform(-1.5, 1.5, 50)
    pts = route.position_at(s_true) + lateral[:, None] * np.column_stack(
        [-np.sin(heading), np.cos(heading)]
    )
    s_local, d_local = window.project(pts)
    s_route, d_route = route.project(pts, s_hint=s_true)
    np.testing.assert_allclose(s_local, s_route, atol=0.3)
    np.testing.assert_allclose(d_local, d_route, atol=0.05)
    with pytest.raises(ValueError, match="s_to"):
        LocalPath(route, 10.0, 5.0)
    env.close()
