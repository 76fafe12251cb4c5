"""Junction traffic that gives way: a path-aware IDM vehicle with gap acceptance.

highway-env's junction traffic has two defects that make it collide on its own: the
``RegulatedRoad`` rule (every half second, a vehicle whose constant-speed prediction overlaps
another's within 3 s and whose lane has the lower priority gets ``target_speed = 0`` for one
regulation period) reacts late and releases the yielding vehicle half a second later, and the
lane-based leader search does not see a vehicle that is between two lanes (leaving a ring for
an exit, crossing the ring's outer lane from the inner one).

:class:`JunctionVehicle` replaces both with two rules evaluated at every simulation step along
the vehicle's own path (the centreline of its route's lanes, :class:`LanePath`):

- **Obstacles on the path.** Any vehicle whose footprint lies on the path ahead (within half
  the vehicle's width plus a margin of the centreline) is a leader for the IDM, whatever lane
  it is assigned to.
- **Give way.** For every other vehicle whose path comes within :data:`CONFLICT_DISTANCE` of
  this one's ahead (a crossing or a merge, :func:`conflicts`), the vehicle decides who goes
  first: the one on the lane of higher priority at the conflict (``lane.priority``); at equal
  priority the one that is already committed, else the one that arrives first. A vehicle that
  has to give way stops at its stop point (its front :data:`STOP_MARGIN` before the conflict)
  unless it can clear the conflict :data:`GAP_TIME` before the other arrives (gap acceptance
  with the other's earliest arrival). Nobody enters a conflict that another vehicle occupies.
  A vehicle that can no longer stop before the conflict (past its stop point, or needing more
  than :data:`MAX_STOP_DECELERATION`) is committed and goes.

The ego is not a :class:`JunctionVehicle`; its path is the scenario's route (``ego.path``,
set by the scenario), so traffic of lower priority gives way to it, and traffic of higher
priority does not (the ego has to yield), but none drives into it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from sim.scenarios.vehicles import IntersectionIDMVehicle, TrafficVehicle

CONFLICT_DISTANCE = 3.0
"""Two paths conflict where their centrelines come closer than this [m]."""

CONFLICT_LENGTH = 12.0
"""Longest stretch of a path one conflict covers; a merge is a conflict up to here [m]."""

LOOKAHEAD = 45.0
"""How far ahead along its path a vehicle looks for obstacles and conflicts [m]."""

STOP_MARGIN = 1.0
"""Distance between a waiting vehicle's front and the conflict's start [m]."""

GAP_TIME = 1.5
"""Time a yielding vehicle must be clear of a conflict before the other arrives [s]."""

MAX_STOP_DECELERATION = 6.0
"""A vehicle that needs more than this to stop before the conflict is committed [m/s^2]."""

CROSS_ACCELERATION = 2.0
"""Acceleration assumed for the vehicle that gives way when it estimates its clearing time."""

ARRIVAL_ACCELERATION = 2.0
"""Acceleration assumed for the other vehicle's earliest arrival [m/s^2]."""

START_DELAY = 1.0
"""Reaction time assumed before a standing vehicle moves off [s]."""

PATH_MARGIN = 0.4
"""Lateral margin beyond half the width within which a footprint is on the path [m]."""

STANDSTILL_GAP = 2.0
"""Bumper-to-bumper gap the IDM keeps to an obstacle on the path [m]."""


class LanePath:
    """The centreline of a sequence of lanes, sampled every metre, with per-sample priority.

    Consecutive lanes that do not touch (a ring lane and the exit it leaves for) are bridged
    by a straight line; the bridge has the priority of the lane it leads to.

    Parameters
    ----------
    network : RoadNetwork
        The road network.
    lanes : sequence of (str, str, int)
        The lanes in driving order.
    spacing : float
        Distance between samples [m].
    stop_nodes : tuple of str
        Prefixes of the nodes where a stop line is: the end of a lane whose end node starts
        with one of them (``"ir"``, the intersection's approaches) is one.

    Attributes
    ----------
    lines : ndarray
        Arc lengths of the stop lines along the path [m].
    """

    def __init__(
        self,
        network: RoadNetwork,
        lanes: tuple[LaneIndex, ...],
        spacing: float = 1.0,
        stop_nodes: tuple[str, ...] = (),
    ) -> None:
        self.lanes = tuple(lanes)
        line_ends: list[int] = []
        points: list[np.ndarray] = []
        priorities: list[float] = []
        limits: list[float] = []
        for index in self.lanes:
            lane = network.get_lane(index)
            count = max(2, int(math.ceil(lane.length / spacing)) + 1)
            s = np.linspace(0.0, lane.length, count)
            samples = np.array([lane.position(x, 0.0) for x in s])
            limit = float(lane.speed_limit) if lane.speed_limit is not None else 10.0
            if points:
                gap = float(np.linalg.norm(samples[0] - points[-1][-1]))
                if gap > spacing:
                    steps = int(math.ceil(gap / spacing))
                    bridge = points[-1][-1] + np.outer(
                        np.arange(1, steps) / steps, samples[0] - points[-1][-1]
                    )
                    points.append(bridge)
                    priorities.extend([float(lane.priority)] * len(bridge))
                    limits.extend([limit] * len(bridge))
                samples = samples[1:]
            points.append(samples)
            priorities.extend([float(lane.priority)] * len(samples))
            limits.extend([limit] * len(samples))
            if stop_nodes and str(index[1]).startswith(stop_nodes):
                line_ends.append(len(priorities) - 1)
        self.points = np.concatenate(points)
        steps = np.diff(self.points, axis=0)
        lengths = np.linalg.norm(steps, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(lengths)])
        self.direction = (
            np.vstack([steps, steps[-1:]])
            / np.maximum(np.concatenate([lengths, lengths[-1:]]), 1e-9)[:, None]
        )
        self.priority = np.asarray(priorities)
        self.speed_limit = np.asarray(limits)
        self.length = float(self.s[-1])
        self.lines = self.s[np.asarray(line_ends, dtype=int)]
        self._s_list = self.s.tolist()
        for array in (self.points, self.s, self.direction, self.priority, self.speed_limit):
            array.setflags(write=False)
        self.lines.setflags(write=False)

    def __deepcopy__(self, memo: dict) -> LanePath:
        """Return the path itself: it is never changed, so copies of a road can share it."""
        return self

    def project(
        self, points: np.ndarray, start: float = 0.0, end: float = math.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Project points onto the samples with ``start <= s <= end``.

        Returns
        -------
        s, lateral : ndarray
            Arc length of the nearest sample plus the along-path offset, and the unsigned
            distance to the centreline, per point; ``lateral`` is ``inf`` where the window is
            empty.
        """
        points = np.atleast_2d(points)
        lo = int(np.searchsorted(self.s, start, side="left"))
        hi = int(np.searchsorted(self.s, end, side="right"))
        lo = max(0, min(lo, len(self.s) - 1))
        hi = max(lo + 1, min(hi, len(self.s)))
        window = self.points[lo:hi]
        delta = points[:, None, :] - window[None, :, :]
        distance = np.einsum("pwk,pwk->pw", delta, delta)
        nearest = np.argmin(distance, axis=1)
        offset = delta[np.arange(len(points)), nearest]
        direction = self.direction[lo + nearest]
        along = np.einsum("pk,pk->p", offset, direction)
        lateral = np.abs(offset[:, 0] * direction[:, 1] - offset[:, 1] * direction[:, 0])
        return self.s[lo + nearest] + along, lateral

    def index(self, s: float) -> int:
        """Index of the last sample at or before arc length ``s``."""
        return min(max(bisect.bisect_right(self._s_list, s) - 1, 0), len(self._s_list) - 1)


@dataclass(frozen=True)
class Conflict:
    """Where two paths cross or merge: ``[a0, a1]`` on the first, ``[b0, b1]`` on the second."""

    a0: float
    a1: float
    b0: float
    b1: float


_CONFLICT_CACHE: dict[tuple, tuple[Conflict, ...]] = {}


def _runs(indices: np.ndarray) -> list[np.ndarray]:
    """Split sorted indices into runs of consecutive ones."""
    if not len(indices):
        return []
    return np.split(indices, np.flatnonzero(np.diff(indices) > 1) + 1)


def conflicts(path_a: LanePath, path_b: LanePath) -> tuple[Conflict, ...]:
    """Return the conflicts between two paths (cached by their lanes and lengths).

    A stretch where the centrelines come within :data:`CONFLICT_DISTANCE` is one conflict,
    capped at :data:`CONFLICT_LENGTH` on each path. A stretch that contains the start of
    either path is a shared lane (one vehicle follows the other), not a conflict; a ring
    path that passes its start again conflicts there as anywhere else.
    """
    key = (path_a.lanes, path_b.lanes, path_a.length, path_b.length)
    if key in _CONFLICT_CACHE:
        return _CONFLICT_CACHE[key]
    delta = path_a.points[:, None, :] - path_b.points[None, :, :]
    close = np.einsum("abk,abk->ab", delta, delta) < CONFLICT_DISTANCE**2
    rows = np.flatnonzero(close.any(axis=1))
    found: list[Conflict] = []
    for run in _runs(rows):
        # a ring path can pass its own start again: each stretch of the other path apart
        for cols in _runs(np.flatnonzero(close[run].any(axis=0))):
            sub = run[close[np.ix_(run, cols)].any(axis=1)]
            if sub[0] == 0 or cols[0] == 0:
                continue
            a0, b0 = float(path_a.s[sub[0]]), float(path_b.s[cols[0]])
            a1 = min(float(path_a.s[sub[-1]]), a0 + CONFLICT_LENGTH)
            b1 = min(float(path_b.s[cols[-1]]), b0 + CONFLICT_LENGTH)
            found.append(Conflict(a0, a1, b0, b1))
    result = tuple(found)
    _CONFLICT_CACHE[key] = result
    return result


def lane_path(
    network: RoadNetwork, lanes: tuple[LaneIndex, ...], stop_nodes: tuple[str, ...] = ()
) -> LanePath:
    """Return the :class:`LanePath` of ``lanes`` on ``network``, cached on the network."""
    cache = network.__dict__.setdefault("_lane_paths", {})
    key = (lanes, stop_nodes)
    if key not in cache:
        cache[key] = LanePath(network, lanes, stop_nodes=stop_nodes)
    return cache[key]


def route_lanes(vehicle: Vehicle) -> tuple[LaneIndex, ...]:
    """Return the lanes a route-following vehicle will drive: its lane, then its route's.

    A ``None`` lane id keeps the current id where the road has that many lanes, else 0.
    """
    network = vehicle.road.network
    lanes = [tuple(vehicle.lane_index)]
    route = list(getattr(vehicle, "route", None) or [])
    while route and tuple(route[0][:2]) != tuple(lanes[0][:2]):
        route.pop(0)
    for _from, _to, lane_id in route[1:] if route else []:
        if lane_id is None:
            count = len(network.graph[_from][_to])
            lane_id = lanes[-1][2] if lanes[-1][2] < count else 0
        lanes.append((_from, _to, int(lane_id)))
    return tuple(lanes)


_CORNERS = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])


def footprints(vehicles: list[Vehicle]) -> np.ndarray:
    """Return the centre and corners of each vehicle's box, shape (n, 5, 2)."""
    position = np.array([v.position for v in vehicles], dtype=float)
    heading = np.array([v.heading for v in vehicles], dtype=float)
    half = np.array([[v.LENGTH / 2, v.WIDTH / 2] for v in vehicles])
    c, s = np.cos(heading), np.sin(heading)
    forward = np.stack([c, s], axis=1) * half[:, :1]
    left = np.stack([-s, c], axis=1) * half[:, 1:]
    return (
        position[:, None, :]
        + _CORNERS[None, :, :1] * forward[:, None, :]
        + _CORNERS[None, :, 1:] * left[:, None, :]
    )


def travel_time(distance: float, speed: float, acceleration: float, top_speed: float) -> float:
    """Time to cover ``distance`` from ``speed`` accelerating at ``acceleration`` to a top speed."""
    if distance <= 0.0:
        return 0.0
    speed = max(speed, 0.0)
    top_speed = max(top_speed, speed, 0.1)
    t_top = (top_speed - speed) / acceleration
    d_top = speed * t_top + 0.5 * acceleration * t_top**2
    if distance <= d_top:
        return (-speed + math.sqrt(speed**2 + 2.0 * acceleration * distance)) / acceleration
    return t_top + (distance - d_top) / top_speed


class _Track:
    """A vehicle's path and where it is on it."""

    def __init__(self, path: LanePath, s: float) -> None:
        self.path = path
        self.s = s


def track_of(vehicle: Vehicle) -> _Track | None:
    """Return the path of a vehicle at a junction and its arc length, or None without one.

    A :class:`JunctionVehicle` tracks itself; another vehicle (the ego) carries ``path``
    (a :class:`LanePath`, set by the scenario) and is projected onto it; a vehicle more than a
    lane width off its path has none.
    """
    if isinstance(vehicle, JunctionVehicle):
        return vehicle.track
    path = getattr(vehicle, "path", None)
    if not isinstance(path, LanePath):
        return None
    key = (float(vehicle.position[0]), float(vehicle.position[1]))
    cached = getattr(vehicle, "_track_cache", None)
    if cached is not None and cached[0] == key and cached[1] is path:
        return cached[2]
    s, lateral = path.project(np.asarray(vehicle.position, dtype=float))
    track = None if lateral[0] > 3.0 else _Track(path, float(s[0]))
    vehicle._track_cache = (key, path, track)
    return track


class JunctionVehicle(TrafficVehicle):
    """IDM traffic that follows obstacles on its path and gives way at conflicts.

    See the module docstring for the rules. ``cruise_speed`` is the speed it aims for (the
    ``target_speed`` it was created with, capped by the lane's limit); highway-env's road
    regulation, which writes ``target_speed``, is switched off where these vehicles drive.
    Lane changes are off: the vehicle keeps its route's lanes.

    Attributes
    ----------
    yielding_to : Vehicle or None
        The vehicle it is waiting for after the last step (for inspection and tests).
    """

    STOP_NODES: tuple[str, ...] = ()
    """Prefixes of the nodes where its path has stop lines (see :class:`LanePath`)."""

    PATH_MARGIN: float = PATH_MARGIN
    """Lateral margin beyond half its width within which a footprint is on its path [m]."""

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.enable_lane_change = False
        self._path: LanePath | None = None
        self._s = 0.0
        self._cruise = float(self.target_speed)
        self.yielding_to: Vehicle | None = None

    # ------------------------------------------------------------------ path
    def plan(self) -> None:
        """(Re)build the path from the current lane and route; call after setting the route."""
        self._path = lane_path(self.road.network, route_lanes(self), self.STOP_NODES)
        s, _ = self._path.project(np.asarray(self.position, dtype=float))
        self._s = float(s[0])

    @property
    def track(self) -> _Track:
        """The vehicle's path and arc length on it."""
        if self._path is None:
            self.plan()
        return _Track(self._path, self._s)

    def _update_s(self) -> None:
        if self._path is None:
            self.plan()
        s, lateral = self._path.project(
            np.asarray(self.position, dtype=float), self._s - 3.0, self._s + 15.0
        )
        if lateral[0] > 4.0:
            self.plan()
        else:
            self._s = float(s[0])

    def on_state_update(self) -> None:
        """Assign the closest lane among the path's lanes (all lanes if none is near)."""
        if self.road is None:
            return
        network = self.road.network
        best, best_distance = None, math.inf
        path = getattr(self, "_path", None)
        if path is not None:
            for index in dict.fromkeys((tuple(self.lane_index), *path.lanes)):
                distance = network.get_lane(index).distance_with_heading(
                    self.position, self.heading
                )
                if distance < best_distance:
                    best, best_distance = index, distance
        if best is None or best_distance > 2.0:
            best = network.get_closest_lane_index(self.position, self.heading)
        self.lane_index = best
        self.lane = network.get_lane(best)
        if self.road.record_history:
            self.history.appendleft(self.create_from(self))

    # ------------------------------------------------------------------ behaviour
    def act(self, action: dict | str | None = None) -> None:
        """Steer along the route; IDM towards obstacles on the path and give-way stops."""
        if self.crashed:
            return
        self.follow_road()
        self._update_s()
        steering = float(
            np.clip(
                self.steering_control(self.target_lane_index),
                -self.MAX_STEERING_ANGLE,
                self.MAX_STEERING_ANGLE,
            )
        )
        acceleration = min(
            self._free_acceleration(), self._path_acceleration(), self._yield_acceleration()
        )
        acceleration = float(np.clip(acceleration, -self.ACC_MAX, self.ACC_MAX))
        Vehicle.act(self, {"steering": steering, "acceleration": acceleration})

    @property
    def cruise_speed(self) -> float:
        """Speed aimed for on the current stretch [m/s]."""
        limit = float(self._path.speed_limit[self._path.index(self._s)])
        return min(float(self._cruise), limit)

    def _free_acceleration(self) -> float:
        return self.COMFORT_ACC_MAX * (
            1.0 - (max(self.speed, 0.0) / max(self.cruise_speed, 0.1)) ** self.DELTA
        )

    def _idm_towards(self, gap: float, closing: float, standstill: float) -> float:
        """IDM acceleration towards an obstacle ``gap`` ahead (bumper to bumper) [m/s^2]."""
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        desired = (
            standstill
            + self.speed * self.TIME_WANTED
            + self.speed * closing / (2.0 * math.sqrt(ab))
        )
        desired = max(desired, standstill)
        return self._free_acceleration() - self.COMFORT_ACC_MAX * (desired / max(gap, 0.05)) ** 2

    def _path_acceleration(self) -> float:
        """IDM towards the nearest footprint on the path ahead."""
        path, s_self = self._path, self._s
        front_s = s_self + self.LENGTH / 2
        others = [
            other
            for other in self.road.vehicles
            if other is not self
            and abs(other.position[0] - self.position[0]) < LOOKAHEAD + 10.0
            and abs(other.position[1] - self.position[1]) < LOOKAHEAD + 10.0
        ]
        if not others:
            return math.inf
        corners = footprints(others)
        s, lateral = path.project(corners.reshape(-1, 2), s_self - 1.0, s_self + LOOKAHEAD)
        s, lateral = s.reshape(-1, 5), lateral.reshape(-1, 5)
        hits = (lateral < self.WIDTH / 2 + self.PATH_MARGIN) & (s > front_s - 0.5)
        rows = np.flatnonzero(hits.any(axis=1))
        if not len(rows):
            return math.inf
        nearest = np.where(hits[rows], s[rows], np.inf).min(axis=1)
        k = int(np.argmin(nearest))
        other = others[int(rows[k])]
        direction = path.direction[path.index(float(nearest[k]))]
        closing = self.speed - float(np.dot(other.velocity, direction))
        return self._idm_towards(float(nearest[k]) - front_s, closing, STANDSTILL_GAP)

    def _stop_distance(self, conflict_start: float) -> float:
        """Distance from the front to where it waits for a conflict starting at ``conflict_start``.

        That is the stop line before the conflict if the front has not passed it, else
        :data:`STOP_MARGIN` before the conflict.
        """
        front = self._s + self.LENGTH / 2
        stop = conflict_start - STOP_MARGIN
        lines = self._path.lines
        before = lines[(lines <= stop) & (lines >= front - 0.5)]
        if len(before):
            stop = float(before.min())
        return stop - front

    def _committed(self, conflict_start: float) -> bool:
        """Whether it can no longer stop before the conflict (past its stop point, or too fast)."""
        distance = self._stop_distance(conflict_start)
        if distance < -0.5:
            return True
        return self.speed > 1.0 and self.speed**2 / (2.0 * max(distance, 0.01)) > (
            MAX_STOP_DECELERATION
        )

    def _yield_acceleration(self) -> float:
        """IDM towards the stop point of the nearest conflict where this vehicle gives way."""
        self.yielding_to = None
        stop_at = math.inf
        mine = self.track
        for other in self.road.vehicles:
            if other is self or other.crashed:
                continue
            theirs = track_of(other)
            if theirs is None:
                continue
            for conflict in conflicts(mine.path, theirs.path):
                if conflict.a0 - mine.s > LOOKAHEAD or mine.s > conflict.a1 + self.LENGTH:
                    continue
                if theirs.s > conflict.b1 + other.LENGTH / 2:
                    continue  # it has cleared the conflict
                if self._gives_way(mine, other, theirs, conflict):
                    if self._committed(conflict.a0):
                        continue
                    if conflict.a0 < stop_at:
                        stop_at, self.yielding_to = conflict.a0, other
        if stop_at == math.inf:
            return math.inf
        return self._idm_towards(self._stop_distance(stop_at) + 0.5, self.speed, 0.5)

    def _gives_way(self, mine: _Track, other: Vehicle, theirs: _Track, conflict: Conflict) -> bool:
        """Whether this vehicle must wait for ``other`` at ``conflict``."""
        other_front = theirs.s + other.LENGTH / 2
        if other_front >= conflict.b0:
            return True  # the other occupies the conflict
        mine_priority = mine.path.priority[mine.path.index(conflict.a0)]
        theirs_priority = theirs.path.priority[theirs.path.index(conflict.b0)]
        if mine_priority > theirs_priority:
            return False
        arrive = _arrival_time(other, conflict.b0 - other_front)
        clear = travel_time(
            conflict.a1 + self.LENGTH / 2 + self.LENGTH - (self._s + self.LENGTH / 2),
            self.speed,
            CROSS_ACCELERATION,
            self.cruise_speed,
        )
        if clear + GAP_TIME < arrive:
            return False
        if mine_priority < theirs_priority:
            return True
        # Equal priority: the committed one goes, else the first to arrive.
        other_committed = (
            other._committed(conflict.b0) if isinstance(other, JunctionVehicle) else False
        )
        if other_committed:
            return True
        if self._committed(conflict.a0):
            return False
        mine_arrive = _arrival_time(self, conflict.a0 - (self._s + self.LENGTH / 2))
        return (arrive, *other.position) < (mine_arrive, *self.position)


def _arrival_time(vehicle: Vehicle, distance: float) -> float:
    """Earliest time the vehicle's front can reach a point ``distance`` ahead [s]."""
    if distance <= 0.0:
        return 0.0
    top = max(float(vehicle.speed), float(getattr(vehicle, "target_speed", 0.0) or 0.0), 10.0)
    if vehicle.speed < 0.5:
        return START_DELAY + travel_time(distance, 0.0, ARRIVAL_ACCELERATION, top)
    return travel_time(distance, float(vehicle.speed), ARRIVAL_ACCELERATION, top)


class RingVehicle(JunctionVehicle):
    """A :class:`JunctionVehicle` for a roundabout's ring.

    A ring lane joins its exit across a gap of several metres, which the path bridges with a
    straight line that the steering does not follow exactly: a car in that gap is taken for an
    obstacle within a wider margin (1 m; the other ring lane is 4 m away).
    """

    PATH_MARGIN = 1.0


class IntersectionJunctionVehicle(JunctionVehicle, IntersectionIDMVehicle):
    """A :class:`JunctionVehicle` with highway-env's intersection IDM parameters.

    Its stop lines are the ends of the approach lanes (``o*`` to ``ir*``).
    """

    STOP_NODES = ("ir",)


def setup(vehicle: JunctionVehicle) -> JunctionVehicle:
    """Record the cruise speed (its ``target_speed``) and plan the path once the route is set."""
    vehicle._cruise = float(vehicle.target_speed)
    vehicle.plan()
    return vehicle
