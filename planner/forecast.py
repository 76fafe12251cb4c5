"""Forecasts of the other road users for the privileged expert.

Each vehicle keeps its current acceleration (braking down to a stop; speeding up for at most
``accel_time_s``) and follows its lane (its target lane while it changes lanes, with the lateral
offset decaying), continuing onto the next lane of its own route; static objects stay put.
Cheap, deterministic, and exact for traffic that cruises or brakes steadily.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane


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
    d = np.broadcast_to(np.asarray(lateral, dtype=float), s.shape)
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


def _follow_lanes(vehicle, network, distances: np.ndarray, offsets: np.ndarray):
    """Positions and headings of ``vehicle`` after driving ``distances`` along its lanes."""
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


def forecast_agents(
    road,
    ego,
    horizon_s: float = 4.0,
    dt: float = 0.1,
    radius: float = 120.0,
    lateral_decay_s: float = 1.0,
    accel_time_s: float = 1.0,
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
    """
    times = np.arange(0.0, horizon_s + 1e-9, dt)
    positions, headings, speeds, lengths, widths, static = [], [], [], [], [], []
    network = road.network
    for agent in list(road.vehicles) + list(road.objects):
        if agent is ego:
            continue
        if np.hypot(*(agent.position - ego.position)) > radius:
            continue
        speed = max(float(agent.speed), 0.0)
        action = getattr(agent, "action", None) or {}
        accel = float(action.get("acceleration", 0.0)) if isinstance(action, dict) else 0.0
        is_static = agent in road.objects or (speed < 0.05 and accel <= 0.0)
        held = np.minimum(times, accel_time_s) if accel > 0 else times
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
