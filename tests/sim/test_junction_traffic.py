"""Junction traffic gives way on its own: the yield rule on scripted cases, its geometry.

The traffic-only collision count with the ego parked is in tests/hydranext/test_survey.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenarios import make_env
from sim.scenarios.vehicles import plan_route
from sim.scenarios.yielding import (
    IntersectionJunctionVehicle,
    JunctionVehicle,
    LanePath,
    conflicts,
    setup,
    travel_time,
)

JUNCTION_SCENARIOS = (
    "hydranext/giveway-left-turn-v0",
    "hydranext/giveway-roundabout-v0",
    "hydranext/signs-yield-v0",
)


def _crossing_case(priority_longitudinal: float):
    """The yield junction with only the parked ego, a minor-road car and a priority car.

    The minor car comes from the north (approach 2) 20 m before its line at 8 m/s and drives
    straight across the priority road; the priority car comes from the west (approach 1) and
    drives straight on, ``priority_longitudinal`` along its 100 m approach.
    """
    env = make_env("hydranext/signs-yield-v0")
    env.reset(seed=0)
    core = env.unwrapped
    core.ego.speed = 0.0
    core.road.vehicles = [core.ego]
    core.arrivals, core._next_arrival = [], 0

    def add(approach: int, destination: int, longitudinal: float) -> IntersectionJunctionVehicle:
        vehicle = IntersectionJunctionVehicle.make_on_lane(
            core.road, (f"o{approach}", f"ir{approach}", 0), longitudinal=longitudinal, speed=8.0
        )
        plan_route(vehicle, f"o{destination}")
        setup(vehicle)
        core.road.vehicles.append(vehicle)
        return vehicle

    minor = add(2, 0, 80.0)
    priority = add(1, 3, priority_longitudinal)
    return env, core, minor, priority


def _run(env, core, minor, seconds: float) -> list[tuple[float, float]]:
    """Step with a zero action; return the minor car's (arc length, speed) per step."""
    trace = []
    for _ in range(int(seconds * core.config["policy_frequency"])):
        env.step(np.zeros(2))
        trace.append((minor.track.s, minor.speed))
    return trace


def test_a_yielding_car_stops_at_the_line_when_a_priority_car_is_close():
    env, core, minor, priority = _crossing_case(priority_longitudinal=55.0)
    trace = _run(env, core, minor, 5.5)
    line = float(minor.track.path.lines[0])
    front = max(s for s, _ in trace) + minor.LENGTH / 2
    assert front <= line + 0.1  # it never passed its stop line
    assert trace[-1][1] < 0.5  # and stands there
    assert minor.yielding_to is priority
    assert priority.speed > 7.0  # the priority car keeps its speed
    _run(env, core, minor, 6.0)  # once the priority car has passed, it goes
    assert minor.track.s > line + 10.0
    assert not minor.crashed and not priority.crashed
    env.close()


def test_a_yielding_car_goes_when_the_priority_car_is_far():
    env, core, minor, priority = _crossing_case(priority_longitudinal=5.0)
    trace = _run(env, core, minor, 4.0)
    line = float(minor.track.path.lines[0])
    assert min(v for _, v in trace) > 5.0  # it never slowed down to wait
    assert trace[-1][0] > line + 5.0
    assert minor.yielding_to is None
    env.close()


def test_conflicts_of_crossing_paths_and_of_a_shared_lane():
    env = make_env("hydranext/signs-yield-v0")
    env.reset(seed=0)
    network = env.unwrapped.road.network
    north_south = LanePath(network, (("o2", "ir2", 0), ("ir2", "il0", 0), ("il0", "o0", 0)))
    west_east = LanePath(network, (("o1", "ir1", 0), ("ir1", "il3", 0), ("il3", "o3", 0)))
    west_south = LanePath(network, (("o1", "ir1", 0), ("ir1", "il0", 0), ("il0", "o0", 0)))
    (crossing,) = conflicts(north_south, west_east)
    assert 100.0 < crossing.a0 < crossing.a1 < 125.0
    assert 100.0 < crossing.b0 < crossing.b1 < 125.0
    # west-east and west-south share their approach: a follower, not a conflict
    assert conflicts(west_east, west_south) == ()
    # north-south and west-south merge into the south exit
    assert any(c.a1 - c.a0 > 3.0 for c in conflicts(north_south, west_south))
    env.close()


def test_travel_time_accelerates_then_cruises():
    assert travel_time(0.0, 5.0, 2.0, 10.0) == 0.0
    assert travel_time(4.0, 0.0, 2.0, 10.0) == pytest.approx(2.0)
    # 25 m to reach 10 m/s from rest at 2 m/s^2, then 10 m at 10 m/s
    assert travel_time(35.0, 0.0, 2.0, 10.0) == pytest.approx(6.0)


def test_junction_traffic_is_junction_vehicles():
    for scenario_id in JUNCTION_SCENARIOS:
        env = make_env(scenario_id)
        env.reset(seed=1)
        core = env.unwrapped
        traffic = [v for v in core.road.vehicles if v is not core.ego]
        assert traffic and all(isinstance(v, JunctionVehicle) for v in traffic)
        assert isinstance(core.ego.path, LanePath)
        env.close()


@pytest.mark.parametrize(
    ("scenario_id", "priority_approaches"),
    [("hydranext/giveway-left-turn-v0", (1,)), ("hydranext/signs-yield-v0", (1, 3))],
)
def test_priority_streams_leave_one_gap_after_their_first_vehicles(
    scenario_id: str, priority_approaches: tuple[int, ...]
) -> None:
    """No priority vehicle reaches the junction inside the drawn window, and every stream
    has one that reaches it before the window, so the ego has to give way first."""
    env = make_env(scenario_id)
    for seed in range(6):
        env.reset(seed=seed)
        core = env.unwrapped
        start, end = core.priority_gap
        assert 8.0 <= start <= 12.0 and 8.0 <= end - start <= 10.0
        for approach in priority_approaches:
            times = [
                a.time + (100.0 - a.longitudinal) / 8.0
                for a in core.arrivals
                if a.approach == approach
            ]
            assert not any(start <= t <= end for t in times), (seed, approach)
            assert min(times) < start, (seed, approach)
            assert max(times) > end, (seed, approach)  # the stream resumes after the gap
    env.close()
