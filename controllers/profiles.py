"""Jerk-limited longitudinal profiles with ruckig: speed plans and a comfort filter.

* :func:`plan_speed_profile` plans the time-optimal jerk-limited change of speed from
  ``(v0, a0)`` to a target speed (ruckig's velocity interface on the speed) and samples it.
* :class:`JerkLimitedFilter` turns any tracker's requested acceleration into one that keeps the
  acceleration and jerk bounds, one step at a time.
* :class:`FilteredTracker` wraps a tracker with that filter.

Defaults are nuPlan's comfort bounds: longitudinal acceleration in [-4.05, 2.40] m/s^2 and
longitudinal jerk below 4.13 m/s^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Trajectory

from controllers.base import ReferenceTrajectory, Tracker, TrackerOutput

__all__ = [
    "COMFORT_MAX_ACCEL",
    "COMFORT_MAX_JERK",
    "COMFORT_MIN_ACCEL",
    "FilteredTracker",
    "JerkLimitedFilter",
    "SpeedProfile",
    "plan_speed_profile",
]

COMFORT_MIN_ACCEL = -4.05
"""nuPlan's lower bound on longitudinal acceleration [m/s^2]."""
COMFORT_MAX_ACCEL = 2.40
"""nuPlan's upper bound on longitudinal acceleration [m/s^2]."""
COMFORT_MAX_JERK = 4.13
"""nuPlan's bound on the magnitude of longitudinal jerk [m/s^3]."""

_OK = (Result.Working, Result.Finished)


def _real(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _positive(name: str, value: float) -> float:
    value = _real(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return value


def _check_limits(min_accel: float, max_accel: float, max_jerk: float) -> tuple[float, ...]:
    min_accel = _real("min_accel", min_accel)
    max_accel = _real("max_accel", max_accel)
    if min_accel >= 0:
        raise ValueError(f"min_accel must be negative, got {min_accel!r}")
    if max_accel <= 0:
        raise ValueError(f"max_accel must be positive, got {max_accel!r}")
    return min_accel, max_accel, _positive("max_jerk", max_jerk)


@dataclass(frozen=True)
class SpeedProfile:
    """A sampled 1-DoF longitudinal profile.

    Parameters
    ----------
    t : ndarray, shape (T,)
        Sample times from 0 [s].
    s : ndarray, shape (T,)
        Distance travelled since ``t = 0`` [m].
    v : ndarray, shape (T,)
        Speed [m/s].
    a : ndarray, shape (T,)
        Acceleration [m/s^2].
    duration : float
        Time at which the target speed is reached [s]; beyond it the speed is held.
    """

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    duration: float


def plan_speed_profile(
    v0: float,
    a0: float,
    v_target: float,
    dt: float = 0.1,
    horizon: float | None = None,
    *,
    min_accel: float = COMFORT_MIN_ACCEL,
    max_accel: float = COMFORT_MAX_ACCEL,
    max_jerk: float = COMFORT_MAX_JERK,
) -> SpeedProfile:
    """Plan the time-optimal jerk-limited profile from ``(v0, a0)`` to ``v_target``.

    Ruckig's velocity interface on one degree of freedom (the speed): the acceleration stays in
    ``[min_accel, max_accel]``, the jerk in ``[-max_jerk, max_jerk]``, and the profile ends at
    ``v_target`` with zero acceleration.

    Parameters
    ----------
    v0 : float
        Initial speed [m/s].
    a0 : float
        Initial acceleration [m/s^2], within ``[min_accel, max_accel]``.
    v_target : float
        Target speed [m/s].
    dt : float
        Sampling period [s].
    horizon : float, optional
        Sample up to this time [s] (holding the target speed after the profile ends); by default
        up to the first sample at or after the profile's duration.
    min_accel, max_accel : float
        Acceleration bounds [m/s^2]; ``min_accel < 0 < max_accel``.
    max_jerk : float
        Jerk bound [m/s^3].

    Returns
    -------
    SpeedProfile
        Samples at ``t = 0, dt, 2 dt, ...``.

    Raises
    ------
    ValueError
        For non-finite inputs, non-positive ``dt``, ``horizon`` or ``max_jerk``, bounds with
        the wrong sign, or ``a0`` outside the bounds.
    """
    v0 = _real("v0", v0)
    a0 = _real("a0", a0)
    v_target = _real("v_target", v_target)
    dt = _positive("dt", dt)
    min_accel, max_accel, max_jerk = _check_limits(min_accel, max_accel, max_jerk)
    if not min_accel <= a0 <= max_accel:
        raise ValueError(f"a0 must lie in [min_accel, max_accel] = [{min_accel}, {max_accel}]")
    if horizon is not None:
        horizon = _positive("horizon", horizon)

    inp = InputParameter(1)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position = [0.0]
    inp.current_velocity = [v0]
    inp.current_acceleration = [a0]
    inp.target_velocity = [v_target]
    inp.target_acceleration = [0.0]
    inp.max_acceleration = [max_accel]
    inp.min_acceleration = [min_accel]
    inp.max_jerk = [max_jerk]
    trajectory = Trajectory(1)
    result = Ruckig(1).calculate(inp, trajectory)
    if result not in _OK:
        raise RuntimeError(f"ruckig failed to plan the speed profile: {result}")
    duration = float(trajectory.duration)

    end = duration if horizon is None else horizon
    n = int(math.ceil(end / dt - 1e-9)) + 1
    t = np.arange(n) * dt
    s = np.empty(n)
    v = np.empty(n)
    a = np.empty(n)
    s_end = trajectory.at_time(duration)[0][0]
    for i, ti in enumerate(t):
        if ti <= duration:
            pos, vel, acc = trajectory.at_time(float(ti))
            s[i], v[i], a[i] = pos[0], vel[0], acc[0]
        else:
            s[i], v[i], a[i] = s_end + v_target * (ti - duration), v_target, 0.0
    return SpeedProfile(t, s, v, a, duration)


class JerkLimitedFilter:
    """Stateful comfort filter on a requested acceleration, one ruckig step per call.

    Each call moves the held acceleration towards the (bounded) request along a time-optimal
    profile whose rate of change (the jerk) stays within ``max_jerk`` and whose jerk changes at
    most at ``max_snap``. It runs ruckig's velocity interface on the acceleration itself:
    ruckig's velocity, acceleration and jerk stand for our acceleration, jerk and snap. (Running
    the velocity interface on the speed instead would be time-optimal towards a speed target and
    turn moderate requests into limit-riding bang-bang profiles.)

    The returned acceleration is meant to be held over the next step, so that successive outputs
    satisfy ``|a_k+1 - a_k| <= max_jerk * dt`` and ``min_accel <= a_k <= max_accel``.

    Parameters
    ----------
    dt : float
        Step [s].
    min_accel, max_accel : float
        Acceleration bounds [m/s^2] (nuPlan comfort: -4.05, 2.40).
    max_jerk : float
        Jerk bound [m/s^3] (nuPlan longitudinal comfort: 4.13).
    max_snap : float
        Bound on the rate of change of the jerk [m/s^4]; with the default the jerk can swing
        over its full range in about one 0.1 s step.
    """

    def __init__(
        self,
        dt: float = 0.1,
        min_accel: float = COMFORT_MIN_ACCEL,
        max_accel: float = COMFORT_MAX_ACCEL,
        max_jerk: float = COMFORT_MAX_JERK,
        max_snap: float = 40.0,
    ) -> None:
        self.dt = _positive("dt", dt)
        self.min_accel, self.max_accel, self.max_jerk = _check_limits(
            min_accel, max_accel, max_jerk
        )
        self.max_snap = _positive("max_snap", max_snap)
        self._otg = Ruckig(1, self.dt)
        self._out = OutputParameter(1)
        inp = InputParameter(1)
        inp.control_interface = ControlInterface.Velocity
        inp.current_position = [0.0]
        inp.target_acceleration = [0.0]
        inp.max_velocity = [self.max_accel]
        inp.min_velocity = [self.min_accel]
        inp.max_acceleration = [self.max_jerk]
        inp.min_acceleration = [-self.max_jerk]
        inp.max_jerk = [self.max_snap]
        self._inp = inp
        self._accel = 0.0
        self._jerk = 0.0

    def __repr__(self) -> str:
        return (
            f"JerkLimitedFilter(dt={self.dt}, min_accel={self.min_accel}, "
            f"max_accel={self.max_accel}, max_jerk={self.max_jerk}, max_snap={self.max_snap})"
        )

    @property
    def accel(self) -> float:
        """Return the acceleration last returned (held over the current step) [m/s^2]."""
        return self._accel

    @property
    def jerk(self) -> float:
        """Return the filter's internal jerk at the end of the last step [m/s^3]."""
        return self._jerk

    def reset(self, accel: float = 0.0, jerk: float = 0.0) -> None:
        """Restart from ``accel`` (within the bounds) and ``jerk`` (within ``max_jerk``)."""
        accel = _real("accel", accel)
        jerk = _real("jerk", jerk)
        if not self.min_accel <= accel <= self.max_accel:
            raise ValueError(
                f"accel must lie in [{self.min_accel}, {self.max_accel}], got {accel!r}"
            )
        if abs(jerk) > self.max_jerk:
            raise ValueError(f"jerk must satisfy |jerk| <= {self.max_jerk}, got {jerk!r}")
        self._accel = accel
        self._jerk = jerk

    def step(self, requested_accel: float) -> float:
        """Return the filtered acceleration for a request, and advance the filter by ``dt``.

        Parameters
        ----------
        requested_accel : float
            What the tracker asks for [m/s^2]; clipped to the bounds before filtering.

        Returns
        -------
        float
            Acceleration to hold over the next step [m/s^2].
        """
        target = min(max(_real("requested_accel", requested_accel), self.min_accel), self.max_accel)
        inp, out = self._inp, self._out
        inp.current_velocity = [self._accel]
        inp.current_acceleration = [self._jerk]
        inp.target_velocity = [target]
        result = self._otg.update(inp, out)
        if result not in _OK:  # pragma: no cover - ruckig accepts every state we give it
            raise RuntimeError(f"ruckig step failed: {result}")
        accel = out.new_velocity[0]
        jerk = out.new_acceleration[0]
        if accel > self.max_accel or accel < self.min_accel:
            # A snap-limited approach may overshoot a bound it aims at: stop at the bound.
            accel = min(max(accel, self.min_accel), self.max_accel)
            jerk = 0.0
        self._accel = accel
        self._jerk = min(max(jerk, -self.max_jerk), self.max_jerk)
        return accel

    __call__ = step


class FilteredTracker(Tracker):
    """A tracker whose acceleration passes through a :class:`JerkLimitedFilter`.

    Parameters
    ----------
    inner : Tracker
        Tracker that computes the command; its wheel angle is passed through unchanged.
    comfort_filter : JerkLimitedFilter, optional
        Filter with the same ``dt`` as ``inner``; nuPlan's comfort bounds by default.

    Notes
    -----
    ``name`` is ``f"{inner.name}+ruckig"``. The output's ``control`` is left to
    :meth:`Tracker.control_tuple`, since an inner tracker's native control tuple (PID) no
    longer matches the filtered acceleration.
    """

    def __init__(self, inner: Tracker, comfort_filter: JerkLimitedFilter | None = None) -> None:
        if not isinstance(inner, Tracker):
            raise ValueError(f"inner must be a Tracker, got {type(inner).__name__}")
        super().__init__(inner.params, inner.dt, inner.actuation)
        if comfort_filter is None:
            comfort_filter = JerkLimitedFilter(dt=inner.dt)
        if not isinstance(comfort_filter, JerkLimitedFilter):
            raise ValueError(
                f"comfort_filter must be a JerkLimitedFilter, got {type(comfort_filter).__name__}"
            )
        if not math.isclose(comfort_filter.dt, inner.dt):
            raise ValueError(
                f"comfort_filter.dt ({comfort_filter.dt}) must equal the tracker's dt ({inner.dt})"
            )
        self.inner = inner
        self.comfort_filter = comfort_filter
        self.name = f"{inner.name}+ruckig"

    def reset(self) -> None:
        """Reset the inner tracker and the filter."""
        self.inner.reset()
        self.comfort_filter.reset()

    def _track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        out = self.inner.track(state, reference)
        accel = self.comfort_filter.step(out.accel)
        return TrackerOutput(accel, out.wheel_angle, out.status, None, out.plan)
