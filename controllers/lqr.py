r"""Split LQR trackers after nuPlan: a longitudinal speed LQR and a lateral LQR on error states.

Both trackers share the same longitudinal loop and reference processing; they differ in how the
lateral gain is obtained:

* :class:`LQRTracker` (``"lqr"``) solves a finite-horizon, time-varying LQR by a backward Riccati
  recursion along the previewed reference curvature (affine terms included).
* :class:`InfiniteHorizonLQRTracker` (``"lqr-dlqr"``) uses python-control's ``dlqr`` on the
  lateral error model at the current speed (gains cached on a speed grid) plus curvature
  feed-forward.

Lateral error model
-------------------
The state is at the centre of gravity (``l_r = L / 2``), so the nuPlan error model (written at the
rear axle) is rederived by linearising the bicycle about the reference. With the slip angle
:math:`b(\delta) = \arctan(l_r / L \tan\delta)`, the path tangent :math:`\theta_p`, its curvature
:math:`\kappa` and the steady-state slip on that curve :math:`b_r = \arcsin(l_r \kappa)` (wheel
angle :math:`\delta_r = b^{-1}(b_r)`), the error states are

* ``e``: signed lateral offset from the path (positive towards +y of the path frame),
* ``psi``: body yaw minus the reference body yaw :math:`\theta_p - b_r` (zero when the vehicle
  sits on the path in the steady state of the curve),
* ``delta``: the wheel angle applied during the previous step,

and, to first order about :math:`(0, 0, \delta_r)`,

.. math::

    \dot e = v\,\psi + v\,b'(\delta_r)(\delta - \delta_r), \qquad
    \dot\psi = \frac{v \cos b_r\, b'(\delta_r)}{l_r} (\delta - \delta_r) + \dot b_r, \qquad
    \dot\delta = u .

The input is the wheel-angle rate ``u``. Each call outputs ``delta_applied = delta + dt * u``,
held constant over the step as the simulator does, so the discrete model is Euler on the above
with the *updated* wheel angle in the first two rows (``B`` has ``dt**2`` entries in ``e`` and
``psi``); that is exactly what :meth:`KinematicBicycle.step` does with a held wheel angle.
For small angles ``b' = l_r / L``, ``cos b_r = 1`` and the model reduces to nuPlan's with an extra
``v l_r / L delta`` term in ``e``: the centre of gravity moves sideways when the wheels turn.

Reference processing
--------------------
As in nuPlan, finite-difference estimates of the reference are regularised by least squares: the
reference speed over the horizon is fitted by an initial speed and piecewise-constant
accelerations with ``jerk_penalty`` on consecutive acceleration differences (residuals in
displacement units, ``dt * speed``), and the previewed curvature by an initial curvature and
piecewise-constant curvature rates with ``curvature_rate_penalty`` on the rates (residuals are
heading increments ``v dt kappa``). The speed target is the fitted speed one tracking horizon
ahead; the longitudinal LQR is nuPlan's one-step problem on ``v_next = v + (N dt) a``.

The curvature preview is indexed by arc length: the vehicle's projection on the path plus the
distance it travels at the planned speed profile, mapped to reference times. Beyond the end of the
reference the path continues straight (as :meth:`ReferenceTrajectory.sample` extrapolates).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import control
import numpy as np

from controllers.base import ReferenceTrajectory, Tracker, TrackerOutput, TrackerStatus
from dynamics import ActuationMap, VehicleParams

__all__ = [
    "InfiniteHorizonLQRTracker",
    "LQRConfig",
    "LQRTracker",
    "lateral_error_model",
    "riccati_recursion",
]

_MIN_FIT_SPEED = 1.0  # floor on the speed that weights the curvature fit [m/s]


# ---------------------------------------------------------------------------- validation
def _check_finite(name: str, value: float, *, positive: bool = False, nonneg: bool = False):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if nonneg and value < 0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return value


def _check_weights(name: str, value, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1) if np.ndim(value) else np.full(size, value)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have {size} entries, got shape {np.shape(value)}")
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
    return arr.astype(float)


# ---------------------------------------------------------------------------- model
def _slip_terms(curvature: np.ndarray, params: VehicleParams):
    """Return ``(b_r, delta_r, b'(delta_r), cos b_r)`` of the steady state on ``curvature``."""
    ratio = params.lr_ratio
    sin_b = np.clip(params.rear_to_cg * np.asarray(curvature, dtype=float), -0.99, 0.99)
    b_ref = np.arcsin(sin_b)
    tan_d = np.tan(b_ref) / ratio
    delta_ref = np.arctan(tan_d)
    dbeta = ratio * (1.0 + tan_d * tan_d) / (1.0 + (ratio * tan_d) ** 2)
    return b_ref, delta_ref, dbeta, np.cos(b_ref)


def lateral_error_model(
    speed: np.ndarray,
    curvature: np.ndarray,
    dt: float,
    params: VehicleParams | None = None,
    next_curvature: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Return the discrete lateral error model ``x+ = A x + B u + g`` along a reference.

    The state is ``[lateral error, heading error, wheel angle]`` and the input the wheel-angle
    rate (see the module notes for the derivation at the centre of gravity).

    Parameters
    ----------
    speed : array_like, shape (N,) or scalar
        Speed over each step [m/s].
    curvature : array_like, shape (N,) or scalar
        Path curvature over each step [1/m].
    dt : float
        Step length [s].
    params : VehicleParams, optional
        Vehicle geometry; highway-env's by default.
    next_curvature : array_like, shape (N,), optional
        Curvature at the end of each step, for the ``db_r/dt`` term of the heading error; the
        curvature is taken as constant over the step when omitted.

    Returns
    -------
    A : ndarray, shape (N, 3, 3)
    B : ndarray, shape (N, 3)
    g : ndarray, shape (N, 3)
        Affine term; zero on a straight path.
    """
    params = params if params is not None else VehicleParams.highway_env()
    dt = _check_finite("dt", dt, positive=True)
    speed, curvature = np.broadcast_arrays(
        np.atleast_1d(np.asarray(speed, dtype=float)),
        np.atleast_1d(np.asarray(curvature, dtype=float)),
    )
    if not (np.isfinite(speed).all() and np.isfinite(curvature).all()):
        raise ValueError("speed and curvature must be finite")
    n = speed.size
    b_ref, delta_ref, dbeta, cos_b = _slip_terms(curvature, params)
    if next_curvature is None:
        db_ref = np.zeros(n)
    else:
        db_ref = _slip_terms(np.broadcast_to(next_curvature, (n,)), params)[0] - b_ref
    k_e = dt * speed * dbeta  # d e+ / d delta_applied
    k_psi = dt * speed * cos_b * dbeta / params.rear_to_cg  # d psi+ / d delta_applied
    A = np.zeros((n, 3, 3))
    A[:, 0, 0] = A[:, 1, 1] = A[:, 2, 2] = 1.0
    A[:, 0, 1] = dt * speed
    A[:, 0, 2] = k_e
    A[:, 1, 2] = k_psi
    B = np.empty((n, 3))
    B[:, 0] = dt * k_e
    B[:, 1] = dt * k_psi
    B[:, 2] = dt
    g = np.zeros((n, 3))
    g[:, 0] = -k_e * delta_ref
    g[:, 1] = -k_psi * delta_ref + db_ref
    return A, B, g


def riccati_recursion(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: float,
    Q_terminal: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Solve a finite-horizon, time-varying LQR with a scalar input by backward recursion.

    Minimises :math:`\sum_{k<N} (x_k^T Q x_k + R u_k^2) + x_N^T Q_N x_N` subject to
    :math:`x_{k+1} = A_k x_k + B_k u_k`; affine dynamics are handled by augmenting the state with
    a constant 1.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n)
    Q : ndarray, shape (n, n)
        Stage cost, symmetric positive semi-definite.
    R : float
        Input weight, positive.
    Q_terminal : ndarray, shape (n, n), optional
        Terminal cost; ``Q`` by default.

    Returns
    -------
    K : ndarray, shape (N, n)
        Gains, ``u_k = -K_k x_k``.
    P0 : ndarray, shape (n, n)
        Cost-to-go matrix at step 0.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ValueError(f"A must have shape (N, n, n), got {A.shape}")
    n_steps, n = A.shape[0], A.shape[1]
    if B.shape != (n_steps, n):
        raise ValueError(f"B must have shape ({n_steps}, {n}), got {B.shape}")
    Q = np.asarray(Q, dtype=float)
    if Q.shape != (n, n):
        raise ValueError(f"Q must have shape ({n}, {n}), got {Q.shape}")
    R = _check_finite("R", R, positive=True)
    P = Q if Q_terminal is None else np.asarray(Q_terminal, dtype=float)
    if P.shape != (n, n):
        raise ValueError(f"Q_terminal must have shape ({n}, {n}), got {P.shape}")
    # H = [A B]' P [A B] holds A'PA, A'PB and B'PB in one product.
    M = np.concatenate([A, B[:, :, None]], axis=2)
    MT = M.transpose(0, 2, 1)
    gains = np.empty((n_steps, n))
    for k in range(n_steps - 1, -1, -1):
        H = MT[k] @ P @ M[k]
        h = H[n, :n]
        s = R + H[n, n]
        gains[k] = h / s
        P = Q + H[:n, :n] - np.multiply.outer(h, h) / s
    return gains, 0.5 * (P + P.T)


def _lateral_riccati(
    a01: list[float],
    a02: list[float],
    a12: list[float],
    g0: list[float],
    g1: list[float],
    dt: float,
    q: list[float],
    r: float,
) -> np.ndarray:
    """Scalar backward Riccati recursion for the sparse lateral error model.

    ``A_k = [[1, a01, a02], [0, 1, a12], [0, 0, 1]]``, ``B_k = [dt a02, dt a12, dt]``, affine
    ``g_k = [g0, g1, 0]``; cost-to-go ``x'Px + 2 l'x`` with stage and terminal cost
    ``diag(q)``. Returns ``(N, 4)`` gains ``[K_e, K_psi, K_delta, k_affine]``.
    """
    q0, q1, q2 = q
    p00, p01, p02, p11, p12, p22 = q0, 0.0, 0.0, q1, 0.0, q2
    l0 = l1 = l2 = 0.0
    n_steps = len(a01)
    out = [None] * n_steps
    for k in range(n_steps - 1, -1, -1):
        x01, x02, x12, y0, y1 = a01[k], a02[k], a12[k], g0[k], g1[k]
        c0, c1 = dt * x02, dt * x12
        # X = P A, then the upper triangle of H = A' P A.
        X01 = x01 * p00 + p01
        X02 = x02 * p00 + x12 * p01 + p02
        X11 = x01 * p01 + p11
        X12 = x02 * p01 + x12 * p11 + p12
        X22 = x02 * p02 + x12 * p12 + p22
        H11 = x01 * X01 + X11
        H12 = x01 * X02 + X12
        H22 = x02 * X02 + x12 * X12 + X22
        # w = P g + l (affine part of the cost-to-go gradient), pb = P B.
        w0 = p00 * y0 + p01 * y1 + l0
        w1 = p01 * y0 + p11 * y1 + l1
        w2 = p02 * y0 + p12 * y1 + l2
        pb0 = p00 * c0 + p01 * c1 + p02 * dt
        pb1 = p01 * c0 + p11 * c1 + p12 * dt
        pb2 = p02 * c0 + p12 * c1 + p22 * dt
        h0 = pb0  # h = B' P A
        h1 = x01 * pb0 + pb1
        h2 = x02 * pb0 + x12 * pb1 + pb2
        s = r + c0 * pb0 + c1 * pb1 + dt * pb2
        bw = c0 * w0 + c1 * w1 + dt * w2
        K0, K1, K2, kf = h0 / s, h1 / s, h2 / s, bw / s
        out[k] = (K0, K1, K2, kf)
        p00, p01, p02 = q0 + p00 - h0 * K0, X01 - h0 * K1, X02 - h0 * K2
        p11, p12, p22 = q1 + H11 - h1 * K1, H12 - h1 * K2, q2 + H22 - h2 * K2
        l0, l1, l2 = w0 - h0 * kf, x01 * w0 + w1 - h1 * kf, x02 * w0 + x12 * w1 + w2 - h2 * kf
    return np.array(out)


# ---------------------------------------------------------------------------- fits
def _speed_fit_rows(horizon: int, dt: float, jerk_penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows giving the fitted speed at step N and the fitted first acceleration.

    nuPlan's jerk-penalised fit: unknowns ``[v_0, a_0..a_{N-1}]``, residuals ``dt (v_k - v_ref_k)``
    (displacement units) for ``k = 0..N``, penalty ``jerk_penalty * sum (a_{k+1} - a_k)^2``. The
    fit is linear in the samples, so ``v_N = w_v @ v_ref`` and ``a_0 = w_a @ v_ref``.
    """
    n = horizon
    C = np.zeros((n + 1, n + 1))
    C[:, 0] = 1.0
    for k in range(1, n + 1):
        C[k, 1 : k + 1] = dt
    D = np.zeros((max(n - 1, 0), n + 1))
    for k in range(n - 1):
        D[k, k + 1], D[k, k + 2] = -1.0, 1.0
    solve = np.linalg.solve(dt * dt * C.T @ C + jerk_penalty * D.T @ D, dt * dt * C.T)
    return C[n] @ solve, solve[1]


# ---------------------------------------------------------------------------- trackers
@dataclass(frozen=True)
class LQRConfig:
    """Weights, horizon and regularisation of the split LQR trackers (nuPlan's defaults).

    Parameters
    ----------
    q_longitudinal, r_longitudinal : float
        Weights of the one-step speed LQR (nuPlan: 10, 1).
    q_lateral : sequence of 3 floats
        Stage and terminal weights of ``[lateral error, heading error, wheel angle]``
        (nuPlan: 1, 10, 0).
    r_lateral : float
        Weight of the wheel-angle rate (nuPlan: 1).
    tracking_horizon : int
        Steps of the lateral horizon and of the speed look-ahead (nuPlan: 10).
    jerk_penalty, curvature_rate_penalty : float
        Regularisation of the reference speed and curvature fits (nuPlan: 1e-4, 1e-2).
    stopping_velocity, stopping_gain : float
        Below this speed (vehicle and reference) a P-controller with this gain holds the stop
        and the wheel angle is frozen (nuPlan: 0.2 m/s, 0.5).
    acceleration_feedforward : bool
        Penalise the deviation from the fitted reference acceleration instead of the
        acceleration itself (not in nuPlan). The speed-only loop otherwise lags a decelerating
        reference by ``r / (q N dt)`` of its deceleration (0.3 m/s at 3 m/s^2) and overshoots a
        time-indexed stop by about 3 m; with it, about 1 m.

    Raises
    ------
    ValueError
        For a value out of range; the message names it.
    """

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_velocity: float = 0.2
    stopping_gain: float = 0.5
    acceleration_feedforward: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.acceleration_feedforward, (bool, np.bool_)):
            raise ValueError(
                f"acceleration_feedforward must be a bool, got {self.acceleration_feedforward!r}"
            )
        checks = {
            "q_longitudinal": {"nonneg": True},
            "r_longitudinal": {"positive": True},
            "r_lateral": {"positive": True},
            "jerk_penalty": {"positive": True},
            "curvature_rate_penalty": {"positive": True},
            "stopping_velocity": {"nonneg": True},
            "stopping_gain": {"positive": True},
        }
        for name, kind in checks.items():
            object.__setattr__(self, name, _check_finite(name, getattr(self, name), **kind))
        weights = tuple(_check_weights("q_lateral", self.q_lateral, 3).tolist())
        object.__setattr__(self, "q_lateral", weights)
        object.__setattr__(self, "acceleration_feedforward", bool(self.acceleration_feedforward))
        horizon = self.tracking_horizon
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"tracking_horizon must be a positive integer, got {horizon!r}")
        object.__setattr__(self, "tracking_horizon", int(horizon))


def lqr_config(config: LQRConfig | None, overrides: dict) -> LQRConfig:
    """Return ``config`` (the default one if None) with ``overrides`` replaced, validated.

    Raises
    ------
    ValueError
        For a config of another type or an override that is not an :class:`LQRConfig` field.
    """
    if config is None:
        config = LQRConfig()
    if not isinstance(config, LQRConfig):
        raise ValueError(f"config must be an LQRConfig, got {type(config).__name__}")
    unknown = sorted(set(overrides) - set(LQRConfig.__dataclass_fields__))
    if unknown:
        raise ValueError(
            f"unknown LQR settings {unknown}; choose from {list(LQRConfig.__dataclass_fields__)}"
        )
    return dataclasses.replace(config, **overrides) if overrides else config


class _SplitLQRBase(Tracker):
    """Longitudinal LQR and reference processing shared by the two lateral solvers.

    The parameters are :class:`LQRTracker`'s.
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
        *,
        config: LQRConfig | None = None,
        **overrides,
    ) -> None:
        super().__init__(params, dt, actuation)
        self.config = c = lqr_config(config, overrides)
        self.acceleration_feedforward = c.acceleration_feedforward  # the expert switches it
        self.q_longitudinal, self.r_longitudinal = c.q_longitudinal, c.r_longitudinal
        self.q_lateral = np.array(c.q_lateral, dtype=float)
        self.r_lateral = c.r_lateral
        self.tracking_horizon = c.tracking_horizon
        self.jerk_penalty = c.jerk_penalty
        self.curvature_rate_penalty = c.curvature_rate_penalty
        self.stopping_velocity, self.stopping_gain = c.stopping_velocity, c.stopping_gain

        n = self.tracking_horizon
        self._steps = np.arange(n + 1) * self.dt
        self._speed_row, self._accel_row = _speed_fit_rows(n, self.dt, self.jerk_penalty)
        # Curvature fit: kappa = C x, x = [kappa_0, rate_0..rate_{N-2}].
        self._kappa_basis = np.tril(np.ones((n, n)), -1)[:, : n - 1] * self.dt
        self._kappa_basis = np.hstack([np.ones((n, 1)), self._kappa_basis])
        self._kappa_reg = np.diag(np.r_[1e-10, np.full(n - 1, self.curvature_rate_penalty)])
        self._wheel_angle = 0.0
        self._cached_ref: ReferenceTrajectory | None = None
        self._cached_arc = np.zeros(0)
        self._setup()

    def _setup(self) -> None:
        """Precompute what the lateral solver needs (called at the end of ``__init__``)."""

    # -------------------------------------------------------------- state
    @property
    def wheel_angle(self) -> float:
        """Return the wheel angle the tracker believes is applied [rad]."""
        return self._wheel_angle

    def reset(self, wheel_angle: float = 0.0) -> None:
        """Forget the integrated wheel angle (set it to ``wheel_angle``, straight by default)."""
        wheel_angle = _check_finite("wheel_angle", wheel_angle)
        limit = self.params.max_wheel_angle
        if abs(wheel_angle) > limit:
            raise ValueError(
                f"wheel_angle must satisfy |wheel_angle| <= {limit}, got {wheel_angle}"
            )
        self._wheel_angle = wheel_angle

    def set_applied_input(self, accel: float, wheel_angle: float) -> None:
        """Continue from the wheel angle that was applied (clipped to the limit).

        The tracker integrates its own wheel angle; when the car was steered by something else
        (an ensemble's mean), its next rate must start from what the vehicle did.
        """
        super().set_applied_input(accel, wheel_angle)
        limit = self.params.max_wheel_angle
        self._wheel_angle = min(max(float(wheel_angle), -limit), limit)

    # -------------------------------------------------------------- reference processing
    def _arc_length(self, reference: ReferenceTrajectory) -> np.ndarray:
        if reference is not self._cached_ref:
            seg = np.hypot(*np.diff(reference.poses[:, :2], axis=0).T)
            self._cached_arc = np.concatenate([[0.0], np.cumsum(seg)])
            self._cached_ref = reference
        return self._cached_arc

    def reference_speed(self, reference: ReferenceTrajectory) -> tuple[float, float]:
        """Return the regularised reference speed one horizon ahead and acceleration now.

        Returns
        -------
        speed : float
            Fitted reference speed at ``t = N dt`` [m/s].
        accel : float
            Fitted reference acceleration over the first step [m/s^2].
        """
        speeds = reference.sample(self._steps)[:, 3]
        return float(self._speed_row @ speeds), float(self._accel_row @ speeds)

    def longitudinal_command(
        self, speed: float, reference_speed: float, reference_accel: float = 0.0
    ) -> float:
        """Return the longitudinal LQR (or stopping P-controller) acceleration [m/s^2].

        nuPlan's one-step LQR on ``v_N = v + (N dt) a`` with cost
        ``q (v_N - v_ref)^2 + r (a - a_ff)^2``, where ``a_ff = reference_accel`` (nuPlan: 0, the
        default unless ``acceleration_feedforward``). When both speeds are below
        ``stopping_velocity``, ``a = -k_p (v - v_ref)``.
        """
        if speed <= self.stopping_velocity and reference_speed <= self.stopping_velocity:
            return -self.stopping_gain * (speed - reference_speed)
        b = self.tracking_horizon * self.dt
        q, r = self.q_longitudinal, self.r_longitudinal
        a_ff = reference_accel
        return a_ff + q * b * (reference_speed - speed - b * a_ff) / (q * b * b + r)

    def preview_curvature(
        self, reference: ReferenceTrajectory, arc_length: float, speeds: np.ndarray
    ) -> np.ndarray:
        """Return the regularised curvature over the horizon steps, shape (N,).

        Parameters
        ----------
        reference : ReferenceTrajectory
            The tracked reference.
        arc_length : float
            Arc length of the vehicle's projection on the reference path [m].
        speeds : ndarray, shape (N,)
            Planned speed over each step [m/s].
        """
        arc = self._arc_length(reference)
        travelled = arc_length + self.dt * np.concatenate([[0.0], np.cumsum(speeds[:-1])])
        times = np.interp(travelled, arc, reference.times)
        raw = np.where(travelled <= arc[-1], reference.curvature(times), 0.0)
        weight = (self.dt * np.maximum(np.abs(speeds), _MIN_FIT_SPEED)) ** 2
        basis = self._kappa_basis
        weighted = basis * weight[:, None]
        coeffs = np.linalg.solve(basis.T @ weighted + self._kappa_reg, weighted.T @ raw)
        return basis @ coeffs

    # -------------------------------------------------------------- tracking
    def _lateral_rate(
        self, heading_error: float, lateral_error: float, speeds: np.ndarray, kappa: np.ndarray
    ) -> float:
        raise NotImplementedError

    def _track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        speed = float(state[3])
        v_ref, a_ref = self.reference_speed(reference)
        arc_length, lateral_error, path_yaw = reference.project(state[:2])
        accel = self.longitudinal_command(
            speed, v_ref, a_ref if self.acceleration_feedforward else 0.0
        )
        stopping = speed <= self.stopping_velocity and v_ref <= self.stopping_velocity
        if stopping:
            return TrackerOutput(accel, self._wheel_angle, TrackerStatus(status="stopping"))
        n = self.tracking_horizon
        speeds = np.maximum(speed + accel * self._steps[:n], 0.0)
        kappa = self.preview_curvature(reference, arc_length, speeds)
        b_ref0 = math.asin(min(max(self.params.rear_to_cg * kappa[0], -0.99), 0.99))
        heading_error = (state[2] - path_yaw + b_ref0 + math.pi) % (2.0 * math.pi) - math.pi
        rate = self._lateral_rate(heading_error, lateral_error, speeds, kappa)
        limit = self.params.max_wheel_angle
        wheel = min(max(self._wheel_angle + self.dt * rate, -limit), limit)
        self._wheel_angle = wheel
        return TrackerOutput(accel, wheel, TrackerStatus())


class LQRTracker(_SplitLQRBase):
    """nuPlan-style split tracker: longitudinal speed LQR plus finite-horizon lateral LTV LQR.

    Parameters
    ----------
    params : VehicleParams, optional
        Vehicle model; highway-env's by default.
    dt : float
        Control period and discretisation step [s].
    actuation : ActuationMap, optional
        Map to control tuples.
    config : LQRConfig, optional
        Weights, horizon and regularisation (nuPlan's by default).
    **overrides
        :class:`LQRConfig` fields that replace those of ``config`` (``tracking_horizon=20``).

    Notes
    -----
    The tracker integrates its own wheel angle: each call applies
    ``wheel_angle + dt * rate`` (clipped to the wheel-angle limit) and remembers it, assuming the
    command is executed. :meth:`reset` clears it. nuPlan's tracker holds one rate over the whole
    horizon and weighs only the terminal error; this one solves the full finite-horizon problem
    (stage costs ``Q``, terminal cost ``Q``) by a backward Riccati recursion over the previewed
    speeds and curvatures, and applies the first gain.

    The planned speeds are clipped at zero: the lateral model is for forward driving, and it
    loses lateral control authority at standstill (where the stopping controller takes over).
    """

    name = "lqr"

    def lateral_gains(self, speeds: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """Return the augmented gains ``K_k`` (shape (N, 4)) along the previewed reference.

        ``u_k = -K_k [e, psi, delta, 1]``; the last column is the affine (feed-forward) part.
        The result equals :func:`riccati_recursion` on :func:`lateral_error_model` (with the
        curvature at the end of each step taken from the next step, and the affine term carried
        by a constant state), computed by a scalar recursion that exploits the sparsity of the
        error model (about 5x faster than the dense numpy recursion at N = 10).
        """
        p, dt = self.params, self.dt
        b_ref, delta_ref, dbeta, cos_b = _slip_terms(kappa, p)
        db_ref = np.zeros_like(b_ref)
        db_ref[:-1] = b_ref[1:] - b_ref[:-1]
        k_e = dt * speeds * dbeta
        k_psi = k_e * cos_b / p.rear_to_cg
        return _lateral_riccati(
            (dt * speeds).tolist(),
            k_e.tolist(),
            k_psi.tolist(),
            (-k_e * delta_ref).tolist(),
            (db_ref - k_psi * delta_ref).tolist(),
            dt,
            self.q_lateral.tolist(),
            self.r_lateral,
        )

    def _lateral_rate(
        self, heading_error: float, lateral_error: float, speeds: np.ndarray, kappa: np.ndarray
    ) -> float:
        gains = self.lateral_gains(speeds, kappa)
        k = gains[0]
        return -(k[0] * lateral_error + k[1] * heading_error + k[2] * self._wheel_angle + k[3])


@lru_cache(maxsize=16)
def _dlqr_gain_table(
    params: VehicleParams, dt: float, q: tuple[float, float, float], r: float, grid: tuple
) -> np.ndarray:
    gains = np.empty((len(grid), 3))
    Q = np.diag(q)
    for i, v in enumerate(grid):
        A, B, _ = lateral_error_model(v, 0.0, dt, params)
        K, _, _ = control.dlqr(A[0], B[0][:, None], Q, np.array([[r]]))
        gains[i] = np.asarray(K).reshape(3)
    gains.setflags(write=False)
    return gains


class InfiniteHorizonLQRTracker(_SplitLQRBase):
    """Split tracker with an infinite-horizon lateral LQR from ``control.dlqr``.

    The lateral gain is the discrete LQR of :func:`lateral_error_model` on a straight path at the
    current speed, interpolated from a table over ``speed_grid`` (computed once per parameter
    set). The wheel angle is regulated about the steady-state angle of the previewed curvature,
    with a rate feed-forward from its change over the first step.

    Parameters
    ----------
    params, dt, actuation, config, **overrides
        As for :class:`LQRTracker`; ``tracking_horizon`` sets the speed look-ahead and the
        curvature preview.
    speed_grid : array_like, optional
        Increasing positive speeds [m/s] for the gain table; 0.5 to 40 m/s in 0.5 m/s steps by
        default. Speeds outside it use the nearest end (the lateral model loses
        controllability at standstill).
    """

    name = "lqr-dlqr"

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
        *,
        config: LQRConfig | None = None,
        speed_grid: np.ndarray | None = None,
        **overrides,
    ) -> None:
        self._grid_arg = speed_grid
        super().__init__(params, dt, actuation, config=config, **overrides)

    def _setup(self) -> None:
        speed_grid = self._grid_arg
        grid = np.arange(0.5, 40.0 + 1e-9, 0.5) if speed_grid is None else speed_grid
        grid = np.asarray(grid, dtype=float)
        if grid.ndim != 1 or grid.size < 2 or not np.isfinite(grid).all():
            raise ValueError(f"speed_grid must be 1-D, finite, with >= 2 entries, got {grid!r}")
        if grid[0] <= 0 or np.any(np.diff(grid) <= 0):
            raise ValueError("speed_grid must be positive and strictly increasing")
        self.speed_grid = grid
        self._gains = _dlqr_gain_table(
            self.params, self.dt, tuple(self.q_lateral), self.r_lateral, tuple(grid)
        )

    def gain(self, speed: float) -> np.ndarray:
        """Return the lateral gain ``K`` (shape (3,)) at ``speed``, interpolated on the grid."""
        grid, table = self.speed_grid, self._gains
        v = min(max(float(speed), grid[0]), grid[-1])
        i = min(int(np.searchsorted(grid, v, side="right")) - 1, grid.size - 2)
        w = (v - grid[i]) / (grid[i + 1] - grid[i])
        return (1.0 - w) * table[i] + w * table[i + 1]

    def _lateral_rate(
        self, heading_error: float, lateral_error: float, speeds: np.ndarray, kappa: np.ndarray
    ) -> float:
        k = self.gain(speeds[0])
        _, delta_ref, _, _ = _slip_terms(kappa[:2] if kappa.size > 1 else kappa, self.params)
        feedforward = (delta_ref[-1] - delta_ref[0]) / self.dt
        error = (lateral_error, heading_error, self._wheel_angle - delta_ref[0])
        return feedforward - (k[0] * error[0] + k[1] * error[1] + k[2] * error[2])
