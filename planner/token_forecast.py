"""Forecasts of the observed agents from the observation's tokens alone.

The collision guard (:mod:`planner.guard`) must read only what the learned policy reads. Two
forecasts over its short horizon:

- ``"cv"``: every agent keeps its observed velocity (a straight line);
- ``"lane"``: a moving agent follows the observed lane polyline it drives along (the nearest
  lane point within ``match_distance`` whose heading is within ``match_heading`` of the
  agent's), at its observed speed, keeping its lateral offset from that lane; where no lane
  matches, or past a polyline's last point, it goes on straight. This is the idea of the
  expert's privileged forecast (:mod:`planner.forecast`) from the observation's lane tokens:
  a car turning in a junction sweeps its turn, not the tangent of it, so a car that turns away
  from the ego's path no longer looks like a collision.

Both take an agent's acceleration along its path where one is given (from two observations,
:func:`observed_accelerations`; the tokens carry none): its speed then changes at that rate, and
an agent that brakes stops rather than going backwards. The lane forecast can also let an agent
that speeds up do so only up to its lane's speed limit (``speed_up``): a car pulling away from
a stop line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynamics.frames import ego_to_world
from sim.observation import AGENT_FEATURES, LANE_FEATURES, Observation

FORECASTS = ("cv", "lane")
"""Names of the forecasts."""

_X, _Y, _COS, _SIN, _VX, _VY = (
    AGENT_FEATURES.index(name) for name in ("x", "y", "cos_yaw", "sin_yaw", "vx", "vy")
)
_LX, _LY, _LCOS, _LSIN, _LIMIT = (
    LANE_FEATURES.index(name) for name in ("x", "y", "cos_yaw", "sin_yaw", "speed_limit")
)


@dataclass(frozen=True)
class AgentPaths:
    """Forecast poses of the agents.

    Attributes
    ----------
    centers : ndarray, shape (T, K, 2)
        Box centres at steps 1 .. T (ego frame at t = 0).
    cos, sin : ndarray, shape (T, K)
        Box headings at those steps.
    """

    centers: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


def travelled(
    speed: np.ndarray,
    accel: np.ndarray | None,
    t: np.ndarray,
    top_speed: np.ndarray | None = None,
) -> np.ndarray:
    """Return the distance along the path at times ``t`` (T,) of agents ``(K,)``: shape (T, K).

    Speed changes at ``accel`` (``None``: constant speed); a braking agent stops at zero speed.
    With ``top_speed`` (K,), an agent that speeds up stops speeding up there (one already at or
    above it keeps its speed); without, it speeds up for the whole of ``t``.
    """
    speed = np.asarray(speed, dtype=float)
    t = np.asarray(t, dtype=float)[:, None]
    if accel is None:
        return t * speed[None, :]
    accel = np.asarray(accel, dtype=float)
    slowing = accel * speed < 0
    end = np.where(slowing, -speed / np.where(slowing, accel, 1.0), np.inf)
    end_speed = np.zeros_like(speed)
    if top_speed is not None:
        top = np.maximum(np.asarray(top_speed, dtype=float), speed)
        rising = accel > 0
        end = np.where(rising, (top - speed) / np.where(rising, accel, 1.0), end)
        end_speed = np.where(rising, top, end_speed)
    t_changing = np.minimum(t, end[None, :])
    changing = speed[None, :] * t_changing + 0.5 * accel[None, :] * t_changing**2
    return changing + end_speed[None, :] * (t - t_changing)


def constant_velocity(
    agents: np.ndarray,
    steps: int,
    dt: float,
    accelerations: np.ndarray | None = None,
    top_speed: np.ndarray | None = None,
) -> AgentPaths:
    """Return the straight-line forecast of agent tokens ``(K, F)`` over ``steps`` of ``dt``.

    With ``accelerations`` (K,), along their heading [m/s^2], each speed changes at that rate
    (:func:`travelled`, up to ``top_speed`` (K,) where given); without, the observed velocity
    is kept.
    """
    tokens = np.asarray(agents, dtype=float)
    t = dt * np.arange(1, steps + 1)
    if accelerations is None:
        centers = tokens[None, :, [_X, _Y]] + t[:, None, None] * tokens[None, :, [_VX, _VY]]
    else:
        heading = tokens[:, [_COS, _SIN]]
        speed = (tokens[:, [_VX, _VY]] * heading).sum(-1)
        s = travelled(speed, accelerations, t, top_speed)
        centers = tokens[None, :, [_X, _Y]] + s[..., None] * heading[None]
    cos = np.broadcast_to(tokens[:, _COS], (steps, tokens.shape[0])).copy()
    sin = np.broadcast_to(tokens[:, _SIN], (steps, tokens.shape[0])).copy()
    return AgentPaths(centers, cos, sin)


def observed_accelerations(
    previous: Observation, current: Observation, match_distance: float = 1.0, limit: float = 10.0
) -> np.ndarray | None:
    """Return each current agent's acceleration along its heading since ``previous`` [m/s^2].

    An agent is the same one in both when its id (``agent_ids``) is, and its position now lies
    within ``match_distance`` of where its previous position and velocity put it (an id is an
    index into the road's vehicle list, which shifts when a vehicle leaves). Its acceleration
    is the change of its speed over the time between the observations, clipped to
    ``[-limit, limit]``; 0 for an agent seen once.

    Returns
    -------
    ndarray, shape (K,), or None
        ``None`` when the observations are not in time order.
    """
    dt = float(current.time) - float(previous.time)
    if not dt > 0:
        return None
    accel = np.zeros(len(current.agent_mask))
    before = {
        int(i): k
        for k, i in enumerate(previous.agent_ids)
        if previous.agent_mask[k] and int(i) >= 0
    }
    now_rows = [
        k for k, i in enumerate(current.agent_ids) if current.agent_mask[k] and int(i) in before
    ]
    if not now_rows:
        return accel
    then_rows = [before[int(current.agent_ids[k])] for k in now_rows]
    now = np.asarray(current.agents, dtype=float)[now_rows]
    then = np.asarray(previous.agents, dtype=float)[then_rows]
    pose_now = np.asarray(current.ego_state, dtype=float)[:3]
    pose_then = np.asarray(previous.ego_state, dtype=float)[:3]
    moved = ego_to_world(then[:, [_X, _Y]] + dt * then[:, [_VX, _VY]], pose_then)
    same = np.hypot(*(ego_to_world(now[:, [_X, _Y]], pose_now) - moved).T) <= match_distance
    change = (np.hypot(now[:, _VX], now[:, _VY]) - np.hypot(then[:, _VX], then[:, _VY])) / dt
    accel[np.asarray(now_rows)[same]] = np.clip(change[same], -limit, limit)
    return accel


def lane_following(
    agents: np.ndarray,
    agent_mask: np.ndarray,
    lanes: np.ndarray,
    lane_mask: np.ndarray,
    steps: int,
    dt: float,
    match_distance: float = 2.5,
    match_heading: float = np.deg2rad(30.0),
    min_speed: float = 0.5,
    accelerations: np.ndarray | None = None,
    speed_up: bool = False,
) -> AgentPaths:
    """Return the lane-following forecast (module docstring) of the observed agents.

    Parameters
    ----------
    agents : ndarray, shape (K, F)
        Agent tokens (:data:`sim.observation.AGENT_FEATURES`), ego frame.
    agent_mask : ndarray of bool, shape (K,)
    lanes : ndarray, shape (M, P, 5)
        Lane polyline tokens (:data:`sim.observation.LANE_FEATURES`), points in driving order.
    lane_mask : ndarray of bool, shape (M, P)
    steps : int
        Forecast steps.
    dt : float
        Step [s].
    match_distance : float
        Largest distance from an agent to the lane point it is matched with [m].
    match_heading : float
        Largest heading difference of that match [rad].
    min_speed : float
        Slower agents keep the straight-line forecast [m/s], unless ``speed_up`` and their
        acceleration is positive (a car pulling away from a stop line).
    accelerations : ndarray, shape (K,), optional
        Along each agent's path [m/s^2] (:func:`travelled`); constant speeds without.
    speed_up : bool
        An agent that speeds up (a positive acceleration) does so up to the speed limit of the
        nearest lane point it heads along (however far: a car at a stop line may stand before
        the first point of its lane's token), or its own speed if faster; with no such point it
        keeps its speed. Off: accelerations are applied as given, without a limit.

    Returns
    -------
    AgentPaths
    """
    tokens = np.asarray(agents, dtype=float)
    speed = np.hypot(tokens[:, _VX], tokens[:, _VY])
    accel = None if accelerations is None else np.asarray(accelerations, dtype=float)
    top = speed.copy() if speed_up and accel is not None else None
    points = np.asarray(lanes, dtype=float)
    valid_points = np.asarray(lane_mask, dtype=bool)
    if not valid_points.any():
        return constant_velocity(tokens, steps, dt, accel, top)
    t = dt * np.arange(1, steps + 1)
    cos_match = np.cos(match_heading)
    moving = speed >= min_speed
    if top is not None:
        moving |= accel > 0
    matched = []
    for k in np.flatnonzero(np.asarray(agent_mask, dtype=bool) & moving):
        offset = points[..., [_LX, _LY]] - tokens[k, [_X, _Y]]
        distance = np.hypot(offset[..., 0], offset[..., 1])
        aligned = points[..., _LCOS] * tokens[k, _COS] + points[..., _LSIN] * tokens[k, _SIN]
        heading_along = valid_points & (aligned >= cos_match)
        if top is not None and heading_along.any():
            # the speed limit of the nearest lane point the agent heads along, however far
            nearest = np.argmin(np.where(heading_along, distance, np.inf))
            limit = float(points[..., _LIMIT].reshape(-1)[nearest])
            top[k] = max(speed[k], limit) if limit > 0 else speed[k]
        candidates = heading_along & (distance <= match_distance)
        if not candidates.any():
            continue
        lane, index = np.unravel_index(
            np.argmin(np.where(candidates, distance, np.inf)), distance.shape
        )
        keep = valid_points[lane]
        keep[:index] = False  # the polyline from the matched point on
        line = points[lane][keep]
        if line.shape[0] < 2:
            continue
        matched.append((k, line))
    paths = constant_velocity(tokens, steps, dt, accel, top)
    distance_along = travelled(speed, accel, t, top)  # (T, K)
    for k, line in matched:
        xy = line[:, [_LX, _LY]]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        # the agent's signed lateral offset from the lane at the match, kept along the path
        normal = np.array([-line[0, _LSIN], line[0, _LCOS]])
        lateral = float((tokens[k, [_X, _Y]] - xy[0]) @ normal)
        along = float((tokens[k, [_X, _Y]] - xy[0]) @ np.array([line[0, _LCOS], line[0, _LSIN]]))
        s = along + distance_along[:, k]
        inside = s <= arc[-1]
        x = np.interp(s, arc, xy[:, 0])
        y = np.interp(s, arc, xy[:, 1])
        segment = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2)
        heading = np.arctan2(
            xy[segment + 1, 1] - xy[segment, 1], xy[segment + 1, 0] - xy[segment, 0]
        )
        beyond = s - arc[-1]
        x = np.where(inside, x, xy[-1, 0] + beyond * np.cos(heading))
        y = np.where(inside, y, xy[-1, 1] + beyond * np.sin(heading))
        paths.centers[:, k, 0] = x - lateral * np.sin(heading)
        paths.centers[:, k, 1] = y + lateral * np.cos(heading)
        paths.cos[:, k] = np.cos(heading)
        paths.sin[:, k] = np.sin(heading)
    return paths
