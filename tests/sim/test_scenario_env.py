"""Scenario environments: determinism, time limits, termination, and highway-env workarounds."""

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock environments)
import numpy as np
import pytest
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from sim.scenarios import SCENARIOS, make_env
from sim.scenarios.base import validate_frequencies
from sim.scenarios.roads import ConnectedRoad

IDM_ATTRIBUTES = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED")
ALL_IDS = list(SCENARIOS)


def _snapshot(env) -> np.ndarray:
    """Positions, headings and speeds of every vehicle, ego first, as one array."""
    road = env.unwrapped.road
    vehicles = [env.unwrapped.ego] + [v for v in road.vehicles if v is not env.unwrapped.ego]
    return np.array([[*v.position, v.heading, v.speed] for v in vehicles])


def _rollout(scenario_id: str, seed: int, steps: int = 25) -> list[np.ndarray]:
    env = make_env(scenario_id)
    env.reset(seed=seed)
    actions = np.random.default_rng(7).uniform(-0.3, 0.3, size=(steps, 2))
    trace = [_snapshot(env)]
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        trace.append(_snapshot(env))
        if terminated or truncated:
            break
    env.close()
    return trace


@pytest.mark.parametrize("scenario_id", ALL_IDS)
def test_same_seed_same_rollout_and_seeds_vary_traffic(scenario_id):
    first = _rollout(scenario_id, seed=100_000)
    second = _rollout(scenario_id, seed=100_000)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    other = _rollout(scenario_id, seed=100_001, steps=0)
    assert other[0].shape != first[0].shape or not np.array_equal(other[0], first[0])


@pytest.mark.parametrize("scenario_id", ALL_IDS)
def test_time_limit_truncates(scenario_id):
    env = make_env(scenario_id, time_limit_s=1.0)
    env.reset(seed=3)
    assert env.unwrapped.config["time_limit_s"] == 1.0
    for step in range(1, 11):
        _, _, terminated, truncated, info = env.step(np.array([-0.2, 0.0]))
        assert not terminated
        assert truncated == (step == 10)
    assert info["termination"] == "timeout"
    assert info["time"] == pytest.approx(1.0)
    env.close()


def test_default_time_limits_come_from_the_specs():
    for scenario_id in ("hydranext/merge-onramp-v0", "hydranext/giveway-roundabout-v0"):
        env = make_env(scenario_id)
        assert env.unwrapped.config["time_limit_s"] == SCENARIOS[scenario_id].time_limit_s
        env.close()


def test_frequencies_must_divide():
    with pytest.raises(
        ValueError, match=r"simulation_frequency \(15 Hz\).*policy_frequency \(10 Hz\)"
    ):
        make_env("brake-lead-v0", simulation_frequency=15)
    with pytest.raises(ValueError, match="positive integer"):
        validate_frequencies(10.5, 10)
    env = make_env("brake-lead-v0", simulation_frequency=20)
    env.reset(seed=0)
    env.step(np.zeros(2))
    assert env.unwrapped.steps == 2
    assert env.unwrapped.sim_time == pytest.approx(0.1)
    env.close()


def test_only_continuous_actions():
    with pytest.raises(ValueError, match="ContinuousAction"):
        make_env("brake-lead-v0", action={"type": "DiscreteMetaAction"})


@pytest.mark.parametrize("stock_id", ["merge-v1", "roundabout-v1"])
def test_stock_merge_and_roundabout_crash_with_continuous_actions(stock_id):
    """The defect: their rewards evaluate ``action in [0, 2]`` on an array."""
    with pytest.raises(ValueError, match="truth value"):
        gym.make(stock_id, config={"action": {"type": "ContinuousAction"}})


@pytest.mark.parametrize("scenario_id", ["merge-onramp-v0", "giveway-roundabout-v0"])
def test_our_merge_and_roundabout_take_continuous_actions(scenario_id):
    env = make_env(scenario_id)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.array([0.1, 0.0]))
    assert np.isfinite(reward)
    assert set(info["rewards"]) == {"progress", "collision", "arrived"}
    env.close()


@pytest.fixture
def restore_idm_attributes():
    saved = {name: getattr(IDMVehicle, name) for name in IDM_ATTRIBUTES}
    yield saved
    for name, value in saved.items():
        setattr(IDMVehicle, name, value)


def test_stock_intersection_mutates_idm_class_attributes(restore_idm_attributes):
    gym.make("intersection-v2").close()
    assert IDMVehicle.DISTANCE_WANTED != restore_idm_attributes["DISTANCE_WANTED"]


@pytest.mark.parametrize("scenario_id", ["giveway-left-turn-v0", "signs-yield-v0"])
def test_our_intersections_leave_idm_class_attributes_alone(scenario_id, restore_idm_attributes):
    env = make_env(scenario_id)
    env.reset(seed=5)
    for _ in range(10):
        env.step(np.zeros(2))
    env.close()
    for name, value in restore_idm_attributes.items():
        assert getattr(IDMVehicle, name) == value, name


def test_intersection_spawning_is_time_based():
    """The same traffic enters whatever the policy frequency (the stock env spawns per step)."""
    counts = {}
    for policy_frequency in (10, 5):
        env = make_env(
            "giveway-left-turn-v0", policy_frequency=policy_frequency, offroad_duration_s=None
        )
        env.reset(seed=11)
        for _ in range(int(16 * policy_frequency)):  # past the priority gap (8-22 s)
            env.step(np.array([-1.0, 0.0]))  # the ego stops before the junction
        unwrapped = env.unwrapped
        due = [a for a in unwrapped.arrivals if a.time <= unwrapped.sim_time + 1e-9]
        counts[policy_frequency] = len(unwrapped.spawned)
        assert len(unwrapped.spawned) >= len(due) - 1
        assert any(a.time > 0 for a in unwrapped.spawned)
        env.close()
    assert counts[10] == counts[5]


def _teleport(env, lane_index, longitudinal):
    lane = env.unwrapped.road.network.get_lane(lane_index)
    ego = env.unwrapped.ego
    ego.position = lane.position(longitudinal, 0.0)
    ego.heading = lane.heading_at(longitudinal)
    ego.speed = 0.0
    ego.on_state_update()


@pytest.mark.parametrize(
    ("exit_lane", "arrives"),
    [(("il0", "o0", 0), True), (("il1", "o1", 0), False), (("il2", "o2", 0), False)],
)
def test_arrival_is_judged_against_the_route(exit_lane, arrives):
    env = make_env("giveway-left-turn-v0")
    env.reset(seed=2)
    unwrapped = env.unwrapped
    unwrapped.road.vehicles = [unwrapped.ego]
    _teleport(env, exit_lane, 40.0)
    # highway-env's own check accepts any exit for a continuous ego
    assert IntersectionEnv.has_arrived(unwrapped, unwrapped.ego)
    assert unwrapped.has_arrived() is arrives
    _, _, terminated, _, info = env.step(np.array([-1.0, 0.0]))
    assert terminated is arrives
    assert (info["termination"] == "arrived") is arrives
    env.close()


def test_arrival_needs_the_goal_lane_after_overtaking():
    env = make_env("overtake-stalled-v0")
    env.reset(seed=0)
    unwrapped = env.unwrapped
    unwrapped.road.vehicles = [unwrapped.ego]
    goal = unwrapped.route.goal_s
    _teleport(env, ("s0", "s1", 0), goal + 5.0)  # past the goal, but in the passing lane
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert not terminated and info["termination"] is None
    _teleport(env, ("s0", "s1", 1), goal + 5.0)
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["termination"] == "arrived"
    env.close()


def test_crash_and_offroad_terminations():
    env = make_env("brake-lead-v0")
    env.reset(seed=0)
    info = {}
    for _ in range(250):
        _, reward, terminated, truncated, info = env.step(np.array([0.5, 0.0]))
        if terminated or truncated:
            break
    assert info["termination"] == "crashed" and terminated
    assert reward < 0
    env.close()

    env = make_env("overtake-slow-v0", offroad_duration_s=0.5)
    env.reset(seed=0)
    unwrapped = env.unwrapped
    unwrapped.road.vehicles = [unwrapped.ego]
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.4]))
        if terminated:
            break
    assert info["termination"] == "offroad"
    assert not unwrapped.ego.on_road
    env.close()


def test_rendered_frames_are_not_black_under_the_dummy_video_driver(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    stock = gym.make("highway-fast-v0", render_mode="rgb_array")
    stock.reset(seed=0)
    assert not stock.render().any()  # the defect: highway-env draws nothing
    stock.close()
    env = make_env("signs-speed-zone-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2))
    frame = env.render()
    assert frame.shape == (220, 900, 3) and frame.dtype == np.uint8
    assert frame.any() and len(np.unique(frame.reshape(-1, 3), axis=0)) > 3
    env.close()


def test_ego_target_speed_keeps_idm_estimates_finite():
    """highway-env's IDM reads ``target_speed`` (0 for a plain Vehicle) when it predicts."""
    env = make_env("merge-ramp-cut-in-v0")
    env.reset(seed=0)
    ego = env.unwrapped.ego
    leader = IDMVehicle(env.unwrapped.road, ego.position + np.array([80.0, 0.0]), 0.0, ego.speed)
    assert ego.target_speed == pytest.approx(ego.lane.speed_limit)
    assert IDMVehicle.acceleration(leader, ego, leader) > -3.0
    plain = Vehicle(env.unwrapped.road, ego.position.copy(), 0.0, ego.speed)
    assert IDMVehicle.acceleration(leader, plain, leader) < -1e3  # the defect
    env.close()


def test_neighbour_search_follows_the_lane_geometry_at_a_ramp_join():
    env = make_env("merge-ramp-cut-in-v0")
    env.reset(seed=0)
    network = env.unwrapped.road.network
    ramp = network.get_lane(("k", "b", 0))
    on_ramp = IDMVehicle(None, ramp.position(ramp.length - 10.0, 0.0), ramp.heading_at(70.0), 20.0)
    main_left = network.get_lane(("b", "c", 0))
    accel_lane = network.get_lane(("b", "c", 2))
    left_car = Vehicle(None, main_left.position(15.0, 0.0), 0.0, 20.0)
    ahead_on_ramp = Vehicle(None, accel_lane.position(30.0, 0.0), 0.0, 20.0)
    for road_class in (Road, ConnectedRoad):
        road = road_class(network, [on_ramp, left_car, ahead_on_ramp], [], None, False, True)
        for vehicle in road.vehicles:
            vehicle.road = road
            vehicle.on_state_update()
        front, _ = road.neighbour_vehicles(on_ramp, ("k", "b", 0))
        expected = left_car if road_class is Road else ahead_on_ramp
        assert front is expected, road_class.__name__
    env.close()


def test_deepcopy_continues_identically():
    import copy

    env = make_env("brake-cut-in-v0")
    env.reset(seed=4)
    for _ in range(5):
        env.step(np.zeros(2))
    clone = copy.deepcopy(env.unwrapped)
    for _ in range(10):
        env.unwrapped.step(np.array([-0.3, 0.0]))
        clone.step(np.array([-0.3, 0.0]))
    np.testing.assert_array_equal(_snapshot(env), _snapshot(clone))
    env.close()


def test_routes_with_fewer_lanes_ahead_can_be_predicted():
    """highway-env reuses the current lane id on every road of a planned route."""
    from highway_env.road.regulation import RegulatedRoad

    from sim.scenarios.vehicles import plan_route

    env = make_env("giveway-roundabout-v0")
    env.reset(seed=0)
    road = env.unwrapped.road
    stock = IDMVehicle.make_on_lane(road, ("ee", "nx", 1), 10.0, 10.0)
    stock.plan_route_to("nxr")
    ours = plan_route(IDMVehicle.make_on_lane(road, ("ee", "nx", 1), 10.0, 10.0), "nxr")
    with pytest.raises(IndexError):
        RegulatedRoad.is_conflict_possible(stock, ours)
    assert RegulatedRoad.is_conflict_possible(ours, ours)  # a vehicle conflicts with itself
    env.close()


@pytest.mark.parametrize("scenario_id", ["giveway-left-turn-v0", "giveway-roundabout-v0"])
def test_lane_joins_never_turn_back(scenario_id):
    """An arm's outgoing lane ends a lane width from the start of its incoming lane."""
    from sim.scenarios.roads import MAX_JOIN_TURN, connected_lanes

    env = make_env(scenario_id)
    env.reset(seed=0)
    network = env.unwrapped.road.network
    for _from, to_dict in network.graph.items():
        for _to, lanes in to_dict.items():
            for lane_id, lane in enumerate(lanes):
                joined = connected_lanes(network, (_from, _to, lane_id))[1:]
                for other, offset in joined:
                    s_this = lane.length if offset > 0 else 0.0
                    s_other = 0.0 if offset > 0 else other.length
                    turn = abs(
                        (other.heading_at(s_other) - lane.heading_at(s_this) + np.pi) % (2 * np.pi)
                        - np.pi
                    )
                    assert turn <= MAX_JOIN_TURN + 1e-9, ((_from, _to, lane_id), turn)
    if scenario_id == "giveway-left-turn-v0":
        for arm in range(4):
            outgoing = (f"il{arm}", f"o{arm}", 0)
            incoming = network.get_lane((f"o{arm}", f"ir{arm}", 0))
            joined = [lane for lane, _ in connected_lanes(network, outgoing)]
            assert incoming not in joined
    env.close()


def test_a_car_leaving_the_junction_does_not_brake_for_oncoming_traffic():
    """Before the heading check, the incoming lane of the same arm counted as the next lane."""
    env = make_env("giveway-left-turn-v0")
    env.reset(seed=0)
    road = env.unwrapped.road
    network = road.network
    outgoing = network.get_lane(("il0", "o0", 0))
    incoming = network.get_lane(("o0", "ir0", 0))
    leaving = IDMVehicle(road, outgoing.position(outgoing.length - 12.0, 0.0), 0.0, 10.0)
    leaving.heading = outgoing.heading_at(outgoing.length - 12.0)
    arriving = Vehicle(road, incoming.position(6.0, 0.0), incoming.heading_at(6.0), 8.0)
    road.vehicles = [leaving, arriving]
    for vehicle in road.vehicles:
        vehicle.on_state_update()
    front, _ = road.neighbour_vehicles(leaving, ("il0", "o0", 0))
    assert front is None
    env.close()


def test_traffic_never_drives_backwards():
    """highway-env's speed floor is -40 m/s; a squeezed IDM car would reverse."""
    from sim.scenarios.vehicles import TrafficVehicle

    env = make_env("brake-lead-v0")
    env.reset(seed=0)
    core = env.unwrapped
    road = core.road
    lane = road.network.get_lane(core.lane_at(1, 100.0)[0])
    # creeping up to a standing car with a 1 m bumper gap: IDM wants its 5 m back
    blocker = Vehicle(road, lane.position(206.0, 0.0), 0.0, 0.0)
    squeezed = TrafficVehicle(road, lane.position(200.0, 0.0), 0.0, 1.0)
    stock = IDMVehicle(road, lane.position(100.0, 0.0), 0.0, 1.0)
    stock_blocker = Vehicle(road, lane.position(106.0, 0.0), 0.0, 0.0)
    road.vehicles = [blocker, squeezed, stock, stock_blocker]
    for vehicle in road.vehicles:
        vehicle.on_state_update()
    start = squeezed.position[0]
    speeds, stock_speeds = [], []
    for _ in range(30):
        for vehicle in (squeezed, stock):
            vehicle.act()
            vehicle.step(0.1)
        speeds.append(squeezed.speed)
        stock_speeds.append(stock.speed)
    assert min(stock_speeds) < -1.0  # the defect, on highway-env's own class
    assert min(speeds) >= 0.0
    assert squeezed.position[0] >= start
    env.close()


def test_route_completion_starts_at_zero_where_the_ego_starts():
    env = make_env("hydranext/signs-yield-v0")
    _, info = env.reset(seed=0)
    assert env.unwrapped.start_route_s > 0.0  # the ego starts along the route's first lane
    assert info["route_completion"] == 0.0
    env.close()


def test_roadworks_cones_close_the_ego_lane_only():
    """highway-env takes an object up to 1 m past a lane's edge for one on that lane."""
    env = make_env("hydranext/overtake-roadworks-v0")
    env.reset(seed=0)
    road = env.unwrapped.road
    cones = [o for o in road.objects if type(o).__name__ == "Obstacle"]
    assert len(cones) == 7
    for cone in cones:
        own = road.network.get_closest_lane_index(cone.position)
        left = (own[0], own[1], own[2] - 1)
        assert not road.network.get_lane(left).on_lane(cone.position, margin=1)
    # the last cone leaves less than the ego's width between it and the lane line
    lane = road.network.get_lane(road.network.get_closest_lane_index(cones[-1].position))
    _, lateral = lane.local_coordinates(cones[-1].position)
    assert lateral + 0.5 * lane.width_at(0) - 0.3 < 2.0
    env.close()
