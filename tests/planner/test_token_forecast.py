"""The guard's forecasts from observation tokens: straight lines, and along observed lanes."""

from __future__ import annotations

import numpy as np
import pytest

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from planner.guard import GuardConfig, guard_control
from planner.token_forecast import constant_velocity, lane_following
from sim.observation import AGENT_FEATURES, LANE_FEATURES

K, M, P = 4, 3, 20


def _agent(x, y, yaw, speed):
    token = np.zeros(len(AGENT_FEATURES))
    values = {
        "x": x,
        "y": y,
        "cos_yaw": np.cos(yaw),
        "sin_yaw": np.sin(yaw),
        "vx": speed * np.cos(yaw),
        "vy": speed * np.sin(yaw),
        "length": 5.0,
        "width": 2.0,
    }
    for name, value in values.items():
        token[AGENT_FEATURES.index(name)] = value
    return token


def _arc_lane(center, radius, start, sweep, points=P):
    """A polyline on a circle, counter-clockwise from angle ``start`` over ``sweep`` [rad]."""
    angles = start + np.linspace(0.0, sweep, points)
    lane = np.zeros((points, len(LANE_FEATURES)))
    lane[:, LANE_FEATURES.index("x")] = center[0] + radius * np.cos(angles)
    lane[:, LANE_FEATURES.index("y")] = center[1] + radius * np.sin(angles)
    lane[:, LANE_FEATURES.index("cos_yaw")] = np.cos(angles + np.pi / 2)
    lane[:, LANE_FEATURES.index("sin_yaw")] = np.sin(angles + np.pi / 2)
    return lane


def _scene(agent_tokens, lane_list):
    agents = np.zeros((K, len(AGENT_FEATURES)))
    mask = np.zeros(K, dtype=bool)
    for k, token in enumerate(agent_tokens):
        agents[k], mask[k] = token, True
    lanes = np.zeros((M, P, len(LANE_FEATURES)))
    lane_mask = np.zeros((M, P), dtype=bool)
    for m, lane in enumerate(lane_list):
        lanes[m, : len(lane)], lane_mask[m, : len(lane)] = lane, True
    return agents, mask, lanes, lane_mask


def test_an_agent_on_a_curved_lane_follows_the_curve():
    # a left turn of 15 m radius about (0, 15): the agent at its start, heading +x at 8 m/s
    radius, speed = 15.0, 8.0
    lane = _arc_lane((0.0, radius), radius, -np.pi / 2, np.pi / 2)
    agents, mask, lanes, lane_mask = _scene([_agent(0.0, 0.0, 0.0, speed)], [lane])
    steps, dt = 10, 0.1
    paths = lane_following(agents, mask, lanes, lane_mask, steps, dt)
    # on the circle (chords of 1.2 m: within 2 cm of it), having swept speed * t / radius
    end = paths.centers[-1, 0]
    assert np.hypot(end[0], end[1] - radius) == pytest.approx(radius, abs=0.05)
    swept = np.arctan2(end[1] - radius, end[0]) + np.pi / 2
    assert swept == pytest.approx(speed * steps * dt / radius, abs=0.02)
    assert np.arctan2(paths.sin[-1, 0], paths.cos[-1, 0]) == pytest.approx(swept, abs=0.05)
    # the straight line leaves the circle: 8 m along the tangent
    straight = constant_velocity(agents, steps, dt)
    np.testing.assert_allclose(straight.centers[-1, 0], [8.0, 0.0], atol=1e-9)


def test_a_lateral_offset_is_kept_and_unmatched_agents_go_straight():
    lane = _arc_lane((0.0, 15.0), 15.0, -np.pi / 2, np.pi / 2)
    offset = _agent(0.0, 1.0, 0.0, 8.0)  # 1 m inside the curve
    opposite = _agent(3.0, 0.0, np.pi, 8.0)  # on the lane, driving against it
    parked = _agent(5.0, 0.5, 0.0, 0.0)
    agents, mask, lanes, lane_mask = _scene([offset, opposite, parked], [lane])
    paths = lane_following(agents, mask, lanes, lane_mask, 10, 0.1)
    end = paths.centers[-1, 0]
    assert np.hypot(end[0], end[1] - 15.0) == pytest.approx(14.0, abs=0.05)
    straight = constant_velocity(agents, 10, 0.1)
    np.testing.assert_allclose(paths.centers[:, 1:3], straight.centers[:, 1:3])


def test_the_lane_forecast_does_not_brake_for_a_car_turning_away():
    # the ego at the origin heading +x at 6 m/s; a car 8 m ahead and 3 m to the left comes
    # across the ego's path at 6 m/s, but its lane turns it (3 m radius) onto the ego's
    # heading ahead of the ego: straight on, it would be hit within the second
    lane = _arc_lane((11.0, 3.0), 3.0, np.pi, np.pi / 2)
    car = _agent(8.0, 3.0, -np.pi / 2, 6.0)
    agents, mask, lanes, lane_mask = _scene([car], [lane])
    actuation, model = ActuationMap(), KinematicBicycle(VehicleParams())
    control = Control(0, 0.3, 0.0)
    braked, reason = guard_control(control, agents, mask, 6.0, GuardConfig(), actuation, model)
    assert reason is not None and braked.brake == 1
    lane_guard = GuardConfig(forecast="lane")
    along = guard_control(
        control, agents, mask, 6.0, lane_guard, actuation, model, (lanes, lane_mask)
    )
    assert along == (control, None)
    with pytest.raises(ValueError, match="needs the observation's lanes"):
        guard_control(control, agents, mask, 6.0, lane_guard, actuation, model)
    with pytest.raises(ValueError, match="forecast"):
        GuardConfig(forecast="bogus")
