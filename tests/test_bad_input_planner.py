"""Bad input at the planner entry points: the refinement (``refine``, ``RefinementConfig``) and
the policy-name parser. Each must raise a ValueError naming the offending value or argument
(hypothesis generates the bad values)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.refinement import CANDIDATES, RefinementConfig, refine
from planner.registry import POLICIES, VARIANT_KEYS, parse_policy_name

SETTINGS = settings(max_examples=40, deadline=None)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])

SHAPES = {"trajectory": (6, 2), "ctrl_seq": (4, 3), "proposals": (5, 10, 3), "pid_control": (3,)}


def good_inputs() -> dict:
    traj = np.column_stack([5.0 * np.arange(1, 7), np.zeros(6)])
    return {
        "trajectory": traj,
        "ctrl_seq": np.tile([0.0, 0.4, 0.0], (4, 1)),
        "proposals": np.tile([0.0, 0.4, 0.0], (5, 10, 1)),
        "pid_control": np.array([0.0, 0.4, 0.0]),
    }


def call(inputs: dict, speed: float = 10.0, config: RefinementConfig | None = None):
    return refine(
        inputs["trajectory"],
        inputs["ctrl_seq"],
        inputs["proposals"],
        inputs["pid_control"],
        speed,
        config,
    )


def test_good_inputs_refine():
    assert call(good_inputs()).control is not None


@SETTINGS
@given(st.sampled_from(list(SHAPES)), st.integers(0, 10_000), non_finite)
def test_refine_rejects_non_finite_inputs(name, index, bad):
    inputs = good_inputs()
    inputs[name].flat[index % inputs[name].size] = bad
    with pytest.raises(ValueError, match=name):
        call(inputs)


@SETTINGS
@given(
    st.sampled_from(list(SHAPES)),
    st.lists(st.integers(0, 7), min_size=1, max_size=4).map(tuple),
)
def test_refine_rejects_wrong_shapes(name, shape):
    expected = SHAPES[name]
    ok = len(shape) == len(expected) and shape[-1] == expected[-1] and min(shape) > 0
    if ok and name == "pid_control":
        ok = shape == expected
    if ok:
        return  # a valid shape of another size: not bad input
    inputs = good_inputs()
    inputs[name] = np.zeros(shape)
    with pytest.raises(ValueError, match=name):
        call(inputs)


@SETTINGS
@given(
    st.sampled_from(["ctrl_seq", "proposals"]),
    st.sampled_from([(0, 0.5), (1, 1.5), (1, -0.1), (2, 1.2), (2, -3.0), (0, 0.3)]),
)
def test_refine_rejects_tuples_out_of_range(name, column_value):
    column, value = column_value
    inputs = good_inputs()
    inputs[name][..., column] = value
    with pytest.raises(ValueError, match=name):
        call(inputs)


@SETTINGS
@given(st.one_of(non_finite, st.just("fast"), st.just(None), st.just(True)))
def test_refine_rejects_a_bad_speed(speed):
    with pytest.raises(ValueError, match="speed"):
        call(good_inputs(), speed)


@SETTINGS
@given(st.sampled_from(list(SHAPES)))
def test_refine_names_a_missing_input(name):
    inputs = good_inputs()
    inputs[name] = None
    with pytest.raises(ValueError, match=f"{name} is required"):
        call(inputs)


# ----------------------------------------------------------------------------- config
@SETTINGS
@given(
    st.lists(st.sampled_from(CANDIDATES), min_size=1, max_size=4, unique=True),
    st.one_of(st.integers(-5, 0), st.integers(5, 50), st.floats(1.1, 3.9), st.just(True)),
)
def test_tau_outside_the_candidates(candidates, tau):
    if isinstance(tau, int) and not isinstance(tau, bool) and 1 <= tau <= len(candidates):
        return  # a valid threshold
    with pytest.raises(ValueError, match="tau"):
        RefinementConfig(tau=tau, candidates=tuple(candidates))


@SETTINGS
@given(st.text(min_size=1, max_size=8).filter(lambda c: c not in CANDIDATES))
def test_unknown_candidates(name):
    with pytest.raises(ValueError, match="candidates"):
        RefinementConfig(tau=1, candidates=("pid", name))


@SETTINGS
@given(
    st.one_of(
        st.tuples(st.floats(0.5, 1.0), st.floats(0.0, 0.49)),
        st.tuples(st.floats(-5.0, -1e-6), st.floats(0.0, 1.0)),
        st.tuples(st.floats(0.0, 1.0), st.floats(1.0001, 5.0)),
        st.tuples(non_finite, st.floats(0.0, 1.0)),
        st.tuples(st.floats(0.0, 1.0)),
    )
)
def test_bad_throttle_clip(clip):
    with pytest.raises(ValueError, match="throttle_clip"):
        RefinementConfig(throttle_clip=clip)


@SETTINGS
@given(st.one_of(non_finite, st.floats(-5.0, -1e-6), st.floats(1.0001, 5.0)))
def test_bad_pid_brake_floor(value):
    with pytest.raises(ValueError, match="pid_brake_floor"):
        RefinementConfig(pid_brake_floor=value)


@SETTINGS
@given(st.text(min_size=1, max_size=10).filter(lambda m: m not in ("trajectory", "release")))
def test_bad_matching(matching):
    with pytest.raises(ValueError, match="matching"):
        RefinementConfig(matching=matching)


# ----------------------------------------------------------------------------- policy names
names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz+-_", min_size=1, max_size=14)


@SETTINGS
@given(names.filter(lambda n: n not in POLICIES))
def test_unknown_policy_is_named(name):
    with pytest.raises(ValueError, match=re.escape(f"unknown policy '{name}'")):
        parse_policy_name(name)


@SETTINGS
@given(
    st.sampled_from([p for p in POLICIES if p != "hydranext"]),
    st.sampled_from(["tau=1", "n=5"]),
)
def test_variants_of_other_policies(base, spec):
    with pytest.raises(ValueError, match="only hydranext"):
        parse_policy_name(f"{base}@{spec}")


@SETTINGS
@given(names.filter(lambda k: k not in VARIANT_KEYS), st.integers(0, 9))
def test_unknown_variant_key(key, value):
    with pytest.raises(ValueError, match=re.escape(f"'{key}={value}'")):
        parse_policy_name(f"hydranext@{key}={value}")


@SETTINGS
@given(
    st.sampled_from(["tau", "n", "steps", "brake"]),  # the numeric settings
    st.text(alphabet="abcxyz!?", min_size=1, max_size=5),
)
def test_variant_value_of_the_wrong_type(key, value):
    with pytest.raises(ValueError, match=f"bad value for '{key}'.*{re.escape(repr(value))}"):
        parse_policy_name(f"hydranext@{key}={value}")


@SETTINGS
@given(st.sampled_from(list(VARIANT_KEYS)))
def test_variant_setting_without_a_value(key):
    with pytest.raises(ValueError, match=re.escape(f"'{key}'")):
        parse_policy_name(f"hydranext@{key}")
