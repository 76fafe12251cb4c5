"""Forecasts of the other road users for the privileged expert.

Each vehicle keeps its current acceleration (braking down to a stop; speeding up for at most
``accel_time_s``; a vehicle rolling backwards, as highway-env's IDM vehicles do when they keep
braking, goes on rolling backwards) and follows its lane (its target lane while it changes
lanes, with the lateral offset decaying), continuing onto the next lane of its own route;
static objects stay put. Cheap, deterministic, and exact for traffic that cruises or brakes
steadily.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane

MIN_SPEED = -40.0
"""highway-env's lowest vehicle speed (``Vehicle.MIN_SPEED``) [m/s]."""

MERGE_REACH = 150.0
"""A vehicle is forecast to merge once its lane ends within this much beyond the distance it
covers over the horizon [m]."""


@dataclass
class AgentForecast:
    """Forecast footprints of the other agents, world frame.

    Attributes
    ----------
    positions : ndarray, shape (A, T+1, 2)
    headings : ndarray, shape (A, T+1)
    speeds : ndarray, shape (A, T+1)
        Forecast speed of each agent at each step.
    lengths, widths : ndarray, shape (A,)
    is_static : ndarray of bool, shape (A,)
    """

    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    lengths: np.ndarray
    widths: np.ndarray
    is_static: np.ndarray

    @property
    def count(self) -> int:
        """Return the number of agents."""
        return self.positions.shape[0]


def lane_poses(
    lane, longitudinal: np.ndarray, lateral: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``lane.position`` and ``lane.heading_at`` for arrays of coordinates.

    highway-env's straight, sine and circular lanes are evaluated in closed form (the same
    formulas as their methods); other lane types fall back to a loop.
    """
    s = np.asarray(longitudinal, dtype=float)
    d = np.asarray(lateral, dtype=float)
    if d.shape != s.shape:
        d = np.broadcast_to(d, s.shape)
    kind = type(lane)
    if kind is SineLane:
        phase = lane.pulsation * s + lane.phase
        d = d + lane.amplitude * np.sin(phase)
        heading = lane.heading + np.arctan(lane.amplitude * lane.pulsation * np.cos(phase))
        pos = lane.start + s[:, None] * lane.direction + d[:, None] * lane.direction_lateral
        return pos, heading
    if kind is StraightLane:
        pos = lane.start + s[:, None] * lane.direction + d[:, None] * lane.direction_lateral
        return pos, np.full(s.shape, lane.heading)
    if kind is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        radius = lane.radius - d * lane.direction
        pos = lane.center + radius[:, None] * np.column_stack([np.cos(phi), np.sin(phi)])
        return pos, phi + np.pi / 2 * lane.direction
    pos = np.array([lane.position(a, b) for a, b in zip(s, d, strict=True)]).reshape(-1, 2)
    return pos, np.array([lane.heading_at(a) for a in s])


def _follow_lanes(vehicle, network, distances: np.ndarray, offsets: np.ndarray, index=None):
    """Positions and headings of ``vehicle`` after driving ``distances`` along its lanes.

    ``index`` is the lane to start from (by default its target lane, else its lane).
    """
    if index is None:
        index = getattr(vehicle, "target_lane_index", None) or vehicle.lane_index
    lane = network.get_lane(index)
    s0, _ = lane.local_coordinates(vehicle.position)
    route = list(getattr(vehicle, "route", None) or [])
    pos = np.empty((distances.size, 2))
    head = np.empty(distances.size)
    along = s0 + distances
    remaining = np.arange(distances.size)
    for _ in range(8):
        inside = along[remaining] <= lane.length
        here = remaining[inside]
        if here.size:
            pos[here], head[here] = lane_poses(lane, along[here], offsets[here])
        remaining = remaining[~inside]
        if remaining.size == 0:
            return pos, head
        next_index = network.next_lane(index, route=route, position=lane.position(lane.length, 0))
        if next_index == index:
            break
        along[remaining] -= lane.length
        index, lane = next_index, network.get_lane(next_index)
    # past the last lane: straight on along its final heading
    end = lane.position(lane.length, 0.0)
    yaw = lane.heading_at(lane.length)
    extra = along[remaining] - lane.length
    pos[remaining] = end + extra[:, None] * np.array([math.cos(yaw), math.sin(yaw)])
    head[remaining] = yaw
    return pos, head


def merge_lane(network, index):
    """Return the lane a vehicle on ``index`` must merge into, if its lane ends.

    A lane ends where every road after it has fewer lanes than its id (an acceleration
    lane); the vehicle then has to move to the next lane towards lower ids on its road.
    Returns ``None`` for a lane that continues, for lane 0, and at the end of the network.
    """
    _from, _to, _id = index
    following = network.graph.get(_to, {})
    if _id == 0 or not following or any(_id < len(lanes) for lanes in following.values()):
        return None
    return (_from, _to, _id - 1)


def _merge_hypothesis(agent, network, distance, times, merge_time_s):
    """Poses of ``agent`` merging from its ending lane now, or ``None`` (see forecast)."""
    if merge_time_s is None:
        return None
    index = getattr(agent, "target_lane_index", None) or agent.lane_index
    try:
        target = merge_lane(network, index)
        if target is None:
            return None
        lane = network.get_lane(index)
        s_here, _ = lane.local_coordinates(agent.position)
        if lane.length - s_here > distance[-1] + MERGE_REACH:
            return None  # the lane goes on well beyond the horizon
        _, d_target = network.get_lane(target).local_coordinates(agent.position)
        u = np.clip(times / merge_time_s, 0.0, 1.0)
        offsets = d_target * (1.0 - u * u * (3.0 - 2.0 * u))
        pos, head = _follow_lanes(agent, network, distance, offsets, index=target)
    except (KeyError, IndexError, ValueError):
        return None
    pos[0] = agent.position
    head[0] = agent.heading
    return pos, head


def forecast_agents(
    road,
    ego,
    horizon_s: float = 4.0,
    dt: float = 0.1,
    radius: float = 120.0,
    lateral_decay_s: float = 1.0,
    accel_time_s: float = 1.0,
    agents: list | None = None,
    keep_braking: bool = True,
    merge_time_s: float | None = 3.0,
) -> AgentForecast:
    """Forecast every vehicle and object within ``radius`` of the ego.

    Parameters
    ----------
    road : highway_env.road.road.Road
        The road.
    ego : highway_env.vehicle.kinematics.Vehicle
        The controlled vehicle (excluded).
    horizon_s, dt : float
        Forecast length and step [s].
    radius : float
        Agents farther away are ignored [m].
    lateral_decay_s : float
        Time constant with which an agent's offset from its (target) lane centre decays [s].
    accel_time_s : float
        A positive acceleration is held this long, then the speed stays [s].
    agents : list, optional
        Forecast only these vehicles and objects (still within ``radius``); all by default.
    keep_braking : bool
        If false, a braking vehicle is forecast at its current speed instead (an upper bound
        on how far it gets when its braking is short-lived, e.g. a yield that is released).
    merge_time_s : float or None
        A vehicle on a lane that ends within reach (:func:`merge_lane`, ``MERGE_REACH``) is
        forecast a second time, as an extra agent, moving into the lane it must merge into
        over this long from now: it may cut in at any moment. ``None``: no such hypothesis.
    """
    times = np.arange(0.0, horizon_s + 1e-9, dt)
    positions, headings, speeds, lengths, widths, static = [], [], [], [], [], []
    network = road.network
    candidates = list(road.vehicles) + list(road.objects) if agents is None else list(agents)
    for agent in candidates:
        if agent is ego:
            continue
        if np.hypot(*(agent.position - ego.position)) > radius:
            continue
        raw_speed = float(agent.speed)
        speed = max(raw_speed, 0.0)
        action = getattr(agent, "action", None) or {}
        accel = float(action.get("acceleration", 0.0)) if isinstance(action, dict) else 0.0
        if not keep_braking:
            accel = max(accel, 0.0)
        # highway-env lets an IDM vehicle that keeps braking roll backwards, faster and faster
        reversing = raw_speed < -0.05 and agent not in road.objects
        is_static = agent in road.objects or (not reversing and speed < 0.05 and accel <= 0.0)
        held = np.minimum(times, accel_time_s) if accel > 0 else times
        if reversing:
            profile = np.clip(raw_speed + accel * times, MIN_SPEED, 0.0)
        else:
            profile = np.maximum(speed + accel * held, 0.0)
        distance = np.concatenate([[0.0], np.cumsum(0.5 * (profile[1:] + profile[:-1]) * dt)])
        if is_static:
            profile = np.zeros_like(times)
            pos = np.broadcast_to(agent.position, (times.size, 2)).copy()
            head = np.full(times.size, float(agent.heading))
        else:
            try:
                index = getattr(agent, "target_lane_index", None) or agent.lane_index
                _, d0 = network.get_lane(index).local_coordinates(agent.position)
                offsets = d0 * np.exp(-times / lateral_decay_s)
                pos, head = _follow_lanes(agent, network, distance, offsets)
            except (KeyError, IndexError, ValueError):
                direction = np.array([math.cos(agent.heading), math.sin(agent.heading)])
                pos = agent.position + distance[:, None] * direction
                head = np.full(times.size, float(agent.heading))
            # the first sample is where the agent is, not its lane's centre
            pos[0] = agent.position
            head[0] = agent.heading
        positions.append(pos)
        headings.append(head)
        speeds.append(profile)
        lengths.append(float(agent.LENGTH))
        widths.append(float(agent.WIDTH))
        static.append(bool(is_static))
        if not is_static:
            merged = _merge_hypothesis(agent, network, distance, times, merge_time_s)
            if merged is not None:  # a second agent, after the first
                positions.append(merged[0])
                headings.append(merged[1])
                speeds.append(profile)
                lengths.append(float(agent.LENGTH))
                widths.append(float(agent.WIDTH))
                static.append(False)
    if not positions:
        empty = np.zeros((0, times.size, 2))
        return AgentForecast(
            empty,
            np.zeros((0, times.size)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, dtype=bool),
        )
    return AgentForecast(
        np.array(positions),
        np.array(headings),
        np.array(speeds),
        np.array(lengths),
        np.array(widths),
        np.array(static),
    )
