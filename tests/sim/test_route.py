"""Route sampling and projection, against highway-env's own lane coordinates."""

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock environments)
import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

from sim.route import Route, lanes_along_path
from sim.scenarios import make_env


@pytest.fixture(scope="module")
def roundabout_network():
    env = gym.make("roundabout-v1")
    network = env.unwrapped.road.network
    env.close()
    return network


@pytest.fixture(scope="module")
def roundabout_route(roundabout_network):
    ring = ("se", "ex", "ee", "nx")
    outer = {(a, b): 1 for a, b in zip(ring[:-1], ring[1:], strict=True)}
    lanes = lanes_along_path(roundabout_network, "ser", "nxr", outer)
    return Route(roundabout_network, lanes)


def test_straight_route_matches_world_x():
    network = RoadNetwork.straight_road_network(3, length=200.0)
    route = Route(network, [("0", "1", 1)], goal_s=150.0)
    assert route.length == pytest.approx(200.0)
    points = np.array([[10.0, 4.0], [55.5, 5.25], [120.0, 2.0]])
    s, lateral = route.project(points)
    np.testing.assert_allclose(s, points[:, 0], atol=1e-9)
    np.testing.assert_allclose(lateral, points[:, 1] - 4.0, atol=1e-9)
    np.testing.assert_allclose(route.speed_limit, 30.0)
    np.testing.assert_allclose(route.width, 4.0)
    assert route.goal_lateral_tolerance == pytest.approx(2.0)


def test_centreline_projects_to_zero_lateral_and_increasing_s(roundabout_route):
    s, lateral = roundabout_route.project(roundabout_route.xy)
    np.testing.assert_allclose(s, roundabout_route.s, atol=1e-9)
    np.testing.assert_allclose(lateral, 0.0, atol=1e-9)
    assert np.all(np.diff(roundabout_route.s) > 0)
    steps = np.linalg.norm(np.diff(roundabout_route.xy, axis=0), axis=1)
    assert steps.max() <= roundabout_route.spacing + 1e-9  # gaps between lanes are bridged


def test_projection_against_per_lane_coordinates(roundabout_network, roundabout_route):
    """Points given in a lane's own frame come back with that lane's coordinates."""
    rng = np.random.default_rng(0)
    for index in roundabout_route.lane_indices:
        lane = roundabout_network.get_lane(index)
        if type(lane).__name__ == "SineLane":
            continue  # its longitudinal coordinate is not an arc length
        start = roundabout_route.s_of_lane(index, 0.0)
        along = rng.uniform(1.0, lane.length - 1.0, size=20)
        offset = rng.uniform(-1.5, 1.5, size=20)
        points = np.array([lane.position(u, d) for u, d in zip(along, offset, strict=True)])
        s, lateral = roundabout_route.project(points)
        direct = np.array([lane.local_coordinates(p) for p in points])
        np.testing.assert_allclose(s - start, direct[:, 0], atol=2e-2)
        np.testing.assert_allclose(lateral, direct[:, 1], atol=2e-2)


def test_points_along_the_route_project_in_order(roundabout_network, roundabout_route):
    points = []
    for index in roundabout_route.lane_indices:
        lane = roundabout_network.get_lane(index)
        points += [lane.position(u, 0.0) for u in np.linspace(0.0, lane.length, 15)]
    s, lateral = roundabout_route.project(np.array(points))
    assert np.all(np.diff(s) >= -1e-9)
    assert np.abs(lateral).max() < 0.05


def test_projection_is_vectorised_and_extends_past_the_ends():
    network = RoadNetwork.straight_road_network(2, length=100.0)
    route = Route(network, [("0", "1", 0)])
    grid = np.stack(np.meshgrid(np.linspace(-20, 130, 4), np.linspace(-1, 1, 3)), axis=-1)
    s, lateral = route.project(grid)
    assert s.shape == lateral.shape == (3, 4)
    np.testing.assert_allclose(s, grid[..., 0], atol=1e-9)
    s_one, _ = route.project([130.0, 0.0])
    assert s_one.shape == () and float(s_one) == pytest.approx(130.0)


def test_lane_change_on_one_road_is_a_smooth_blend():
    env = make_env("merge-onramp-v0")
    env.reset(seed=0)
    route = env.unwrapped.route
    network = env.unwrapped.road.network
    env.close()
    heading_step = np.abs(np.diff(np.unwrap(route.heading)))
    assert heading_step.max() < 0.02
    ramp = network.get_lane(("b", "c", 2))
    main = network.get_lane(("b", "c", 1))
    _, lateral_start = route.project(ramp.position(0.0, 0.0))
    s_end, lateral_end = route.project(main.position(main.length, 0.0))
    assert abs(lateral_start) < 1e-6 and abs(lateral_end) < 1e-6
    assert route.s_of_lane(("c", "d", 1), 0.0) == pytest.approx(float(s_end), abs=1e-6)


def test_s_hint_keeps_the_projection_local():
    network = RoadNetwork.straight_road_network(1, length=100.0)
    route = Route(network, [("0", "1", 0)])
    s, _ = route.project([50.0, 0.0], s_hint=90.0, window=(-5.0, 5.0))
    assert float(s) == pytest.approx(85.0, abs=0.5)  # clamped to the searched stretch


def test_interpolators():
    network = RoadNetwork.straight_road_network(2, length=100.0, speed_limit=20.0)
    route = Route(network, [("0", "1", 1)])
    np.testing.assert_allclose(route.position_at([0.0, 50.0]), [[0.0, 4.0], [50.0, 4.0]])
    np.testing.assert_allclose(route.heading_at(25.0), 0.0)
    np.testing.assert_allclose(route.speed_limit_at([10.0, 90.0]), 20.0)


@pytest.mark.parametrize(
    ("lanes", "kwargs", "message"),
    [
        ([], {}, "at least one"),
        ([("0", "9", 0)], {}, "not in the road network"),
        ([("0", "1", None)], {}, "int lane id"),
        ([("0", "1", 0)], {"goal_s": 500.0}, "goal_s"),
        ([("0", "1", 0)], {"spacing": 0.0}, "spacing"),
        ([("0", "1", 0), ("0", "1", 0)], {}, "repeated"),
    ],
)
def test_invalid_routes(lanes, kwargs, message):
    network = RoadNetwork.straight_road_network(2, length=100.0)
    with pytest.raises(ValueError, match=message):
        Route(network, lanes, **kwargs)


def test_lanes_along_path(roundabout_network):
    lanes = lanes_along_path(roundabout_network, "ser", "exr", {("se", "ex"): 1})
    assert lanes == [
        ("ser", "ses", 0),
        ("ses", "se", 0),
        ("se", "ex", 1),
        ("ex", "exs", 0),
        ("exs", "exr", 0),
    ]
    with pytest.raises(ValueError, match="no path"):
        lanes_along_path(roundabout_network, "ser", "nowhere")
