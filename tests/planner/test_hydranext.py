"""The Hydra-NeXt policies and the MPC projection baseline on a tiny trained checkpoint."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

import sim.runner
import sim.scenarios
from controllers.mpc_common import SolveResult
from dynamics import Control
from hydranext.collect import CollectConfig, collect
from learned.pi_traj import ScoreWeights
from learned.train import TrainConfig, train
from planner.guard import GuardConfig
from planner.hydranext import (
    DiffusionTrajectoryPolicy,
    HydraNeXtConfig,
    HydraNeXtPolicy,
    SamplerConfig,
    TrajectoryControlPolicy,
    TrajectoryTrackerPolicy,
)
from planner.mpc_projection import MPCProjectionPolicy
from planner.refinement import RefinementConfig
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.runner import run_episode

SCENARIO = "hydranext/signs-yield-v0"
EPISODE_S = 2.0
PAPER = HydraNeXtConfig(tracker="pid", guard=None)
"""The paper's candidates: PID(T), no guard (the shipped default differs in both)."""


def paper(**sampling) -> HydraNeXtConfig:
    """PAPER with pi_dp sampling overrides."""
    return dataclasses.replace(PAPER, sampling=SamplerConfig(**sampling))


def tiny_config() -> TrainConfig:
    return TrainConfig(
        steps=4,
        batch_size=16,
        traj_batch_size=8,
        vocab_size=16,
        stop_anchors=False,
        d_model=32,
        threads=1,
        log_every=2,
        eval_every=2,
        checkpoint_every=2,
        warmup_steps=1,
    )


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.set_num_threads(1)
    data = tmp_path_factory.mktemp("collection")
    config = CollectConfig(scenarios=(SCENARIO,), seeds=(3,), shard_episodes=1, sample_every=3)
    collect(config, data, workers=1, progress=False)
    return train(data, tmp_path_factory.mktemp("ckpt"), tiny_config(), progress=False)


@pytest.fixture
def short_episodes(monkeypatch):
    """Make run_episode's environments end after EPISODE_S seconds."""
    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=EPISODE_S)
    )


@pytest.fixture(scope="module")
def scene():
    env = sim.scenarios.make_env(SCENARIO)
    env.reset(seed=100_001)
    core = env.unwrapped
    observation = ObservationBuilder().build(core.road, core.ego, core.route)
    context = EpisodeContext(SCENARIO, core.route, 0.1, 5, env=None)
    env.close()
    return observation, context


BUILDERS = {
    "hydranext": lambda ck: HydraNeXtPolicy(PAPER, ck),
    "traj+ctrl": lambda ck: TrajectoryControlPolicy(checkpoint=ck),
    "dp-traj": lambda ck: DiffusionTrajectoryPolicy(checkpoint=ck),
    "traj+lqr": lambda ck: TrajectoryTrackerPolicy("lqr", ck),
    "traj+mpc": lambda ck: TrajectoryTrackerPolicy("mpc-osqp", ck),
    "mpc-projection": lambda ck: MPCProjectionPolicy("mpc-osqp", "trajectory", ck),
    "mpc-projection-matched": lambda ck: MPCProjectionPolicy("mpc-casadi", "matched", ck),
}


@pytest.mark.parametrize("name", list(BUILDERS))
def test_policies_drive_in_closed_loop(name, checkpoint, short_episodes):
    torch.set_num_threads(1)
    policy = BUILDERS[name](checkpoint)
    assert policy.name == name
    result = run_episode(policy, SCENARIO, 100_000)
    controls = result.trace.controls
    assert controls.shape[0] >= 5 and np.isfinite(controls).all()
    assert set(np.unique(controls[:, 0])) <= {0.0, 1.0}
    # no step event; the one summary says the shipped checkpoint's inputs were checked or not
    (summary,) = result.trace.events
    assert set(summary) == {"step", "input_range"}
    assert summary["input_range"]["steps"] == controls.shape[0]


def test_hydranext_step_records_matching(checkpoint, scene):
    observation, context = scene
    policy = HydraNeXtPolicy(paper(num_proposals=6), checkpoint)
    policy.reset(context)
    out = policy.act(observation, context)
    info = out.info
    assert "fallback" not in info
    assert set(info["votes"]) == {"pid", "ctrl", "dp_traj", "dp_ctrl"}
    assert 0 <= info["i"] < 6 and 0 <= info["j"] < 6
    last = policy.last
    assert last.proposals.shape == (6, 10, 3) and last.refinement.proposal_rollouts.shape[0] == 6
    assert last.control == out.control
    assert set(last.timings_ms) >= {"encoder", "pi_traj", "pi_ctrl", "pi_dp", "pid", "refine"}


def test_same_seed_same_controls(checkpoint, short_episodes):
    torch.set_num_threads(1)
    runs = [run_episode(HydraNeXtPolicy(PAPER, checkpoint), SCENARIO, 100_002) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].trace.controls, runs[1].trace.controls)


def test_seed_drives_the_proposals(checkpoint, scene):
    observation, context = scene
    proposals = []
    for seed in (5, 5, 6):
        policy = HydraNeXtPolicy(PAPER, checkpoint)
        policy.reset(EpisodeContext(context.scenario_id, context.route, 0.1, seed))
        policy.act(observation, context)
        proposals.append(policy.last.proposals)
    np.testing.assert_array_equal(proposals[0], proposals[1])
    assert not np.array_equal(proposals[0], proposals[2])


def test_sampler_overrides_leave_the_shared_model_alone(checkpoint, scene):
    observation, context = scene
    policy = HydraNeXtPolicy(paper(num_proposals=3, sampler="ddpm", inference_steps=5), checkpoint)
    dp = policy.model.pi_dp
    before = (dp.cfg, dp.sampler, type(dp.sampler).__name__, dp.sampler.num_inference_steps)
    policy.reset(context)
    out = policy.act(observation, context)
    assert "fallback" not in out.info and policy.last.proposals.shape == (3, 10, 3)
    assert type(policy._scheduler).__name__ == "DDPMScheduler"
    assert len(policy._scheduler.timesteps) == 5
    after = (dp.cfg, dp.sampler, type(dp.sampler).__name__, dp.sampler.num_inference_steps)
    assert after == before
    ctrl_cfg = policy.model.pi_ctrl.cfg
    strict = HydraNeXtPolicy(dataclasses.replace(PAPER, brake_threshold=0.01), checkpoint)
    strict.reset(context)
    strict.act(observation, context)
    assert strict.model.pi_ctrl.cfg is ctrl_cfg and ctrl_cfg.brake_threshold != 0.01
    assert strict.last.ctrl_seq[:, 0].all()  # every step brakes at a threshold of 0.01
    with pytest.raises(ValueError, match="inference_steps"):
        HydraNeXtPolicy(paper(inference_steps=10_000), checkpoint)
    with pytest.raises(ValueError, match="sampler"):
        HydraNeXtPolicy(paper(sampler="euler"), checkpoint)
    with pytest.raises(ValueError, match="solver"):
        MPCProjectionPolicy("lqr", checkpoint=checkpoint)
    with pytest.raises(ValueError, match="target"):
        MPCProjectionPolicy("mpc-osqp", "anchor", checkpoint)


def nan_like_sample(*scene, num_proposals=None, generator=None, **_):
    return torch.full((1, num_proposals or 10, 10, 2), float("nan"))


def test_nan_proposals_fall_back_to_the_two_branch_ensemble(
    checkpoint, scene, monkeypatch, short_episodes
):
    observation, context = scene
    policy = HydraNeXtPolicy(PAPER, checkpoint)
    monkeypatch.setattr(policy.model.pi_dp, "sample", nan_like_sample)
    policy.reset(context)
    out = policy.act(observation, context)
    assert "pi_dp" in out.info["fallback"]
    assert set(out.info["votes"]) == {"pid", "ctrl"} and out.info["tau"] == 1
    assert policy.last.proposals is None
    result = run_episode(policy, SCENARIO, 100_000)
    assert np.isfinite(result.trace.controls).all()
    fallbacks = [e for e in result.trace.events if "fallback" in e]
    assert len(fallbacks) == result.trace.controls.shape[0]
    assert all("pi_dp" in e["fallback"] for e in fallbacks)


def test_partly_nan_proposals_are_dropped(checkpoint, scene, monkeypatch):
    observation, context = scene
    policy = HydraNeXtPolicy(paper(num_proposals=4), checkpoint)
    real = policy.model.pi_dp.sample

    def some_nan(*args, **kwargs):
        actions = real(*args, **kwargs).clone()
        actions[:, 1] = float("nan")
        return actions

    monkeypatch.setattr(policy.model.pi_dp, "sample", some_nan)
    policy.reset(context)
    out = policy.act(observation, context)
    assert "1 non-finite proposals" in out.info["fallback"]
    assert policy.last.proposals.shape == (3, 10, 3) and len(out.info["votes"]) == 4


def test_failures_fall_back_to_pid_then_brake(checkpoint, scene, monkeypatch):
    observation, context = scene
    policy = HydraNeXtPolicy(PAPER, checkpoint)
    policy.reset(context)

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr("planner.hydranext.refine", broken)
    out = policy.act(observation, context)
    assert "refinement failed" in out.info["fallback"] and "PID(T)" in out.info["fallback"]
    assert out.control == policy.last.pid_control

    monkeypatch.setattr(policy.model.pi_traj, "select", lambda *a, **k: broken())
    monkeypatch.setattr(policy.model.pi_dp, "sample", nan_like_sample)
    monkeypatch.setattr(policy.model.pi_ctrl, "decode", lambda *a, **k: broken())
    out = policy.act(observation, context)
    assert out.control.brake == 1 and out.control.steer == 0.0
    assert "safe brake" in out.info["fallback"] and "pi_traj failed" in out.info["fallback"]


def test_dp_traj_applies_the_matched_proposal(checkpoint, scene):
    observation, context = scene
    policy = DiffusionTrajectoryPolicy(checkpoint=checkpoint)
    policy.reset(context)
    out = policy.act(observation, context)
    first = policy.last.proposals[out.info["i"], 0]
    np.testing.assert_allclose(out.control.as_array(), first)
    assert "pi_ctrl" not in policy.last.timings_ms


def test_two_branch_policy_skips_pi_dp(checkpoint, scene):
    observation, context = scene
    policy = TrajectoryControlPolicy(checkpoint=checkpoint)
    policy.reset(context)
    out = policy.act(observation, context)
    assert policy.refinement == RefinementConfig(tau=1, candidates=("pid", "ctrl"))
    assert "pi_dp" not in policy.last.timings_ms and set(out.info["votes"]) == {"pid", "ctrl"}


def test_mpc_failure_uses_the_tracker_fallback(checkpoint, scene, monkeypatch):
    observation, context = scene
    policy = MPCProjectionPolicy("mpc-osqp", "matched", checkpoint)
    policy.reset(context)
    first = policy.act(observation, context)
    assert "fallback" not in first.info and "i" in first.info
    failed = SolveResult(False, "forced failure", 0, None, None)
    monkeypatch.setattr(policy.tracker, "_solve", lambda *a, **k: failed)
    out = policy.act(observation, context)
    assert "shifted_plan" in out.info["fallback"] and np.isfinite(out.control.as_array()).all()
    policy.reset(context)
    out = policy.act(observation, context)
    assert "stop" in out.info["fallback"]


@pytest.mark.parametrize("plan_speed", [8.5, 10.0, 12.0])
def test_tcp_brake_rule_on_the_tracked_t_candidate(checkpoint, plan_speed):
    """t_brake="tcp": T's LQR candidate also brakes when TCP's rule on T says so."""
    from types import SimpleNamespace

    observation = SimpleNamespace(ego_state=np.array([0.0, 0.0, 0.0, 10.0]))
    traj = np.column_stack([plan_speed * 0.5 * np.arange(1, 7), np.zeros(6)])
    by_rule = {}
    for rule in ("tracker", "tcp"):
        policy = HydraNeXtPolicy(
            dataclasses.replace(PAPER, tracker="lqr", t_brake=rule), checkpoint
        )
        by_rule[rule] = policy._track_t(traj, observation, 10.0)
    slower = 10.0 / plan_speed > 1.1  # TCP's brake ratio
    assert by_rule["tracker"].brake == 0  # a gentle slow-down is not nearer full braking
    if slower:
        assert by_rule["tcp"].brake == 1 and by_rule["tcp"].throttle == 0.0
        assert by_rule["tcp"].steer == by_rule["tracker"].steer
    else:
        assert by_rule["tcp"] == by_rule["tracker"]


def test_unknown_t_brake_rule_is_named(checkpoint):
    with pytest.raises(ValueError, match="t_brake.*'sometimes'"):
        HydraNeXtConfig(tracker="lqr", t_brake="sometimes")


def test_guard_brake_is_applied_and_recorded(checkpoint, short_episodes, monkeypatch):
    """guard=True: the guard's brake replaces the control and lands in the episode trace."""
    import planner.hydranext as hn

    torch.set_num_threads(1)

    def always_brake(control, *args):
        return Control(1, 0.0, control.steer), "guard: test"

    monkeypatch.setattr(hn, "guard_control", always_brake)
    result = run_episode(
        HydraNeXtPolicy(dataclasses.replace(PAPER, guard=GuardConfig()), checkpoint),
        SCENARIO,
        100_000,
    )
    assert (result.trace.controls[:, 0] == 1.0).all()
    assert [e["guard"] for e in result.trace.events if "guard" in e] == ["guard: test"] * len(
        result.trace.controls
    )
    with pytest.raises(ValueError, match="guard must be a GuardConfig or None"):
        HydraNeXtConfig(guard="yes")


def test_emergency_brake_decelerates_at_the_limit_and_is_recorded(
    checkpoint, short_episodes, monkeypatch
):
    """An emergency brake applies -5 m/s^2 (not the tuple's 4) and lands in the trace."""
    import planner.hydranext as hn

    torch.set_num_threads(1)
    monkeypatch.setattr(hn, "guard_control", lambda c, *a: (Control(1, 0.0, c.steer), "guard: t"))
    monkeypatch.setattr(hn, "emergency_brake", lambda *args: "emergency: test")
    result = run_episode(
        HydraNeXtPolicy(dataclasses.replace(PAPER, guard=GuardConfig()), checkpoint),
        SCENARIO,
        100_000,
    )
    speeds = result.trace.states[:, 3]
    moving = speeds[:-1] > 1.0
    assert moving.sum() >= 5
    # highway-env integrates the commanded acceleration: 5 m/s^2 over 0.1 s is 0.5 m/s a step
    np.testing.assert_allclose(np.diff(speeds)[moving], -0.5, atol=1e-6)
    recorded = [e["emergency"] for e in result.trace.events if "emergency" in e]
    assert recorded == ["emergency: test"] * len(result.trace.controls)


def test_the_guard_gets_the_agents_accelerations_from_the_step_before(
    checkpoint, short_episodes, monkeypatch
):
    """agent_braking: from the second step of each episode the guard gets accelerations."""
    import planner.hydranext as hn

    torch.set_num_threads(1)
    seen = []
    real = hn.guard_control

    def recording(*args):
        seen.append(args[8])  # accelerations (args[9] is the route)
        return real(*args)

    monkeypatch.setattr(hn, "guard_control", recording)
    guard = GuardConfig(agent_braking=True)
    policy = HydraNeXtPolicy(dataclasses.replace(PAPER, guard=guard), checkpoint)
    for _ in range(2):  # reset forgets the last episode's observation
        seen.clear()
        result = run_episode(policy, SCENARIO, 100_000)
        assert len(seen) == len(result.trace.controls) > 2
        assert seen[0] is None
        assert all(a is not None and a.ndim == 1 and np.isfinite(a).all() for a in seen[1:])
    seen.clear()
    off = GuardConfig(agent_braking=False)
    plain = HydraNeXtPolicy(dataclasses.replace(PAPER, guard=off), checkpoint)
    run_episode(plain, SCENARIO, 100_000)
    assert seen and all(a is None for a in seen)


def test_the_guard_hears_whether_its_previous_step_was_the_crossing_brake(
    checkpoint, short_episodes, monkeypatch
):
    """crossing_hold_speed: the policy passes the previous step's crossing brake on, per episode."""
    import planner.hydranext as hn
    from planner.guard import crossing_braked

    torch.set_num_threads(1)
    seen = []

    def every_other_step(control, *args):
        seen.append(args[9])  # crossing_braking (args[8] is the route)
        if len(seen) % 2:
            return Control(
                1, 0.0, control.steer
            ), "guard: holding the control takes crossing agent 0"
        return control, None

    monkeypatch.setattr(hn, "guard_control", every_other_step)
    policy = HydraNeXtPolicy(dataclasses.replace(PAPER, guard=GuardConfig()), checkpoint)
    for _ in range(2):  # reset forgets the last episode's brake
        seen.clear()
        result = run_episode(policy, SCENARIO, 100_000)
        assert len(seen) == len(result.trace.controls) > 2
        assert seen == [k % 2 == 1 for k in range(len(seen))]
    assert crossing_braked("guard: holding the control takes crossing agent 0")


def test_failing_guard_keeps_the_control_and_says_so(checkpoint, scene, monkeypatch):
    import planner.hydranext as hn

    def broken(*args):
        raise RuntimeError("boom")

    observation, context = scene
    plain = HydraNeXtPolicy(PAPER, checkpoint)
    plain.reset(context)
    expected = plain.act(observation, context).control
    monkeypatch.setattr(hn, "guard_control", broken)
    policy = HydraNeXtPolicy(dataclasses.replace(PAPER, guard=GuardConfig()), checkpoint)
    policy.reset(context)
    out = policy.act(observation, context)
    assert out.control == expected and "guard failed: RuntimeError: boom" in out.info["fallback"]


def test_act_batch_gives_each_episode_its_own_decision(checkpoint, scene):
    """One network pass for three episodes equals three passes of one (to float rounding)."""
    observation, context = scene
    contexts = [EpisodeContext(SCENARIO, context.route, 0.1, seed) for seed in (5, 6, 7)]
    alone, lanes = [], []
    for ctx in contexts:
        policy = HydraNeXtPolicy(PAPER, checkpoint)
        policy.reset(ctx)
        alone.append((policy.act(observation, ctx), policy.last))
        lane = HydraNeXtPolicy(PAPER, checkpoint)
        lane.reset(ctx)
        lanes.append(lane)
    together = HydraNeXtPolicy.act_batch(lanes, [observation] * 3, contexts)
    for (out, last), batched, lane in zip(alone, together, lanes, strict=True):
        np.testing.assert_allclose(last.proposals, lane.last.proposals, atol=1e-5)
        np.testing.assert_allclose(out.control.as_array(), batched.control.as_array(), atol=1e-5)
    # the seeds drive the proposals episode by episode, in a batch as alone
    assert not np.allclose(lanes[0].last.proposals, lanes[1].last.proposals)


@pytest.mark.parametrize("tracker", ["lqr", "mpc-osqp"])
def test_t_tracker_continues_from_the_applied_input(checkpoint, scene, tracker):
    """T's tracker integrates its own output; the ensemble's applied control is fed back."""
    from planner.refinement import default_models

    observation, context = scene
    policy = HydraNeXtPolicy(dataclasses.replace(PAPER, tracker=tracker), checkpoint)
    policy.reset(context)
    out = policy.act(observation, context)
    speed = float(observation.ego_state[3])
    accel, wheel = default_models()[0].to_physical(out.control.as_array(), speed)
    if tracker == "lqr":
        assert policy._tracker.wheel_angle == pytest.approx(wheel, abs=1e-12)
    else:
        np.testing.assert_allclose(policy._tracker._applied, [accel, wheel], atol=1e-12)


def test_comfort_stage_drives_physical_commands_within_the_jerk_bound(checkpoint, short_episodes):
    from planner.comfort import ComfortConfig

    config = dataclasses.replace(PAPER, comfort=ComfortConfig())
    result = run_episode(HydraNeXtPolicy(config, checkpoint), SCENARIO, 100_000)
    plain = run_episode(HydraNeXtPolicy(PAPER, checkpoint), SCENARIO, 100_000)
    speeds = result.trace.states[:, 3]
    accel = np.diff(speeds) / 0.1  # what the simulator did with the held command
    assert np.isfinite(result.trace.controls).all()
    jerk = np.abs(np.diff(accel[:-1])) / 0.1
    rough = np.abs(np.diff(np.diff(plain.trace.states[:, 3]) / 0.1)[:-1]) / 0.1
    assert jerk.max() <= ComfortConfig().max_jerk + 0.5
    assert jerk.max() <= rough.max()


@pytest.mark.parametrize("score_weights", [None, ScoreWeights()])
def test_score_overrides_replace_only_those_weights(checkpoint, scene, score_weights):
    """``score_overrides`` change the named weights of the weights in use, nothing else."""
    observation, context = scene
    seen = []
    for overrides in ((), (("right_of_way", 3.0), ("progress", 0.0))):
        config = dataclasses.replace(PAPER, score_weights=score_weights, score_overrides=overrides)
        policy = HydraNeXtPolicy(config, checkpoint)
        decoder = policy.model.pi_traj
        original = decoder.select

        def spy(outputs, weights=None, original=original):
            seen.append(weights)
            return original(outputs, weights)

        decoder.select = spy
        try:
            policy.reset(context)
            policy.act(observation, context)
        finally:
            decoder.select = original
    base = score_weights or policy.model.pi_traj.cfg.score
    assert seen[0] is score_weights
    assert seen[-1] == dataclasses.replace(base, right_of_way=3.0, progress=0.0)


@pytest.mark.parametrize(
    ("bad", "named"),
    [
        ((("right_of_way", -0.1),), "'right_of_way'.*-0.1"),
        ((("progress", float("nan")),), "'progress'.*nan"),
        ((("progress", True),), "'progress'.*True"),
        ((("comfort", 1.0),), "'comfort', not a score weight"),
        (("progress",), "pairs, got 'progress'"),
    ],
)
def test_bad_score_overrides_are_named(bad, named):
    with pytest.raises(ValueError, match=named):
        HydraNeXtConfig(score_overrides=bad)
