"""Roads whose neighbour search follows the lane geometry across segment joins.

highway-env 1.12's ``neighbour_vehicles_connected_lanes`` extends the search for leaders and
followers onto the next and previous road segments, but it pairs lanes by id: the single lane
of a merge ramp (id 0) continues, for that search, into lane 0 of the main road (its leftmost
lane) instead of the acceleration lane it physically joins, so a ramp vehicle brakes for
traffic two lanes away and ignores what is in front of it. Here every connection goes to the
lane of each adjacent road whose end point is nearest (within ``MAX_JOIN_GAP``), which is the
same lane as highway-env's wherever the lane counts agree. A lane only joins one that carries
on in its direction (headings within ``MAX_JOIN_TURN``): at an intersection the outgoing lane of an
arm ends within a lane width of the start of the same arm's incoming lane, and pairing those
two would make a car leaving the junction see the cars arriving on the other side of the road as
its leaders (it brakes for them, stops and, with highway-env's negative speed floor, reverses).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.objects import Landmark

MAX_JOIN_GAP = 8.0
"""Largest distance between a lane's end and the next lane's start to count as joined [m]."""

MAX_JOIN_TURN = np.pi / 3
"""Largest heading change between a lane's end and the next lane's start to count as joined."""


def _turn(heading_a: float, heading_b: float) -> float:
    """Absolute heading change from ``heading_a`` to ``heading_b``, wrapped to [0, pi]."""
    return abs((heading_b - heading_a + np.pi) % (2.0 * np.pi) - np.pi)


def _nearest_joined(lanes: list[AbstractLane], point: np.ndarray, heading: float, at_end: bool):
    """Return the lane of ``lanes`` starting (or ending) nearest ``point`` that turns little."""
    best, best_gap = None, MAX_JOIN_GAP
    for candidate in lanes:
        s = candidate.length if at_end else 0.0
        gap = float(np.linalg.norm(candidate.position(s, 0.0) - point))
        if gap <= best_gap and _turn(heading, float(candidate.heading_at(s))) <= MAX_JOIN_TURN:
            best, best_gap = candidate, gap
    return best


def connected_lanes(
    network: RoadNetwork, lane_index: LaneIndex
) -> list[tuple[AbstractLane, float]]:
    """Lanes to search for neighbours of a vehicle on ``lane_index``, with their s offsets.

    Returns
    -------
    list of (AbstractLane, float)
        The lane itself (offset 0), the nearest lane of every road leaving its end node
        (offset: this lane's length) and of every road entering its start node (offset: minus
        that lane's length), each only if its end lies within ``MAX_JOIN_GAP`` and its heading
        there within ``MAX_JOIN_TURN`` of this lane's.
    """
    _from, _to, _id = lane_index
    lane = network.get_lane(lane_index)
    start, end = lane.position(0.0, 0.0), lane.position(lane.length, 0.0)
    start_heading, end_heading = float(lane.heading_at(0.0)), float(lane.heading_at(lane.length))
    result: list[tuple[AbstractLane, float]] = [(lane, 0.0)]
    for next_lanes in network.graph.get(_to, {}).values():
        following = _nearest_joined(next_lanes, end, end_heading, at_end=False)
        if following is not None:
            result.append((following, float(lane.length)))
    for to_dict in network.graph.values():
        previous = _nearest_joined(to_dict.get(_from, []), start, start_heading, at_end=True)
        if previous is not None:
            result.append((previous, -float(previous.length)))
    return result


class _GeometricNeighbours:
    """Mixin for ``Road`` classes: neighbour search over geometrically connected lanes."""

    _connections: dict

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex = None):
        """Find the preceding and following vehicles of ``vehicle`` on ``lane_index``."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        if not self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        cache = self.__dict__.setdefault("_connections", {})
        if lane_index not in cache:
            cache[lane_index] = connected_lanes(self.network, lane_index)
        lanes_offsets = cache[lane_index]
        lane = lanes_offsets[0][0]
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for other in self.vehicles + self.objects:
            if other is vehicle or isinstance(other, Landmark):
                continue
            for search_lane, offset in lanes_offsets:
                s_v, lat_v = search_lane.local_coordinates(other.position)
                if not search_lane.on_lane(other.position, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, other
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, other
                break
        return v_front, v_rear


class ConnectedRoad(_GeometricNeighbours, Road):
    """A ``Road`` with geometric lane connections for the neighbour search."""


class ConnectedRegulatedRoad(_GeometricNeighbours, RegulatedRoad):
    """A ``RegulatedRoad`` (priorities at junctions) with geometric lane connections.

    ``regulated = False`` switches highway-env's road rule off (``enforce_road_rules``), for
    traffic that gives way on its own (``sim.scenarios.yielding``).
    """

    regulated: bool = True

    def enforce_road_rules(self) -> None:
        """Apply highway-env's yielding rule unless ``regulated`` is false."""
        if self.regulated:
            super().enforce_road_rules()


def with_connected_lanes(road: Road, connected: bool = True) -> Road:
    """Return a copy of ``road`` (same network, vehicles and objects) of the connected kind."""
    regulated = isinstance(road, RegulatedRoad)
    road_class = ConnectedRegulatedRoad if regulated else ConnectedRoad
    kwargs = {"obstacles" if regulated else "road_objects": list(road.objects)}
    new_road = road_class(
        network=road.network,
        vehicles=list(road.vehicles),
        np_random=road.np_random,
        record_history=road.record_history,
        neighbour_vehicles_connected_lanes=connected,
        **kwargs,
    )
    for item in new_road.vehicles + new_road.objects:
        item.road = new_road
    return new_road
