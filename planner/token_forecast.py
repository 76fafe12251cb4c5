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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.observation import AGENT_FEATURES, LANE_FEATURES

FORECASTS = ("cv", "lane")
"""Names of the forecasts."""

_X, _Y, _COS, _SIN, _VX, _VY = (
    AGENT_FEATURES.index(name) for name in ("x", "y", "cos_yaw", "sin_yaw", "vx", "vy")
)
_LX, _LY, _LCOS, _LSIN = (LANE_FEATURES.index(name) for name in ("x", "y", "cos_yaw", "sin_yaw"))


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


def constant_velocity(agents: np.ndarray, steps: int, dt: float) -> AgentPaths:
    """Return the straight-line forecast of agent tokens ``(K, F)`` over ``steps`` of ``dt``."""
    tokens = np.asarray(agents, dtype=float)
    t = dt * np.arange(1, steps + 1)
    centers = tokens[None, :, [_X, _Y]] + t[:, None, None] * tokens[None, :, [_VX, _VY]]
    cos = np.broadcast_to(tokens[:, _COS], (steps, tokens.shape[0])).copy()
    sin = np.broadcast_to(tokens[:, _SIN], (steps, tokens.shape[0])).copy()
    return AgentPaths(centers, cos, sin)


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
        Slower agents keep the straight-line forecast [m/s].

    Returns
    -------
    AgentPaths
    """
    tokens = np.asarray(agents, dtype=float)
    paths = constant_velocity(tokens, steps, dt)
    points = np.asarray(lanes, dtype=float)
    valid_points = np.asarray(lane_mask, dtype=bool)
    if not valid_points.any():
        return paths
    speed = np.hypot(tokens[:, _VX], tokens[:, _VY])
    t = dt * np.arange(1, steps + 1)
    cos_match = np.cos(match_heading)
    for k in np.flatnonzero(np.asarray(agent_mask, dtype=bool) & (speed >= min_speed)):
        offset = points[..., [_LX, _LY]] - tokens[k, [_X, _Y]]
        distance = np.hypot(offset[..., 0], offset[..., 1])
        aligned = points[..., _LCOS] * tokens[k, _COS] + points[..., _LSIN] * tokens[k, _SIN]
        candidates = valid_points & (distance <= match_distance) & (aligned >= cos_match)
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
        xy = line[:, [_LX, _LY]]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        # the agent's signed lateral offset from the lane at the match, kept along the path
        normal = np.array([-line[0, _LSIN], line[0, _LCOS]])
        lateral = float((tokens[k, [_X, _Y]] - xy[0]) @ normal)
        along = float((tokens[k, [_X, _Y]] - xy[0]) @ np.array([line[0, _LCOS], line[0, _LSIN]]))
        s = along + speed[k] * t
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
