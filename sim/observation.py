"""Vectorised scene tokens from highway-env's road state, without its pandas observation.

Everything is in the ego frame (x forward, y to the ego's right; a rotation of the world
frame). The builder caches the road network's lane polylines once per road, then each call
gathers the vehicles into arrays and does the rest with numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dynamics.frames import world_to_ego
from sim.sensor import SENSORS, visible_agents

NAV_COMMANDS = ("left", "straight", "right")
AGENT_FEATURES = ("x", "y", "cos_yaw", "sin_yaw", "vx", "vy", "length", "width", "is_static")
LANE_FEATURES = ("x", "y", "cos_yaw", "sin_yaw", "speed_limit")
EGO_FEATURES = (
    "speed",
    "accel",
    "yaw_rate",
    "wheel_angle",
    "nav_left",
    "nav_straight",
    "nav_right",
    "target_x",
    "target_y",
    "speed_limit",
)


@dataclass(frozen=True)
class ObservationConfig:
    """Sizes of the token sets.

    Parameters
    ----------
    num_agents : int
        K nearest agents kept (vehicles and static objects).
    agent_radius : float
        Agents farther than this [m] are masked out.
    num_lanes : int
        M lane polylines kept, nearest first.
    lane_points : int
        P points per polyline.
    lane_spacing : float
        Distance between polyline points [m].
    lane_behind_points : int
        Points of each polyline kept behind its point nearest to the ego.
    lane_radius : float
        Lanes whose nearest point is farther than this [m] are masked out.
    route_points : int
        Points of the route centreline ahead of the ego.
    route_spacing : float
        Their spacing [m].
    target_distance : float
        Distance along the route of the target point [m].
    turn_threshold : float
        Route heading change [rad] within ``target_distance`` that makes the command a turn.
    sensor : {"full", "occluded"}
        Which agents are seen (:mod:`sim.sensor`): every one in range, or only those in line
        of sight from the ego past the other vehicles' and solid objects' boxes.
    min_visible : float
        With the occluding sensor, the fraction of an agent's outline that must be in sight
        for the agent to be seen (an unobstructed box shows about half of its outline).
    """

    num_agents: int = 16
    agent_radius: float = 80.0
    num_lanes: int = 10
    lane_points: int = 20
    lane_spacing: float = 4.0
    lane_behind_points: int = 4
    lane_radius: float = 40.0
    route_points: int = 10
    route_spacing: float = 5.0
    target_distance: float = 30.0
    turn_threshold: float = 0.35
    sensor: str = "full"
    min_visible: float = 0.15

    def __post_init__(self) -> None:
        for name in ("num_agents", "num_lanes", "lane_points", "route_points"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in (
            "agent_radius",
            "lane_spacing",
            "lane_radius",
            "route_spacing",
            "target_distance",
            "turn_threshold",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and positive, got {value!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {SENSORS}, got {self.sensor!r}")
        if not (isinstance(self.min_visible, int | float) and 0.0 < self.min_visible <= 1.0):
            raise ValueError(f"min_visible must lie in (0, 1], got {self.min_visible!r}")
        if not 0 <= self.lane_behind_points < self.lane_points:
            raise ValueError(
                f"lane_behind_points must lie in [0, lane_points), got {self.lane_behind_points}"
            )


@dataclass
class Observation:
    """Scene tokens for one step; arrays in the ego frame unless stated.

    Attributes
    ----------
    ego_state : ndarray, shape (4,)
        ``[x, y, yaw, v]`` in the world frame (for rollouts and trackers).
    ego : ndarray, shape (len(EGO_FEATURES),)
        Ego status, navigation command (one-hot) and route target point.
    agents : ndarray, shape (K, len(AGENT_FEATURES))
    agent_mask : ndarray of bool, shape (K,)
    agent_ids : ndarray of int, shape (K,)
        Index of each agent in ``road.vehicles + road.objects`` at build time (-1 if masked),
        to look up logged futures for labelling.
    lanes : ndarray, shape (M, P, len(LANE_FEATURES))
    lane_mask : ndarray of bool, shape (M, P)
    route : ndarray, shape (R, 2)
        Route centreline ahead, ego frame.
    time : float
        Simulation time [s].
    lane_width : ndarray, shape (M, P), optional
        Width of the lane at each polyline point [m] (0 where masked); for labels.
    """

    ego_state: np.ndarray
    ego: np.ndarray
    agents: np.ndarray
    agent_mask: np.ndarray
    agent_ids: np.ndarray
    lanes: np.ndarray
    lane_mask: np.ndarray
    route: np.ndarray
    time: float
    lane_width: np.ndarray | None = None


class LanePolylines:
    """All lanes of a road network sampled every ``spacing`` metres, concatenated.

    Parameters
    ----------
    network : highway_env.road.road.RoadNetwork
        The network to sample.
    spacing : float
        Sample spacing [m].
    """

    def __init__(self, network, spacing: float) -> None:
        points, headings, limits, widths, starts = [], [], [], [], [0]
        self.lane_indices = []
        for _from, tos in network.graph.items():
            for _to, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    n = max(2, int(math.ceil(lane.length / spacing)) + 1)
                    s = np.linspace(0.0, lane.length, n)
                    points.append(np.array([lane.position(si, 0.0) for si in s]))
                    headings.append(np.array([lane.heading_at(si) for si in s]))
                    limit = lane.speed_limit if lane.speed_limit is not None else np.nan
                    limits.append(np.full(n, float(limit)))
                    widths.append(np.full(n, float(lane.width_at(0.0))))
                    starts.append(starts[-1] + n)
                    self.lane_indices.append((_from, _to, i))
        self.points = np.concatenate(points)
        self.headings = np.concatenate(headings)
        self.speed_limits = np.nan_to_num(np.concatenate(limits), nan=0.0)
        self.widths = np.concatenate(widths)
        self.starts = np.array(starts[:-1])
        self.ends = np.array(starts[1:])


class ObservationBuilder:
    """Build :class:`Observation` tokens from a highway-env road.

    Parameters
    ----------
    config : ObservationConfig, optional
        Token set sizes.
    """

    def __init__(self, config: ObservationConfig | None = None) -> None:
        self.config = config if config is not None else ObservationConfig()
        self._network_id: int | None = None
        self._lanes: LanePolylines | None = None
        self._prev_speed: float | None = None
        self._route_s: float | None = None

    def reset(self) -> None:
        """Forget the previous speed and route progress, and the lane cache."""
        self._prev_speed = None
        self._route_s = None
        self._network_id = None
        self._lanes = None

    def lane_polylines(self, network) -> LanePolylines:
        """Return the (cached) sampled lanes of ``network``."""
        if self._lanes is None or self._network_id != id(network):
            self._lanes = LanePolylines(network, self.config.lane_spacing)
            self._network_id = id(network)
        return self._lanes

    def build(
        self,
        road,
        ego,
        route=None,
        time: float = 0.0,
        dt: float = 0.1,
        *,
        ego_state: np.ndarray | None = None,
        agent_sensor: Callable[[np.ndarray, list], np.ndarray] | None = None,
    ) -> Observation:
        """Return the tokens of the current road state.

        Parameters
        ----------
        road : highway_env.road.road.Road
            The road (vehicles, objects, network).
        ego : highway_env.vehicle.kinematics.Vehicle
            The controlled vehicle.
        route : sim.route.Route, optional
            The ego's route; without it the command is "straight" and the target lies ahead
            along the ego's heading.
        time : float
            Simulation time [s].
        dt : float
            Time since the previous call, for the acceleration estimate [s].
        ego_state : array_like, shape (4,), optional
            Build as if the ego were at this world ``[x, y, yaw, v]`` (a noisy measurement or
            an estimate) instead of its true pose and speed: every ego-frame token, the route
            progress and the speed features use it. The ego's lane (speed limit), its applied
            steering and its identity (excluded from the agents) are still read from ``ego``.
        agent_sensor : callable, optional
            ``f(states, agents) -> states``: what the policy sees of the other agents, given
            their true world ``[x, y, yaw, v]`` (shape ``(n, 4)``) and the agents themselves
            (vehicles, then static objects, one per row, for identities); applied before they
            are selected and turned into tokens (measurement noise, a tracker).
        """
        if ego_state is None:
            pose = np.array([ego.position[0], ego.position[1], ego.heading], dtype=float)
            speed = float(ego.speed)
        else:
            override = np.asarray(ego_state, dtype=float)
            if override.shape != (4,):
                raise ValueError(f"ego_state must have shape (4,), got {override.shape}")
            pose, speed = override[:3].copy(), float(override[3])
        ego_state = np.array([*pose, speed])
        if not np.isfinite(ego_state).all():
            raise ValueError(f"ego state contains NaN or infinity: {ego_state}")
        for name, value, low in (("dt", dt, 0.0), ("time", time, None)):
            real = isinstance(value, (int, float, np.integer, np.floating))
            if isinstance(value, bool) or not real or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if low is not None and value <= low:
                raise ValueError(f"{name} must be positive, got {value!r}")

        agents, agent_mask, agent_ids = self._agents(road, ego, pose, agent_sensor)
        lanes, lane_mask, lane_width = self.lane_tokens(road.network, pose)
        route_pts, target, command, limit = self._route(route, ego, pose)

        accel = 0.0 if self._prev_speed is None else (speed - self._prev_speed) / dt
        self._prev_speed = speed
        wheel = float(ego.action.get("steering", 0.0)) if hasattr(ego, "action") else 0.0
        beta = math.atan(0.5 * math.tan(wheel))
        yaw_rate = speed * math.sin(beta) / (ego.LENGTH / 2)
        nav = np.zeros(3)
        nav[NAV_COMMANDS.index(command)] = 1.0
        ego_vec = np.array([speed, accel, yaw_rate, wheel, *nav, *target, limit])
        return Observation(
            ego_state,
            ego_vec,
            agents,
            agent_mask,
            agent_ids,
            lanes,
            lane_mask,
            route_pts,
            float(time),
            lane_width,
        )

    # ------------------------------------------------------------------ parts
    def _agents(self, road, ego, pose, agent_sensor=None):
        cfg = self.config
        others = [v for v in road.vehicles if v is not ego] + list(road.objects)
        k = cfg.num_agents
        agents = np.zeros((k, len(AGENT_FEATURES)))
        mask = np.zeros(k, dtype=bool)
        ids = np.full(k, -1, dtype=int)
        if not others:
            return agents, mask, ids
        n = len(others)
        raw = np.empty((n, 7))
        for i, v in enumerate(others):
            raw[i, 0] = v.position[0]
            raw[i, 1] = v.position[1]
            raw[i, 2] = v.heading
            raw[i, 3] = v.speed
            raw[i, 4] = v.LENGTH
            raw[i, 5] = v.WIDTH
        raw[:, 6] = 0.0
        raw[len(others) - len(road.objects) :, 6] = 1.0
        seen_by_sensor = None
        if cfg.sensor == "occluded":  # line of sight in the true scene, before any noise
            boxes = np.column_stack([raw[:, 0:3], raw[:, 4:6]])
            solid = np.array([bool(getattr(o, "solid", True)) for o in others])
            origin = np.asarray(ego.position, dtype=float)
            seen_by_sensor = visible_agents(origin, boxes, solid, cfg.min_visible)
        if agent_sensor is not None:
            seen = np.asarray(agent_sensor(raw[:, :4].copy(), others), dtype=float)
            if seen.shape != (n, 4):
                raise ValueError(f"agent_sensor must return shape ({n}, 4), got {seen.shape}")
            raw[:, :4] = seen
        rel = world_to_ego(raw[:, :2], pose)
        dist2 = (rel * rel).sum(axis=1)
        if seen_by_sensor is not None:
            dist2 = np.where(seen_by_sensor, dist2, np.inf)
        order = np.argsort(dist2, kind="stable")[:k]
        order = order[dist2[order] <= cfg.agent_radius**2]
        m = order.size
        dyaw = raw[order, 2] - pose[2]
        c, s = np.cos(dyaw), np.sin(dyaw)
        agents[:m, 0:2] = rel[order]
        agents[:m, 2] = c
        agents[:m, 3] = s
        agents[:m, 4] = raw[order, 3] * c
        agents[:m, 5] = raw[order, 3] * s
        agents[:m, 6:9] = raw[order, 4:7]
        mask[:m] = True
        ids[:m] = order
        return agents, mask, ids

    def lane_tokens(self, network, pose: np.ndarray):
        """Return the lane tokens, mask and widths around ``pose`` (world ``[x, y, yaw]``)."""
        cfg = self.config
        lanes = self.lane_polylines(network)
        d = lanes.points - pose[:2]
        dist2 = (d * d).sum(axis=1)
        nearest = np.minimum.reduceat(dist2, lanes.starts)
        order = np.argsort(nearest, kind="stable")[: cfg.num_lanes]
        order = order[nearest[order] <= cfg.lane_radius**2]
        tokens = np.zeros((cfg.num_lanes, cfg.lane_points, len(LANE_FEATURES)))
        mask = np.zeros((cfg.num_lanes, cfg.lane_points), dtype=bool)
        width = np.zeros((cfg.num_lanes, cfg.lane_points))
        if order.size == 0:
            return tokens, mask, width
        # index of each chosen lane's nearest point, then a window of P points around it
        idx = np.empty(order.size, dtype=int)
        for j, lane in enumerate(order):
            lo, hi = lanes.starts[lane], lanes.ends[lane]
            idx[j] = lo + int(np.argmin(dist2[lo:hi]))
        offsets = np.arange(cfg.lane_points) - cfg.lane_behind_points
        gather = idx[:, None] + offsets[None, :]
        valid = (gather >= lanes.starts[order][:, None]) & (gather < lanes.ends[order][:, None])
        gather = np.clip(gather, 0, lanes.points.shape[0] - 1)
        rel = world_to_ego(lanes.points[gather], pose)
        dyaw = lanes.headings[gather] - pose[2]
        m = order.size
        tokens[:m, :, 0:2] = rel
        tokens[:m, :, 2] = np.cos(dyaw)
        tokens[:m, :, 3] = np.sin(dyaw)
        tokens[:m, :, 4] = lanes.speed_limits[gather]
        tokens[:m] *= valid[..., None]
        mask[:m] = valid
        width[:m] = lanes.widths[gather] * valid
        return tokens, mask, width

    def _route(self, route, ego, pose):
        cfg = self.config
        ahead = cfg.route_spacing * np.arange(1, cfg.route_points + 1)
        lane_limit = getattr(ego.lane, "speed_limit", None) if ego.lane is not None else None
        limit = float(lane_limit) if lane_limit is not None else 0.0
        if route is None:
            pts = np.column_stack([ahead, np.zeros_like(ahead)])
            return pts, np.array([cfg.target_distance, 0.0]), "straight", limit
        s0 = float(route.project(pose[:2], s_hint=self._route_s)[0])
        self._route_s = s0
        pts = world_to_ego(route.position_at(s0 + ahead), pose)
        target = world_to_ego(route.position_at(s0 + cfg.target_distance), pose)
        heading = route.heading_at(np.array([s0, s0 + cfg.target_distance]))
        turn = float((heading[1] - heading[0] + np.pi) % (2 * np.pi) - np.pi)
        command = "straight"
        if turn > cfg.turn_threshold:
            command = "right"
        elif turn < -cfg.turn_threshold:
            command = "left"
        return pts, target, command, limit
