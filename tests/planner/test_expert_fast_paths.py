"""The expert's fast paths give the numbers of the straightforward ones, bit for bit."""

import numpy as np
import pytest

from dynamics import KinematicBicycle
from planner.expert import ExpertPolicy, _circle_distance, _circles
from planner.local_path import LocalPath, RouteTables
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.scenarios import make_env


@pytest.fixture(scope="module")
def roundabout():
    env = make_env("hydranext/giveway-roundabout-v0")
    env.reset(seed=100001)
    yield env.unwrapped
    env.close()


def test_pruned_projection_equals_the_exhaustive_one(roundabout):
    route = roundabout.route
    rng = np.random.default_rng(0)
    for start in (-40.0, 0.0, 30.0, route.length - 150.0):
        window = LocalPath(route, start, start + 320.0)
        s = rng.uniform(start - 60.0, start + 380.0, 300)
        points = [
            route.position_at(s)
            + rng.normal(size=(300, 2)) * rng.choice([0.1, 3.0, 40.0], (300, 1)),
            window.xy[rng.integers(0, len(window.xy), 40)],  # on vertices: ties
            rng.uniform(-300.0, 300.0, (40, 2)) + window.xy.mean(axis=0),
        ]
        flat = np.concatenate(points)
        dense = window._nearest_dense(flat)
        pruned = window._nearest_pruned(flat)
        for a, b in zip(dense, pruned, strict=True):
            np.testing.assert_array_equal(a, b)
        s_win, d_win = window.project(flat.reshape(-1, 4, 2))
        assert s_win.shape == d_win.shape == (flat.shape[0] // 4, 4)


def test_route_tables_equal_the_route_methods(roundabout):
    route = roundabout.route
    tables = RouteTables(route)
    s = np.random.default_rng(1).uniform(-10.0, route.length + 10.0, (7, 41))
    for name in ("position_at", "heading_at", "width_at", "speed_limit_at"):
        np.testing.assert_array_equal(getattr(tables, name)(s), getattr(route, name)(s))
        np.testing.assert_array_equal(getattr(tables, name)(12.3), getattr(route, name)(12.3))


def test_constant_speed_limit_is_the_limit_in_force_all_over():
    env = make_env("hydranext/signs-speed-zone-v0")
    env.reset(seed=100000)
    route = env.unwrapped.route
    tables = RouteTables(route)
    assert len(set(route.speed_limit.tolist())) > 1
    for a in np.linspace(-5.0, route.length, 60):
        for b in (a, a + 3.0, a + 40.0, a + 150.0, route.length + 20.0):
            # the limit in force changes only at samples in (a, b]
            inside = route.s[(route.s > a) & (route.s <= b)]
            in_force = route.speed_limit_at(np.concatenate([[a], inside]))
            expected = float(in_force[0]) if (in_force == in_force[0]).all() else None
            assert tables.constant_speed_limit(a, b) == expected
    env.close()


def test_planar_euler_step_equals_the_bicycle_step():
    model = KinematicBicycle()
    rng = np.random.default_rng(2)
    state = np.column_stack(
        [
            rng.normal(size=50) * 50,
            rng.normal(size=50) * 50,
            rng.uniform(-3, 3, 50),
            rng.uniform(-1, 45, 50),
        ]
    )
    accel, wheel = rng.uniform(-5, 3, 50), rng.uniform(-0.7, 0.7, 50)
    expected = model.step(state, accel, wheel, 0.1)
    pos, yaw, v = model.euler_step_planar(
        state[:, :2].T.copy(), state[:, 2], state[:, 3], accel, wheel, 0.1
    )
    np.testing.assert_array_equal(np.column_stack([pos.T, yaw, v]), expected)
    inside = np.abs(state[:, 3]) < 30.0
    pos, yaw, v = model.euler_step_planar(
        state[inside, :2].T.copy(),
        state[inside, 2],
        state[inside, 3],
        accel[inside],
        wheel[inside],
        0.1,
        False,
    )
    np.testing.assert_array_equal(np.column_stack([pos.T, yaw, v]), expected[inside])


def test_batched_tracking_and_circles_equal_the_state_form(roundabout):
    expert = ExpertPolicy()
    context = EpisodeContext("g", roundabout.route, 0.1, 100001, env=roundabout)
    expert.reset(context)
    obs = ObservationBuilder().build(roundabout.road, roundabout.ego, roundabout.route)
    expert.act(obs, context)
    reference = expert.last.reference
    state = obs.ego_state
    np.testing.assert_array_equal(expert.last.rollout, expert._track_batch(state, reference))
    np.testing.assert_array_equal(
        expert._track_batch(state, reference), expert._track_batch_states(state, reference)
    )
    rollout = expert.last.rollout
    a = _circles(rollout[..., :2], rollout[..., 2], np.full(rollout.shape[:2], 5.0))
    b = _circles(rollout[::-1, :, :2] + 1.5, rollout[::-1, :, 2], np.full(rollout.shape[:2], 4.0))
    expected = np.sqrt(((a[:, :, :, None, :] - b[:, :, None, :, :]) ** 2).sum(-1)).min(
        axis=(-1, -2)
    )
    np.testing.assert_array_equal(_circle_distance(a, b), expected)
