"""Route-centreline following at a target speed: trackers without decisions (``lane-*``)."""

from __future__ import annotations

import math

import numpy as np

from controllers.base import ReferenceTrajectory, Tracker
from controllers.registry import make_tracker
from sim.observation import Observation
from sim.policy import EpisodeContext, Policy, PolicyOutput


def route_reference(
    route,
    s0: float,
    speed: float,
    target_speed: float,
    horizon_s: float = 6.0,
    dt: float = 0.1,
    accel: float = 1.5,
    decel: float = 2.0,
) -> ReferenceTrajectory:
    """Return a timed reference along the route centreline.

    The speed ramps from ``speed`` towards ``min(target_speed, limit)`` with constant
    acceleration (or deceleration), where the limit is the route's speed limit at each point.

    Parameters
    ----------
    route : sim.route.Route
        The route.
    s0 : float
        Current progress along the route [m].
    speed, target_speed : float
        Current and wanted speed [m/s].
    horizon_s, dt : float
        Reference length and spacing [s].
    accel, decel : float
        Largest speed change rates of the ramp [m/s^2].
    """
    times = np.arange(0.0, horizon_s + 1e-9, dt)
    s = np.empty_like(times)
    v = np.empty_like(times)
    s[0], v[0] = s0, max(speed, 0.0)
    for k in range(1, times.size):
        limit = float(route.speed_limit_at(s[k - 1]))
        goal = min(target_speed, limit) if limit > 0 else target_speed
        dv = np.clip(goal - v[k - 1], -decel * dt, accel * dt)
        v[k] = v[k - 1] + dv
        s[k] = s[k - 1] + 0.5 * (v[k] + v[k - 1]) * dt
    xy = route.position_at(s)
    yaw = route.heading_at(s)
    return ReferenceTrajectory(times, np.column_stack([xy, yaw]), v)


class LaneFollowPolicy(Policy):
    """Follow the route centreline at a target speed with one tracker.

    Parameters
    ----------
    tracker : str or Tracker
        Registered tracker name (``"pid"``, ``"lqr"``, ``"mpc-osqp"``, ...) or an instance.
    target_speed : float or None
        Wanted speed [m/s]; ``None`` drives at the route's speed limit.
    """

    def __init__(self, tracker: str | Tracker = "pid", target_speed: float | None = None):
        self.tracker = make_tracker(tracker) if isinstance(tracker, str) else tracker
        if target_speed is not None and not (math.isfinite(target_speed) and target_speed > 0):
            raise ValueError(f"target_speed must be positive, got {target_speed!r}")
        self.target_speed = target_speed
        self.name = f"lane-{tracker if isinstance(tracker, str) else tracker.name}"
        self._s: float | None = None

    def reset(self, context: EpisodeContext) -> None:
        """Reset the tracker and the route progress."""
        self.tracker.reset()
        self._s = None

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Track the route centreline."""
        state = observation.ego_state
        route = context.route
        self._s = float(route.project(state[:2], s_hint=self._s)[0])
        target = self.target_speed if self.target_speed is not None else math.inf
        reference = route_reference(route, self._s, state[3], target, dt=context.dt)
        out = self.tracker.track(state, reference)
        info = {"tracker_status": out.status.status}
        if out.status.fallback:
            info["fallback"] = out.status.fallback
        return PolicyOutput(self.tracker.control_tuple(out, state[3]), info=info)
