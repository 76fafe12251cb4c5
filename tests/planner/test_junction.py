"""Gap acceptance at junctions, and the forecasts it relies on."""

import numpy as np
import pytest

from dynamics import ActuationMap, VehicleParams
from planner.expert import ExpertPolicy
from planner.forecast import forecast_agents, merge_lane
from planner.junction import GapAcceptance, JunctionConfig, simulate_go
from sim.infractions import priority_vehicles
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.scenarios import make_env
from sim.scenarios.junction import Arrival

YIELD = "hydranext/signs-yield-v0"


def _junction(seed=100000, arrivals=()):
    """The yield junction with only the ego, plus the given arrivals."""
    env = make_env(YIELD)
    env.reset(seed=seed)
    core = env.unwrapped
    core.road.vehicles = [core.ego]
    core.arrivals, core._next_arrival = [], 0
    for arrival in arrivals:
        assert core.spawn(arrival) is not None
    return env, core


def _ego_s(core):
    return float(core.route.project(core.ego.position)[0])


def test_priority_vehicles_are_those_on_the_priority_road():
    env = make_env(YIELD)
    env.reset(seed=100000)
    core = env.unwrapped
    found = priority_vehicles(core.road, core.ego, core.route, core.conflict_zone_s)
    others = [v for v in core.road.vehicles if v is not core.ego]
    assert found and len(found) == len(others)  # all traffic comes from the priority road
    assert all(v.lane_index[0] in ("o1", "o3", "ir1", "ir3") for v in found)
    env.close()


def test_simulate_go_leaves_the_environment_untouched():
    env = make_env(YIELD)
    env.reset(seed=100003)
    core = env.unwrapped
    for _ in range(20):
        env.step(np.zeros(2))
    before = [(id(v), v.position.copy(), v.heading, v.speed) for v in core.road.vehicles]
    steps = core.road.steps
    simulate_go(core, core.route, _ego_s(core), core.ego.speed, JunctionConfig())
    after = [(id(v), v.position, v.heading, v.speed) for v in core.road.vehicles]
    assert [b[0] for b in before] == [a[0] for a in after]
    for (_, p0, h0, v0), (_, p1, h1, v1) in zip(before, after, strict=True):
        np.testing.assert_array_equal(p0, p1)
        assert (h0, v0) == (h1, v1)
    assert core.road.steps == steps
    env.close()


def test_simulate_go_is_clear_on_an_empty_junction():
    env, core = _junction()
    assert simulate_go(core, core.route, _ego_s(core), core.ego.speed, JunctionConfig()) is None
    env.close()


@pytest.mark.parametrize("longitudinal, clear", [(70.0, False), (5.0, True)])
def test_simulate_go_flags_a_priority_vehicle_arriving_with_the_ego(longitudinal, clear):
    # a car from the west, straight on, reaching the crossing together with the ego, or late
    env, core = _junction(arrivals=[Arrival(0.0, 1, 3, longitudinal, 8.0)])
    reason = simulate_go(core, core.route, _ego_s(core), core.ego.speed, JunctionConfig())
    assert (reason is None) == clear
    if not clear:
        assert reason in ("yield", "collision")
    env.close()


def test_gap_acceptance_stops_at_the_line_goes_when_clear_and_finishes():
    cfg = JunctionConfig()
    for longitudinal, expected in [(70.0, "stop"), (5.0, "go")]:
        env, core = _junction(arrivals=[Arrival(0.0, 1, 3, longitudinal, 8.0)])
        zone_entry = core.conflict_zone_s[0]
        gap = GapAcceptance(cfg)
        route = core.route
        # far from the zone nothing is decided
        assert gap.update(core, route, zone_entry - cfg.decide_distance - 5.0, 8.0, 0.1) is None
        assert gap.state == "free"
        s = zone_entry - 20.0
        line = gap.update(core, route, s, 8.0, 0.1)
        assert gap.state == expected
        if expected == "stop":
            assert line == pytest.approx(zone_entry - cfg.stop_margin)
        else:
            assert line is None
        # past the zone it is over
        assert gap.update(core, route, core.conflict_zone_s[1] + 1.0, 8.0, 0.1) is None
        assert gap.state == "done"
        env.close()


def test_expert_never_enters_the_zone_while_it_is_told_to_stop():
    env = make_env(YIELD)
    env.reset(seed=100006)
    core = env.unwrapped
    route = core.route
    expert = ExpertPolicy()
    context = EpisodeContext(YIELD, route, 0.1, 100006, env=core)
    expert.reset(context)
    builder = ObservationBuilder()
    amap = ActuationMap(VehicleParams.highway_env())
    zone = core.conflict_zone_s
    stopped_before = False
    for k in range(120):
        out = expert.act(builder.build(core.road, core.ego, route, time=0.1 * k), context)
        told_to_stop = expert.junction.state == "stop"
        accel, wheel = amap.to_physical(out.control.as_array(), float(core.ego.speed))
        _, _, terminated, truncated, _ = env.step(amap.to_env_action(accel, wheel))
        if told_to_stop:
            stopped_before = True
            assert _ego_s(core) < zone[0]
        if terminated or truncated:
            break
    assert stopped_before  # the seed has priority traffic to give way to
    env.close()


def test_forecast_of_a_reversing_vehicle_rolls_backwards():
    env = make_env("hydranext/overtake-slow-v0")
    env.reset(seed=100000)
    core = env.unwrapped
    other = next(v for v in core.road.vehicles if v is not core.ego)
    other.speed = -3.0
    other.action = {"steering": 0.0, "acceleration": -2.0}
    forecast = forecast_agents(core.road, core.ego, 2.0, 0.1, agents=[other])
    heading = np.array([np.cos(other.heading), np.sin(other.heading)])
    moved = (forecast.positions[0, -1] - other.position) @ heading
    # 3 m/s backwards, 2 m/s^2 faster every second: 10 m in 2 s
    assert moved == pytest.approx(-10.0, abs=0.3)
    assert not forecast.is_static[0]
    env.close()


def test_a_vehicle_on_an_ending_lane_is_also_forecast_merging():
    env = make_env("hydranext/merge-ramp-cut-in-v0")
    env.reset(seed=100001)
    core = env.unwrapped
    network = core.road.network
    assert merge_lane(network, ("b", "c", 2)) == ("b", "c", 1)
    assert merge_lane(network, ("b", "c", 1)) is None
    assert merge_lane(network, ("a", "b", 1)) is None
    # put a vehicle on the acceleration lane, 120 m before its end
    other = next(v for v in core.road.vehicles if v is not core.ego)
    lane = network.get_lane(("b", "c", 2))
    other.position = lane.position(lane.length - 120.0, 0.0)
    other.heading = lane.heading_at(lane.length - 120.0)
    other.lane_index = other.target_lane_index = ("b", "c", 2)
    other.lane = lane
    other.route = None
    forecast = forecast_agents(core.road, core.ego, 4.0, 0.1, radius=np.inf, agents=[other])
    assert forecast.count == 2  # as it drives, and merging
    target = network.get_lane(("b", "c", 1))
    lateral = [target.local_coordinates(p)[1] for p in forecast.positions[:, -1]]
    assert abs(lateral[0]) > 3.0 and abs(lateral[1]) < 0.3
    env.close()
