"""Emergency braking: a lead that brakes hard, a cut-in at a short gap, a revealed obstacle.

All three run on a straight two-lane road with the ego in the right lane (lane 1) and traffic
in the left lane, so that swerving is not a free way out.
"""

from __future__ import annotations

from sim.scenarios.straight import StraightRoadScenario, uniform
from sim.scenarios.vehicles import ScriptedVehicle, StoppedVehicle, TrafficVehicle

_HALF_LENGTHS = 5.0  # centre-to-centre distance of two cars touching bumpers [m]


class BrakeLeadEnv(StraightRoadScenario):
    """The lead vehicle brakes harder than the ego can (up to 8 m/s^2) at a scripted time."""

    SCENARIO_ID = "hydranext/brake-lead-v0"
    SEGMENTS = ((600.0, 25.0),)
    GOAL_X = 360.0

    def _make_vehicles(self) -> None:
        ego_x, speed = 40.0, 25.0
        self.add_ego_at(ego_x, speed)
        lead_x = ego_x + _HALF_LENGTHS + uniform(self, 15.0, 30.0)
        self.place(
            ScriptedVehicle,
            1,
            lead_x,
            speed,
            target_speed=speed,
            brake_time=uniform(self, 1.5, 4.0),
            brake_decel=uniform(self, 6.5, 8.0),
            brake_to_speed=uniform(self, 0.0, 8.0),
            brake_hold_s=uniform(self, 1.0, 2.0),
        )
        self.add_stream(0, uniform(self, -60.0, -30.0), 320.0, (18.0, 35.0), (24.0, 25.0))


class BrakeCutInEnv(StraightRoadScenario):
    """A slower vehicle from the left lane cuts in a few metres ahead, then brakes."""

    SCENARIO_ID = "hydranext/brake-cut-in-v0"
    SEGMENTS = ((600.0, 25.0),)
    GOAL_X = 360.0

    def _make_vehicles(self) -> None:
        ego_x, speed = 40.0, 25.0
        self.add_ego_at(ego_x, speed)
        cut_time = uniform(self, 1.0, 2.5)
        slower = uniform(self, 2.0, 5.0)
        gap = uniform(self, 6.0, 14.0)  # cutter's rear to ego's front at cut_time [m]
        cutter_x = ego_x + _HALF_LENGTHS + gap + slower * cut_time
        cutter_speed = speed - slower
        self.place(
            ScriptedVehicle,
            0,
            cutter_x,
            cutter_speed,
            target_speed=cutter_speed,
            lane_change_time=cut_time,
            lane_change_to=1,
            brake_time=cut_time + uniform(self, 0.5, 1.5),
            brake_decel=uniform(self, 2.5, 4.5),
            brake_to_speed=cutter_speed - uniform(self, 3.0, 8.0),
            brake_hold_s=1.0,
            cruise_until_lane_change=True,
        )
        keep_clear = ((cutter_x - 25.0, cutter_x + 25.0),)
        self.add_stream(
            0, uniform(self, -80.0, -40.0), 330.0, (25.0, 45.0), (21.0, 24.0), keep_clear
        )
        ahead_speed = uniform(self, 24.0, 25.0)
        self.place(TrafficVehicle, 1, ego_x + 90.0, ahead_speed, target_speed=ahead_speed)


class BrakeRevealEnv(StraightRoadScenario):
    """The lead swerves late around a stopped vehicle, which the ego sees only then."""

    SCENARIO_ID = "hydranext/brake-reveal-v0"
    SEGMENTS = ((700.0, 25.0),)
    GOAL_X = 360.0

    def _make_vehicles(self) -> None:
        ego_x, speed = 40.0, 24.0
        self.add_ego_at(ego_x, speed)
        stop_x = uniform(self, 230.0, 270.0)
        self.place(StoppedVehicle, 1, stop_x, 0.0)
        lead_x = ego_x + _HALF_LENGTHS + uniform(self, 18.0, 30.0)
        self.place(
            ScriptedVehicle,
            1,
            lead_x,
            speed,
            target_speed=speed,
            lane_change_x=stop_x - uniform(self, 25.0, 45.0),
            lane_change_to=0,
            blind=True,
        )
        keep_clear = ((lead_x - 30.0, lead_x + 30.0),)
        self.add_stream(
            0, uniform(self, -120.0, -60.0), 300.0, (40.0, 90.0), (23.0, 24.0), keep_clear
        )
