"""Vehicles for the scenarios: the ego, stopped and scripted traffic, intersection traffic.

Scripted behaviour is plain data on the vehicle (times, thresholds, lane ids) and a clock the
vehicle advances in its own ``step``, so that events happen at the same simulated time whatever
the policy frequency, and a ``deepcopy`` of the road carries the script along.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

HAZARD_COLOR = (230, 120, 40)
"""Colour of stopped vehicles and scripted actors in rendered frames."""


def _constant_steering_prediction(
    vehicle: Vehicle, times: np.ndarray
) -> tuple[list[np.ndarray], list[float]]:
    """Predict ``Vehicle.step`` at constant speed and steering, without copying the road.

    ``Vehicle.predict_trajectory_constant_speed`` deep-copies the vehicle and with it the whole
    road; highway-env's ``RegulatedRoad`` calls it for every pair of vehicles twice a second.
    """
    steering = float(vehicle.action.get("steering", 0.0)) if not vehicle.crashed else 0.0
    beta = np.arctan(0.5 * np.tan(steering))
    position = np.array(vehicle.position, dtype=float)
    heading = float(vehicle.heading)
    speed = float(vehicle.speed)
    positions, headings = [], []
    previous = 0.0
    for t in np.asarray(times, dtype=float):
        dt = t - previous
        previous = t
        position = (
            position + speed * np.array([np.cos(heading + beta), np.sin(heading + beta)]) * dt
        )
        heading += speed * np.sin(beta) / (vehicle.LENGTH / 2) * dt
        positions.append(position.copy())
        headings.append(heading)
    return positions, headings


class EgoVehicle(Vehicle):
    """The controlled vehicle: highway-env's kinematic ``Vehicle`` with two additions.

    ``target_speed`` is defined (the lane's speed limit unless set), because highway-env's IDM
    reads ``getattr(vehicle, "target_speed", 0)`` when it predicts another vehicle's reaction:
    for a plain ``Vehicle`` ego that is 0, so MOBIL believes any lane change in front of the ego
    forces it to brake without bound, and no IDM car ever merges ahead of it. The trajectory
    prediction used by ``RegulatedRoad`` is computed without deep-copying the road.
    """

    def __init__(
        self,
        road,
        position,
        heading: float = 0.0,
        speed: float = 0.0,
        predition_type: str = "constant_steering",
    ) -> None:
        super().__init__(road, position, heading, speed, predition_type)
        self._target_speed: float | None = None
        self.color = VehicleGraphics.EGO_COLOR

    @property
    def target_speed(self) -> float:
        """Speed the ego is assumed to aim for [m/s]: the set value, else the lane's limit."""
        if self._target_speed is not None:
            return self._target_speed
        if self.lane is not None and self.lane.speed_limit is not None:
            return float(self.lane.speed_limit)
        return float(self.speed)

    @target_speed.setter
    def target_speed(self, value: float | None) -> None:
        self._target_speed = None if value is None else float(value)

    def predict_trajectory_constant_speed(
        self, times: np.ndarray
    ) -> tuple[list[np.ndarray], list[float]]:
        """Predict positions and headings at ``times`` at constant speed and steering."""
        return _constant_steering_prediction(self, times)


class StoppedVehicle(Vehicle):
    """A vehicle standing still in its lane (a breakdown); it never moves on its own."""

    target_speed = 0.0

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0) -> None:
        super().__init__(road, position, heading, 0.0)
        self.color = HAZARD_COLOR

    def act(self, action: dict | str | None = None) -> None:
        """Hold still: zero acceleration and steering whatever the action."""
        self.action = {"steering": 0.0, "acceleration": -self.speed}

    def predict_trajectory_constant_speed(
        self, times: np.ndarray
    ) -> tuple[list[np.ndarray], list[float]]:
        """Predict the standing vehicle: its pose at every time."""
        return _constant_steering_prediction(self, times)


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL car that never drives backwards.

    ``Vehicle.MIN_SPEED`` is -40 m/s: an IDM car squeezed behind a close leader brakes through
    zero and reverses, which no traffic participant does. Its speed is floored at zero after
    every step, so a stopped car stays where it stopped.
    """

    def step(self, dt: float) -> None:
        """Advance the vehicle; a speed below zero becomes zero."""
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class ScriptedVehicle(TrafficVehicle):
    """An IDM vehicle (MOBIL off) with scripted manoeuvres.

    Parameters
    ----------
    road, position, heading, speed
        As for ``IDMVehicle``.
    target_speed : float, optional
        Cruise speed [m/s]; defaults to the initial speed.
    lane_change_time : float, optional
        Simulated time [s] at which the vehicle starts a lane change to ``lane_change_to``.
    lane_change_x : float, optional
        Alternatively, world x [m] beyond which it starts the lane change (straight roads).
    lane_change_to : int, optional
        Lane id on the current road to change to.
    brake_time : float, optional
        Simulated time [s] at which the vehicle brakes at ``brake_decel``.
    brake_decel : float
        Deceleration magnitude of the scripted braking [m/s^2].
    brake_to_speed : float
        Braking stops at this speed [m/s]; the vehicle then holds it for ``brake_hold_s``.
    brake_hold_s : float
        How long the low speed is held before the vehicle resumes its IDM behaviour [s].
    blind : bool
        If true, the vehicle ignores vehicles ahead (cruise control only): a lead that does not
        slow for the obstacle it will swerve around.
    cruise_until_lane_change : bool
        If true, the vehicle holds its speed (cruise control) through its scripted lane change
        until its scripted braking starts, so that the gap and closing speed of a cut-in are the
        ones the script set up, not whatever its old lane's traffic made of them.
    """

    def __init__(
        self,
        road,
        position,
        heading: float = 0.0,
        speed: float = 0.0,
        target_speed: float | None = None,
        lane_change_time: float | None = None,
        lane_change_x: float | None = None,
        lane_change_to: int | None = None,
        brake_time: float | None = None,
        brake_decel: float = 7.0,
        brake_to_speed: float = 0.0,
        brake_hold_s: float = 1.0,
        blind: bool = False,
        cruise_until_lane_change: bool = False,
    ) -> None:
        super().__init__(road, position, heading, speed, target_speed=target_speed)
        if (lane_change_time is not None or lane_change_x is not None) and lane_change_to is None:
            raise ValueError("a scripted lane change needs lane_change_to")
        if brake_decel <= 0:
            raise ValueError(f"brake_decel must be positive, got {brake_decel}")
        self.enable_lane_change = False
        self.clock = 0.0
        self.lane_change_time = lane_change_time
        self.lane_change_x = lane_change_x
        self.lane_change_to = lane_change_to
        self.lane_change_done = False
        self.brake_time = brake_time
        self.brake_decel = float(brake_decel)
        self.brake_to_speed = float(brake_to_speed)
        self.brake_hold_s = float(brake_hold_s)
        self.brake_phase = "before" if brake_time is not None else "none"
        self.hold_until = np.inf
        self.blind = blind
        self.cruise_until_lane_change = cruise_until_lane_change
        self.color = HAZARD_COLOR

    def _lane_change_due(self) -> bool:
        if self.lane_change_done or self.lane_change_to is None:
            return False
        if self.lane_change_time is not None and self.clock >= self.lane_change_time:
            return True
        return self.lane_change_x is not None and self.position[0] >= self.lane_change_x

    def act(self, action: dict | str | None = None) -> None:
        """Follow the script, else behave as IDM (or as cruise control when blind)."""
        if self.crashed:
            return
        if self._lane_change_due():
            _from, _to, _ = self.lane_index
            self.target_lane_index = (_from, _to, int(self.lane_change_to))
            self.lane_change_done = True
        cruising = self.cruise_until_lane_change and self.brake_phase in ("before", "none")
        if self.blind or cruising:
            self.follow_road()
            steering = np.clip(
                self.steering_control(self.target_lane_index),
                -self.MAX_STEERING_ANGLE,
                self.MAX_STEERING_ANGLE,
            )
            accel = self.acceleration(ego_vehicle=self, front_vehicle=None)
            Vehicle.act(self, {"steering": float(steering), "acceleration": float(accel)})
        else:
            super().act(action)
        self._apply_brake_script()

    def _apply_brake_script(self) -> None:
        if self.brake_phase == "before" and self.clock >= self.brake_time:
            self.brake_phase = "braking"
        if self.brake_phase == "braking":
            if self.speed > self.brake_to_speed:
                self.action["acceleration"] = -self.brake_decel
                return
            self.brake_phase = "holding"
            self.hold_until = self.clock + self.brake_hold_s
        if self.brake_phase == "holding":
            if self.clock < self.hold_until:
                self.action["acceleration"] = float(self.brake_to_speed - self.speed)
            else:
                self.brake_phase = "done"

    def step(self, dt: float) -> None:
        """Advance the script clock and the vehicle."""
        self.clock += dt
        super().step(dt)


class IntersectionIDMVehicle(TrafficVehicle):
    """IDM traffic with the parameters highway-env's intersection uses, on a subclass.

    ``IntersectionEnv._make_vehicles`` writes ``DISTANCE_WANTED = 7``, ``COMFORT_ACC_MAX = 6``
    and ``COMFORT_ACC_MIN = -3`` on the configured vehicle class, which is ``IDMVehicle`` itself
    by default: every IDM in the process changes. Here they live on this subclass only.
    """

    DISTANCE_WANTED = 7.0
    COMFORT_ACC_MAX = 6.0
    COMFORT_ACC_MIN = -3.0


def plan_route(vehicle: IDMVehicle, destination: str) -> IDMVehicle:
    """Plan ``vehicle``'s route to ``destination`` with explicit ids on single-lane roads.

    ``ControlledVehicle.plan_route_to`` leaves every lane id after the first as ``None``, and
    ``RoadNetwork.position_heading_along_route`` then reuses the current lane id on the next
    road, checked against the current road's lane count: a vehicle in lane 1 of a two-lane
    ring with a one-lane exit on its route raises ``IndexError`` in ``RegulatedRoad``'s
    conflict prediction. Single-lane roads get id 0 here.
    """
    vehicle.plan_route_to(destination)
    graph = vehicle.road.network.graph
    vehicle.route = [
        (a, b, 0 if lane_id is None and len(graph[a][b]) == 1 else lane_id)
        for a, b, lane_id in vehicle.route
    ]
    return vehicle
