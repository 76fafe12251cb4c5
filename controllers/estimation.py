"""State estimation with filterpy's extended Kalman filter.

* :class:`EgoStateEstimator`: the kinematic bicycle as process model (state ``[x, y, yaw, v]``
  at the centre of gravity, inputs ``(acceleration, wheel_angle)``, Jacobian from
  :meth:`KinematicBicycle.jacobians`), measuring position, heading and speed.
* :class:`AgentStateEstimator`: other vehicles, whose inputs are unknown, with a constant turn
  rate and speed model (state ``[x, y, yaw, v, yaw_rate]``).
* :class:`AgentTracks`: one :class:`AgentStateEstimator` per agent identity, started when an
  agent is first measured and dropped when it is no longer measured (association is given).

Both measure ``[x, y, yaw, v]`` (world frame) with ``H`` = identity on those components; a mask
drops some of them for one update. The heading residual is wrapped to ``[-pi, pi)`` and the
estimated yaw is kept in that range.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from dynamics import KinematicBicycle, VehicleParams

__all__ = ["AgentStateEstimator", "AgentTracks", "EgoStateEstimator"]

_MEAS_DIM = 4
_YAW = 2
DEFAULT_MEASUREMENT_STD = (0.5, 0.5, 0.02, 0.5)
"""Default measurement noise: position 0.5 m (each axis), heading 0.02 rad, speed 0.5 m/s."""


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _real(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _covariance(
    name: str, std: Sequence[float] | None, matrix: np.ndarray | None, dim: int, std_name: str
) -> np.ndarray:
    """Return a covariance from a full matrix or from standard deviations (diagonal)."""
    if matrix is not None:
        cov = np.asarray(matrix, dtype=float)
        if cov.shape != (dim, dim):
            raise ValueError(f"{name} must have shape ({dim}, {dim}), got {cov.shape}")
        if not np.isfinite(cov).all():
            raise ValueError(f"{name} contains NaN or infinity")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
            raise ValueError(f"{name} must be symmetric")
        if np.linalg.eigvalsh(cov).min() < -1e-12 * max(1.0, np.abs(cov).max()):
            raise ValueError(f"{name} must be positive semi-definite")
        return cov.copy()
    arr = np.asarray(std, dtype=float)
    if arr.shape != (dim,):
        raise ValueError(f"{std_name} must have {dim} entries, got shape {arr.shape}")
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"{std_name} must be finite and non-negative, got {std!r}")
    return np.diag(arr**2)


class _Filter(ExtendedKalmanFilter):
    """filterpy's EKF with a nonlinear state propagation supplied by the estimator."""

    def __init__(self, dim_x: int, dim_z: int, propagate) -> None:
        super().__init__(dim_x, dim_z)
        self._propagate = propagate

    def predict_x(self, u=0) -> None:  # noqa: D102 - filterpy hook
        self.x = self._propagate(self.x[:, 0], u).reshape(-1, 1)


class _EKFEstimator:
    """Measurement update, masking and bookkeeping shared by the estimators."""

    dim_x: int = 4

    def __init__(
        self,
        dt: float,
        process_noise: np.ndarray,
        measurement_std: Sequence[float],
        measurement_noise: np.ndarray | None,
    ) -> None:
        dt = _real("dt", dt)
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt!r}")
        self.dt = dt
        self.measurement_noise = _covariance(
            "measurement_noise", measurement_std, measurement_noise, _MEAS_DIM, "measurement_std"
        )
        if np.linalg.eigvalsh(self.measurement_noise).min() <= 0:
            raise ValueError("measurement noise must be positive definite")
        self._ekf = _Filter(self.dim_x, _MEAS_DIM, self._propagate)
        self._ekf.Q = process_noise
        self._ready = False
        self._masked: dict[tuple[bool, ...], tuple] = {}
        self._nis = float("nan")

    # -------------------------------------------------------------- hooks
    def _propagate(self, x: np.ndarray, u) -> np.ndarray:
        raise NotImplementedError

    def _default_covariance(self) -> np.ndarray:
        raise NotImplementedError

    # -------------------------------------------------------------- state
    @property
    def state(self) -> np.ndarray:
        """Return the current estimate (a copy), yaw in ``[-pi, pi)``."""
        self._require_ready()
        return self._ekf.x[:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Return the covariance of the current estimate (a copy)."""
        self._require_ready()
        return self._ekf.P.copy()

    @property
    def nis(self) -> float:
        """Return the normalised innovation squared of the last update (NaN before one)."""
        return self._nis

    def _require_ready(self) -> None:
        if not self._ready:
            raise RuntimeError("call reset(state) before using the estimator")

    def _check_state(self, state: np.ndarray) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        if state.shape != (self.dim_x,):
            raise ValueError(f"state must have shape ({self.dim_x},), got {state.shape}")
        if not np.isfinite(state).all():
            raise ValueError(f"state contains NaN or infinity: {state}")
        return state

    def reset(self, state: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """Restart the filter at ``state``.

        Parameters
        ----------
        state : array_like
            Initial estimate.
        covariance : array_like, optional
            Initial covariance; by default the measurement noise on the measured components
            (as if initialised from one measurement).
        """
        state = self._check_state(state).copy()
        state[_YAW] = _wrap(state[_YAW])
        cov = (
            self._default_covariance()
            if covariance is None
            else _covariance("covariance", None, covariance, self.dim_x, "")
        )
        self._ekf.x = state.reshape(-1, 1)
        self._ekf.P = cov
        self._ready = True
        self._nis = float("nan")

    def nees(self, true_state: np.ndarray) -> float:
        """Return the normalised estimation error squared against ``true_state``.

        ``e' P^-1 e`` with the heading error wrapped; for a consistent filter its mean is the
        state dimension.
        """
        self._require_ready()
        err = self._check_state(true_state) - self._ekf.x[:, 0]
        err[_YAW] = _wrap(err[_YAW])
        return float(err @ np.linalg.solve(self._ekf.P, err))

    # -------------------------------------------------------------- update
    def _masked_model(self, mask: tuple[bool, ...]):
        model = self._masked.get(mask)
        if model is None:
            idx = np.flatnonzero(mask)
            H = np.zeros((idx.size, self.dim_x))
            H[np.arange(idx.size), idx] = 1.0
            R = self.measurement_noise[np.ix_(idx, idx)]
            yaw_pos = int(np.flatnonzero(idx == _YAW)[0]) if _YAW in idx else None

            def hjacobian(x, H=H):
                return H

            def hx(x, idx=idx):
                return x[idx]

            def residual(z, h, yaw_pos=yaw_pos):
                y = z - h
                if yaw_pos is not None:
                    y[yaw_pos] = (y[yaw_pos] + math.pi) % (2.0 * math.pi) - math.pi
                return y

            model = (idx, hjacobian, hx, residual, R)
            self._masked[mask] = model
        return model

    def update(self, measurement: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Correct the estimate with a measurement of ``[x, y, yaw, v]``.

        Parameters
        ----------
        measurement : array_like, shape (4,)
            Measured position [m], heading [rad] and speed [m/s], world frame. Entries that the
            mask drops may be NaN.
        mask : array_like of bool, shape (4,), optional
            Which components were measured; all by default. An all-False mask skips the
            update.
        """
        self._require_ready()
        z = np.asarray(measurement, dtype=float)
        if z.shape != (_MEAS_DIM,):
            raise ValueError(f"measurement must have shape ({_MEAS_DIM},), got {z.shape}")
        if mask is None:
            key = (True,) * _MEAS_DIM
        else:
            m = np.asarray(mask)
            if m.shape != (_MEAS_DIM,) or m.dtype != bool:
                raise ValueError(f"mask must be a boolean array of shape (4,), got {mask!r}")
            key = tuple(bool(b) for b in m)
        if not any(key):
            return
        idx, hjacobian, hx, residual, R = self._masked_model(key)
        z = z[idx]
        if not np.isfinite(z).all():
            raise ValueError(f"measurement contains NaN or infinity where measured: {z}")
        ekf = self._ekf
        ekf.update(z.reshape(-1, 1), hjacobian, hx, R=R, residual=residual)
        ekf.x[_YAW, 0] = _wrap(ekf.x[_YAW, 0])
        y = ekf.y[:, 0]
        self._nis = float(y @ ekf.SI @ y)


class EgoStateEstimator(_EKFEstimator):
    """EKF on the ego state ``[x, y, yaw, v]`` with the kinematic bicycle as process model.

    Parameters
    ----------
    params : VehicleParams, optional
        Vehicle geometry; highway-env's by default.
    dt : float
        Prediction step [s].
    process_std : sequence of 4 floats
        Per-step standard deviations of additive process noise on ``[x, y, yaw, v]``
        ([m], [m], [rad], [m/s]); model error of the bicycle and of the actuation.
    measurement_std : sequence of 4 floats
        Standard deviations of the measured ``[x, y, yaw, v]``; position 0.5 m, heading
        0.02 rad and speed 0.5 m/s by default.
    process_noise, measurement_noise : ndarray, shape (4, 4), optional
        Full covariances; they override the corresponding ``*_std``.
    integrator : {"euler", "rk4"}
        Discretisation of the bicycle (``"euler"`` is the simulator's).

    Notes
    -----
    Call :meth:`reset` first, then alternate :meth:`predict` (with the inputs applied over the
    step) and :meth:`update`. The propagation is the bicycle's step and the covariance uses its
    analytic discrete Jacobian at the prior estimate.
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        *,
        process_std: Sequence[float] = (0.05, 0.05, 0.01, 0.1),
        measurement_std: Sequence[float] = DEFAULT_MEASUREMENT_STD,
        process_noise: np.ndarray | None = None,
        measurement_noise: np.ndarray | None = None,
        integrator: str = "euler",
    ) -> None:
        self.model = KinematicBicycle(params, integrator)  # validates the integrator
        self.params = self.model.params
        self.process_noise = _covariance(
            "process_noise", process_std, process_noise, 4, "process_std"
        )
        super().__init__(dt, self.process_noise, measurement_std, measurement_noise)

    def _default_covariance(self) -> np.ndarray:
        return self.measurement_noise.copy()

    def _propagate(self, x: np.ndarray, u) -> np.ndarray:
        # inputs were validated in predict(); skip the model's own checks on this hot path
        return self.model.step(np.asarray(x, dtype=float), u[0], u[1], self.dt, validate=False)

    def predict(self, accel: float, wheel_angle: float) -> None:
        """Propagate the estimate over one step with the applied inputs.

        Parameters
        ----------
        accel : float
            Acceleration applied over the step [m/s^2].
        wheel_angle : float
            Front wheel angle applied over the step [rad], ``|wheel_angle| < pi/2``.
        """
        self._require_ready()
        accel = _real("accel", accel)
        wheel_angle = _real("wheel_angle", wheel_angle)
        if abs(wheel_angle) >= math.pi / 2:
            raise ValueError(f"wheel_angle must satisfy |wheel_angle| < pi/2, got {wheel_angle}")
        ekf = self._ekf
        ekf.F = self.model.jacobians(ekf.x[:, 0], accel, wheel_angle, self.dt, validate=False)[0]
        ekf.predict(u=(accel, wheel_angle))
        ekf.x[_YAW, 0] = _wrap(ekf.x[_YAW, 0])


class AgentStateEstimator(_EKFEstimator):
    """EKF on another vehicle's state ``[x, y, yaw, v, yaw_rate]`` (constant turn rate and speed).

    The process propagates with the heading at mid-step,
    ``x += v dt cos(yaw + yaw_rate dt / 2)`` (likewise ``y``), ``yaw += yaw_rate dt``, and
    models unknown inputs as white acceleration and yaw acceleration noise.

    Parameters
    ----------
    dt : float
        Prediction step [s].
    accel_std : float
        Standard deviation of the unknown longitudinal acceleration [m/s^2].
    yaw_accel_std : float
        Standard deviation of the unknown yaw acceleration [rad/s^2].
    measurement_std : sequence of 4 floats
        Standard deviations of the measured ``[x, y, yaw, v]``.
    measurement_noise : ndarray, shape (4, 4), optional
        Full measurement covariance; overrides ``measurement_std``.
    initial_yaw_rate_std : float
        Prior standard deviation of the (unmeasured) yaw rate after :meth:`reset` [rad/s].
    """

    dim_x = 5

    def __init__(
        self,
        dt: float = 0.1,
        *,
        accel_std: float = 1.0,
        yaw_accel_std: float = 0.3,
        measurement_std: Sequence[float] = DEFAULT_MEASUREMENT_STD,
        measurement_noise: np.ndarray | None = None,
        initial_yaw_rate_std: float = 0.2,
    ) -> None:
        self.accel_std = _real("accel_std", accel_std)
        self.yaw_accel_std = _real("yaw_accel_std", yaw_accel_std)
        self.initial_yaw_rate_std = _real("initial_yaw_rate_std", initial_yaw_rate_std)
        for name in ("accel_std", "yaw_accel_std", "initial_yaw_rate_std"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        super().__init__(dt, np.zeros((5, 5)), measurement_std, measurement_noise)

    def _default_covariance(self) -> np.ndarray:
        cov = np.zeros((5, 5))
        cov[:4, :4] = self.measurement_noise
        cov[4, 4] = self.initial_yaw_rate_std**2
        return cov

    def reset(self, state: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """Restart the filter at ``state``.

        Parameters
        ----------
        state : array_like, shape (5,) or (4,)
            Initial ``[x, y, yaw, v, yaw_rate]``; a 4-vector (a measurement) starts with zero
            yaw rate.
        covariance : array_like, shape (5, 5), optional
            Initial covariance; by default the measurement noise and ``initial_yaw_rate_std``.
        """
        state = np.asarray(state, dtype=float)
        if state.shape == (4,):
            state = np.append(state, 0.0)
        super().reset(state, covariance)

    def _propagate(self, x: np.ndarray, u) -> np.ndarray:
        dt = self.dt
        yaw, v, omega = x[2], x[3], x[4]
        mid = yaw + 0.5 * omega * dt
        return np.array(
            [
                x[0] + v * dt * math.cos(mid),
                x[1] + v * dt * math.sin(mid),
                yaw + omega * dt,
                v,
                omega,
            ]
        )

    def jacobians(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the process Jacobian ``F`` and the process noise ``Q`` at ``state``.

        ``Q = G diag(accel_std^2, yaw_accel_std^2) G'`` with the noise gain ``G`` of white
        acceleration and yaw acceleration held over the step.
        """
        state = self._check_state(state)
        dt = self.dt
        yaw, v, omega = state[2], state[3], state[4]
        mid = yaw + 0.5 * omega * dt
        c, s = math.cos(mid), math.sin(mid)
        F = np.eye(5)
        F[0, 2] = -v * dt * s
        F[0, 3] = dt * c
        F[0, 4] = -0.5 * v * dt * dt * s
        F[1, 2] = v * dt * c
        F[1, 3] = dt * s
        F[1, 4] = 0.5 * v * dt * dt * c
        F[2, 4] = dt
        G = np.zeros((5, 2))
        G[0, 0] = 0.5 * dt * dt * c
        G[1, 0] = 0.5 * dt * dt * s
        G[3, 0] = dt
        G[2, 1] = 0.5 * dt * dt
        G[4, 1] = dt
        Q = G @ np.diag([self.accel_std**2, self.yaw_accel_std**2]) @ G.T
        return F, Q

    def predict(self) -> None:
        """Propagate the estimate over one step."""
        self._require_ready()
        ekf = self._ekf
        ekf.F, ekf.Q = self.jacobians(ekf.x[:, 0])
        ekf.predict()
        ekf.x[_YAW, 0] = _wrap(ekf.x[_YAW, 0])


class AgentTracks:
    """Track several agents, one :class:`AgentStateEstimator` per identity.

    Association is given (each measurement comes with its agent's key), as from a tracker with
    identities. An agent measured for the first time starts a track at its measurement; an agent
    missing from an update loses its track.

    Parameters
    ----------
    dt : float
        The estimators' prediction step [s]; an update ``k`` steps after a track's last one
        predicts ``k`` times first.
    **estimator_kwargs
        Passed to every :class:`AgentStateEstimator` (``accel_std``, ``yaw_accel_std``,
        ``measurement_std``, ...); validated here, once.
    """

    def __init__(self, dt: float = 0.1, **estimator_kwargs) -> None:
        AgentStateEstimator(dt, **estimator_kwargs)  # validate the settings at the boundary
        self.dt = float(dt)
        self._kwargs = dict(estimator_kwargs)
        self._tracks: dict[Hashable, tuple[AgentStateEstimator, float]] = {}

    def __len__(self) -> int:
        return len(self._tracks)

    def reset(self) -> None:
        """Forget every track."""
        self._tracks.clear()

    def update(self, keys: Sequence[Hashable], measurements: np.ndarray, time: float) -> np.ndarray:
        """Correct the tracks with this step's measurements and return the estimates.

        Parameters
        ----------
        keys : sequence of hashable
            The agent of each measurement row (distinct).
        measurements : array_like, shape (n, 4)
            Measured world ``[x, y, yaw, v]`` per agent.
        time : float
            Time of the measurements [s]; must not decrease between calls.

        Returns
        -------
        ndarray, shape (n, 4)
            The estimated ``[x, y, yaw, v]`` per row (a new track returns its measurement).
        """
        z = np.asarray(measurements, dtype=float)
        keys = list(keys)
        if z.ndim != 2 or z.shape[1] != _MEAS_DIM or z.shape[0] != len(keys):
            raise ValueError(
                f"measurements must have shape ({len(keys)}, {_MEAS_DIM}), got {z.shape}"
            )
        if not np.isfinite(z).all():
            bad = sorted({int(i) for i in np.flatnonzero(~np.isfinite(z).all(axis=1))})
            raise ValueError(f"measurements contain NaN or infinity in rows {bad}")
        if len(set(keys)) != len(keys):
            raise ValueError("keys must be distinct")
        time = _real("time", time)
        tracks: dict[Hashable, tuple[AgentStateEstimator, float]] = {}
        out = np.empty_like(z)
        for row, key in enumerate(keys):
            entry = self._tracks.get(key)
            if entry is None:
                est = AgentStateEstimator(self.dt, **self._kwargs)
                est.reset(z[row])
            else:
                est, last = entry
                if time < last - 1e-9:
                    raise ValueError(f"time went back from {last} to {time}")
                for _ in range(max(1, round((time - last) / self.dt))):
                    est.predict()
                est.update(z[row])
            tracks[key] = (est, time)
            out[row] = est.state[:4]
        self._tracks = tracks
        return out
