"""The guard's forecasts from observation tokens: straight lines, and along observed lanes."""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from dynamics.frames import world_to_ego
from planner.guard import GuardConfig, emergency_brake, guard_control
from planner.refinement import default_models
from planner.token_forecast import (
    constant_velocity,
    lane_following,
    observed_accelerations,
    travelled,
)
from sim.observation import (
    AGENT_FEATURES,
    LANE_FEATURES,
    Observation,
    ObservationBuilder,
    ObservationConfig,
)

K, M, P = 4, 3, 20
ACT, BIKE = default_models()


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
    # (without the crossing check's rear gap, which keeps the ego half a second of the car's
    # travel behind it once it drives ahead: a headway, not what this test is about)
    lane_guard = GuardConfig(forecast="lane", crossing_rear_gap_s=0.0)
    along = guard_control(
        control, agents, mask, 6.0, lane_guard, actuation, model, (lanes, lane_mask)
    )
    assert along == (control, None)
    with pytest.raises(ValueError, match="needs the observation's lanes"):
        guard_control(control, agents, mask, 6.0, lane_guard, actuation, model)
    with pytest.raises(ValueError, match="forecast"):
        GuardConfig(forecast="bogus")


def test_travelled_changes_speed_at_the_rate_and_stops_a_braking_agent():
    t = np.array([0.5, 1.0, 2.0, 3.0])
    got = travelled(np.array([6.0, 10.0, 4.0]), np.array([-6.0, 0.0, 2.0]), t)
    # closed forms: braking from 6 m/s at 6 m/s^2 stops after 1 s and 3 m
    np.testing.assert_allclose(got[:, 0], [2.25, 3.0, 3.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(got[:, 1], 10.0 * t, atol=1e-12)
    np.testing.assert_allclose(got[:, 2], 4.0 * t + t**2, atol=1e-12)
    np.testing.assert_allclose(travelled(np.array([6.0]), None, t)[:, 0], 6.0 * t)


def test_a_braking_agent_is_forecast_to_stop_on_a_straight_line_and_on_its_lane():
    agents, mask, lanes, lane_mask = _scene(
        [_agent(0.0, 0.0, 0.0, 6.0)], [_arc_lane((0.0, 15.0), 15.0, -np.pi / 2, np.pi / 2)]
    )
    still = constant_velocity(agents, 30, 0.1)
    zero = constant_velocity(agents, 30, 0.1, np.zeros(K))
    np.testing.assert_allclose(zero.centers, still.centers, atol=1e-12)
    braking = constant_velocity(agents, 30, 0.1, np.array([-6.0, 0, 0, 0]))
    np.testing.assert_allclose(braking.centers[9:, 0, 0], 3.0, atol=1e-12)  # 3 m, then still
    np.testing.assert_allclose(braking.centers[:, 0, 1], 0.0, atol=1e-12)
    # along the lane: the same 3 m of arc, then it stands
    lane_path = lane_following(
        agents, mask, lanes, lane_mask, 30, 0.1, accelerations=np.array([-6.0, 0, 0, 0])
    )
    stops = lane_path.centers[9:, 0]
    np.testing.assert_allclose(stops, np.broadcast_to(stops[0], stops.shape), atol=1e-9)
    # it followed the curve for those 3 m of arc: on the circle, 3 / 15 rad round
    arc_end = (15.0 * np.sin(0.2), 15.0 - 15.0 * np.cos(0.2))
    np.testing.assert_allclose(lane_path.centers[-1, 0], arc_end, atol=0.05)


def _observation(ego_state, tokens, ids, time):
    agents = np.zeros((K, len(AGENT_FEATURES)))
    mask = np.zeros(K, dtype=bool)
    agent_ids = np.full(K, -1)
    for k, (token, i) in enumerate(zip(tokens, ids, strict=True)):
        agents[k], mask[k], agent_ids[k] = token, True, i
    empty_lanes = np.zeros((M, P, len(LANE_FEATURES)))
    return Observation(
        np.asarray(ego_state, float), np.zeros(3), agents, mask, agent_ids, empty_lanes,
        np.zeros((M, P), bool), np.zeros((1, 2)), time,
    )  # fmt: skip


def _ego_frame_token(world_xy, world_yaw, speed, pose):
    rel = world_to_ego(np.asarray(world_xy, float), pose)
    return _agent(rel[0], rel[1], world_yaw - pose[2], speed)


def test_observed_accelerations_match_agents_by_id_and_position():
    # the ego turns and moves between the two frames; agent 7 brakes from 20 to 19.4 m/s
    pose_then, pose_now = np.array([0.0, 0.0, 0.3]), np.array([2.4, 0.7, 0.35])
    yaw = 0.2
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    start = np.array([30.0, 5.0])
    then = [_ego_frame_token(start, yaw, 20.0, pose_then)]
    now = [_ego_frame_token(start + 0.1 * 20.0 * heading, yaw, 19.4, pose_now)]
    previous = _observation([*pose_then, 24.0], then, [7], 1.0)
    current = _observation([*pose_now, 24.0], now, [7], 1.1)
    accel = observed_accelerations(previous, current)
    np.testing.assert_allclose(accel, [-6.0, 0, 0, 0], atol=1e-9)
    # another id, or the same id on a car elsewhere (the list shifted): no acceleration
    assert not observed_accelerations(
        previous, _observation([*pose_now, 24.0], now, [8], 1.1)
    ).any()
    moved = [_ego_frame_token(start + np.array([0.0, 3.5]), yaw, 19.4, pose_now)]
    assert not observed_accelerations(
        previous, _observation([*pose_now, 24.0], moved, [7], 1.1)
    ).any()
    # clipped to the limit; frames out of order give none
    hard = [_ego_frame_token(start + 2.0 * heading, yaw, 15.0, pose_now)]
    clipped = observed_accelerations(previous, _observation([*pose_now, 24.0], hard, [7], 1.1))
    np.testing.assert_allclose(clipped[0], -10.0)
    assert observed_accelerations(current, previous) is None


def test_observed_accelerations_equal_the_simulators_on_highway_v0():
    env = gym.make(
        "highway-v0",
        config={
            "vehicles_count": 30,
            "action": {"type": "ContinuousAction"},
            "simulation_frequency": 10,
            "policy_frequency": 10,
        },
    )
    env.reset(seed=3)
    road, ego = env.unwrapped.road, env.unwrapped.vehicle
    builder = ObservationBuilder(ObservationConfig(num_agents=16, agent_radius=150.0))
    compared = changing = 0
    previous = builder.build(road, ego, time=0.0)
    for step in range(1, 15):
        env.step(np.zeros(2))
        current = builder.build(road, ego, time=0.1 * step)
        accel = observed_accelerations(previous, current, limit=1e9)
        others = [v for v in road.vehicles if v is not ego]
        seen = set(previous.agent_ids[previous.agent_mask].tolist())
        for k in np.flatnonzero(current.agent_mask):
            if int(current.agent_ids[k]) in seen:
                # the simulator's own: the acceleration its last step applied to that car
                applied = others[current.agent_ids[k]].action["acceleration"]
                assert accel[k] == pytest.approx(applied, abs=1e-6)
                compared += 1
                changing += abs(applied) > 0.1
        previous = current
    env.close()
    assert compared > 90
    assert changing > 20  # cars that do change speed were matched, not only steady ones


def test_the_guard_brakes_earlier_for_a_leader_seen_braking():
    # a leader 12 m ahead at the ego's 25 m/s, braking at 6 m/s^2 (seen over two frames)
    cfg = GuardConfig(agent_braking=True, emergency_horizon_s=3.0)
    agents, mask, _, _ = _scene([_agent(12.0, 0.0, 0.0, 25.0)], [])
    accelerations = np.array([-6.0, 0, 0, 0])
    cruise = Control(0, 0.3, 0.0)
    unseen = guard_control(cruise, agents, mask, 25.0, cfg, ACT, BIKE)
    assert unseen == (cruise, None)  # at a constant speed nothing closes
    control, reason = guard_control(cruise, agents, mask, 25.0, cfg, ACT, BIKE, None, accelerations)
    assert control.brake and "leader 0" in reason
    # and the emergency brake compares the brakes against the braking leader
    assert emergency_brake(Control(1, 0, 0), agents, mask, 25.0, cfg, ACT, BIKE) is None
    why = emergency_brake(Control(1, 0, 0), agents, mask, 25.0, cfg, ACT, BIKE, None, accelerations)
    assert why is not None and "5 m/s^2" in why
    # off, the accelerations are ignored
    off = GuardConfig(agent_braking=False)
    assert guard_control(cruise, agents, mask, 25.0, off, ACT, BIKE, None, accelerations) == (
        cruise,
        None,
    )
    with pytest.raises(ValueError, match="accelerations"):
        guard_control(cruise, agents, mask, 25.0, cfg, ACT, BIKE, None, np.array([np.nan] * K))


def _straight_lane(x0, limit, points=P, spacing=5.0):
    """A polyline along +x from ``x0`` with the speed limit ``limit`` [m/s]."""
    lane = np.zeros((points, len(LANE_FEATURES)))
    lane[:, LANE_FEATURES.index("x")] = x0 + spacing * np.arange(points)
    lane[:, LANE_FEATURES.index("cos_yaw")] = 1.0
    lane[:, LANE_FEATURES.index("speed_limit")] = limit
    return lane


def test_travelled_stops_speeding_up_at_the_top_speed():
    t = np.array([0.5, 1.0, 1.5, 2.0, 3.0])
    got = travelled(np.array([1.0, 12.0, 6.0]), np.array([6.0, 2.0, -6.0]), t, np.full(3, 10.0))
    # closed forms: from 1 m/s at 6 m/s^2 it reaches 10 m/s after 1.5 s and 8.25 m
    expected = np.where(t <= 1.5, t + 3.0 * t**2, 8.25 + 10.0 * (t - 1.5))
    np.testing.assert_allclose(got[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(got[:, 1], 12.0 * t, atol=1e-12)  # above it already: kept
    np.testing.assert_allclose(got[:, 2], np.where(t <= 1.0, 6.0 * t - 3.0 * t**2, 3.0), atol=1e-12)


@pytest.mark.parametrize("x0", [-20.0, 5.0])
def test_a_car_speeding_up_does_so_to_its_lanes_speed_limit(x0):
    # on its lane (x0 = -20) or standing 5 m before the lane token's first point (beyond the
    # match distance: a stop line): 1 m/s, speeding up at 6 m/s^2, the lane's limit 10 m/s
    agents, mask, lanes, lane_mask = _scene(
        [_agent(0.0, 0.0, 0.0, 1.0)], [_straight_lane(x0, 10.0)]
    )
    accel = np.array([6.0, 0.0, 0.0, 0.0])
    t = 0.1 * np.arange(1, 31)
    paths = lane_following(
        agents, mask, lanes, lane_mask, 30, 0.1, accelerations=accel, speed_up=True
    )
    expected = np.where(t <= 1.5, t + 3.0 * t**2, 8.25 + 10.0 * (t - 1.5))
    np.testing.assert_allclose(paths.centers[:, 0, 0], expected, atol=1e-9)
    np.testing.assert_allclose(paths.centers[:, 0, 1], 0.0, atol=1e-9)
    unlimited = lane_following(agents, mask, lanes, lane_mask, 30, 0.1, accelerations=accel)
    np.testing.assert_allclose(unlimited.centers[:, 0, 0], t + 3.0 * t**2, atol=1e-9)
    # only a lane heading the other way: nothing to speed up to, it keeps its speed
    backwards = lanes.copy()
    backwards[..., LANE_FEATURES.index("cos_yaw")] = -1.0
    kept = lane_following(
        agents, mask, backwards, lane_mask, 30, 0.1, accelerations=accel, speed_up=True
    )
    np.testing.assert_allclose(kept.centers[:, 0, 0], t, atol=1e-9)
