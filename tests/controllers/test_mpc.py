"""Tests of the MPC trackers against independent computations.

The QP that OSQP solves is checked against a dense KKT solve in numpy and against qpOASES
(through CasADi); its cost against a formula written out here; its dynamics rows against finite
differences of the bicycle step. The LTV and NMPC trackers are checked against each other (an
LTV iterated to convergence is an SQP method on the same problem), and both in closed loop.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import casadi as ca
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose

from controllers.base import ReferenceTrajectory
from controllers.mpc_casadi import CasadiNMPCTracker
from controllers.mpc_common import MPCConfig, feedforward_inputs, sample_reference
from controllers.mpc_osqp import OSQPMPCTracker
from dynamics import KinematicBicycle, VehicleParams

DT = 0.1
TIGHT_OSQP = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000, "polishing": True}
TIGHT_SQP = {"tol_pr": 1e-10, "tol_du": 1e-10, "min_step_size": 1e-16}


# ---------------------------------------------------------------------- scenarios
def straight(speed: float = 20.0, y: float = 0.0, duration: float = 6.0) -> ReferenceTrajectory:
    t = np.arange(0.0, duration, DT)
    states = np.column_stack(
        [speed * t, np.full_like(t, y), np.zeros_like(t), np.full_like(t, speed)]
    )
    return ReferenceTrajectory.from_states(t, states)


def arc(speed: float = 15.0, radius: float = 60.0, duration: float = 6.0) -> ReferenceTrajectory:
    t = np.arange(0.0, duration, DT)
    th = speed * t / radius
    states = np.column_stack(
        [radius * np.sin(th), radius * (1 - np.cos(th)), th, np.full_like(t, speed)]
    )
    return ReferenceTrajectory.from_states(t, states)


def lane_change(t_end: float, speed: float = 25.0, shift: float = 3.5, length: float = 100.0):
    """Quintic 3.5 m lane change over 100 m (4 s at 25 m/s), starting at x = 50 m."""
    t = np.arange(0.0, t_end + 1e-9, 0.05)
    x = speed * t
    s = np.clip((x - 50.0) / length, 0.0, 1.0)
    y = shift * (10 * s**3 - 15 * s**4 + 6 * s**5)
    dy = shift * (30 * s**2 - 60 * s**3 + 30 * s**4) / length
    return t, np.column_stack([x, y, np.arctan(dy), speed * np.sqrt(1 + dy**2)])


def closed_loop(tracker, t_global, s_global, state, steps, window=6.0):
    """Drive the Euler bicycle with ``tracker``; the reference is re-sliced every step."""
    model = KinematicBicycle()
    outputs, states = [], [state]
    for i in range(steps):
        now = i * DT
        sel = (t_global >= now - 1e-9) & (t_global <= now + window)
        ref = ReferenceTrajectory.from_states(t_global[sel] - now, s_global[sel])
        out = tracker.track(state, ref)
        outputs.append(out)
        state = model.step(state, out.accel, out.wheel_angle, DT)
        states.append(state)
    return outputs, np.array(states)


def full_hessian(P):
    P = P.toarray()
    return P + P.T - np.diag(np.diag(P))


# ---------------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("horizon", 2.5),
        ("w_lateral", -1.0),
        ("w_heading", math.nan),
        ("w_speed", math.inf),
        ("terminal_factor", 0.0),
        ("accel_min", 1.0),
        ("accel_max", -1.0),
        ("max_wheel_angle", 2.0),
        ("max_wheel_angle", -0.1),
        ("max_jerk", 0.0),
        ("max_wheel_rate", math.nan),
        ("w_accel", "big"),
    ],
)
def test_config_rejects_bad_field(field, value):
    with pytest.raises(ValueError, match=field):
        MPCConfig(**{field: value})


def test_config_bounds_intersect_vehicle_limits():
    params = VehicleParams(max_accel=3.5, max_wheel_angle=0.5)
    b = MPCConfig(accel_min=-6.0, accel_max=2.0, max_wheel_angle=0.7).bounds(params)
    assert (b.accel_min, b.accel_max, b.max_wheel_angle) == (-3.5, 2.0, 0.5)
    b = MPCConfig(max_wheel_angle=0.2).bounds(params)
    assert b.max_wheel_angle == 0.2
    assert MPCConfig().bounds(VehicleParams()).max_wheel_angle == VehicleParams().max_wheel_angle


def test_first_window_is_never_empty():
    b = MPCConfig(max_jerk=10.0).bounds(VehicleParams())
    lo, hi = b.first_window(np.array([-4.5, 0.0]), DT)  # below a_min, but one step recovers
    assert_allclose([lo[0], hi[0]], [-4.0, -3.5])
    lo, hi = b.first_window(np.array([-6.0, 0.0]), DT)  # below a_min by more than one step
    assert lo[0] == hi[0] == b.accel_min
    lo, hi = b.first_window(np.array([1.0, 0.05]), DT)
    assert_allclose(lo, [0.0, -0.05])
    assert_allclose(hi, [2.0, 0.15])
    lo, hi = b.first_window(None, DT)
    assert_allclose(lo, b.lower)


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        (lambda: CasadiNMPCTracker(solver="snopt"), "solver"),
        (lambda: OSQPMPCTracker(cold_iterations=0), "cold_iterations"),
        (lambda: OSQPMPCTracker(config={"horizon": 20}), "config"),
    ],
)
def test_tracker_rejects_bad_arguments(factory, field):
    with pytest.raises(ValueError, match=field):
        factory()


# ---------------------------------------------------------------------- the QP itself
def test_osqp_qp_matches_dense_kkt_when_constraints_inactive():
    tracker = OSQPMPCTracker(solver_settings=TIGHT_OSQP)
    out = tracker.track(np.array([0.0, 0.2, 0.01, 19.8]), straight())
    assert out.status.success
    P, q, A, lo, hi = tracker.qp_matrices()
    z = tracker._solver.solve(raise_error=False).x  # the solution of exactly this QP
    eq = lo == hi
    Az = A @ z
    # the inequality rows are slack: this is an equality-constrained QP
    assert np.all(Az[~eq] > lo[~eq] + 1e-3) and np.all(Az[~eq] < hi[~eq] - 1e-3)
    H = full_hessian(P)
    E = A[eq].toarray()
    n, m = H.shape[0], E.shape[0]
    kkt = np.block([[H, E.T], [E, np.zeros((m, m))]])
    sol = np.linalg.solve(kkt, np.concatenate([-q, lo[eq]]))
    assert_allclose(z, sol[:n], atol=1e-7, rtol=0)


def test_osqp_qp_matches_qpoases_with_active_bounds():
    cfg = MPCConfig(max_wheel_angle=0.05, max_jerk=5.0, max_wheel_rate=0.2)
    tracker = OSQPMPCTracker(cfg, solver_settings=TIGHT_OSQP)
    # 2 m off to the side and 5 m/s too fast: wheel bound, braking bound and rates all bind
    out = tracker.track(np.array([0.0, -2.0, 0.0, 25.0]), straight(speed=20.0))
    assert out.status.success
    P, q, A, lo, hi = tracker.qp_matrices()
    z = tracker._solver.solve(raise_error=False).x
    layout = tracker.layout
    inputs = z[layout["inputs"]].reshape(-1, 2)
    assert np.isclose(np.abs(inputs[:, 1]).max(), 0.05, atol=1e-6)
    assert np.isclose(inputs[:, 0].min(), -4.0, atol=1e-6)
    # a second, active-set method: qpOASES through CasADi's conic interface
    H = ca.DM(sp.csc_matrix(full_hessian(P)))
    Ad = ca.DM(A)
    qp = ca.conic("ref", "qpoases", {"h": H.sparsity(), "a": Ad.sparsity()}, {"printLevel": "none"})
    ref = qp(h=H, g=q, a=Ad, lba=lo, uba=hi)
    assert qp.stats()["success"]
    assert_allclose(z, np.asarray(ref["x"]).ravel(), atol=1e-6, rtol=0)


def reference_cost(states, inputs, ref, previous, cfg, dt):
    """The MPC objective written out directly (see controllers.mpc_common)."""
    f = np.ones(len(ref))
    f[-1] = cfg.terminal_factor
    d = states[1:, :2] - ref[:, :2]
    yaw = ref[:, 2]
    e_lon = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    e_lat = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
    track = (
        cfg.w_longitudinal * e_lon**2
        + cfg.w_lateral * e_lat**2
        + cfg.w_heading * (states[1:, 2] - yaw) ** 2
        + cfg.w_speed * (states[1:, 3] - ref[:, 3]) ** 2
    )
    rates = np.diff(np.vstack([previous, inputs]), axis=0) / dt
    return (
        (f * track).sum()
        + cfg.w_accel * (inputs[:, 0] ** 2).sum()
        + cfg.w_wheel * (inputs[:, 1] ** 2).sum()
        + cfg.w_jerk * (rates[:, 0] ** 2).sum()
        + cfg.w_wheel_rate * (rates[:, 1] ** 2).sum()
    )


def test_osqp_objective_equals_written_out_cost():
    cfg = MPCConfig(horizon=12, w_longitudinal=0.7, w_lateral=13.0, terminal_factor=3.0)
    tracker = OSQPMPCTracker(cfg)
    reference = arc()
    state = np.array([0.3, 0.5, 0.1, 14.0])
    tracker.track(state, reference)
    tracker.track(state + np.array([1.5, 0.0, 0.0, 0.0]), reference)  # a warm call, u_prev set
    previous = tracker.last_plan[1][0]
    tracker.track(state + np.array([3.0, 0.1, 0.0, 0.1]), reference)
    P, q, *_ = tracker.qp_matrices()
    H = full_hessian(P)
    ref = sample_reference(reference, state, cfg.horizon, DT)
    layout = tracker.layout
    rng = np.random.default_rng(0)

    def z_of(states, inputs):
        d = states[1:, :2] - ref[:, :2]
        c, s = np.cos(ref[:, 2]), np.sin(ref[:, 2])
        errors = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
        z = np.empty(H.shape[0])
        z[layout["states"]] = states.ravel()
        z[layout["inputs"]] = inputs.ravel()
        z[layout["errors"]] = errors.ravel()
        return z

    costs_qp, costs_ref = [], []
    for _ in range(4):
        states = ref[[0, *range(cfg.horizon)]] + rng.normal(scale=0.5, size=(cfg.horizon + 1, 4))
        inputs = rng.normal(scale=0.3, size=(cfg.horizon, 2))
        z = z_of(states, inputs)
        costs_qp.append(0.5 * z @ H @ z + q @ z)
        costs_ref.append(reference_cost(states, inputs, ref, previous, cfg, DT))
    assert_allclose(np.diff(costs_qp), np.diff(costs_ref), rtol=1e-9)


def test_osqp_dynamics_rows_are_exact_at_the_linearisation_point():
    cfg = MPCConfig(horizon=10)
    tracker = OSQPMPCTracker(cfg, cold_iterations=1)
    reference = arc()
    state = np.array([0.0, 0.4, 0.05, 14.0])
    tracker.track(state, reference)  # cold: linearised along [state; reference]
    _, _, A, lo, _ = tracker.qp_matrices()
    A = A.toarray()
    ref = sample_reference(reference, state, cfg.horizon, DT)
    lin_x = np.vstack([state, ref])[: cfg.horizon]
    lin_u = feedforward_inputs(state, ref, DT, tracker.params, tracker.bounds)
    model = KinematicBicycle()
    layout = tracker.layout
    n_x = layout["states"].stop
    for k in range(cfg.horizon):
        rows = slice(4 + 4 * k, 8 + 4 * k)
        xs, us = slice(4 * k, 4 * k + 4), slice(n_x + 2 * k, n_x + 2 * k + 2)
        # -A_k and -B_k against central differences of the bicycle step
        eps = 1e-6
        fd_a = np.column_stack(
            [
                (
                    model.step(lin_x[k] + eps * e, *lin_u[k], DT)
                    - model.step(lin_x[k] - eps * e, *lin_u[k], DT)
                )
                / (2 * eps)
                for e in np.eye(4)
            ]
        )
        fd_b = np.column_stack(
            [
                (
                    model.step(lin_x[k], *(lin_u[k] + eps * e), DT)
                    - model.step(lin_x[k], *(lin_u[k] - eps * e), DT)
                )
                / (2 * eps)
                for e in np.eye(2)
            ]
        )
        assert_allclose(-A[rows, xs], fd_a, atol=1e-6)
        assert_allclose(-A[rows, us], fd_b, atol=1e-6)
        # x_{k+1} = A x + B u + c reproduces the nonlinear step at the linearisation point
        z = np.zeros(A.shape[1])
        z[xs] = lin_x[k]
        z[us] = lin_u[k]
        z[4 * k + 4 : 4 * k + 8] = model.step(lin_x[k], *lin_u[k], DT)
        assert_allclose(A[rows] @ z, lo[rows], atol=1e-9)


# ---------------------------------------------------------------------- LTV vs NMPC
def test_ltv_iterated_to_convergence_equals_nmpc():
    state = np.array([0.0, 0.8, -0.05, 14.0])
    reference = arc()
    ltv = OSQPMPCTracker(cold_iterations=6, solver_settings=TIGHT_OSQP).track(state, reference)
    sqp = CasadiNMPCTracker(solver_options=TIGHT_SQP).track(state, reference)
    ipopt = CasadiNMPCTracker(solver="ipopt", solver_options={"ipopt": {"tol": 1e-10}}).track(
        state, reference
    )
    assert ltv.status.success and sqp.status.success and ipopt.status.success
    assert_allclose([ltv.accel, ltv.wheel_angle], [sqp.accel, sqp.wheel_angle], atol=1e-6)
    assert_allclose([ipopt.accel, ipopt.wheel_angle], [sqp.accel, sqp.wheel_angle], atol=1e-6)
    assert_allclose(ltv.plan, sqp.plan, atol=1e-5)


def test_ltv_and_nmpc_first_inputs_agree_with_default_settings():
    """One LTV pass per step (real-time setting) stays close to the NMPC along a closed loop."""
    reference_t = np.arange(0.0, 9.0, 0.05)
    th = 15.0 * reference_t / 60.0
    s_global = np.column_stack([60 * np.sin(th), 60 * (1 - np.cos(th)), th, np.full_like(th, 15.0)])
    ltv, nmpc = OSQPMPCTracker(), CasadiNMPCTracker()
    model = KinematicBicycle()
    state = np.array([0.0, 0.8, -0.05, 14.0])
    gaps = []
    for i in range(25):
        now = i * DT
        sel = (reference_t >= now - 1e-9) & (reference_t <= now + 6.0)
        ref = ReferenceTrajectory.from_states(reference_t[sel] - now, s_global[sel])
        a, b = ltv.track(state, ref), nmpc.track(state, ref)
        assert a.status.success and b.status.success
        gaps.append([a.accel - b.accel, a.wheel_angle - b.wheel_angle])
        state = model.step(state, b.accel, b.wheel_angle, DT)
    gaps = np.abs(np.array(gaps))
    assert gaps[:, 0].max() < 5e-3  # m/s^2, out of accelerations up to ~3
    assert gaps[:, 1].max() < 1e-3  # rad, out of wheel angles up to ~0.2


# ---------------------------------------------------------------------- closed loop
TRACKERS = {
    "osqp": lambda cfg=None: OSQPMPCTracker(cfg),
    "casadi": lambda cfg=None: CasadiNMPCTracker(cfg),
}


@pytest.mark.parametrize(
    ("name", "horizon"), [("osqp", 20), ("osqp", 50), ("casadi", 20), ("casadi", 50)]
)
def test_lane_change_lateral_error(name, horizon):
    t_g, s_g = lane_change(t_end=18.0)
    path = ReferenceTrajectory.from_states(t_g, s_g)
    start = s_g[0] + np.array([0.0, 0.3, 0.0, -1.0])  # a little off the reference
    outputs, states = closed_loop(
        TRACKERS[name](MPCConfig(horizon=horizon)), t_g, s_g, start, steps=100
    )
    assert all(o.status.success for o in outputs)
    assert all(o.plan.shape == (len(o.plan), 4) for o in outputs)
    lateral = np.array([abs(path.project(s[:2])[1]) for s in states[1:]])
    assert lateral.mean() <= 0.10
    assert states[-1, 1] == pytest.approx(3.5, abs=0.05)  # the lane change was made
    assert abs(states[-1, 3] - 25.0) < 0.1


@pytest.mark.parametrize("name", ["osqp", "casadi"])
def test_bounds_and_rate_limits_hold_in_closed_loop(name):
    cfg = MPCConfig(max_wheel_angle=0.08, max_jerk=6.0, max_wheel_rate=0.25, accel_max=2.0)
    tracker = TRACKERS[name](cfg)
    # from 15 m/s: a reference that jumps to 25 m/s within 1 s and swerves 3.5 m within 25 m
    t = np.arange(0.0, 14.0, 0.05)
    v = np.clip(15.0 + 10.0 * t, 15.0, 25.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.05)])
    s = np.clip((x - 20.0) / 25.0, 0.0, 1.0)
    y = 3.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    yaw = np.arctan(np.gradient(y, x))
    s_g = np.column_stack([x, y, yaw, v])
    tracker.set_applied_input(0.0, 0.0)  # cruising before: the rate limits hold from k = 0
    outputs, states = closed_loop(tracker, t, s_g, np.array([0.0, 0.0, 0.0, 15.0]), steps=60)
    assert all(o.status.success for o in outputs)
    u = np.array([[o.accel, o.wheel_angle] for o in outputs])
    tol = 1e-6
    assert u[:, 0].min() >= -4.0 - tol and u[:, 0].max() <= 2.0 + tol
    assert np.abs(u[:, 1]).max() <= 0.08 + tol
    du = np.abs(np.diff(u, axis=0))
    assert du[:, 0].max() <= 6.0 * DT + tol
    assert du[:, 1].max() <= 0.25 * DT + tol
    # the limits were actually reached (so the test tests something)
    assert u[:, 0].max() > 2.0 - 1e-3
    assert np.abs(u[:, 1]).max() > 0.08 - 1e-3
    assert du[:, 0].max() > 6.0 * DT - 1e-3
    assert du[:, 1].max() > 0.25 * DT - 1e-3


@pytest.mark.parametrize("name", ["osqp", "casadi"])
def test_yaw_is_unwrapped_near_the_state(name):
    """Heading west across the +-pi seam: a 2 pi shift of the state's yaw changes nothing."""
    t = np.arange(0.0, 6.0, DT)
    yaw = math.pi - 0.1 + 0.04 * t  # crosses pi at t = 2.5 s
    xy = np.cumsum(15.0 * DT * np.column_stack([np.cos(yaw), np.sin(yaw)]), axis=0)
    wrapped = (yaw + math.pi) % (2 * math.pi) - math.pi
    ref = ReferenceTrajectory.from_states(t, np.column_stack([xy, wrapped, np.full_like(t, 15.0)]))
    state = np.array([xy[0, 0], xy[0, 1] + 0.2, yaw[0], 15.0])
    make = {
        "osqp": lambda: OSQPMPCTracker(solver_settings=TIGHT_OSQP),
        "casadi": lambda: CasadiNMPCTracker(solver_options=TIGHT_SQP),
    }[name]
    a = make().track(state, ref)
    b = make().track(state - np.array([0, 0, 2 * math.pi, 0]), ref)
    assert a.status.success and b.status.success
    assert_allclose([a.accel, a.wheel_angle], [b.accel, b.wheel_angle], atol=1e-7)
    assert abs(a.wheel_angle) < 0.1
    assert np.abs(np.diff(a.plan[:, 2])).max() < 0.1  # no 2 pi jump in the plan


@pytest.mark.parametrize("name", ["osqp", "casadi"])
def test_reset_forgets_the_warm_start(name):
    state = np.array([0.0, 0.5, 0.0, 19.0])
    reference = straight()
    fresh = TRACKERS[name]().track(state, reference)
    tracker = TRACKERS[name]()
    for dx in (0.0, 2.0, 4.0):
        tracker.track(state + np.array([dx, 0, 0, 0]), reference)
    tracker.reset()
    again = tracker.track(state, reference)
    assert_allclose([again.accel, again.wheel_angle], [fresh.accel, fresh.wheel_angle], atol=1e-9)


def test_set_applied_input_moves_the_rate_window():
    tracker = OSQPMPCTracker(MPCConfig(max_jerk=5.0))
    state = np.array([0.0, 0.0, 0.0, 20.0])
    tracker.track(state, straight())
    tracker.set_applied_input(-3.0, 0.0)  # e.g. an ensemble braked instead
    out = tracker.track(state + np.array([2.0, 0, 0, 0]), straight(duration=6.2))
    assert out.accel <= -3.0 + 5.0 * DT + 1e-6
    with pytest.raises(ValueError):
        tracker.set_applied_input(math.nan, 0.0)


# ---------------------------------------------------------------------- failures
def test_osqp_max_iter_gives_stop_fallback():
    tracker = OSQPMPCTracker(solver_settings={"max_iter": 1, "check_termination": 1})
    state = np.array([0.0, 1.0, 0.0, 18.0])
    out = tracker.track(state, straight())
    assert not out.status.success
    assert out.status.fallback == "stop"
    assert out.status.status == "maximum iterations reached"
    assert (out.accel, out.wheel_angle) == tracker.stop_command(state)


def test_casadi_max_iter_gives_stop_fallback():
    tracker = CasadiNMPCTracker(solver_options={"max_iter": 1})
    state = np.array([0.0, 1.0, 0.0, 18.0])
    out = tracker.track(state, straight())
    assert not out.status.success
    assert out.status.fallback == "stop"
    assert out.status.status == "Maximum_Iterations_Exceeded"
    assert (out.accel, out.wheel_angle) == tracker.stop_command(state)


def _fake_osqp_failure(*args, **kwargs):
    info = SimpleNamespace(
        status="primal infeasible",
        status_val=int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
        iter=7,
    )
    return SimpleNamespace(x=None, y=None, info=info)


def _raise_runtime(*args, **kwargs):
    raise RuntimeError("solver crashed")


def _break_osqp(tracker, monkeypatch, mode):
    if mode == "status":
        monkeypatch.setattr(tracker._solver, "solve", _fake_osqp_failure)
    else:
        monkeypatch.setattr(tracker._solver, "solve", _raise_runtime)


def _break_casadi(tracker, monkeypatch, mode):
    monkeypatch.setattr(tracker, "_function", _raise_runtime)


@pytest.mark.parametrize(
    ("factory", "breaker", "mode"),
    [
        (OSQPMPCTracker, _break_osqp, "status"),
        (OSQPMPCTracker, _break_osqp, "raise"),
        (CasadiNMPCTracker, _break_casadi, "raise"),
    ],
)
def test_failure_walks_the_last_good_plan_then_stops(factory, breaker, mode, monkeypatch):
    tracker = factory(MPCConfig(horizon=5))
    reference = straight()
    state = np.array([0.0, 0.5, 0.0, 19.0])
    tracker.track(state, reference)
    good = tracker.track(state + np.array([1.9, 0.0, 0.0, 0.0]), reference)
    assert good.status.success
    _, plan_inputs = tracker.last_plan
    breaker(tracker, monkeypatch, mode)
    for k in range(1, 5):
        out = tracker.track(state, reference)
        assert not out.status.success
        assert out.status.fallback == "shifted_plan"
        assert_allclose([out.accel, out.wheel_angle], plan_inputs[min(k, 4)])
        assert out.plan.shape == (6, 4)
    out = tracker.track(state, reference)
    assert out.status.fallback == "stop"
    assert (out.accel, out.wheel_angle) == tracker.stop_command(state)
    monkeypatch.undo()
    recovered = tracker.track(state, reference)
    assert recovered.status.success and recovered.status.fallback is None
