"""Bad input at the simulation entry points: the observation builder, the fault configuration,
the scenario factory and the episode runner. Each must raise a ValueError or TypeError naming
the offending value or argument (hypothesis generates the bad values)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.registry import make_policy
from sim.faults import FAULT_NAMES, FaultConfig, parse_fault_settings
from sim.observation import ObservationBuilder, ObservationConfig
from sim.runner import run_episode
from sim.scenarios import make_env

SETTINGS = settings(max_examples=30, deadline=None)
SCENARIO = "hydranext/brake-lead-v0"

non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
finite = st.floats(-50.0, 50.0)


@pytest.fixture(scope="module")
def road():
    env = make_env(SCENARIO)
    env.reset(seed=1)
    core = env.unwrapped
    yield core.road, core.ego, core.route
    env.close()


# ----------------------------------------------------------------------------- observations
@SETTINGS
@given(st.lists(finite, min_size=4, max_size=4), st.integers(0, 3), non_finite)
def test_builder_rejects_a_non_finite_ego_state(road, state, index, bad):
    state[index] = bad
    road_, ego, route = road
    with pytest.raises(ValueError, match="ego state contains NaN"):
        ObservationBuilder().build(road_, ego, route, ego_state=np.array(state))
    # the same through the vehicle itself (a proxy with the bad pose)
    proxy = SimpleNamespace(
        position=np.array(state[:2]), heading=state[2], speed=state[3], lane=ego.lane
    )
    with pytest.raises(ValueError, match="ego state contains NaN"):
        ObservationBuilder().build(road_, proxy, route)


@SETTINGS
@given(st.integers(0, 8).filter(lambda n: n != 4))
def test_builder_rejects_a_wrong_ego_state_shape(road, size):
    road_, ego, route = road
    with pytest.raises(ValueError, match="ego_state"):
        ObservationBuilder().build(road_, ego, route, ego_state=np.zeros(size))


@SETTINGS
@given(st.one_of(non_finite, st.floats(-5.0, 0.0), st.just("0.1")), st.booleans())
def test_builder_rejects_bad_dt_and_time(road, value, on_dt):
    road_, ego, route = road
    if not on_dt and isinstance(value, float) and math.isfinite(value):
        return  # any finite time is valid (negative too)
    kwargs = {"dt": value} if on_dt else {"time": value}
    with pytest.raises(ValueError, match="dt" if on_dt else "time"):
        ObservationBuilder().build(road_, ego, route, **kwargs)


@SETTINGS
@given(
    st.sampled_from(["num_agents", "num_lanes", "lane_points", "route_points"]),
    st.one_of(st.integers(-5, 0), st.floats(1.5, 9.5)),
)
def test_observation_config_rejects_non_positive_counts(field, value):
    with pytest.raises(ValueError, match=field):
        ObservationConfig(**{field: value})


@SETTINGS
@given(
    st.sampled_from(["agent_radius", "lane_spacing", "lane_radius", "route_spacing"]),
    st.one_of(non_finite, st.floats(-100.0, 0.0)),
)
def test_observation_config_rejects_non_positive_lengths(field, value):
    with pytest.raises(ValueError, match=field):
        ObservationConfig(**{field: value})


# ----------------------------------------------------------------------------- faults
@SETTINGS
@given(
    st.sampled_from(["position_std", "speed_std", "heading_std"]),
    st.one_of(non_finite, st.floats(-10.0, -1e-9)),
)
def test_fault_config_rejects_bad_sigmas(field, value):
    with pytest.raises(ValueError, match=f"{field}.*{value!r}"):
        FaultConfig(noise=True, **{field: value})


@SETTINGS
@given(st.one_of(non_finite, st.floats(-10.0, -1e-9), st.floats(1.0, 10.0)))
def test_fault_config_rejects_drop_rates_outside_unit_interval(rate):
    with pytest.raises(ValueError, match=f"drop_rate.*{rate!r}"):
        FaultConfig(drop=True, drop_rate=rate)


@SETTINGS
@given(
    st.one_of(
        st.floats(-5.0, -1e-3),
        st.floats(0.01, 2.0).filter(lambda d: abs(d * 10 - round(d * 10)) > 1e-6),
    )
)
def test_fault_config_rejects_delays_off_the_policy_period(delay):
    with pytest.raises(ValueError, match=f"delay_s.*{delay!r}"):
        FaultConfig(delay=True, delay_s=delay)


@SETTINGS
@given(
    st.sampled_from(["noise", "drop", "delay", "ekf", "noise_agents"]),
    st.sampled_from([1, 0, "yes", None, 1.0]),
)
def test_fault_switches_must_be_bools(field, value):
    with pytest.raises(TypeError, match=field):
        FaultConfig(**{field: value})


fault_words = st.text(alphabet="abcdefghijklmnopqrstuvwxyz-_", min_size=1, max_size=10)


@SETTINGS
@given(fault_words.filter(lambda w: w not in (*FAULT_NAMES, "ekf")))
def test_unknown_fault_names(word):
    with pytest.raises(ValueError, match=f"unknown fault '{word}'"):
        FaultConfig.from_name(f"noise+{word}")
    with pytest.raises(ValueError, match=f"'{word}'"):
        parse_fault_settings(f"none,{word}")


@SETTINGS
@given(fault_words.filter(lambda w: w not in ("on", "off", "both")))
def test_unknown_ekf_mode(mode):
    with pytest.raises(ValueError, match=f"'{mode}'"):
        parse_fault_settings("noise", ekf=mode)


# ----------------------------------------------------------------------------- env, runner
@settings(max_examples=20, deadline=None)
@given(st.integers(1, 95).filter(lambda f: f % 10 != 0))
def test_simulation_frequency_must_be_a_multiple_of_the_policy_frequency(frequency):
    with pytest.raises(ValueError, match=f"simulation_frequency.*{frequency}"):
        make_env(SCENARIO, simulation_frequency=frequency)


@settings(max_examples=15, deadline=None)
@given(st.one_of(st.integers(-1000, 0), non_finite, st.floats(0.5, 9.5)))
def test_simulation_frequency_must_be_a_positive_integer(frequency):
    with pytest.raises(ValueError, match="simulation_frequency"):
        make_env(SCENARIO, simulation_frequency=frequency)


@settings(max_examples=15, deadline=None)
@given(st.one_of(st.integers(-10_000, -1), st.floats(0.5, 9.5), st.just("7"), st.just(True)))
def test_run_episode_rejects_bad_seeds(seed):
    with pytest.raises(ValueError, match="seed"):
        run_episode(make_policy("lane-pid"), SCENARIO, seed)


@settings(max_examples=10, deadline=None)
@given(st.sampled_from(["noise", {"noise": True}, 1, True]))
def test_run_episode_rejects_faults_of_another_type(faults):
    with pytest.raises(TypeError, match="faults"):
        run_episode(make_policy("lane-pid"), SCENARIO, 1, faults=faults)
