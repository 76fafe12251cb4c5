"""EKF state estimation: consistency (NEES/NIS) on simulated noisy data, masking, wrap-around,
and the predict/update steps against textbook formulas and finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.stats import chi2

from controllers.estimation import AgentStateEstimator, AgentTracks, EgoStateEstimator
from dynamics import KinematicBicycle

DT = 0.1


def _inputs(k):
    return 1.5 * math.sin(0.05 * k), 0.05 * math.sin(0.1 * k)


def _simulate(est, rng, steps, x0, mask_fn=None):
    """Truth = bicycle + N(0, Q) per step; measurements = truth + N(0, R)."""
    model = KinematicBicycle()
    Q, R = est.process_noise, est.measurement_noise
    x = np.array(x0, dtype=float)
    est.reset(x + rng.multivariate_normal(np.zeros(4), R))
    out = {"truth": [], "est": [], "meas": [], "nees": [], "nis": [], "trace": []}
    for k in range(steps):
        a, d = _inputs(k)
        x = model.step(x, a, d, DT) + rng.multivariate_normal(np.zeros(4), Q)
        z = x + rng.multivariate_normal(np.zeros(4), R)
        est.predict(a, d)
        mask = None if mask_fn is None else mask_fn(k)
        if mask is not None:
            z = np.where(mask, z, np.nan)
        est.update(z, mask)
        out["truth"].append(x.copy())
        out["est"].append(est.state)
        out["meas"].append(z)
        out["nees"].append(est.nees(x))
        out["nis"].append(est.nis)
        out["trace"].append(np.trace(est.covariance))
    return {k: np.array(v) for k, v in out.items()}


def _wrapped(err):
    err = np.array(err, dtype=float)
    err[..., 2] = (err[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return err


# ---------------------------------------------------------------------------- consistency
def test_ekf_accuracy_and_nees_consistency():
    rng = np.random.default_rng(0)
    est = EgoStateEstimator()
    runs, steps = 30, 150
    nees = np.empty((runs, steps))
    errors, meas_errors, nis = [], [], []
    for r in range(runs):
        sim = _simulate(est, rng, steps, [0.0, 0.0, 0.3, 15.0])
        nees[r] = sim["nees"]
        nis.append(sim["nis"])
        errors.append(_wrapped(sim["est"] - sim["truth"]))
        meas_errors.append(sim["meas"] - sim["truth"])
    err = np.concatenate(errors)
    meas = np.concatenate(meas_errors)
    pos_rms = math.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2))
    meas_rms = math.sqrt(np.mean(meas[:, 0] ** 2 + meas[:, 1] ** 2))
    # Measured: 0.24 m against 0.71 m for the raw measurements (0.5 m per axis).
    assert pos_rms < 0.3
    assert pos_rms < 0.45 * meas_rms
    assert math.sqrt(np.mean(err[:, 2] ** 2)) < 0.015  # measured 0.0125 (meas 0.02)
    assert math.sqrt(np.mean(err[:, 3] ** 2)) < 0.25  # measured 0.21 (meas 0.5)
    # NEES: mean over runs per step ~ chi2(4 runs) / runs; most steps inside the 95 % band.
    lo, hi = chi2.ppf([0.025, 0.975], 4 * runs) / runs
    per_step = nees.mean(axis=0)
    assert np.mean((per_step > lo) & (per_step < hi)) > 0.85
    assert 3.6 < nees.mean() < 4.4  # measured 3.9
    assert 3.6 < np.mean(nis) < 4.4  # innovation consistency, dim 4


def test_dropped_measurements_keep_it_running():
    rng = np.random.default_rng(1)
    est = EgoStateEstimator()

    def mask(k):
        if 60 <= k < 80:
            return np.zeros(4, dtype=bool)  # outage: nothing measured
        if k % 2:
            return np.array([False, False, True, True])  # heading and speed only
        return None

    sim = _simulate(est, rng, 150, [0.0, 0.0, -0.2, 20.0], mask)
    trace = sim["trace"]
    assert np.all(np.diff(trace[60:80]) > 0)  # uncertainty grows while blind
    assert trace[100] < 0.5 * trace[79]  # and shrinks once measurements return
    err = _wrapped(sim["est"] - sim["truth"])
    assert np.isfinite(err).all()
    assert np.hypot(err[100:, 0], err[100:, 1]).max() < 1.0
    assert 2.5 < sim["nees"].mean() < 6.0  # consistent through the outage (one run)


def test_heading_wraps_through_pi():
    rng = np.random.default_rng(2)
    model = KinematicBicycle()
    est = EgoStateEstimator()
    x = np.array([0.0, 0.0, math.pi - 0.05, 10.0])
    est.reset(x)
    worst = 0.0
    for _ in range(60):
        x = model.step(x, 0.0, 0.02, DT)  # turning towards +yaw: crosses pi
        z = x + rng.normal(0.0, [0.5, 0.5, 0.02, 0.5])
        z[2] = (z[2] + np.pi) % (2 * np.pi) - np.pi  # a sensor reports wrapped headings
        est.predict(0.0, 0.02)
        est.update(z)
        yaw = est.state[2]
        assert -np.pi <= yaw < np.pi
        worst = max(worst, abs(_wrapped(est.state - x)[2]))
    assert x[2] > math.pi + 0.15  # the truth has crossed over (by 0.19 rad)
    assert worst < 0.05


# ---------------------------------------------------------------------------- algebra
def test_predict_is_bicycle_step_and_jacobian_propagation():
    model = KinematicBicycle()
    est = EgoStateEstimator(process_std=(0.1, 0.2, 0.03, 0.4))
    x0 = np.array([3.0, -1.0, 0.4, 12.0])
    P0 = np.diag([0.3, 0.2, 0.01, 0.5])
    P0[0, 1] = P0[1, 0] = 0.05
    est.reset(x0, P0)
    est.predict(1.2, -0.04)
    assert_allclose(est.state, model.step(x0, 1.2, -0.04, DT), rtol=1e-14)
    # Independent Jacobian: central differences of the bicycle step.
    h = 1e-6
    F = np.empty((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = h
        F[:, j] = (model.step(x0 + d, 1.2, -0.04, DT) - model.step(x0 - d, 1.2, -0.04, DT)) / (
            2 * h
        )
    assert_allclose(est.covariance, F @ P0 @ F.T + est.process_noise, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("mask", [None, [True, True, False, False], [False, True, True, False]])
def test_update_is_the_kalman_update(mask):
    est = EgoStateEstimator()
    x0 = np.array([1.0, 2.0, 3.1, 8.0])
    P0 = np.diag([0.4, 0.3, 0.02, 0.2])
    est.reset(x0, P0)
    z = np.array([1.3, 1.7, -3.1, 8.4])  # heading measured across the wrap
    used = np.ones(4, bool) if mask is None else np.array(mask)
    H = np.eye(4)[used]
    R = est.measurement_noise[np.ix_(used, used)]
    y = z[used] - x0[used]
    y[H[:, 2] == 1] = (y[H[:, 2] == 1] + np.pi) % (2 * np.pi) - np.pi
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    x_expected = x0 + K @ y
    x_expected[2] = (x_expected[2] + np.pi) % (2 * np.pi) - np.pi
    P_expected = (np.eye(4) - K @ H) @ P0
    est.update(z if mask is None else np.where(used, z, np.nan), None if mask is None else used)
    assert_allclose(est.state, x_expected, rtol=1e-12, atol=1e-12)
    assert_allclose(est.covariance, P_expected, rtol=1e-10, atol=1e-12)
    assert est.nis == pytest.approx(y @ np.linalg.solve(S, y), rel=1e-10)


def test_all_false_mask_skips_the_update():
    est = EgoStateEstimator()
    est.reset(np.array([0.0, 0.0, 0.0, 5.0]))
    before = est.state, est.covariance
    est.update(np.full(4, np.nan), np.zeros(4, dtype=bool))
    assert_allclose(est.state, before[0])
    assert_allclose(est.covariance, before[1])


# ---------------------------------------------------------------------------- other agents
def test_agent_estimator_tracks_a_turning_vehicle():
    rng = np.random.default_rng(4)
    est = AgentStateEstimator()
    omega, v = 0.15, 12.0
    x = np.array([0.0, 0.0, 0.0, v, omega])
    est.reset(x[:4] + rng.normal(0.0, [0.5, 0.5, 0.02, 0.5]))
    pos_err, meas_err, rates = [], [], []
    for k in range(200):
        mid = x[2] + 0.5 * omega * DT
        x = x + np.array([v * DT * math.cos(mid), v * DT * math.sin(mid), omega * DT, 0.0, 0.0])
        z = x[:4] + rng.normal(0.0, [0.5, 0.5, 0.02, 0.5])
        est.predict()
        est.update(z)
        if k >= 100:
            rates.append(est.state[4])
        if k >= 50:
            pos_err.append(np.hypot(*(est.state[:2] - x[:2])))
            meas_err.append(np.hypot(*(z[:2] - x[:2])))
    # The yaw rate is never measured: unbiased, with an RMS of ~0.03 rad/s (yaw_accel_std 0.3).
    assert np.mean(rates) == pytest.approx(omega, abs=0.01)
    assert math.sqrt(np.mean((np.array(rates) - omega) ** 2)) < 0.05
    assert math.sqrt(np.mean(np.square(pos_err))) < 0.5 * math.sqrt(np.mean(np.square(meas_err)))


def test_agent_jacobian_matches_finite_differences():
    est = AgentStateEstimator()
    x0 = np.array([1.0, 2.0, 0.7, 9.0, -0.3])
    est.reset(x0)
    F, Q = est.jacobians(x0)
    h = 1e-6
    num = np.empty((5, 5))
    for j in range(5):
        d = np.zeros(5)
        d[j] = h
        num[:, j] = (est._propagate(x0 + d, None) - est._propagate(x0 - d, None)) / (2 * h)
    assert_allclose(F, num, rtol=1e-7, atol=1e-9)
    assert_allclose(Q, Q.T)
    assert np.linalg.eigvalsh(Q).min() >= -1e-15
    est.reset(x0[:4])
    assert est.state[4] == 0.0  # a 4-vector reset starts with zero yaw rate
    assert est.covariance[4, 4] == pytest.approx(est.initial_yaw_rate_std**2)


def test_agent_tracks_follow_each_agent_and_drop_the_vanished():
    rng = np.random.default_rng(7)
    sigma = np.array([0.5, 0.5, 0.02, 0.5])
    tracks = AgentTracks(DT)
    # two agents on straight lines at different speeds; "b" vanishes at step 100
    truth = {"a": np.array([0.0, 0.0, 0.0, 10.0]), "b": np.array([0.0, 4.0, 0.0, 20.0])}
    err = {"a": [], "b": []}
    raw = []
    for k in range(150):
        keys = ["a", "b"] if k < 100 else ["a"]
        for key in keys:
            truth[key] = truth[key] + np.array([truth[key][3] * DT, 0.0, 0.0, 0.0])
        z = np.array([truth[key] + rng.normal(0.0, sigma) for key in keys])
        est = tracks.update(keys, z, time=k * DT)
        assert est.shape == (len(keys), 4) and len(tracks) == len(keys)
        if k == 0:
            np.testing.assert_allclose(est, z, atol=1e-12)  # a new track returns its measurement
        if k >= 30:
            for row, key in enumerate(keys):
                err[key].append(est[row] - truth[key])
                raw.append(z[row] - truth[key])
    raw = np.array(raw)
    for key in ("a", "b"):
        e = np.array(err[key])
        # each track keeps its own agent: errors a fraction of the measurement noise
        assert np.sqrt((e[:, :2] ** 2).sum(axis=1).mean()) < 0.5 * np.sqrt(
            (raw[:, :2] ** 2).sum(axis=1).mean()
        )
        assert np.sqrt((e[:, 3] ** 2).mean()) < 0.5 * np.sqrt((raw[:, 3] ** 2).mean())
    # "b" reappearing is a new track (starts at its measurement)
    again = tracks.update(["a", "b"], np.array([truth["a"], [50.0, 4.0, 0.0, 20.0]]), time=15.0)
    np.testing.assert_allclose(again[1], [50.0, 4.0, 0.0, 20.0], atol=1e-12)


def test_agent_tracks_predict_over_missed_steps():
    tracks = AgentTracks(DT, accel_std=0.1)
    x = np.array([0.0, 0.0, 0.0, 10.0])
    for k in range(20):
        tracks.update(["a"], (x + [10.0 * DT * k, 0, 0, 0])[None], time=k * DT)
    # three steps later (two updates missed): the track predicts three steps, then corrects
    est = tracks.update(["a"], (x + [10.0 * DT * 22, 0, 0, 0])[None], time=22 * DT)
    assert est[0, 0] == pytest.approx(22.0, abs=1e-6)


def test_agent_tracks_reject_bad_input():
    tracks = AgentTracks(DT)
    with pytest.raises(ValueError, match="measurements must have shape"):
        tracks.update(["a"], np.zeros((2, 4)), time=0.0)
    with pytest.raises(ValueError, match="distinct"):
        tracks.update(["a", "a"], np.zeros((2, 4)), time=0.0)
    with pytest.raises(ValueError, match="time"):
        tracks.update(["a"], np.zeros((1, 4)), time=float("nan"))
    with pytest.raises(ValueError, match="measurement"):
        tracks.update(["a"], np.full((1, 4), np.nan), time=0.0)
    tracks.update(["a"], np.zeros((1, 4)), time=1.0)
    with pytest.raises(ValueError, match="went back"):
        tracks.update(["a"], np.zeros((1, 4)), time=0.5)
    with pytest.raises(ValueError, match="accel_std"):
        AgentTracks(DT, accel_std=-1.0)


# ---------------------------------------------------------------------------- validation
def test_bad_inputs_raise():
    est = EgoStateEstimator()
    with pytest.raises(RuntimeError, match="reset"):
        est.predict(0.0, 0.0)
    with pytest.raises(ValueError, match="state"):
        est.reset(np.zeros(3))
    est.reset(np.zeros(4))
    with pytest.raises(ValueError, match="accel"):
        est.predict(float("nan"), 0.0)
    with pytest.raises(ValueError, match="wheel_angle"):
        est.predict(0.0, 2.0)
    with pytest.raises(ValueError, match="measurement"):
        est.update(np.zeros(3))
    with pytest.raises(ValueError, match="measurement"):
        est.update(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="mask"):
        est.update(np.zeros(4), mask=[1, 0, 1, 0])
    with pytest.raises(ValueError, match="covariance"):
        est.reset(np.zeros(4), -np.eye(4))
    for kwargs, name in [
        ({"dt": 0.0}, "dt"),
        ({"process_std": (0.1, 0.1)}, "process_std"),
        ({"measurement_std": (0.5, -0.5, 0.02, 0.5)}, "measurement_std"),
        ({"measurement_noise": np.ones((4, 4)) - 2 * np.eye(4)}, "measurement_noise"),
        ({"process_noise": np.eye(3)}, "process_noise"),
        ({"integrator": "midpoint"}, "integrator"),
    ]:
        with pytest.raises(ValueError, match=name):
            EgoStateEstimator(**kwargs)
    with pytest.raises(ValueError, match="accel_std"):
        AgentStateEstimator(accel_std=0.0)
