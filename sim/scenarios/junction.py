"""Scenarios at highway-env's four-way intersection, with time-based traffic arrivals.

The road is ``IntersectionEnv``'s (a ``RegulatedRoad``): approaches 0 south, 1 west, 2 north,
3 east; the horizontal road (1 and 3) has priority 3 for straight and right-turn lanes and 2 for
left turns, the vertical road priority 1 and 0. Traffic is
:class:`~sim.scenarios.yielding.IntersectionJunctionVehicle` (highway-env's intersection IDM
parameters on a subclass, so the stock environment's writes to ``IDMVehicle`` class attributes
never happen): it gives way by those priorities at its stop line (the end of its approach)
with gap acceptance, and the road's own regulation is off. The ego carries its route as a
path, so traffic of lower priority gives way to it and traffic of higher priority does not.
New traffic enters on a schedule of simulated arrival times drawn at reset (not one spawn
attempt per policy step, which made the stock traffic grow with the policy frequency).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv

from sim.route import Route, lanes_along_path
from sim.scenarios.base import ScenarioEnv
from sim.scenarios.vehicles import plan_route
from sim.scenarios.yielding import IntersectionJunctionVehicle, LanePath, setup

APPROACH_LENGTH = 100.0
"""Length of an approach lane of ``IntersectionEnv`` (its ``access_length``) [m]."""


@dataclass(frozen=True)
class Arrival:
    """A scheduled vehicle.

    Parameters
    ----------
    time : float
        Simulated time at which it enters [s]; 0 for the initial traffic.
    approach : int
        Approach it comes from (0 south, 1 west, 2 north, 3 east).
    destination : int
        Exit it drives to.
    longitudinal : float
        Where it enters on its approach lane (100 m long, the junction at its end) [m].
    speed : float
        Initial speed [m/s].
    """

    time: float
    approach: int
    destination: int
    longitudinal: float
    speed: float


class IntersectionScenario(ScenarioEnv, IntersectionEnv):
    """Base of the intersection scenarios.

    Subclasses set ``EGO_APPROACH`` and ``EGO_DESTINATION`` and implement
    :meth:`_traffic`, which returns the initial traffic and the scheduled arrivals.
    """

    EGO_APPROACH: ClassVar[int] = 0
    EGO_DESTINATION: ClassVar[int] = 2
    GOAL_INTO_EXIT: ClassVar[float] = 25.0
    SPAWN_CLEARANCE: ClassVar[float] = 15.0
    GAP_START_S: ClassVar[tuple[float, float]] = (8.0, 12.0)
    GAP_LENGTH_S: ClassVar[tuple[float, float]] = (8.0, 10.0)

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self.arrivals: list[Arrival] = []
        self.spawned: list[Arrival] = []
        self._next_arrival = 0
        self.priority_gap: tuple[float, float] | None = None
        super().__init__(config=config, render_mode=render_mode)

    @classmethod
    def default_config(cls) -> dict:
        """Return the base defaults with the intersection's square screen."""
        config = super().default_config()
        config.update(
            {
                "screen_width": 600,
                "screen_height": 600,
                "centering_position": [0.5, 0.6],
                "scaling": 5.5 * 1.3,
            }
        )
        return config

    def _make_route(self) -> Route:
        start, goal = f"o{self.EGO_APPROACH}", f"o{self.EGO_DESTINATION}"
        lanes = lanes_along_path(self.road.network, start, goal)
        exit_lane = lanes[-1]
        route = Route(self.road.network, lanes, goal_lane=(exit_lane, self.GOAL_INTO_EXIT))
        self.conflict_zone_s = (route.s_of_lane(lanes[1], 0.0), route.s_of_lane(exit_lane, 0.0))
        return route

    def _traffic(self) -> list[Arrival]:
        raise NotImplementedError

    def _make_vehicles(self) -> None:
        ego_lane = (f"o{self.EGO_APPROACH}", f"ir{self.EGO_APPROACH}", 0)
        ego = self._add_ego(ego_lane, float(self.np_random.uniform(58.0, 66.0)), 8.0)
        ego.path = LanePath(self.road.network, self.route.lane_indices)
        self.road.regulated = False  # the traffic gives way on its own (sim.scenarios.yielding)
        self.arrivals = sorted(self._traffic(), key=lambda arrival: arrival.time)
        self.spawned = []
        self._next_arrival = 0
        self._spawn_due()

    def spawn(self, arrival: Arrival) -> IntersectionJunctionVehicle | None:
        """Add a vehicle for ``arrival`` unless another one is within the spawn clearance."""
        lane_index = (f"o{arrival.approach}", f"ir{arrival.approach}", 0)
        vehicle = IntersectionJunctionVehicle.make_on_lane(
            self.road, lane_index, longitudinal=arrival.longitudinal, speed=arrival.speed
        )
        for other in self.road.vehicles:
            if np.linalg.norm(other.position - vehicle.position) < self.SPAWN_CLEARANCE:
                return None
        plan_route(vehicle, f"o{arrival.destination}")
        vehicle.randomize_behavior()
        setup(vehicle)
        self.road.vehicles.append(vehicle)
        self.spawned.append(arrival)
        return vehicle

    def _spawn_due(self) -> None:
        """Spawn the arrivals whose time has come; a blocked one waits, with those behind it."""
        while self._next_arrival < len(self.arrivals):
            arrival = self.arrivals[self._next_arrival]
            if arrival.time > self.sim_time + 1e-9 or self.spawn(arrival) is None:
                return
            self._next_arrival += 1

    def _is_leaving(self, vehicle: IntersectionJunctionVehicle) -> bool:
        _from, _to, _ = vehicle.lane_index
        if not (_from.startswith("il") and _to.startswith("o")):
            return False
        longitudinal, _ = vehicle.lane.local_coordinates(vehicle.position)
        return longitudinal >= vehicle.lane.length - 4 * vehicle.LENGTH

    def _on_simulation_step(self, dt: float) -> None:
        self.road.vehicles = [
            v for v in self.road.vehicles if v is self.vehicle or not self._is_leaving(v)
        ]
        self._spawn_due()

    def gap_window(self) -> tuple[float, float]:
        """Draw when the priority streams leave the ego a gap, and for how long.

        Without one, streams of 2-6 s headways rarely leave the 5-6 s that crossing or turning
        from a standstill takes, and a careful driver waited until the time limit (most of the
        expert's junction failures were such timeouts). The window opens after the first
        vehicles of every stream have reached the junction (they are within 75 m at t = 0), so
        the ego still has to give way to them.

        Returns
        -------
        (float, float)
            Start and end of the window in junction time (see :meth:`stream`) [s], also kept
            as ``priority_gap``.
        """
        start = float(self.np_random.uniform(*self.GAP_START_S))
        self.priority_gap = (start, start + float(self.np_random.uniform(*self.GAP_LENGTH_S)))
        return self.priority_gap

    def stream(
        self,
        approach: int,
        destinations: tuple[int, ...],
        weights: tuple[float, ...],
        first: tuple[float, float],
        headway: tuple[float, float],
        until: float,
        gap: tuple[float, float] | None = None,
    ) -> list[Arrival]:
        """Draw a stream of arrivals on one approach: one near the junction, then more.

        Parameters
        ----------
        approach : int
            The approach.
        destinations, weights : tuple
            Exits and their probabilities.
        first : (float, float)
            Range of the longitudinal position of the first vehicle, present at t = 0 [m].
        headway : (float, float)
            Range of the time between arrivals [s]; vehicles between the first one and the
            approach's start are placed at that spacing at 8 m/s, the rest enter later at
            ``longitudinal = 5``.
        until : float
            No arrival after this time [s].
        gap : (float, float), optional
            No vehicle of the stream reaches the junction within this window of junction time
            (when it would reach the end of its approach at 8 m/s) [s].

        Returns
        -------
        list of Arrival
        """
        probabilities = np.asarray(weights, dtype=float) / np.sum(weights)

        def pick() -> int:
            return int(destinations[self.np_random.choice(len(destinations), p=probabilities)])

        def speed() -> float:
            return float(8.0 + self.np_random.normal() * 0.5)

        def outside_gap(arrival: Arrival) -> bool:
            at_junction = arrival.time + (APPROACH_LENGTH - arrival.longitudinal) / 8.0
            return gap is None or not gap[0] <= at_junction <= gap[1]

        arrivals = []
        longitudinal = float(self.np_random.uniform(*first))
        while longitudinal >= 5.0:
            arrivals.append(Arrival(0.0, approach, pick(), longitudinal, speed()))
            longitudinal -= 8.0 * float(self.np_random.uniform(*headway))
        time = (5.0 - longitudinal) / 8.0
        while time <= until:
            arrivals.append(Arrival(time, approach, pick(), 5.0, speed()))
            time += float(self.np_random.uniform(*headway))
        return [arrival for arrival in arrivals if outside_gap(arrival)]
