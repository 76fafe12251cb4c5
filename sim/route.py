"""A route through a highway-env road network: its centreline polyline and projection onto it.

A route is a list of lane indices ``(from_node, to_node, lane_id)``, usually the nodes of
``road.network.shortest_path`` with a lane id per road. Consecutive lanes connect end to start;
two consecutive lanes on the same road (``("b", "c", 2), ("b", "c", 1)``) mean a lane change
along that road, drawn as a smooth lateral blend over the road's length. Where one lane ends
away from where the next begins (highway-env's roundabout entries stop short of the ring), the
gap is bridged by a cubic Hermite curve between the two poses.

All arrays are in highway-env's world frame (x along the road, y towards the right-hand lanes,
yaw from +x towards +y). The lateral offset is positive to the right of the route's direction,
as ``AbstractLane.local_coordinates`` has it. ``s`` is the cumulative arc length of the sampled
polyline, starting at 0 where the first lane begins.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import RoadNetwork

LaneIndex = tuple[str, str, int]

_JOIN_TOLERANCE = 0.05  # [m] lanes closer than this at a join are treated as connected


def _wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _lane_points(lane: AbstractLane, longitudinal: np.ndarray) -> np.ndarray:
    return np.array([lane.position(float(u), 0.0) for u in longitudinal], dtype=float)


def _hermite_bridge(
    p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float, spacing: float
) -> np.ndarray:
    """Interior points of a cubic Hermite curve from pose 0 to pose 1 (endpoints excluded)."""
    gap = float(np.linalg.norm(p1 - p0))
    count = max(int(np.ceil(2.0 * gap / spacing)), 1)  # the curve is longer than the chord
    t = np.linspace(0.0, 1.0, count + 1)[1:-1, None]
    m0 = gap * np.array([np.cos(yaw0), np.sin(yaw0)])
    m1 = gap * np.array([np.cos(yaw1), np.sin(yaw1)])
    h00 = 2 * t**3 - 3 * t**2 + 1
    h10 = t**3 - 2 * t**2 + t
    h01 = -2 * t**3 + 3 * t**2
    h11 = t**3 - t**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


class Route:
    """The centreline of a lane sequence, sampled as a polyline, with projection onto it.

    Parameters
    ----------
    network : RoadNetwork
        The road network the lanes belong to.
    lane_indices : sequence of (str, str, int)
        The lanes in driving order. Every lane id must be an integer.
    goal_s : float, optional
        Arc length at which the route is complete; defaults to the route's length.
    goal_lane : ((str, str, int), float), optional
        Alternatively, the goal as a lane of the route and a longitudinal coordinate on it.
    spacing : float
        Largest distance between samples [m].
    goal_lateral_tolerance : float, optional
        Largest ``|lateral offset|`` at which the goal counts as reached [m]; defaults to half
        the lane width at the goal.

    Attributes
    ----------
    lane_indices : tuple of (str, str, int)
        The lanes, as given.
    samples : ndarray, shape (n, 6)
        Per sample ``[x, y, heading, s, lane_width, speed_limit]``.
    length : float
        Arc length of the whole polyline [m].
    goal_s : float
        Arc length of the goal [m].
    goal_lateral_tolerance : float
        See the parameter.
    """

    def __init__(
        self,
        network: RoadNetwork,
        lane_indices: Sequence[LaneIndex],
        goal_s: float | None = None,
        spacing: float = 0.5,
        goal_lateral_tolerance: float | None = None,
        goal_lane: tuple[LaneIndex, float] | None = None,
    ) -> None:
        lane_indices = tuple(tuple(index) for index in lane_indices)
        if not lane_indices:
            raise ValueError("a route needs at least one lane index")
        if not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing must be finite and positive, got {spacing!r}")
        for index in lane_indices:
            if len(index) != 3 or not isinstance(index[2], (int, np.integer)):
                raise ValueError(f"lane index {index!r} must be (from, to, int lane id)")
            try:
                network.get_lane(index)
            except (KeyError, IndexError) as error:
                raise ValueError(f"lane index {index!r} is not in the road network") from error
        self.lane_indices: tuple[LaneIndex, ...] = lane_indices
        self.spacing = float(spacing)
        points, widths, limits, starts = self._sample(network)
        keep = np.ones(len(points), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
        points, widths, limits = points[keep], widths[keep], limits[keep]
        index_map = np.cumsum(keep) - 1
        self._group_first_sample = [int(index_map[i]) for i in starts]
        if len(points) < 2:
            raise ValueError("the route is shorter than one sample")
        steps = np.diff(points, axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(steps, axis=1))])
        gradient = np.gradient(points, s, axis=0)
        heading = np.arctan2(gradient[:, 1], gradient[:, 0])
        self.samples = np.column_stack([points, heading, s, widths, limits])
        self.samples.setflags(write=False)
        self.length = float(s[-1])
        self._segment_start = points[:-1]
        self._segment_vector = steps
        self._segment_length = np.linalg.norm(steps, axis=1)
        self._segment_direction = steps / self._segment_length[:, None]
        if goal_s is not None and goal_lane is not None:
            raise ValueError("give goal_s or goal_lane, not both")
        if goal_lane is not None:
            goal_s = self.s_of_lane(*goal_lane)
        self.goal_s = self.length if goal_s is None else float(goal_s)
        if not 0.0 < self.goal_s <= self.length + 1e-9:
            raise ValueError(f"goal_s must lie in (0, {self.length:.2f}], got {goal_s!r}")
        if goal_lateral_tolerance is None:
            goal_lateral_tolerance = 0.5 * float(self.width_at(self.goal_s))
        if not goal_lateral_tolerance > 0:
            raise ValueError(
                f"goal_lateral_tolerance must be positive, got {goal_lateral_tolerance}"
            )
        self.goal_lateral_tolerance = float(goal_lateral_tolerance)

    # ------------------------------------------------------------------ construction
    def _groups(self) -> list[list[LaneIndex]]:
        groups: list[list[LaneIndex]] = []
        for index in self.lane_indices:
            if groups and groups[-1][-1][:2] == index[:2]:
                if groups[-1][-1] == index:
                    raise ValueError(f"lane {index!r} is repeated in the route")
                groups[-1].append(index)
            else:
                groups.append([index])
        return groups

    def _sample(self, network: RoadNetwork) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
        points: list[np.ndarray] = []
        widths: list[np.ndarray] = []
        limits: list[np.ndarray] = []
        starts: list[int] = []
        self._group_u0: list[float] = []
        self._lanes = {index: network.get_lane(index) for index in self.lane_indices}
        count = 0
        for group in self._groups():
            lanes = [self._lanes[index] for index in group]
            base = lanes[0]
            u0 = 0.0
            if points:
                previous = points[-1][-1]
                along, _ = base.local_coordinates(previous)
                u0 = float(np.clip(along, 0.0, base.length))
            n = max(int(np.ceil((base.length - u0) / self.spacing)), 1) + 1
            u = np.linspace(u0, base.length, n)
            group_points, group_widths, group_limits = self._blend(lanes, u)
            arc = float(np.linalg.norm(np.diff(group_points, axis=0), axis=1).sum())
            if arc / (n - 1) > self.spacing:  # curved or sinusoidal: longer than its base
                u = np.linspace(u0, base.length, int(np.ceil(1.05 * arc / self.spacing)) + 1)
                group_points, group_widths, group_limits = self._blend(lanes, u)
            if points:
                gap = float(np.linalg.norm(group_points[0] - points[-1][-1]))
                if gap > _JOIN_TOLERANCE:
                    prev_points = points[-1]
                    yaw0 = float(np.arctan2(*(prev_points[-1] - prev_points[-2])[::-1]))
                    yaw1 = float(np.arctan2(*(group_points[1] - group_points[0])[::-1]))
                    bridge = _hermite_bridge(
                        prev_points[-1], yaw0, group_points[0], yaw1, self.spacing
                    )
                    points.append(bridge)
                    widths.append(np.full(len(bridge), group_widths[0]))
                    limits.append(np.full(len(bridge), group_limits[0]))
                    count += len(bridge)
            starts.append(count)
            self._group_u0.append(u0)
            points.append(group_points)
            widths.append(group_widths)
            limits.append(group_limits)
            count += len(group_points)
        return np.concatenate(points), np.concatenate(widths), np.concatenate(limits), starts

    @staticmethod
    def _blend(
        lanes: list[AbstractLane], u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline samples of one road; several lanes mean lane changes spread over it."""
        first = lanes[0]
        width = np.array([first.width_at(float(x)) for x in u])
        limit_of = [np.inf if lane.speed_limit is None else lane.speed_limit for lane in lanes]
        if len(lanes) == 1:
            return _lane_points(first, u), width, np.full(len(u), limit_of[0])
        positions = np.stack([_lane_points(lane, u) for lane in lanes])
        length = first.length
        phase = np.clip(u / length, 0.0, 1.0) * (len(lanes) - 1)
        stage = np.minimum(phase.astype(int), len(lanes) - 2)
        weight = _smoothstep(phase - stage)[:, None]
        rows = np.arange(len(u))
        points = (1 - weight) * positions[stage, rows] + weight * positions[stage + 1, rows]
        limits = np.minimum(np.take(limit_of, stage), np.take(limit_of, stage + 1))
        return points, width, limits

    # ------------------------------------------------------------------ samples
    @property
    def xy(self) -> np.ndarray:
        """Sample positions, shape (n, 2) [m]."""
        return self.samples[:, :2]

    @property
    def x(self) -> np.ndarray:
        """Sample x coordinates [m]."""
        return self.samples[:, 0]

    @property
    def y(self) -> np.ndarray:
        """Sample y coordinates [m]."""
        return self.samples[:, 1]

    @property
    def heading(self) -> np.ndarray:
        """Sample headings [rad], in (-pi, pi]."""
        return self.samples[:, 2]

    @property
    def s(self) -> np.ndarray:
        """Cumulative arc length at each sample [m]."""
        return self.samples[:, 3]

    @property
    def width(self) -> np.ndarray:
        """Lane width at each sample [m]."""
        return self.samples[:, 4]

    @property
    def speed_limit(self) -> np.ndarray:
        """Speed limit at each sample [m/s] (``inf`` where a lane has none)."""
        return self.samples[:, 5]

    def s_of_lane(self, lane_index: LaneIndex, longitudinal: float = 0.0) -> float:
        """Return the route arc length of a point on one of the route's lanes.

        Parameters
        ----------
        lane_index : (str, str, int)
            A lane of the route.
        longitudinal : float
            Longitudinal coordinate on that lane [m], clipped to the lane.

        Returns
        -------
        float
            Arc length of the projection of ``lane.position(longitudinal, 0)`` on the route.
        """
        lane_index = tuple(lane_index)
        if lane_index not in self._lanes:
            raise ValueError(f"lane {lane_index!r} is not on the route {self.lane_indices}")
        lane = self._lanes[lane_index]
        longitudinal = float(np.clip(longitudinal, 0.0, lane.length))
        group = next(k for k, g in enumerate(self._groups()) if lane_index[:2] == g[0][:2])
        estimate = self.s[self._group_first_sample[group]] + longitudinal - self._group_u0[group]
        s, _ = self.project(lane.position(longitudinal, 0.0), s_hint=estimate, window=(-5, 5))
        return float(s)

    def position_at(self, s: np.ndarray) -> np.ndarray:
        """Interpolate the centreline position at arc length(s) ``s``; shape (..., 2)."""
        s = np.asarray(s, dtype=float)
        return np.stack([np.interp(s, self.s, self.x), np.interp(s, self.s, self.y)], axis=-1)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Interpolate the centreline heading at arc length(s) ``s`` [rad]."""
        s = np.asarray(s, dtype=float)
        unwrapped = np.unwrap(self.heading)
        return _wrap_to_pi(np.interp(s, self.s, unwrapped))

    def width_at(self, s: np.ndarray) -> np.ndarray:
        """Interpolate the lane width at arc length(s) ``s`` [m]."""
        return np.interp(np.asarray(s, dtype=float), self.s, self.width)

    def speed_limit_at(self, s: np.ndarray) -> np.ndarray:
        """Speed limit in force at arc length(s) ``s`` (that of the sample behind) [m/s]."""
        s = np.asarray(s, dtype=float)
        index = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 1)
        return self.speed_limit[index]

    # ------------------------------------------------------------------ projection
    def project(
        self,
        position: np.ndarray,
        s_hint: np.ndarray | None = None,
        window: tuple[float, float] = (-20.0, 40.0),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Project world positions onto the route.

        Each position goes to the nearest point of the polyline. Before the first sample and
        past the last one the end segments are extended, so ``s`` may be negative or exceed
        :attr:`length`.

        Parameters
        ----------
        position : array_like, shape (..., 2)
            World positions [m].
        s_hint : array_like, optional
            Previous arc length of each position, broadcastable to ``position[..., 0]``. When
            given, only segments with ``s`` in ``s_hint + window`` are searched, which keeps a
            tracked point from jumping to another part of a route that passes nearby.
        window : (float, float)
            Search window around ``s_hint`` [m].

        Returns
        -------
        s : ndarray, shape (...)
            Arc length of the projection [m].
        lateral : ndarray, shape (...)
            Signed distance to the polyline, positive to the right of its direction [m].
        """
        position = np.asarray(position, dtype=float)
        if position.shape[-1:] != (2,):
            raise ValueError(f"position must have shape (..., 2), got {position.shape}")
        batch = position.shape[:-1]
        points = position.reshape(-1, 2)
        start, vector, length = self._segment_start, self._segment_vector, self._segment_length
        delta = points[:, None, :] - start[None, :, :]
        t = np.einsum("nmk,mk->nm", delta, vector) / (length * length)[None, :]
        last = len(length) - 1
        t_clamped = np.clip(t, 0.0, 1.0)
        t_clamped[:, 0] = np.minimum(t[:, 0], 1.0)
        t_clamped[:, last] = np.maximum(t_clamped[:, last], t[:, last])
        closest = start[None, :, :] + t_clamped[..., None] * vector[None, :, :]
        offset = points[:, None, :] - closest
        distance2 = np.einsum("nmk,nmk->nm", offset, offset)
        if s_hint is not None:
            hint = np.broadcast_to(np.asarray(s_hint, dtype=float), batch).reshape(-1, 1)
            seg_s0 = self.s[:-1][None, :]
            seg_s1 = self.s[1:][None, :]
            outside = (seg_s1 < hint + window[0]) | (seg_s0 > hint + window[1])
            outside &= ~outside.all(axis=1, keepdims=True)
            distance2 = np.where(outside, np.inf, distance2)
        best = np.argmin(distance2, axis=1)
        rows = np.arange(len(points))
        t_best = t_clamped[rows, best]
        s = self.s[best] + t_best * length[best]
        direction = self._segment_direction[best]
        off = offset[rows, best]
        normal_component = direction[:, 0] * off[:, 1] - direction[:, 1] * off[:, 0]
        distance = np.sqrt(distance2[rows, best])
        sign = np.where(normal_component < 0.0, -1.0, 1.0)
        lateral = sign * distance
        return s.reshape(batch), lateral.reshape(batch)

    def __repr__(self) -> str:
        return (
            f"Route({len(self.lane_indices)} lanes, length={self.length:.1f} m, "
            f"goal_s={self.goal_s:.1f} m)"
        )


def lanes_along_path(
    network: RoadNetwork, start: str, goal: str, lane_id: int | dict[tuple[str, str], int] = 0
) -> list[LaneIndex]:
    """Lane indices along ``network.shortest_path(start, goal)``.

    Parameters
    ----------
    network : RoadNetwork
        The road network.
    start, goal : str
        Nodes of the network.
    lane_id : int or dict
        Lane id on every road, or a mapping ``(from, to) -> lane id``; roads missing from the
        mapping, and roads with a single lane, use lane 0. An id beyond a road's lane count is
        clipped to its last lane.

    Returns
    -------
    list of (str, str, int)
    """
    path = network.shortest_path(start, goal)
    if len(path) < 2:
        raise ValueError(f"no path from {start!r} to {goal!r} in the road network")
    lanes = []
    for _from, _to in zip(path[:-1], path[1:], strict=True):
        wanted = lane_id.get((_from, _to), 0) if isinstance(lane_id, dict) else lane_id
        count = len(network.graph[_from][_to])
        lanes.append((_from, _to, int(min(wanted, count - 1))))
    return lanes
