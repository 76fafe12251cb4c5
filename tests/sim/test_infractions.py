"""The failure-to-give-way check: who counts as a priority vehicle, and who does not."""

import numpy as np
import pytest

from sim.infractions import InfractionMonitor, priority_vehicles
from sim.scenarios import make_env
from sim.scenarios.vehicles import IntersectionIDMVehicle

DT = 0.1


@pytest.fixture
def junction():
    """The left turn with the ego in the middle of its conflict zone, and one follower."""
    env = make_env("giveway-left-turn-v0")
    env.reset(seed=100000)
    core = env.unwrapped
    for _ in range(40):  # let priority traffic arrive
        env.step(np.zeros(2))
    zone = core.conflict_zone_s
    s_mid = 0.5 * (zone[0] + zone[1])
    core.ego.position = core.route.position_at(s_mid).astype(float)
    core.ego.heading = float(core.route.heading_at(s_mid))
    core.ego.on_state_update()
    approach = (f"o{core.EGO_APPROACH}", f"ir{core.EGO_APPROACH}", 0)
    follower = IntersectionIDMVehicle.make_on_lane(core.road, approach, 20.0, 8.0)
    core.road.vehicles.append(follower)
    yield core, s_mid, follower
    env.close()


def _brake_behind_ego(vehicle, ego, prev_speed, decel):
    """Put ``vehicle`` 10 m behind the ego on its own heading, braking at ``decel``."""
    direction = np.array([np.cos(vehicle.heading), np.sin(vehicle.heading)])
    vehicle.position = ego.position - 10.0 * direction
    vehicle.speed = prev_speed - decel * DT


def _monitor(core, s_mid):
    monitor = InfractionMonitor(core.scenario_spec, DT)
    monitor.update(core, s_mid, 0.0)  # records speeds and the priority vehicles
    return monitor


def test_a_priority_vehicle_braking_behind_the_ego_is_a_failure_to_yield(junction):
    core, s_mid, follower = junction
    priority = priority_vehicles(core.road, core.ego, core.route, core.conflict_zone_s)
    assert priority and follower not in priority
    monitor = _monitor(core, s_mid)
    car = priority[0]
    monitor._prev_speeds[id(car)] = 10.0
    _brake_behind_ego(car, core.ego, 10.0, 5.0)
    monitor.update(core, s_mid, DT)
    assert [i.kind for i in monitor.infractions] == ["failure_to_yield"]


def test_the_egos_follower_braking_is_not_a_failure_to_yield(junction):
    core, s_mid, follower = junction
    monitor = _monitor(core, s_mid)
    monitor._prev_speeds[id(follower)] = 10.0
    _brake_behind_ego(follower, core.ego, 10.0, 5.0)
    monitor.update(core, s_mid, DT)
    assert monitor.infractions == []


def test_a_standing_priority_vehicle_cannot_brake_for_the_ego(junction):
    core, s_mid, _ = junction
    car = priority_vehicles(core.road, core.ego, core.route, core.conflict_zone_s)[0]
    monitor = _monitor(core, s_mid)
    monitor._prev_speeds[id(car)] = 0.2
    _brake_behind_ego(car, core.ego, 0.2, 5.0)  # speed -0.3: a reversing car's "braking"
    monitor.update(core, s_mid, DT)
    assert monitor.infractions == []
