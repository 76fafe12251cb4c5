"""Every fallback in closed loop: a failure forced for a whole (short) episode must not end it,
must apply a safe control, and must leave its reason in the trace events.

Complements tests/planner/test_hydranext.py, which checks most fallbacks for one planning step
(and pi_dp NaN for hydranext in closed loop). The learned policies load the shipped checkpoint
(shared through the model cache, so the network patches below reach every policy of a test;
monkeypatch undoes them). Episodes are cut to 2 s (20 steps).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import planner.mpc_projection
import planner.refinement
import sim.runner
import sim.scenarios
from controllers.mpc_common import SolveResult
from learned.checkpoint import DEFAULT_CHECKPOINT
from planner.registry import make_policy
from sim.runner import run_episode

SCENARIO = "hydranext/overtake-slow-v0"
SEED = 100_003
NAN = float("nan")
SAFE_BRAKE = [1.0, 0.0, 0.0]

pytestmark = pytest.mark.skipif(
    not (DEFAULT_CHECKPOINT / "config.json").exists(), reason="needs the shipped checkpoint"
)


@pytest.fixture(autouse=True)
def short_episodes(monkeypatch):
    torch.set_num_threads(1)
    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=2.0)
    )


def boom(*args, **kwargs):
    raise RuntimeError("forced failure")


# ----------------------------------------------------------------------------- failures
def nan_trajectory(monkeypatch, model):
    real = model.pi_traj.select

    def select(*args, **kwargs):
        index, traj = real(*args, **kwargs)
        return index, torch.full_like(traj, NAN)

    monkeypatch.setattr(model.pi_traj, "select", select)


def nan_controls(monkeypatch, model):
    real = model.pi_ctrl.decode

    def decode(*args, **kwargs):
        out = dict(real(*args, **kwargs))
        out["controls"] = torch.full_like(out["controls"], NAN)
        out["brake_prob"] = torch.full_like(out["brake_prob"], NAN)
        return out

    monkeypatch.setattr(model.pi_ctrl, "decode", decode)


def nan_proposals(monkeypatch, model):
    real = model.pi_dp.sample

    def sample(*args, **kwargs):
        return torch.full_like(real(*args, **kwargs), NAN)

    monkeypatch.setattr(model.pi_dp, "sample", sample)


def failed_matching(monkeypatch, model):
    monkeypatch.setattr(planner.refinement, "distances_to_trajectory", boom)
    monkeypatch.setattr(planner.mpc_projection, "distances_to_trajectory", boom)


FAILURES = {
    "pi_traj NaN": nan_trajectory,
    "pi_ctrl NaN": nan_controls,
    "pi_dp NaN": nan_proposals,
    "matching raises": failed_matching,
}

# (failure, policy, what the trace must say every step, whether the step brakes safely)
CASES = [
    ("pi_traj NaN", "traj+pid", "pi_traj returned a non-finite trajectory", True),
    ("pi_traj NaN", "traj+lqr", "pi_traj returned a non-finite trajectory", True),
    ("pi_traj NaN", "traj+mpc", "pi_traj returned a non-finite trajectory", True),
    ("pi_traj NaN", "mpc-projection", "pi_traj returned a non-finite trajectory", True),
    ("pi_traj NaN", "hydranext", "ensemble without ['pid', 'dp_traj']", False),
    ("pi_ctrl NaN", "ctrl", "pi_ctrl returned a non-finite control", True),
    ("pi_ctrl NaN", "traj+ctrl", "ensemble without ['ctrl'] (tau 1)", False),
    ("pi_ctrl NaN", "hydranext", "ensemble without ['ctrl', 'dp_ctrl'] (tau 1)", False),
    ("pi_dp NaN", "dp-rand", "pi_dp returned a non-finite proposal", True),
    ("pi_dp NaN", "dp-traj", "pi_dp returned 10 non-finite proposals; using PID(T)", False),
    (
        "pi_dp NaN",
        "mpc-projection-matched",
        "pi_dp returned 10 non-finite proposals; projecting T instead",
        False,
    ),
    ("matching raises", "hydranext", "refinement failed: RuntimeError: forced failure", False),
    (
        "matching raises",
        "mpc-projection-matched",
        "matching failed: RuntimeError: forced failure; projecting T instead",
        False,
    ),
]


def assert_valid_controls(controls: np.ndarray) -> None:
    assert np.isfinite(controls).all()
    assert set(np.unique(controls[:, 0])) <= {0.0, 1.0}
    assert (controls[:, 1] >= 0).all() and (controls[:, 1] <= 1).all()
    assert (np.abs(controls[:, 2]) <= 1).all()


@pytest.mark.parametrize(
    ("failure", "name", "reason", "brakes"), CASES, ids=[f"{c[1]}-{c[0]}" for c in CASES]
)
def test_network_and_matching_failures_fall_back_in_closed_loop(
    failure, name, reason, brakes, monkeypatch
):
    policy = make_policy(name)
    FAILURES[failure](monkeypatch, policy.model)
    result = run_episode(policy, SCENARIO, SEED)
    trace = result.trace
    steps = trace.controls.shape[0]
    assert result.trace.termination == "timeout" and steps == 20  # the episode completed
    assert_valid_controls(trace.controls)
    if brakes:
        np.testing.assert_array_equal(trace.controls, np.tile(SAFE_BRAKE, (steps, 1)))
    fallbacks = [e for e in trace.events if "fallback" in e]
    assert [e["step"] for e in fallbacks] == list(range(steps))
    assert all(reason in e["fallback"] for e in fallbacks), fallbacks[0]


# ----------------------------------------------------------------------------- MPC
def infeasible(*args, **kwargs):
    return SolveResult(False, "primal infeasible", 7, None, None)


def not_converged(*args, **kwargs):
    return SolveResult(False, "maximum iterations reached", 4000, None, None)


def nan_solution(*args, **kwargs):
    return SolveResult(True, "solved", 12, np.full((21, 4), NAN), np.full((20, 2), NAN))


@pytest.mark.parametrize("name", ["traj+mpc", "mpc-projection", "mpc-projection-matched"])
@pytest.mark.parametrize(
    ("solve", "status"),
    [
        (infeasible, "primal infeasible"),
        (not_converged, "maximum iterations reached"),
        (nan_solution, "invalid_solution"),
    ],
)
def test_failed_mpc_stops_and_says_why(name, solve, status):
    policy = make_policy(name)
    policy.tracker._solve = solve
    result = run_episode(policy, SCENARIO, SEED)
    trace = result.trace
    assert trace.controls.shape[0] == 20
    assert_valid_controls(trace.controls)
    events = [e["fallback"] for e in trace.events if "fallback" in e]
    assert len(events) == 20 and all(f"mpc-osqp: stop ({status})" in e for e in events)
    # the controlled stop decelerates: the speed falls every step
    assert np.all(np.diff(trace.states[:, 3]) < 0)


@pytest.mark.parametrize("name", ["traj+mpc", "lane-mpc"])
def test_intermittent_mpc_failures_walk_the_previous_plan(name):
    policy = make_policy(name)
    real, calls = policy.tracker._solve, []

    def every_other(*args, **kwargs):
        calls.append(1)
        return infeasible() if len(calls) % 2 == 0 else real(*args, **kwargs)

    policy.tracker._solve = every_other
    result = run_episode(policy, SCENARIO, SEED)
    trace = result.trace
    assert trace.controls.shape[0] == 20
    assert_valid_controls(trace.controls)
    fallbacks = [e for e in trace.events if "fallback" in e]
    assert [e["step"] for e in fallbacks] == list(range(1, 20, 2))
    # traj+mpc names the tracker and the solver status; lane-mpc records the fallback only
    expected = (
        "mpc-osqp: shifted_plan (primal infeasible)" if name == "traj+mpc" else "shifted_plan"
    )
    assert all(e["fallback"] == expected for e in fallbacks)
