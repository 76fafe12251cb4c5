"""Traffic signs: a speed-limit zone on the route, and a yield sign at a priority junction."""

from __future__ import annotations

from sim.scenarios.junction import Arrival, IntersectionScenario
from sim.scenarios.straight import StraightRoadScenario, uniform

SPEED_ZONE = (200.0, 320.0, 15.0)
"""Route arc lengths where the reduced limit starts and ends, and the limit [m, m, m/s]."""


class SpeedZoneEnv(StraightRoadScenario):
    """A 120 m stretch limited to 15 m/s on a 25 m/s road, with traffic ahead and behind."""

    SCENARIO_ID = "hydranext/signs-speed-zone-v0"
    SEGMENTS = (
        (SPEED_ZONE[0], 25.0),
        (SPEED_ZONE[1] - SPEED_ZONE[0], SPEED_ZONE[2]),
        (600.0 - SPEED_ZONE[1], 25.0),
    )
    GOAL_X = 400.0
    GOAL_ANY_LANE = True

    def _make_vehicles(self) -> None:
        ego_x = 30.0
        self.add_ego_at(ego_x, uniform(self, 22.0, 25.0))
        self.add_stream(1, ego_x + 40.0, ego_x + 140.0, (35.0, 60.0), (22.0, 25.0))
        self.add_stream(1, ego_x - 60.0, ego_x - 30.0, (40.0, 41.0), (23.0, 25.0))
        self.add_stream(0, uniform(self, -60.0, -20.0), 300.0, (30.0, 60.0), (22.0, 25.0))


class YieldJunctionEnv(IntersectionScenario):
    """The ego crosses the priority road from the minor road and must give way both ways.

    Both priority streams leave one common gap (:meth:`IntersectionScenario.gap_window`).
    """

    SCENARIO_ID = "hydranext/signs-yield-v0"
    EGO_APPROACH = 0
    EGO_DESTINATION = 2

    def _traffic(self) -> list[Arrival]:
        until = self.config["time_limit_s"]
        gap = self.gap_window()  # one window for both directions: the ego crosses both
        return [
            *self.stream(1, (3, 0, 2), (0.8, 0.1, 0.1), (50.0, 75.0), (2.5, 6.0), until, gap),
            *self.stream(3, (1, 2, 0), (0.8, 0.1, 0.1), (50.0, 75.0), (2.5, 6.0), until, gap),
        ]
