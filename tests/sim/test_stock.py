"""highway-env's own environments in the harness: routes, frequencies, defects, every family."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hydranext.envconfig import parse_env_config
from planner.registry import make_policy
from sim.runner import run_episode
from sim.scenarios import make_env, resolve_scenarios
from sim.scenarios.stock_ids import UNSUPPORTED, family, stock_ids
from sim.scenarios.vehicles import EgoVehicle


def _core(env_id: str, **config):
    env = make_env(env_id, **config)
    env.reset(seed=3)
    return env, env.unwrapped


def test_highway_route_is_a_corridor_ahead_of_the_ego():
    env, core = _core("highway-v0")
    route = core.route
    assert route.corridor and route.lane_indices[0] == tuple(core.ego.lane_index)
    assert route.length >= 1.2 * 25.0 * 40.0  # the road the ego can drive in 40 s
    assert isinstance(core.ego, EgoVehicle) and core.ego.target_speed > 0  # MOBIL sees it
    assert core.scenario_spec.time_limit_s == 40.0 and core.scenario_spec.group == "overtaking"
    env.close()


def test_merge_route_follows_the_main_road_and_ends_with_the_environment():
    env, core = _core("merge-v0")
    route = core.route
    assert route.arrive_when_ended and not route.corridor
    assert [index[:2] for index in route.lane_indices[:3]] == [("a", "b"), ("b", "c"), ("c", "d")]
    env.close()


@pytest.mark.parametrize(
    "env_id, destinations",
    [
        ("roundabout-v0", {"nxs"}),
        ("intersection-v1", {"o1", "o2", "o3"}),
    ],
)
def test_junction_routes_lead_to_the_planned_destination(env_id, destinations):
    env, core = _core(env_id)
    route = core.route
    assert core.ego.planned_destination in destinations
    assert route.lane_indices[0] == tuple(core.ego.lane_index)
    assert route.lane_indices[-1][1] == core.ego.planned_destination
    assert 0 < route.goal_s <= route.length and not getattr(route, "corridor", False)
    env.close()


def test_frequencies_are_checked_by_name():
    with pytest.raises(ValueError, match=r"simulation_frequency \(15 Hz\).*policy_frequency \(10"):
        make_env("highway-v0", simulation_frequency=15)


def test_unsupported_environments_say_why():
    for env_id in ("parking-v0", "lane-keeping-v0", "intersection-multi-agent-v0"):
        with pytest.raises(ValueError, match=f"{env_id} is not supported: .+"):
            resolve_scenarios(env_id)
    assert set(UNSUPPORTED) >= {"parking", "lane-keeping"}


def test_stock_rewards_that_test_the_action_work_with_a_continuous_one():
    env, core = _core("roundabout-v0")  # stock: ``action in [0, 2]`` raises for an array
    _, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert np.isfinite(reward)
    env.close()


def test_traffic_never_drives_backwards():
    env, core = _core("highway-fast-v0")
    other = next(v for v in core.road.vehicles if v is not core.ego)
    other.speed = -3.0
    env.step(np.zeros(2, dtype=np.float32))
    assert min(v.speed for v in core.road.vehicles if v is not core.ego) >= 0.0
    env.close()


def test_the_intersection_keeps_its_traffic_parameters_to_itself():
    """highway-env's intersection assigns IDM parameters on the traffic class: a private one."""
    from highway_env.vehicle.behavior import IDMVehicle

    names = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
    before = {name: getattr(IDMVehicle, name) for name in names}
    env, core = _core("intersection-v1", yielding_traffic=False)  # highway-env's traffic
    traffic = [v for v in core.road.vehicles if v is not core.ego]
    assert traffic and all(isinstance(v, IDMVehicle) for v in traffic)
    assert {type(v).__name__ for v in traffic} == {"IDMVehicle"}  # infractions name it
    assert all(v.DISTANCE_WANTED == 7 and v.COMFORT_ACC_MIN == -3 for v in traffic)
    assert {name: getattr(IDMVehicle, name) for name in names} == before
    env.close()
    # and a highway built after it has highway-env's own parameters
    env, core = _core("highway-fast-v0")
    other = next(v for v in core.road.vehicles if v is not core.ego)
    assert other.DISTANCE_WANTED == before["DISTANCE_WANTED"]
    env.close()


SUPPORTED = [e for e in stock_ids() if family(e) not in UNSUPPORTED]


@pytest.mark.parametrize("env_id", SUPPORTED)
def test_every_supported_stock_environment_runs_an_episode(env_id):
    torch.set_num_threads(1)
    result = run_episode(make_policy("idm"), env_id, 0, env_config={"time_limit_s": 1.5})
    assert result.trace.controls.shape[0] >= 1
    assert result.metrics.termination in ("arrived", "timeout", "crashed", "ended")


def test_env_config_values_are_json_and_bad_ones_are_named():
    assert parse_env_config('lanes_count=4,vehicles_density=2.5,observation={"type": "TTC"}') == {
        "lanes_count": 4,
        "vehicles_density": 2.5,
        "observation": {"type": "TTC"},
    }
    assert parse_env_config(None) == {} and parse_env_config(" ") == {}
    with pytest.raises(ValueError, match="'lanes_count' is not JSON"):
        parse_env_config("lanes_count=four")
    with pytest.raises(ValueError, match="'lanes' is not KEY=VALUE"):
        parse_env_config("lanes")
    with pytest.raises(ValueError, match="given twice"):
        parse_env_config("duration=5,duration=6")


def test_speed_limit_key_sets_the_highway_and_its_traffic() -> None:
    env = make_env("highway-v0", speed_limit=20.0)
    env.reset(seed=1)
    core = env.unwrapped
    graph = core.road.network.graph
    limits = {lane.speed_limit for ends in graph.values() for row in ends.values() for lane in row}
    assert limits == {20.0}
    assert np.all(core.route.speed_limit == 20.0)
    traffic = [v.speed for v in core.road.vehicles if v is not core.ego]
    assert traffic and max(traffic) <= 0.8 * 20.0 + 1e-9  # drawn from the lane's limit
    env.close()
    default = make_env("highway-v0")
    default.reset(seed=1)
    assert np.all(default.unwrapped.route.speed_limit == 30.0)  # highway-env's own road
    default.close()
    with pytest.raises(ValueError, match="speed_limit"):
        make_env("merge-v0", speed_limit=20.0)  # the merge's road is built for its limits
    with pytest.raises(ValueError, match="speed_limit"):
        make_env("highway-v0", speed_limit=0.0)


def _vehicles_after(env, seconds: float, policy_frequency: int) -> int:
    env.reset(seed=4)
    for _ in range(round(seconds * policy_frequency)):
        env.unwrapped.vehicle.speed = 0.0  # the ego stands: the count is the spawns' alone
        env.step(np.array([-1.0, 0.0]))
    return len(env.unwrapped.road.vehicles)


def test_the_intersection_spawns_at_its_own_rate_not_the_policy_rate(monkeypatch) -> None:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)
    from highway_env.vehicle.behavior import IDMVehicle

    # highway-env's own intersection writes its IDM parameters on IDMVehicle: put them back
    for name in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN"):
        monkeypatch.setattr(IDMVehicle, name, getattr(IDMVehicle, name))

    stock_1hz = gym.make(
        "intersection-v1", config={"policy_frequency": 1, "simulation_frequency": 10}
    )
    stock_10hz = gym.make(
        "intersection-v1", config={"policy_frequency": 10, "simulation_frequency": 10}
    )
    expected = _vehicles_after(stock_1hz, 13.0, 1)
    assert _vehicles_after(stock_10hz, 13.0, 10) > expected + 5  # the defect: ten tries a second
    assert _vehicles_after(make_env("intersection-v1"), 13.0, 10) == expected
    per_step = make_env("intersection-v1", spawn_period_s=0.1)
    assert _vehicles_after(per_step, 13.0, 10) > expected + 5
    assert "spawn_period_s" not in make_env("highway-v0").unwrapped.config
    with pytest.raises(ValueError, match="spawn_period_s"):
        make_env("intersection-v1", spawn_period_s=0.0)


def test_the_intersection_traffic_gives_way_on_its_own() -> None:
    from hydranext.survey import parked_episode
    from sim.scenarios.yielding import IntersectionJunctionVehicle, LanePath

    env, core = _core("intersection-v1")
    traffic = [v for v in core.road.vehicles if v is not core.ego]
    assert traffic and all(isinstance(v, IntersectionJunctionVehicle) for v in traffic)
    assert core.road.regulated is False and isinstance(core.ego.path, LanePath)
    stock = make_env("intersection-v1", yielding_traffic=False)
    stock.reset(seed=0)
    stock_traffic = stock.unwrapped.road.vehicles
    assert not any(isinstance(v, IntersectionJunctionVehicle) for v in stock_traffic)
    # the survey's parked ego: with highway-env's regulation seed 0's traffic collides within 9 s
    stock_run = parked_episode("intersection-v1", 0, {"yielding_traffic": False, "duration": 9})
    assert stock_run["traffic_collision"] and not stock_run["ego_hit"]
    assert not parked_episode("intersection-v1", 0, {"duration": 9})["traffic_collision"]
    with pytest.raises(ValueError, match="yielding_traffic"):
        make_env("intersection-v1", yielding_traffic="yes")
    assert "yielding_traffic" not in make_env("roundabout-v0").unwrapped.config


def test_the_intersection_route_has_its_box_as_conflict_zone() -> None:
    _, core = _core("intersection-v1")
    route = core.route
    turn, exit_lane = route.lane_indices[1], route.lane_indices[2]
    assert turn[0].startswith("ir") and turn[1].startswith("il")
    assert core.conflict_zone_s == (route.s_of_lane(turn, 0.0), route.s_of_lane(exit_lane, 0.0))
    assert core.scenario_spec.priority_traffic
    _, highway = _core("highway-v0")
    assert highway.conflict_zone_s is None and not highway.scenario_spec.priority_traffic


def test_the_intersection_traffic_can_be_switched_back_between_episodes() -> None:
    from sim.scenarios.yielding import IntersectionJunctionVehicle

    env = make_env("intersection-v1")
    env.reset(seed=1)
    env.reset(seed=1)  # a second episode with the project's traffic
    env.unwrapped.configure({"yielding_traffic": False})
    env.reset(seed=1)
    traffic = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.ego]
    assert traffic and not any(isinstance(v, IntersectionJunctionVehicle) for v in traffic)
    assert {type(v).__name__ for v in traffic} == {"IDMVehicle"}
