"""The TCP waypoint PID."""

import math

import numpy as np
import pytest

from bench.trackers import SCENARIOS, run_closed_loop, summarise
from controllers.base import ReferenceTrajectory
from controllers.pid import PIDConfig, PIDTracker, WindowPID
from dynamics import VehicleParams
from dynamics.frames import world_to_ego


def test_window_pid_matches_hand_computation():
    pid = WindowPID(2.0, 0.5, 1.0, window=4)
    errors = [1.0, 3.0, -2.0, 0.5, 4.0]
    window = [0.0] * 4
    for e in errors:
        window = (window + [e])[-4:]
        expected = 2.0 * e + 0.5 * np.mean(window) + 1.0 * (window[-1] - window[-2])
        assert pid.step(e) == pytest.approx(expected)
    pid.reset()
    assert pid.step(0.0) == 0.0


def _straight_waypoints(speed: float, lateral: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 7)
    return np.column_stack([speed * t, np.full(6, lateral)])


def test_cruise_steers_straight_and_keeps_throttle():
    pid = PIDTracker()
    control = pid.control_from_waypoints(_straight_waypoints(20.0), speed=19.5)
    assert control.brake == 0
    assert control.steer == 0.0
    # deficit 0.5 clipped to 0.25: kp * 0.25 + ki * mean(window) + kd * 0.25, capped at 0.75
    assert control.throttle == pytest.approx(min(0.75, 5 * 0.25 + 0.5 * 0.25 / 40 + 1.0 * 0.25))


def test_brakes_for_stop_and_overspeed():
    pid = PIDTracker()
    assert pid.control_from_waypoints(np.zeros((6, 2)), speed=5.0).brake == 1
    assert pid.control_from_waypoints(_straight_waypoints(10.0), speed=11.5).brake == 1
    assert pid.control_from_waypoints(_straight_waypoints(10.0), speed=10.5).brake == 0


def test_steers_towards_positive_y():
    pid = PIDTracker()
    assert pid.control_from_waypoints(_straight_waypoints(8.0, lateral=1.0), 8.0).steer > 0
    pid.reset()
    assert pid.control_from_waypoints(_straight_waypoints(8.0, lateral=-1.0), 8.0).steer < 0


def test_steer_is_read_as_a_fixed_wheel_angle_fraction():
    pid = PIDTracker()
    for speed in (5.0, 25.0):
        pid.reset()
        waypoints = _straight_waypoints(speed, lateral=0.5)
        control = pid.control_from_waypoints(waypoints, speed)
        aim = waypoints[0]
        angle = math.atan2(aim[1], aim[0]) / (math.pi / 2)
        # first call: P term plus the window mean (1/40 of it) plus the first difference
        pid_out = 0.75 * angle + 0.75 * angle / 40 + 0.3 * angle
        wheel = pid_out * math.pi / 4
        assert control.steer == pytest.approx(wheel / pid.actuation.wheel_angle_budget(speed))


def test_ego_frame_is_a_rotation():
    pose = np.array([10.0, 5.0, math.pi / 2])
    # a point 3 m ahead of a car facing +y lies at ego (3, 0); 2 m towards world -x is ego +y
    np.testing.assert_allclose(world_to_ego([[10.0, 8.0]], pose), [[3.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(world_to_ego([[8.0, 5.0]], pose), [[0.0, 2.0]], atol=1e-12)


def test_track_reads_waypoints_from_reference():
    pid = PIDTracker()
    times = np.arange(0, 4.01, 0.1)
    states = np.column_stack(
        [20 * times, np.zeros_like(times), np.zeros_like(times), np.full_like(times, 20.0)]
    )
    out = pid.track(np.array([0, 0, 0, 20.0]), ReferenceTrajectory.from_states(times, states))
    assert out.control is not None and out.control.brake == 0
    assert out.wheel_angle == 0.0
    assert out.status.success and out.status.solve_time_s > 0


def test_closed_loop_lane_change_and_s_curve():
    params = VehicleParams.highway_env()
    by_name = {s.name: s for s in SCENARIOS}
    lane_change = summarise(run_closed_loop(PIDTracker(), by_name["lane_change"], params))
    # measured 0.062 m mean, 0.186 m max with the published gains
    assert lane_change["lateral_error_mean_m"] < 0.08
    assert lane_change["lateral_error_max_m"] < 0.25
    s_curve = summarise(run_closed_loop(PIDTracker(), by_name["s_curve"], params))
    assert s_curve["lateral_error_max_m"] < 0.4


@pytest.mark.parametrize(("field", "value"), [("aim_distance", 0.0), ("turn_kp", float("nan"))])
def test_bad_config_is_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        PIDConfig(**{field: value})
