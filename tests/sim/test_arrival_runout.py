"""arrival_runout_s: an arrived episode runs on past the goal (data collection needs it)."""

from __future__ import annotations

import pytest

from planner.registry import make_policy
from sim.runner import run_episode
from sim.scenarios import make_env

SCENARIO = "hydranext/giveway-left-turn-v0"


def test_an_arrived_episode_runs_on_for_the_runout() -> None:
    plain = run_episode(make_policy("expert"), SCENARIO, 3)
    runout = run_episode(make_policy("expert"), SCENARIO, 3, env_config={"arrival_runout_s": 1.0})
    assert plain.trace.termination == runout.trace.termination == "arrived"
    steps_plain, steps_runout = len(plain.trace.controls), len(runout.trace.controls)
    assert steps_runout == steps_plain + 10  # 1 s at 10 Hz, the same driving before the goal
    assert runout.trace.route_s[-1] > plain.trace.route_s[-1] + 5.0  # it drove on past the goal


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "3", True])
def test_bad_runout_is_named(bad) -> None:
    with pytest.raises(ValueError, match="arrival_runout_s"):
        make_env(SCENARIO, arrival_runout_s=bad)


@pytest.mark.parametrize(
    ("env_id", "config"),
    [("highway-v0", {"duration": 2}), ("merge-v0", {})],  # time-limit and environment ends
)
def test_a_stock_episode_runs_on_past_its_arrival(env_id, config) -> None:
    plain = run_episode(make_policy("idm"), env_id, 3, env_config=config)
    runout = run_episode(
        make_policy("idm"), env_id, 3, env_config={**config, "arrival_runout_s": 1.0}
    )
    assert plain.trace.termination == runout.trace.termination == "arrived"
    assert len(runout.trace.controls) == len(plain.trace.controls) + 10
    assert runout.trace.route_s[-1] > plain.trace.route_s[-1] + 5.0
    with pytest.raises(ValueError, match="arrival_runout_s"):
        make_env(env_id, arrival_runout_s=-1.0)
