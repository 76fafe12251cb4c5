"""Registration, groups, selection and specs of the scenario suite."""

import gymnasium as gym
import pytest

import sim.scenarios as scenarios
from sim.scenarios import GROUPS, SCENARIOS, ScenarioSpec, make_env, resolve_scenarios
from sim.scenarios.spec import GROUP_NAMES


def test_every_scenario_is_registered_with_gymnasium():
    assert len(SCENARIOS) >= 10
    for scenario_id, spec in SCENARIOS.items():
        assert scenario_id.startswith("hydranext/")
        assert scenario_id in gym.registry
        assert gym.registry[scenario_id].entry_point == spec.entry_point
        assert spec.id == scenario_id


def test_registration_is_idempotent():
    scenarios.register_scenarios()
    scenarios.register_scenarios()
    assert all(scenario_id in gym.registry for scenario_id in SCENARIOS)


def test_five_groups_with_two_or_more_variants():
    assert tuple(GROUPS) == GROUP_NAMES
    assert set(GROUPS) == {
        "merging",
        "overtaking",
        "emergency_brake",
        "give_way",
        "traffic_signs",
    }
    for group, ids in GROUPS.items():
        assert len(ids) >= 2, group
        assert all(SCENARIOS[i].group == group for i in ids)
    assert len(GROUPS["emergency_brake"]) >= 3
    assert sorted(i for ids in GROUPS.values() for i in ids) == sorted(SCENARIOS)


def test_specs_are_short_and_describe_their_checks():
    for spec in SCENARIOS.values():
        assert 10.0 <= spec.time_limit_s <= 25.0
        assert spec.description
    assert SCENARIOS["hydranext/signs-speed-zone-v0"].speed_limit_zones
    assert SCENARIOS["hydranext/giveway-left-turn-v0"].priority_traffic
    assert SCENARIOS["hydranext/signs-yield-v0"].priority_traffic
    with pytest.raises(ValueError, match="group"):
        ScenarioSpec("x", "driving", "d", 15.0, "m:C")
    with pytest.raises(ValueError, match="time_limit_s"):
        ScenarioSpec("hydranext/x-v0", "merging", "d", 60.0, "m:C")
    with pytest.raises(ValueError, match="time_limit_s"):
        ScenarioSpec("highway-v0", "overtaking", "d", 0.0, "m:C")
    # A stock environment keeps its own (longer) duration.
    assert ScenarioSpec("highway-v0", "overtaking", "d", 40.0, "m:C").time_limit_s == 40.0


def test_resolve_scenarios():
    assert resolve_scenarios("all") == list(SCENARIOS)
    assert resolve_scenarios("give_way") == GROUPS["give_way"]
    assert resolve_scenarios("hydranext/brake-lead-v0") == ["hydranext/brake-lead-v0"]
    assert resolve_scenarios("brake-lead-v0") == ["hydranext/brake-lead-v0"]
    assert resolve_scenarios("merging, brake-lead-v0,merging") == [
        *GROUPS["merging"],
        "hydranext/brake-lead-v0",
    ]


@pytest.mark.parametrize("selector", ["", "bogus", "merging,bogus"])
def test_resolve_rejects_unknown_names_listing_the_valid_ones(selector):
    with pytest.raises(ValueError, match="valid names: all, merging"):
        resolve_scenarios(selector)


def test_make_env_rejects_unknown_ids_and_keys():
    with pytest.raises(ValueError, match="valid ids: hydranext/merge-onramp-v0"):
        make_env("hydranext/nope-v0")
    with pytest.raises(ValueError, match="unknown config keys"):
        make_env("brake-lead-v0", time_limit=3.0)


def test_env_exposes_spec_route_and_ego():
    env = make_env("hydranext/overtake-slow-v0")
    obs, info = env.reset(seed=1)
    unwrapped = env.unwrapped
    assert unwrapped.scenario_spec is SCENARIOS["hydranext/overtake-slow-v0"]
    assert unwrapped.ego is unwrapped.controlled_vehicles[0]
    assert 0.0 < unwrapped.route.goal_s <= unwrapped.route.length
    assert unwrapped.config["neighbour_vehicles_connected_lanes"]
    assert unwrapped.road.neighbour_vehicles_connected_lanes
    assert env.action_space.shape == (2,)
    assert obs.shape == (6,)
    assert info["termination"] is None
    env.close()
