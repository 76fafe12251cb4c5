"""Named policies and their ablation variants."""

from __future__ import annotations

import dataclasses
import json

import pytest

from learned.checkpoint import DEFAULT_CHECKPOINT
from planner.guard import GuardConfig
from planner.hydranext import HydraNeXtConfig
from planner.refinement import RefinementConfig
from planner.registry import make_policy, parse_policy_name, policy_config, policy_version


def test_variant_settings_reach_the_planner():
    name = "hydranext@tau=3,n=5,matching=release,proposals=ctrl,sampler=ddpm,steps=7"
    policy = make_policy(name)
    assert policy.name == name
    assert policy.refinement.tau == 3 and policy.refinement.matching == "release"
    assert policy.dp_config.num_proposals == 5
    assert (policy.dp_config.sampler, policy.dp_config.inference_steps) == ("ddpm", 7)
    assert policy.proposal_source == "ctrl"
    assert policy.config.tracker == "lqr"  # the shipped default
    assert make_policy("hydranext@tracker=pid").config.tracker == "pid"  # the paper's
    assert make_policy("hydranext@tracker=mpc-osqp").config.tracker == "mpc-osqp"
    assert policy.config.t_brake == "tracker"
    assert make_policy("hydranext@tbrake=tcp").config.t_brake == "tcp"
    with pytest.raises(ValueError, match="tbrake"):
        parse_policy_name("hydranext@tbrake=never")
    assert policy.config.guard == GuardConfig()  # on by default
    assert make_policy("hydranext@guard=off").config.guard is None
    assert make_policy("hydranext@w_right_of_way=2").config.score_overrides == (
        ("right_of_way", 2.0),
    )
    assert make_policy("hydranext@w_progress=0.1,w_imitation=1").config.score_overrides == (
        ("progress", 0.1),
        ("imitation", 1.0),
    )
    assert make_policy("hydranext@escape_lane=1.5").config.guard.lane_half_width_m == 1.5
    steers = make_policy("hydranext@escape_steer=0.8").config.guard.escape_steers
    assert steers[0] == -0.8 and steers[-1] == 0.8 and len(steers) == 17
    assert policy.config.guard.lane_change_escape == "off"
    assert make_policy("hydranext@escape_change=first").config.guard.lane_change_escape == "first"
    assert policy.config.guard.brake_unavoidable
    assert make_policy("hydranext@guard_horizon=2").config.guard.horizon_s == 2.0
    assert not make_policy("hydranext@unavoidable=off").config.guard.brake_unavoidable
    assert make_policy("hydranext@follow=2").config.guard.follow_horizon_s == 2.0
    assert make_policy("hydranext@follow=off").config.guard.follow_horizon_s is None
    assert not make_policy("hydranext@braking=off").config.guard.agent_braking
    assert policy.config.guard.agent_braking
    with pytest.raises(ValueError, match="follow.*'soon'"):
        make_policy("hydranext@follow=soon")
    assert make_policy("hydranext@headway=0.5").config.guard.follow_headway_s == 0.5
    assert policy.config.guard.follow_headway_s == 0.0
    assert make_policy("hydranext@crossing_delay=0").config.guard.crossing_brake_delay_s == 0.0
    assert make_policy("hydranext@crossing_hard=on").config.guard.crossing_hard_stop
    assert not make_policy("hydranext@crossing_speedup=off").config.guard.crossing_speed_up
    assert make_policy("hydranext@crossing_margin=1").config.guard.crossing_margin_m == 1.0
    assert make_policy("hydranext@crossing_rear=0.5").config.guard.crossing_rear_gap_s == 0.5
    assert make_policy("hydranext@crossing_hold=2").config.guard.crossing_hold_speed == 2.0
    assert make_policy("hydranext@road=2").config.guard.road_half_width_m == 2.0
    assert make_policy("hydranext@road=off").config.guard.road_half_width_m is None
    with pytest.raises(ValueError, match="road.*metres"):
        make_policy("hydranext@road=wide")
    crossing = make_policy("hydranext@crossing=2.5,crossing_gap=0.5").config.guard
    assert (crossing.crossing_horizon_s, crossing.crossing_gap_s) == (2.5, 0.5)
    assert make_policy("hydranext@crossing=off").config.guard.crossing_horizon_s is None
    with pytest.raises(ValueError, match="crossing_gap.*-1"):
        make_policy("hydranext@crossing_gap=-1")
    with pytest.raises(ValueError, match="crossing check is the guard's"):
        make_policy("hydranext@guard=off,crossing=3")
    with pytest.raises(ValueError, match="guard"):
        make_policy("hydranext@guard=off,unavoidable=on")
    with pytest.raises(ValueError, match="guard"):
        parse_policy_name("hydranext@guard=maybe")


def test_the_class_default_is_the_shipped_planner():
    """HydraNeXtConfig() is what the named ``hydranext`` runs with the shipped tuning file."""
    assert policy_config("hydranext") == HydraNeXtConfig()
    assert make_policy("hydranext").config == HydraNeXtConfig()
    variant = policy_config("hydranext@tau=1,guard=off,tracker=pid")
    assert variant == dataclasses.replace(
        HydraNeXtConfig(), refinement=RefinementConfig(tau=1), guard=None, tracker="pid"
    )


def test_the_t_candidate_can_be_tracked_by_mpc(monkeypatch):
    """With tracker=mpc-osqp, T's candidate is the OSQP MPC's first control, not PID(T)."""
    from sim.runner import run_episode

    policy = make_policy("hydranext@tracker=mpc-osqp")
    seen = []
    original = policy._track_t

    def spy(traj, observation, speed):
        control = original(traj, observation, speed)
        seen.append((control, policy.pid.control_from_waypoints(traj, speed)))
        return control

    monkeypatch.setattr(policy, "_track_t", spy)
    result = run_episode(policy, "hydranext/merge-onramp-v0", 100000)
    assert len(seen) == result.metrics.steps >= 10
    assert policy.last.pid_control is not None
    assert any(abs(a.steer - b.steer) > 1e-3 or a.throttle != b.throttle for a, b in seen)
    assert isinstance(policy.last.pid_control, type(seen[0][0]))


def test_learned_policies_are_versioned_by_the_checkpoint_and_config(tmp_path):
    sha = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())["weights_sha256"]
    version = policy_version("traj+pid")
    assert version.startswith(sha + "+model-") and "+config-" not in version
    # the Hydra-NeXt policies add their whole config: any setting changes the version
    default = policy_version("hydranext")
    assert default == f"{version}+config-{HydraNeXtConfig().version()}"
    assert policy_version("hydranext@tau=2,guard=on,tracker=lqr") == default
    assert len({default, policy_version("hydranext@tau=1"), policy_version("dp-traj")}) == 3
    assert policy_version("expert") == ""
    assert policy_version("traj+pid", checkpoint=tmp_path) == ""  # no checkpoint there


@pytest.mark.parametrize(
    "bad, match",
    [
        ("hydranext@tau=0", r"'tau'.*'0' \(tau must lie in \[1, 4\]"),
        ("hydranext@tau=5", r"'tau'.*'5'"),
        ("hydranext@n=0", r"'n'.*'0' \(num_proposals must be a positive integer"),
        ("hydranext@steps=-2", r"'steps'.*'-2'"),
        ("hydranext@sampler=euler", r"'euler' \(sampler must be one of \('ddim', 'ddpm'\)"),
        ("hydranext@matching=x", r"'matching'.*'x'"),
        ("hydranext@proposals=x", r"'proposals'.*'x' \(proposal_source must be one of"),
        ("hydranext@brake=1.5", r"'brake'.*'1.5'"),
        ("hydranext@tracker=stanley", r"'tracker'.*'stanley' \(tracker must be one of pid, lqr"),
        ("hydranext@w_progress=-1", r"'w_progress'.*'-1' \(score_overrides: the weight of"),
        ("hydranext@escape_lane=0", r"'escape_lane'.*'0' \(lane_half_width_m must be positive"),
        ("hydranext@guard=off,escape_lane=1", "part of the guard"),
        ("hydranext@escape_steer=1.5", r"'escape_steer'.*'1.5' \(must be a multiple of 0.1"),
        ("hydranext@escape_steer=0.25", r"'escape_steer'.*'0.25'"),
        (
            "hydranext@escape_change=always",
            r"'escape_change'.*'always' \(lane_change_escape must be one of \('off', 'after'",
        ),
        ("hydranext@tau=1,tau=2", "given twice"),
        ("hydranext@", "empty variant"),
        ("hydranext@n", "bad variant setting"),
        ("expert@tau=1", "only hydranext"),
    ],
)
def test_bad_variants_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        parse_policy_name(bad)
        make_policy(bad)


def test_policy_lists_keep_variant_settings_together():
    from planner.registry import split_policy_list

    text = "idm, hydranext@ckpt=checkpoints/a,tracker=lqr,hydranext@tau=1,expert,"
    names = split_policy_list(text)
    assert names == ["idm", "hydranext@ckpt=checkpoints/a,tracker=lqr", "hydranext@tau=1", "expert"]
    assert split_policy_list("hydranext@n=5,tau=3") == ["hydranext@n=5,tau=3"]
    # a stray setting with no variant before it stays an item (and fails where it is parsed)
    assert split_policy_list("tau=1,idm") == ["tau=1", "idm"]
    for name in names:
        parse_policy_name(name)


def test_the_paper_preset_is_the_papers_inference_settings():
    from learned.pi_traj import ScoreWeights

    policy = make_policy("hydranext@paper")
    config = policy.config
    assert (config.tracker, config.guard, config.brake_threshold) == ("pid", None, 0.6)
    assert config.score_weights == ScoreWeights()  # the release's 0.5 / 0.1
    assert (policy.dp_config.sampler, policy.dp_config.inference_steps) == ("ddpm", 100)
    assert policy.refinement.tau == 2 and policy.refinement.matching == "trajectory"
    # settings after the preset override it; a preset after a setting is refused
    assert make_policy("hydranext@paper,tracker=lqr").config.tracker == "lqr"
    with pytest.raises(ValueError, match="preset must come before"):
        parse_policy_name("hydranext@tau=1,paper")
    assert policy_version("hydranext@paper") != policy_version("hydranext@tracker=pid,guard=off")
