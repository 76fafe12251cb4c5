"""The one interface every tracker keeps, and the reference trajectory it tracks.

A tracker turns the current state and a timed reference (poses and speeds in the world frame)
into physical inputs ``(acceleration, wheel_angle)`` plus a status record, so that a notebook or
the planner can switch trackers by name.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def check_state(state: np.ndarray, name: str = "state") -> np.ndarray:
    """Validate a single state ``[x, y, yaw, v]`` and return it as a float array."""
    state = np.asarray(state, dtype=float)
    if state.shape != (4,):
        raise ValueError(f"{name} must have shape (4,), got {state.shape}")
    if not np.isfinite(state).all():
        raise ValueError(f"{name} contains NaN or infinity: {state}")
    return state


@dataclass(frozen=True)
class ReferenceTrajectory:
    """A timed reference in the world frame.

    Parameters
    ----------
    times : ndarray, shape (T,)
        Strictly increasing times [s] relative to now (0 is the current time).
    poses : ndarray, shape (T, 3)
        ``[x, y, yaw]`` at each time.
    speeds : ndarray, shape (T,)
        Reference speed [m/s] at each time.

    Notes
    -----
    :meth:`sample` interpolates linearly (yaw unwrapped) and beyond the last time extrapolates
    along the last heading at the last speed; before the first time it holds the first sample.
    """

    times: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray
    _cum_s: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=float)
        poses = np.asarray(self.poses, dtype=float)
        speeds = np.asarray(self.speeds, dtype=float)
        if times.ndim != 1 or times.size < 2:
            raise ValueError(f"times must be 1-D with at least 2 entries, got shape {times.shape}")
        if poses.shape != (times.size, 3):
            raise ValueError(f"poses must have shape ({times.size}, 3), got {poses.shape}")
        if speeds.shape != (times.size,):
            raise ValueError(f"speeds must have shape ({times.size},), got {speeds.shape}")
        for name, value in (("times", times), ("poses", poses), ("speeds", speeds)):
            if not np.isfinite(value).all():
                raise ValueError(f"{name} contains NaN or infinity")
        if np.any(np.diff(times) <= 0):
            raise ValueError("times must be strictly increasing")
        poses = poses.copy()
        poses[:, 2] = np.unwrap(poses[:, 2])
        seg = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "speeds", speeds)
        object.__setattr__(self, "_cum_s", np.concatenate([[0.0], np.cumsum(seg)]))

    @classmethod
    def from_states(cls, times: np.ndarray, states: np.ndarray) -> ReferenceTrajectory:
        """Build a reference from states ``[x, y, yaw, v]``, shape (T, 4)."""
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or states.shape[1] != 4:
            raise ValueError(f"states must have shape (T, 4), got {states.shape}")
        return cls(times, states[:, :3], states[:, 3])

    @classmethod
    def from_waypoints(
        cls,
        times: np.ndarray,
        xy: np.ndarray,
        start: np.ndarray | None = None,
        min_heading_step: float = 0.05,
    ) -> ReferenceTrajectory:
        """Build a reference from timed waypoints (e.g. a planner's 6 points at 2 Hz).

        Parameters
        ----------
        times : ndarray, shape (T,)
            Waypoint times [s] relative to now, strictly increasing and positive.
        xy : ndarray, shape (T, 2)
            Waypoint positions in the world frame.
        start : ndarray, shape (4,), optional
            Current state; when given it is prepended at time 0 so that headings and speeds are
            defined from the current pose.
        min_heading_step : float
            Segments shorter than this [m] inherit the previous heading (a stopped plan has no
            direction of its own).
        """
        times = np.asarray(times, dtype=float)
        xy = np.asarray(xy, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] != times.size:
            raise ValueError(f"xy must have shape ({times.size}, 2), got {xy.shape}")
        if start is not None:
            start = check_state(start, "start")
            times = np.concatenate([[0.0], times])
            xy = np.vstack([start[:2], xy])
        if times.size < 2:
            raise ValueError("need at least two waypoints (or one and a start state)")
        delta = np.diff(xy, axis=0)
        seg = np.hypot(delta[:, 0], delta[:, 1])
        headings = np.arctan2(delta[:, 1], delta[:, 0])
        first = start[2] if start is not None else headings[0]
        prev = first
        for k in range(headings.size):
            if seg[k] < min_heading_step:
                headings[k] = prev
            prev = headings[k]
        yaw = (
            np.concatenate([[first], headings])
            if start is not None
            else np.append(headings, headings[-1])
        )
        seg_speed = seg / np.diff(times)
        speeds = np.empty(times.size)
        speeds[0] = start[3] if start is not None else seg_speed[0]
        speeds[1:-1] = 0.5 * (seg_speed[:-1] + seg_speed[1:])
        speeds[-1] = seg_speed[-1]
        return cls(times, np.column_stack([xy, yaw]), speeds)

    @property
    def horizon(self) -> float:
        """Return the last reference time [s]."""
        return float(self.times[-1])

    def sample(self, times: np.ndarray) -> np.ndarray:
        """Return reference states ``[x, y, yaw, v]`` at ``times``, shape (len(times), 4)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        t_clip = np.clip(times, self.times[0], self.times[-1])
        out = np.empty((times.size, 4))
        for i in range(3):
            out[:, i] = np.interp(t_clip, self.times, self.poses[:, i])
        out[:, 3] = np.interp(t_clip, self.times, self.speeds)
        beyond = times > self.times[-1]
        if beyond.any():
            extra = times[beyond] - self.times[-1]
            yaw, v = self.poses[-1, 2], max(self.speeds[-1], 0.0)
            out[beyond, 0] = self.poses[-1, 0] + v * extra * math.cos(yaw)
            out[beyond, 1] = self.poses[-1, 1] + v * extra * math.sin(yaw)
            out[beyond, 2] = yaw
            out[beyond, 3] = self.speeds[-1]
        return out

    def curvature(self, times: np.ndarray) -> np.ndarray:
        """Return the path curvature ``dyaw/ds`` [1/m] at ``times`` (0 where the path stalls)."""
        dyaw = np.diff(self.poses[:, 2])
        ds = np.diff(self._cum_s)
        kappa_seg = np.where(ds > 1e-3, dyaw / np.maximum(ds, 1e-3), 0.0)
        mid = 0.5 * (self.times[:-1] + self.times[1:])
        times = np.atleast_1d(np.asarray(times, dtype=float))
        return (
            np.interp(times, mid, kappa_seg) if mid.size > 1 else np.full(times.size, kappa_seg[0])
        )

    def project(self, xy: np.ndarray) -> tuple[float, float, float]:
        """Project a point on the reference polyline.

        Returns
        -------
        arc_length : float
            Distance along the path of the closest point [m].
        lateral_error : float
            Signed offset of ``xy`` from the path, positive towards +y of the path frame [m].
        path_yaw : float
            Heading of the path at the closest point [rad].
        """
        xy = np.asarray(xy, dtype=float)
        a = self.poses[:-1, :2]
        d = np.diff(self.poses[:, :2], axis=0)
        length2 = np.maximum((d * d).sum(axis=1), 1e-12)
        u = np.clip(((xy - a) * d).sum(axis=1) / length2, 0.0, 1.0)
        closest = a + u[:, None] * d
        dist2 = ((xy - closest) ** 2).sum(axis=1)
        k = int(np.argmin(dist2))
        seg_yaw = math.atan2(d[k, 1], d[k, 0]) if length2[k] > 1e-10 else self.poses[k, 2]
        offset = xy - closest[k]
        lateral = -math.sin(seg_yaw) * offset[0] + math.cos(seg_yaw) * offset[1]
        return float(self._cum_s[k] + u[k] * math.sqrt(length2[k])), float(lateral), seg_yaw


@dataclass(frozen=True)
class TrackerStatus:
    """What a tracker reports about one call.

    Parameters
    ----------
    success : bool
        Whether the solver (if any) converged and its plan was applied.
    status : str
        Solver status text (``"solved"``, ``"max_iter_reached"``, ...).
    iterations : int
        Solver iterations (0 for closed-form trackers).
    solve_time_s : float
        Wall time of the call [s].
    fallback : str or None
        Which fallback produced the output when the solver failed
        (``"shifted_plan"`` or ``"stop"``), else None.
    """

    success: bool = True
    status: str = "solved"
    iterations: int = 0
    solve_time_s: float = 0.0
    fallback: str | None = None


@dataclass(frozen=True)
class TrackerOutput:
    """A tracker's command for the current step.

    Parameters
    ----------
    accel : float
        Acceleration [m/s^2].
    wheel_angle : float
        Front wheel angle [rad].
    status : TrackerStatus
        Solver record.
    control : Control or None
        The control tuple, for trackers that compute one natively (PID); others leave it to
        :meth:`Tracker.control_tuple`.
    plan : ndarray or None, shape (H+1, 4)
        Predicted states of an optimisation-based tracker, for plots and warm starts.
    """

    accel: float
    wheel_angle: float
    status: TrackerStatus = TrackerStatus()
    control: Control | None = None
    plan: np.ndarray | None = None


class Tracker(ABC):
    """Base class: validate, time, and delegate to :meth:`_track`.

    Parameters
    ----------
    params : VehicleParams, optional
        Vehicle model parameters; highway-env's vehicle by default.
    dt : float
        Control period [s] (the policy runs at 10 Hz).
    actuation : ActuationMap, optional
        Map used to express outputs as control tuples.
    """

    name: str = "tracker"

    def __init__(
        self,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
    ) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and positive, got {dt!r}")
        self.params = params if params is not None else VehicleParams.highway_env()
        self.dt = float(dt)
        self.actuation = actuation if actuation is not None else ActuationMap(self.params)
        self.model = KinematicBicycle(self.params)

    def reset(self) -> None:
        """Forget internal state (integrators, warm starts) before a new episode."""
        return None

    @abstractmethod
    def _track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        """Compute the command; ``state`` is validated, timing is added by :meth:`track`."""

    def track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        """Return the command that follows ``reference`` from ``state``.

        Parameters
        ----------
        state : array_like, shape (4,)
            Current state ``[x, y, yaw, v]`` in the world frame.
        reference : ReferenceTrajectory
            Timed reference in the world frame, times relative to now.

        Returns
        -------
        TrackerOutput
        """
        state = check_state(state)
        if not isinstance(reference, ReferenceTrajectory):
            raise ValueError(f"reference must be a ReferenceTrajectory, got {type(reference)}")
        start = time.perf_counter()
        out = self._track(state, reference)
        elapsed = time.perf_counter() - start
        status = out.status
        status = TrackerStatus(
            status.success, status.status, status.iterations, elapsed, status.fallback
        )
        accel = float(np.clip(out.accel, -self.params.max_accel, self.params.max_accel))
        wheel = float(
            np.clip(out.wheel_angle, -self.params.max_wheel_angle, self.params.max_wheel_angle)
        )
        return TrackerOutput(accel, wheel, status, out.control, out.plan)

    def control_tuple(self, output: TrackerOutput, speed: float) -> Control:
        """Express a tracker output as the paper's control tuple at the current speed."""
        if output.control is not None:
            return output.control
        tup = self.actuation.to_control_tuple(output.accel, output.wheel_angle, speed)
        return Control(int(tup[0]), float(tup[1]), float(tup[2]))

    def set_applied_input(self, accel: float, wheel_angle: float) -> None:
        """Tell the tracker which input was actually applied last step.

        A tracker that integrates its own output (the LQR's wheel angle, the MPC's previous
        input) assumes its command was executed; when something else chose the input (an
        ensemble, a safety layer), call this so that its state follows what the vehicle did.
        The default keeps no such state.

        Raises
        ------
        ValueError
            If the input is not two finite numbers.
        """
        applied = np.array([accel, wheel_angle], dtype=float)
        if applied.shape != (2,) or not np.isfinite(applied).all():
            raise ValueError(f"applied input must be two finite numbers, got {applied}")

    def stop_command(self, state: np.ndarray) -> tuple[float, float]:
        """Return a controlled-stop command: firm braking, wheels straight."""
        accel = -min(self.actuation.brake_decel, max(state[3], 0.0) / self.dt)
        return accel, 0.0
