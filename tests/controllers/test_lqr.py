"""LQR trackers: Riccati against control.dlqr / scipy DARE, error model against the bicycle,
and closed-loop tracking of a lane change, an S-curve and a stop on the kinematic bicycle."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from controllers.base import ReferenceTrajectory
from controllers.lqr import (
    InfiniteHorizonLQRTracker,
    LQRTracker,
    lateral_error_model,
    riccati_recursion,
)
from dynamics import KinematicBicycle, VehicleParams

DT = 0.1
Q_LAT = np.diag([1.0, 10.0, 0.0])
TRACKERS = (LQRTracker, InfiniteHorizonLQRTracker)


# ---------------------------------------------------------------------------- references
def _resample(t, x, y, speed=None):
    """Reference states at DT from a dense path (yaw = path tangent)."""
    vx, vy = np.gradient(x, t), np.gradient(y, t)
    yaw = np.unwrap(np.arctan2(vy, vx))
    v = np.hypot(vx, vy) if speed is None else speed
    idx = np.arange(0, t.size, int(round(DT / (t[1] - t[0]))))
    return t[idx], np.column_stack([x[idx], y[idx], yaw[idx], np.broadcast_to(v, t.shape)[idx]])


def lane_change(v=25.0, width=3.5, duration=4.0, start=1.0, total=15.0):
    t = np.arange(0.0, total, 0.01)
    u = np.clip((t - start) / duration, 0.0, 1.0)
    return _resample(t, v * t, width * (10 * u**3 - 15 * u**4 + 6 * u**5))


def s_curve(v=15.0, kappa_max=0.015, length=150.0, start=20.0, total=19.0):
    """Two opposite arcs (sinusoidal curvature): peak lateral acceleration v^2 kappa = 3.4."""
    t = np.arange(0.0, total, 0.01)
    ds = v * 0.01
    s = v * t
    inside = (s > start) & (s < start + length)
    kappa = np.where(inside, kappa_max * np.sin(2 * np.pi * (s - start) / length), 0.0)
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (theta[1:] + theta[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    return _resample(t, x, y, speed=v)


def stop(v0=20.0, decel=3.0, start=1.0, total=17.0):
    t = np.arange(0.0, total, 0.01)
    v = np.clip(v0 - decel * np.clip(t - start, 0.0, None), 0.0, None)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.01)])
    idx = np.arange(0, t.size, 10)
    zeros = np.zeros(idx.size)
    return t[idx], np.column_stack([x[idx], zeros, zeros, v[idx]])


def closed_loop(tracker, times, states, duration, offset=(0.0, 0.0), window=31):
    """Track a global reference on the Euler bicycle; the tracker sees a 3 s window from now."""
    model = KinematicBicycle(tracker.params)
    full = ReferenceTrajectory.from_states(times, states)
    state = states[0].copy()
    state[1] += offset[0]
    state[2] += offset[1]
    tracker.reset()
    lateral, speed_err, position, accel, wheel = [], [], [], [], []
    for i in range(int(round(duration / DT))):
        ref = ReferenceTrajectory.from_states(
            times[i : i + window] - times[i], states[i : i + window]
        )
        out = tracker.track(state, ref)
        accel.append(out.accel)
        wheel.append(out.wheel_angle)
        state = model.step(state, out.accel, out.wheel_angle, DT)
        _, e, _ = full.project(state[:2])
        lateral.append(e)
        speed_err.append(state[3] - states[i + 1, 3])
        position.append(np.hypot(*(state[:2] - states[i + 1, :2])))
    return {
        "lateral": np.array(lateral),
        "speed": np.array(speed_err),
        "position": np.array(position),
        "accel": np.array(accel),
        "wheel": np.array(wheel),
        "final": state,
        "full": full,
    }


# ---------------------------------------------------------------------------- Riccati
@pytest.mark.parametrize("speed", [2.0, 10.0, 25.0, 38.0])
def test_long_horizon_riccati_converges_to_dlqr_and_dare(speed):
    A, B, g = lateral_error_model(speed, 0.0, DT)
    assert_allclose(g, 0.0, atol=1e-15)
    horizon = 600
    K, P0 = riccati_recursion(np.repeat(A, horizon, 0), np.repeat(B, horizon, 0), Q_LAT, 1.0)
    K_dlqr, S_dlqr, _ = control.dlqr(A[0], B[0][:, None], Q_LAT, np.eye(1))
    P_dare = scipy.linalg.solve_discrete_are(A[0], B[0][:, None], Q_LAT, np.eye(1))
    # Stated tolerance: relative 1e-8 once the horizon is long against the closed-loop time
    # constants (at 2 m/s they are the slowest; 600 steps = 60 s is ample).
    assert_allclose(K[0], np.ravel(K_dlqr), rtol=1e-8, atol=1e-10)
    assert_allclose(P0, P_dare, rtol=1e-8, atol=1e-8)
    assert_allclose(S_dlqr, P_dare, rtol=1e-8, atol=1e-8)
    # The gap shrinks monotonically with the horizon; at nuPlan's 10 steps it is 0.2 % of the
    # gain at 38 m/s but 32 % at 2 m/s (slow lateral dynamics): a genuinely finite horizon.
    gaps = [
        np.abs(riccati_recursion(A.repeat(n, 0), B.repeat(n, 0), Q_LAT, 1.0)[0][0] - K[0]).max()
        for n in (5, 10, 20, 40)
    ]
    assert np.all(np.diff(gaps) < 0)
    if speed == 2.0:
        assert gaps[1] > 0.2 * np.abs(K[0]).max()


def test_riccati_matches_brute_force_least_squares():
    """Finite-horizon optimum from the batch (condensed) least-squares problem."""
    rng = np.random.default_rng(3)
    n_steps = 6
    speeds = rng.uniform(5.0, 30.0, n_steps)
    kappa = rng.uniform(-0.02, 0.02, n_steps)
    A, B, _ = lateral_error_model(speeds, kappa, DT)
    x0 = np.array([0.7, -0.05, 0.02])
    K, _ = riccati_recursion(A, B, Q_LAT, 2.0)
    # x_k = Phi_k x0 + Gamma_k u; minimise sum x'Qx + 2 u'u + x_N'Q x_N.
    phi = [np.eye(3)]
    gamma = [np.zeros((3, n_steps))]
    for k in range(n_steps):
        phi.append(A[k] @ phi[-1])
        gk = A[k] @ gamma[-1]
        gk[:, k] += B[k]
        gamma.append(gk)
    sqrt_q = np.sqrt(np.diag(Q_LAT))
    rows = [sqrt_q[:, None] * gamma[k] for k in range(n_steps + 1)]
    rhs = [-sqrt_q * (phi[k] @ x0) for k in range(n_steps + 1)]
    rows.append(math.sqrt(2.0) * np.eye(n_steps))
    rhs.append(np.zeros(n_steps))
    u_star = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    assert_allclose(-K[0] @ x0, u_star[0], rtol=1e-9, atol=1e-12)


def test_tracker_scalar_recursion_equals_dense_recursion():
    rng = np.random.default_rng(0)
    tracker = LQRTracker()
    speeds = rng.uniform(0.5, 35.0, 10)
    kappa = rng.uniform(-0.05, 0.05, 10)
    gains = tracker.lateral_gains(speeds, kappa)
    next_kappa = np.append(kappa[1:], kappa[-1])
    A, B, g = lateral_error_model(speeds, kappa, DT, next_curvature=next_kappa)
    A_aug = np.zeros((10, 4, 4))
    A_aug[:, :3, :3] = A
    A_aug[:, :3, 3] = g
    A_aug[:, 3, 3] = 1.0
    B_aug = np.concatenate([B, np.zeros((10, 1))], axis=1)
    Q_aug = np.zeros((4, 4))
    Q_aug[:3, :3] = Q_LAT
    dense, _ = riccati_recursion(A_aug, B_aug, Q_aug, 1.0)
    assert_allclose(gains, dense, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------- error model
def _error_step(state0_err, u, speed, model):
    """One Euler bicycle step from error coordinates on the straight path y = 0, heading +x."""
    e, psi, delta = state0_err
    applied = delta + DT * u
    nxt = model.step(np.array([0.0, e, psi, speed]), 0.0, applied, DT)
    return np.array([nxt[1], nxt[2], applied])


@pytest.mark.parametrize("speed", [3.0, 25.0])
def test_error_model_is_the_bicycle_linearisation(speed):
    model = KinematicBicycle()
    A, B, _ = lateral_error_model(speed, 0.0, DT)
    h = 1e-6
    jac = np.zeros((3, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = h
        plus = _error_step(d[:3], d[3], speed, model)
        minus = _error_step(-d[:3], -d[3], speed, model)
        jac[:, j] = (plus - minus) / (2 * h)
    assert_allclose(A[0], jac[:, :3], rtol=1e-6, atol=1e-9)
    assert_allclose(B[0], jac[:, 3], rtol=1e-6, atol=1e-12)


def test_error_model_steady_state_on_a_circle():
    """On a circle the bicycle's steady wheel angle is a fixed point of the affine model."""
    params = VehicleParams()
    kappa, speed = 0.02, 12.0
    A, B, g = lateral_error_model(speed, kappa, DT, params)
    b_ref = math.asin(params.rear_to_cg * kappa)
    delta_ref = math.atan(math.tan(b_ref) / params.lr_ratio)
    x_ref = np.array([0.0, 0.0, delta_ref])
    assert_allclose(A[0] @ x_ref + g[0], x_ref, atol=1e-14)
    # ... and that wheel angle does drive the bicycle round a circle of radius 1 / kappa.
    yaw_rate = speed * math.sin(math.atan(params.lr_ratio * math.tan(delta_ref)))
    assert yaw_rate / params.rear_to_cg == pytest.approx(speed * kappa, rel=1e-12)


# ---------------------------------------------------------------------------- longitudinal
def test_longitudinal_command_is_the_one_step_lqr():
    tracker = LQRTracker()
    b = tracker.tracking_horizon * DT
    v, v_ref = 18.0, 20.0
    # argmin_a 10 (v + b a - v_ref)^2 + 1 a^2, by least squares.
    lhs = np.array([[math.sqrt(10.0) * b], [1.0]])
    rhs = np.array([math.sqrt(10.0) * (v_ref - v), 0.0])
    expected = np.linalg.lstsq(lhs, rhs, rcond=None)[0][0]
    assert tracker.longitudinal_command(v, v_ref) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(20.0 / 11.0)
    # With feed-forward the same problem is posed on the deviation from the reference input.
    a_ff = -2.0
    rhs_ff = np.array([math.sqrt(10.0) * (v_ref - v - b * a_ff), 0.0])
    expected_ff = a_ff + np.linalg.lstsq(lhs, rhs_ff, rcond=None)[0][0]
    assert tracker.longitudinal_command(v, v_ref, a_ff) == pytest.approx(expected_ff, rel=1e-12)


def test_reference_speed_fit_is_exact_on_a_ramp_and_smooths_a_step():
    tracker = LQRTracker()
    times = np.arange(0.0, 3.0, DT)
    poses = np.column_stack([times, np.zeros_like(times), np.zeros_like(times)])
    ramp = ReferenceTrajectory(times, poses, 20.0 - 3.0 * times)
    assert_allclose(tracker.reference_speed(ramp), (20.0 - 3.0 * 1.0, -3.0), atol=1e-9)
    # A speed jump at the last step is pulled towards the earlier samples by the jerk penalty.
    speeds = np.where(times >= 1.0 - 1e-9, 25.0, 20.0)
    jump, accel = tracker.reference_speed(ReferenceTrajectory(times, poses, speeds))
    assert 20.0 < jump < 25.0
    assert accel > 0.0


def test_stopping_p_controller_below_threshold():
    tracker = LQRTracker()
    times = np.arange(0.0, 2.0, DT)
    zeros = np.zeros_like(times)
    ref = ReferenceTrajectory(times, np.column_stack([zeros, zeros, zeros]), zeros)
    tracker.reset(wheel_angle=0.03)
    out = tracker.track(np.array([0.0, 0.0, 0.0, 0.1]), ref)
    assert out.accel == pytest.approx(-0.5 * 0.1)
    assert out.wheel_angle == pytest.approx(0.03)
    assert out.status.status == "stopping"


# ---------------------------------------------------------------------------- wheel state
@pytest.mark.parametrize("cls", TRACKERS)
def test_wheel_angle_integrates_rate_and_reset_clears_it(cls):
    times, states = lane_change(width=0.0)
    ref = ReferenceTrajectory.from_states(times[:31], states[:31])
    tracker = cls()
    state = states[0] + np.array([0.0, 0.5, 0.0, 0.0])
    first = tracker.track(state, ref)
    assert tracker.wheel_angle == first.wheel_angle != 0.0
    second = tracker.track(state, ref)
    # Same state again: the tracker starts from its own wheel angle, so the output moves on.
    assert second.wheel_angle != first.wheel_angle
    tracker.reset()
    assert tracker.wheel_angle == 0.0
    assert tracker.track(state, ref).wheel_angle == pytest.approx(first.wheel_angle, abs=1e-15)


def test_finite_horizon_tracker_converges_to_dlqr_tracker():
    """Long horizon, straight reference at a grid speed: the two trackers command the same."""
    times = np.arange(0.0, 40.0, DT)
    states = np.column_stack([20.0 * times, 0 * times, 0 * times, np.full(times.size, 20.0)])
    ref = ReferenceTrajectory.from_states(times, states)
    finite = LQRTracker(tracking_horizon=300)
    infinite = InfiniteHorizonLQRTracker(tracking_horizon=300)
    for offset in ([0.0, 0.8, 0.0, 20.0], [0.0, -0.3, 0.05, 20.0]):
        finite.reset(wheel_angle=0.01)
        infinite.reset(wheel_angle=0.01)
        a = finite.track(np.array(offset), ref)
        b = infinite.track(np.array(offset), ref)
        assert a.accel == pytest.approx(0.0, abs=1e-9)
        assert a.wheel_angle == pytest.approx(b.wheel_angle, rel=1e-6, abs=1e-9)


def test_dlqr_gain_table_matches_direct_dlqr_between_grid_points():
    tracker = InfiniteHorizonLQRTracker()
    for speed in (0.5, 12.0, 40.0):  # on the grid: exact
        A, B, _ = lateral_error_model(speed, 0.0, DT)
        K = np.ravel(control.dlqr(A[0], B[0][:, None], Q_LAT, np.eye(1))[0])
        assert_allclose(tracker.gain(speed), K, rtol=1e-10)
    A, B, _ = lateral_error_model(17.3, 0.0, DT)
    K = np.ravel(control.dlqr(A[0], B[0][:, None], Q_LAT, np.eye(1))[0])
    assert_allclose(tracker.gain(17.3), K, rtol=5e-3)  # linear interpolation on a 0.5 m/s grid
    assert_allclose(tracker.gain(100.0), tracker.gain(40.0))


# ---------------------------------------------------------------------------- closed loop
# Measured on the Euler bicycle at dt 0.1 (max |lateral error| / RMS):
#   lane change 25 m/s, 3.5 m in 4 s: lqr 0.005 / 0.002 m, lqr-dlqr 0.010 / 0.004 m
#   S-curve 15 m/s, |kappa| <= 0.015:  lqr 0.006 / 0.002 m, lqr-dlqr 0.025 / 0.015 m
#   stop from 20 m/s at 3 m/s^2:       max |speed error| 1.23 m/s, max along-track 0.95 m
@pytest.mark.parametrize(("cls", "bound"), [(LQRTracker, 0.02), (InfiniteHorizonLQRTracker, 0.03)])
def test_lane_change_at_25_mps(cls, bound):
    times, states = lane_change()
    run = closed_loop(cls(), times, states, duration=10.0)
    assert np.abs(run["lateral"]).max() < bound
    assert np.abs(run["speed"]).max() < 0.05
    assert abs(run["final"][1] - 3.5) < 0.01
    assert np.abs(run["wheel"]).max() < 0.02  # a 3.5 m change at 25 m/s needs ~0.01 rad


@pytest.mark.parametrize(("cls", "bound"), [(LQRTracker, 0.02), (InfiniteHorizonLQRTracker, 0.05)])
def test_s_curve(cls, bound):
    times, states = s_curve()
    run = closed_loop(cls(), times, states, duration=14.0)
    assert np.abs(run["lateral"]).max() < bound
    assert np.sqrt(np.mean(run["lateral"] ** 2)) < bound / 1.5
    assert np.abs(run["speed"]).max() < 0.01
    # Peak wheel angle close to the steady-state angle of the sharpest curvature (~L kappa).
    assert np.abs(run["wheel"]).max() == pytest.approx(5.0 * 0.015, rel=0.1)


@pytest.mark.parametrize("cls", TRACKERS)
@pytest.mark.parametrize(("feedforward", "overshoot"), [(False, 3.4), (True, 1.3)])
def test_stop_from_20_mps(cls, feedforward, overshoot):
    """A time-indexed stop: the speed-only loop (nuPlan) lags and overshoots the stop point.

    Measured: overshoot 3.13 m, max |speed error| 1.23 m/s (nuPlan); 1.14 m, 0.98 m/s with the
    acceleration feed-forward. Position error at equal times stays below the overshoot.
    """
    times, states = stop()
    run = closed_loop(cls(acceleration_feedforward=feedforward), times, states, duration=14.0)
    stop_point = states[-1, 0]
    assert 0.0 < run["final"][0] - stop_point < overshoot
    assert np.abs(run["speed"]).max() < (1.3 if not feedforward else 1.05)
    assert run["position"].max() < overshoot
    assert 0.0 <= run["final"][3] < 0.05
    assert np.abs(run["lateral"]).max() < 1e-9
    assert run["accel"].min() > -3.1  # never harsher than the reference's 3 m/s^2 (+ margin)
    assert np.abs(np.diff(run["accel"])).max() / DT < 3.0  # jerk, m/s^3 (measured 2.69)


@pytest.mark.parametrize("cls", TRACKERS)
@pytest.mark.parametrize("speed", [5.0, 25.0])
def test_recovers_from_lateral_offset(cls, speed):
    times, states = lane_change(v=speed, width=0.0)
    run = closed_loop(cls(), times, states, duration=6.0, offset=(1.0, 0.05))
    lateral = run["lateral"]
    settle = int(2.0 / DT)
    assert np.abs(lateral[settle:]).max() < 0.05
    assert lateral.min() > -0.1  # little overshoot


def test_waypoint_reference_lane_change():
    """The planner's format: 6 waypoints at 2 Hz from the current state."""
    times, states = lane_change()
    tracker = LQRTracker()
    model = KinematicBicycle()
    full = ReferenceTrajectory.from_states(times, states)
    state = states[0].copy()
    errors = []
    for i in range(100):
        idx = i + 5 * np.arange(1, 7)
        ref = ReferenceTrajectory.from_waypoints(times[idx] - times[i], states[idx, :2], state)
        out = tracker.track(state, ref)
        state = model.step(state, out.accel, out.wheel_angle, DT)
        errors.append(full.project(state[:2])[1])
    assert np.abs(errors).max() < 0.1  # measured 0.062


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"q_lateral": (1.0, 10.0)}, "q_lateral"),
        ({"q_lateral": (1.0, -1.0, 0.0)}, "q_lateral"),
        ({"r_lateral": 0.0}, "r_lateral"),
        ({"r_longitudinal": -1.0}, "r_longitudinal"),
        ({"q_longitudinal": float("nan")}, "q_longitudinal"),
        ({"tracking_horizon": 0}, "tracking_horizon"),
        ({"tracking_horizon": 2.5}, "tracking_horizon"),
        ({"jerk_penalty": 0.0}, "jerk_penalty"),
        ({"curvature_rate_penalty": -1.0}, "curvature_rate_penalty"),
        ({"stopping_gain": 0.0}, "stopping_gain"),
        ({"dt": -0.1}, "dt"),
    ],
)
@pytest.mark.parametrize("cls", TRACKERS)
def test_bad_constructor_arguments(cls, kwargs, name):
    with pytest.raises(ValueError, match=name):
        cls(**kwargs)


def test_bad_arguments_elsewhere():
    with pytest.raises(ValueError, match="speed_grid"):
        InfiniteHorizonLQRTracker(speed_grid=[1.0])
    with pytest.raises(ValueError, match="speed_grid"):
        InfiniteHorizonLQRTracker(speed_grid=[0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="wheel_angle"):
        LQRTracker().reset(wheel_angle=2.0)
    A, B, _ = lateral_error_model([10.0, 12.0], 0.0, DT)
    with pytest.raises(ValueError, match="B must"):
        riccati_recursion(A, B[:1], Q_LAT, 1.0)
    with pytest.raises(ValueError, match="R"):
        riccati_recursion(A, B, Q_LAT, 0.0)
    with pytest.raises(ValueError, match="dt"):
        lateral_error_model(10.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="state"):
        LQRTracker().track(np.array([0.0, 0.0, np.nan, 1.0]), lane_change_reference())


def lane_change_reference():
    times, states = lane_change()
    return ReferenceTrajectory.from_states(times[:31], states[:31])


def test_registered_names():
    registry = pytest.importorskip("controllers.registry")
    assert registry.tracker_class("lqr") is LQRTracker
    assert registry.tracker_class("lqr-dlqr") is InfiniteHorizonLQRTracker
    assert LQRTracker.name == "lqr" and InfiniteHorizonLQRTracker.name == "lqr-dlqr"


def test_applied_input_resyncs_the_integrated_wheel_angle():
    tracker = LQRTracker()
    tracker.set_applied_input(0.0, 0.1)
    assert tracker.wheel_angle == 0.1
    tracker.set_applied_input(0.0, 5.0)  # clipped to the wheel-angle limit
    assert tracker.wheel_angle == tracker.params.max_wheel_angle
    with pytest.raises(ValueError, match="finite"):
        tracker.set_applied_input(0.0, float("nan"))
