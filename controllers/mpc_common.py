r"""What the two model-predictive trackers share: configuration, reference handling, fallbacks.

:class:`MPCConfig` holds the cost weights, input bounds and rate limits, so that the OSQP
(linear time-varying) and CasADi (nonlinear) trackers solve the same problem by construction.
:class:`MPCTrackerBase` holds the closed-loop bookkeeping both need: sampling and unwrapping the
reference, the shifted warm start, the previously applied input, and the fallback rules when a
solve fails.

The optimal control problem, for states ``x_k = [x, y, yaw, v]`` (world frame) and inputs
``u_k = [a, delta]``, with reference samples ``r_k`` at ``k dt`` (``k = 1..N``):

.. math::

    \min \sum_{k=1}^{N} f_k \left( w_{lon} e_{lon,k}^2 + w_{lat} e_{lat,k}^2
        + w_\psi (\psi_k - \psi^r_k)^2 + w_v (v_k - v^r_k)^2 \right)
    + \sum_{k=0}^{N-1} \left( w_a a_k^2 + w_\delta \delta_k^2
        + w_j \left(\frac{a_k - a_{k-1}}{dt}\right)^2
        + w_{\dot\delta} \left(\frac{\delta_k - \delta_{k-1}}{dt}\right)^2 \right)

where ``(e_lon, e_lat)`` is the position error rotated into the reference's path frame (its yaw
``psi^r_k``), ``f_k = 1`` except ``f_N = terminal_factor``, and ``u_{-1}`` is the previously
applied input. Subject to the bicycle dynamics, ``x_0`` = the current state,
``a_min <= a_k <= a_max``, ``|delta_k| <= delta_max``, ``|a_k - a_{k-1}| <= jerk_max dt`` and
``|delta_k - delta_{k-1}| <= wheel_rate_max dt`` (``k = 0`` included when ``u_{-1}`` is known).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from controllers.base import ReferenceTrajectory, Tracker, TrackerOutput, TrackerStatus
from dynamics import ActuationMap, VehicleParams

TWO_PI = 2.0 * math.pi

_WEIGHTS = (
    "w_longitudinal",
    "w_lateral",
    "w_heading",
    "w_speed",
    "w_accel",
    "w_wheel",
    "w_jerk",
    "w_wheel_rate",
)


@dataclass(frozen=True)
class MPCConfig:
    """Cost weights, bounds and rate limits shared by the MPC trackers.

    Parameters
    ----------
    horizon : int
        Number of steps ``N`` (the trackers' ``dt`` apart; 20-50 at 0.1 s is the intended range).
    w_longitudinal, w_lateral : float
        Weights on the position error along and across the reference's heading [1/m^2].
    w_heading : float
        Weight on the heading error [1/rad^2].
    w_speed : float
        Weight on the speed error [s^2/m^2].
    w_accel, w_wheel : float
        Input effort weights on the acceleration and the wheel angle.
    w_jerk, w_wheel_rate : float
        Weights on the input rates ``(a_k - a_{k-1}) / dt`` and ``(delta_k - delta_{k-1}) / dt``.
    terminal_factor : float
        Multiplies the four tracking weights at the last step (a terminal cost).
    accel_min, accel_max : float
        Acceleration bounds [m/s^2]; intersected with the vehicle's ``+-max_accel``.
    max_wheel_angle : float or None
        Wheel-angle bound [rad]; None uses the vehicle's ``max_wheel_angle`` (a tighter value
        than the vehicle's wins, a looser one is cut to it).
    max_jerk : float
        Bound on ``|a_k - a_{k-1}| / dt`` [m/s^3]; ``math.inf`` disables it.
    max_wheel_rate : float
        Bound on ``|delta_k - delta_{k-1}| / dt`` [rad/s]; ``math.inf`` disables it.

    Raises
    ------
    ValueError
        Naming the offending field, when a value is out of range.
    """

    horizon: int = 20
    w_longitudinal: float = 1.0
    w_lateral: float = 20.0
    w_heading: float = 10.0
    w_speed: float = 1.0
    w_accel: float = 0.1
    w_wheel: float = 0.1
    w_jerk: float = 0.01
    w_wheel_rate: float = 0.5
    terminal_factor: float = 5.0
    accel_min: float = -4.0
    accel_max: float = 3.0
    max_wheel_angle: float | None = None
    max_jerk: float = 10.0
    max_wheel_rate: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)):
            raise ValueError(f"horizon must be an integer, got {self.horizon!r}")
        if not 2 <= self.horizon <= 500:
            raise ValueError(f"horizon must lie in [2, 500], got {self.horizon}")
        for name in (*_WEIGHTS, "terminal_factor", "accel_min", "accel_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"{name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        for name in _WEIGHTS:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        if self.terminal_factor <= 0:
            raise ValueError(f"terminal_factor must be positive, got {self.terminal_factor!r}")
        if self.w_accel + self.w_jerk <= 0:
            raise ValueError("w_accel and w_jerk must not both be zero (acceleration unpenalised)")
        if self.w_wheel + self.w_wheel_rate <= 0:
            raise ValueError(
                "w_wheel and w_wheel_rate must not both be zero (steering unpenalised)"
            )
        if self.accel_max <= 0:
            raise ValueError(f"accel_max must be positive, got {self.accel_max!r}")
        if self.accel_min >= 0:
            raise ValueError(f"accel_min must be negative, got {self.accel_min!r}")
        if self.max_wheel_angle is not None:
            value = self.max_wheel_angle
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"max_wheel_angle must be a real number, got {value!r}")
            if not (0 < value < math.pi / 2):
                raise ValueError(f"max_wheel_angle must lie in (0, pi/2), got {value!r}")
        for name in ("max_jerk", "max_wheel_rate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"{name} must be a real number, got {value!r}")
            if math.isnan(value) or value <= 0:
                raise ValueError(f"{name} must be positive (inf disables it), got {value!r}")

    def bounds(self, params: VehicleParams) -> InputBounds:
        """Return the effective input bounds: this config intersected with the vehicle's limits."""
        wheel = params.max_wheel_angle
        if self.max_wheel_angle is not None:
            wheel = min(wheel, self.max_wheel_angle)
        return InputBounds(
            accel_min=max(self.accel_min, -params.max_accel),
            accel_max=min(self.accel_max, params.max_accel),
            max_wheel_angle=wheel,
            max_jerk=self.max_jerk,
            max_wheel_rate=self.max_wheel_rate,
        )

    def as_dict(self) -> dict[str, float | int | None]:
        """Return the fields as a plain dictionary (for run configuration files)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


class InputBounds(NamedTuple):
    """Effective input bounds of an MPC tracker (see :meth:`MPCConfig.bounds`)."""

    accel_min: float
    accel_max: float
    max_wheel_angle: float
    max_jerk: float
    max_wheel_rate: float

    @property
    def lower(self) -> np.ndarray:
        """Return the lower input bound ``[a_min, -delta_max]``."""
        return np.array([self.accel_min, -self.max_wheel_angle])

    @property
    def upper(self) -> np.ndarray:
        """Return the upper input bound ``[a_max, delta_max]``."""
        return np.array([self.accel_max, self.max_wheel_angle])

    def max_step(self, dt: float) -> np.ndarray:
        """Return the largest input change over one step ``[jerk_max dt, wheel_rate_max dt]``."""
        return np.array([self.max_jerk * dt, self.max_wheel_rate * dt])

    def first_window(self, previous: np.ndarray | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Return the bounds on the first input ``u_0``: the box intersected with the rate window.

        Parameters
        ----------
        previous : ndarray, shape (2,), or None
            The previously applied input; None leaves the rate at ``k = 0`` unconstrained.
        dt : float
            Step length [s].

        Returns
        -------
        lower, upper : ndarray, shape (2,)
            Always a non-empty interval: when the previous input lies outside the box further
            than one step can recover, the window collapses onto the nearest box edge.
        """
        lower, upper = self.lower, self.upper
        if previous is None:
            return lower, upper
        step = self.max_step(dt)
        lo = np.maximum(lower, previous - step)
        hi = np.minimum(upper, previous + step)
        empty = lo > hi
        if empty.any():
            edge = np.clip(previous, lower, upper)
            lo = np.where(empty, edge, lo)
            hi = np.where(empty, edge, hi)
        return lo, hi


def sample_reference(
    reference: ReferenceTrajectory, state: np.ndarray, horizon: int, dt: float
) -> np.ndarray:
    """Sample the reference at ``k dt`` (``k = 1..N``) with its yaw unwrapped near the state's.

    Parameters
    ----------
    reference : ReferenceTrajectory
        Timed reference, world frame, times relative to now.
    state : ndarray, shape (4,)
        Current state; its yaw picks the ``2 pi`` branch of the reference yaw.
    horizon : int
        Number of samples ``N``.
    dt : float
        Sample spacing [s].

    Returns
    -------
    ndarray, shape (N, 4)
        Reference states ``[x, y, yaw, v]``.
    """
    ref = reference.sample(dt * np.arange(1, horizon + 1))
    turns = round((float(state[2]) - float(ref[0, 2])) / TWO_PI)
    if turns:
        ref[:, 2] += TWO_PI * turns
    return ref


def feedforward_inputs(
    state: np.ndarray,
    ref: np.ndarray,
    dt: float,
    params: VehicleParams,
    bounds: InputBounds,
) -> np.ndarray:
    """Return inputs that would roughly reproduce the reference's speed and yaw changes.

    Used as the initial guess when there is no previous plan to shift.

    Parameters
    ----------
    state : ndarray, shape (4,)
        Current state.
    ref : ndarray, shape (N, 4)
        Reference samples (see :func:`sample_reference`).
    dt : float
        Step length [s].
    params : VehicleParams
        Vehicle geometry.
    bounds : InputBounds
        Box the guess is clipped to.

    Returns
    -------
    ndarray, shape (N, 2)
        ``[acceleration, wheel_angle]`` per step.
    """
    v = np.concatenate([[state[3]], ref[:, 3]])
    yaw = np.concatenate([[state[2]], ref[:, 2]])
    accel = np.diff(v) / dt
    speed = v[:-1]
    moving = np.abs(speed) > 0.5
    safe = np.where(moving, speed, 1.0)
    sin_beta = np.clip(params.rear_to_cg * np.diff(yaw) / dt / safe, -0.9, 0.9)
    wheel = np.where(moving, np.arctan(np.tan(np.arcsin(sin_beta)) / params.lr_ratio), 0.0)
    out = np.column_stack([accel, wheel])
    return np.clip(out, bounds.lower, bounds.upper)


class SolveResult(NamedTuple):
    """What one optimisation returns to :class:`MPCTrackerBase`."""

    success: bool
    status: str
    iterations: int
    states: np.ndarray | None
    inputs: np.ndarray | None


class MPCTrackerBase(Tracker):
    """Closed-loop bookkeeping shared by the MPC trackers.

    Subclasses implement :meth:`_solve`; this class samples the reference, builds the initial
    guess (the previous plan shifted by one step, or the reference on a cold start), keeps the
    previously applied input for the rate terms, and applies the fallback rules: after a failed
    solve the next input of the last good plan (``fallback="shifted_plan"``), or a controlled
    stop (``fallback="stop"``: :meth:`Tracker.stop_command` clipped to the acceleration bounds,
    rate limits not enforced) when no plan is left.

    Parameters
    ----------
    config : MPCConfig, optional
        Cost, bounds and horizon; defaults to ``MPCConfig()``.
    params : VehicleParams, optional
        Vehicle model parameters.
    dt : float
        Control period and discretisation step [s].
    actuation : ActuationMap, optional
        Map used to express outputs as control tuples.
    """

    #: A state further than this from the previous plan's prediction (position [m], yaw [rad],
    #: speed [m/s]) makes the tracker drop its warm start and linearise along the reference.
    RESYNC_TOLERANCE = (2.0, 0.3, 2.0)

    def __init__(
        self,
        config: MPCConfig | None = None,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
    ) -> None:
        super().__init__(params, dt, actuation)
        if config is None:
            config = MPCConfig()
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        self.config = config
        self.horizon = config.horizon
        self.bounds = config.bounds(self.params)
        self._lower = self.bounds.lower
        self._upper = self.bounds.upper
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the previous plan, the warm start and the previously applied input."""
        self._plan_states: np.ndarray | None = None
        self._plan_inputs: np.ndarray | None = None
        self._applied: np.ndarray | None = None
        self._fallback_steps = 0
        self._reset_solver()

    def _reset_solver(self) -> None:  # noqa: B027 - optional hook
        """Forget solver-specific warm-start data (duals); subclasses override."""

    def set_applied_input(self, accel: float, wheel_angle: float) -> None:
        """Tell the tracker which input was actually applied last step.

        By default the tracker assumes its own output was applied. Call this when something else
        (an ensemble, a safety layer) chose the input, so that the rate terms at ``k = 0`` refer
        to what the vehicle really did.
        """
        applied = np.array([accel, wheel_angle], dtype=float)
        if applied.shape != (2,) or not np.isfinite(applied).all():
            raise ValueError(f"applied input must be two finite numbers, got {applied}")
        self._applied = applied

    @property
    def last_plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Return the last good plan ``(states (N+1, 4), inputs (N, 2))`` (None before one)."""
        if self._plan_states is None or self._plan_inputs is None:
            return None
        return self._plan_states.copy(), self._plan_inputs.copy()

    # ------------------------------------------------------------------ guesses
    def _shift(self, states: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shift a plan by one step, extrapolating the last state with the last input."""
        new_inputs = np.empty_like(inputs)
        new_inputs[:-1] = inputs[1:]
        new_inputs[-1] = inputs[-1]
        new_states = np.empty_like(states)
        new_states[:-1] = states[1:]
        # Extrapolate one kinematic-bicycle step (Euler; the last state is only a guess).
        x, y, yaw, v = states[-1].tolist()
        accel, wheel = inputs[-1].tolist()
        beta = math.atan(self.params.lr_ratio * math.tan(wheel))
        dt = self.dt
        new_states[-1] = (
            x + dt * v * math.cos(yaw + beta),
            y + dt * v * math.sin(yaw + beta),
            yaw + dt * v * math.sin(beta) / self.params.rear_to_cg,
            v + dt * accel,
        )
        return new_states, new_inputs

    def _guess(self, state: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Return the initial guess ``(states (N+1, 4), inputs (N, 2), warm)``."""
        if self._plan_states is not None and self._plan_inputs is not None:
            states, inputs = self._shift(self._plan_states, self._plan_inputs)
            gap = (state - states[0]).tolist()
            turns = round(gap[2] / TWO_PI)
            if turns:
                states[:, 2] += TWO_PI * turns
                gap[2] -= TWO_PI * turns
            tol_pos, tol_yaw, tol_v = self.RESYNC_TOLERANCE
            if (
                math.hypot(gap[0], gap[1]) <= tol_pos
                and abs(gap[2]) <= tol_yaw
                and abs(gap[3]) <= tol_v
            ):
                states[0] = state
                return states, inputs, True
        states = np.vstack([state, ref])
        inputs = feedforward_inputs(state, ref, self.dt, self.params, self.bounds)
        return states, inputs, False

    # ------------------------------------------------------------------ main loop
    @abstractmethod
    def _solve(
        self,
        state: np.ndarray,
        ref: np.ndarray,
        previous: np.ndarray,
        window: tuple[np.ndarray, np.ndarray],
        guess_states: np.ndarray,
        guess_inputs: np.ndarray,
        warm: bool,
    ) -> SolveResult:
        """Solve the optimal control problem; never raise for a numerical failure.

        Parameters
        ----------
        state : ndarray, shape (4,)
            Current state ``x_0``.
        ref : ndarray, shape (N, 4)
            Reference samples for ``k = 1..N``.
        previous : ndarray, shape (2,)
            ``u_{-1}`` in the rate cost.
        window : (ndarray, ndarray)
            Bounds on ``u_0`` (box and rate limit at ``k = 0``).
        guess_states, guess_inputs : ndarray, shapes (N+1, 4) and (N, 2)
            Initial guess / linearisation trajectory.
        warm : bool
            Whether the guess is a shifted previous solution (solver warm-start data is valid).
        """

    def _track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        ref = sample_reference(reference, state, self.horizon, self.dt)
        guess_states, guess_inputs, warm = self._guess(state, ref)
        previous = self._applied if self._applied is not None else guess_inputs[0]
        window = self.bounds.first_window(self._applied, self.dt)
        result = self._solve(state, ref, previous, window, guess_states, guess_inputs, warm)
        inputs = result.inputs
        states = result.states
        if (
            result.success
            and inputs is not None
            and states is not None
            and np.isfinite(inputs).all()
            and np.isfinite(states).all()
        ):
            inputs = np.clip(inputs, self._lower, self._upper)
            inputs[0] = np.clip(inputs[0], window[0], window[1])
            self._plan_states, self._plan_inputs = states, inputs
            self._applied = inputs[0].copy()
            self._fallback_steps = 0
            status = TrackerStatus(True, result.status, result.iterations)
            return TrackerOutput(float(inputs[0, 0]), float(inputs[0, 1]), status, plan=states)
        return self._fallback(state, result)

    def _fallback(self, state: np.ndarray, result: SolveResult) -> TrackerOutput:
        status = "invalid_solution" if result.success else result.status
        if self._plan_states is not None and self._plan_inputs is not None:
            # One step further along the last good plan; the stored plan is shifted so that
            # consecutive failures walk along it and the next solve warm-starts from it.
            steps = self._fallback_steps + 1
            if steps < self.horizon:
                self._fallback_steps = steps
                states, inputs = self._shift(self._plan_states, self._plan_inputs)
                self._plan_states, self._plan_inputs = states, inputs
                self._applied = inputs[0].copy()
                out_status = TrackerStatus(
                    False, status, result.iterations, fallback="shifted_plan"
                )
                return TrackerOutput(
                    float(inputs[0, 0]), float(inputs[0, 1]), out_status, plan=states.copy()
                )
        self._plan_states = self._plan_inputs = None
        self._fallback_steps = 0
        self._reset_solver()
        accel, wheel = self.stop_command(state)
        accel = min(max(accel, self.bounds.accel_min), self.bounds.accel_max)
        self._applied = np.array([accel, wheel])
        out_status = TrackerStatus(False, status, result.iterations, fallback="stop")
        return TrackerOutput(accel, wheel, out_status)
