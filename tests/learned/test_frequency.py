"""The frequency ablation: pi_ctrl and pi_dp at 2 or 10 Hz, trained, loaded and driven."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
import torch

import sim.runner
import sim.scenarios
from hydranext.cli import build_parser, main
from hydranext.commands.train import config_from_args
from hydranext.studies import frequency_study
from learned.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint, load_model
from learned.dataset import observation_batch
from learned.losses import expert_sequence
from learned.model import ModelConfig
from learned.pi_ctrl import ControlDecoderConfig, hold_steps
from learned.pi_dp import DiffusionPolicyConfig
from learned.train import TrainConfig, _resume_config, train
from planner.refinement import (
    HOLD_STEPS,
    hold_controls,
    hold_steps_for,
    refine,
    rollout_batch,
    to_policy_rate,
)
from planner.registry import make_policy, policy_version
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.runner import run_episode

SCENARIO = "hydranext/signs-yield-v0"
EPISODE_S = 2.0
RATES = {"10-10": (10, 10), "2-2": (2, 2)}
"""The two non-default pairs of the study (pi_ctrl Hz, pi_dp Hz), trained here."""


def tiny_config(ctrl_hz: int, dp_hz: int) -> TrainConfig:
    return TrainConfig(
        steps=3,
        batch_size=16,
        traj_batch_size=8,
        vocab_size=16,
        stop_anchors=False,
        d_model=32,
        threads=1,
        log_every=3,
        eval_every=3,
        checkpoint_every=3,
        warmup_steps=1,
        ctrl_hz=ctrl_hz,
        dp_hz=dp_hz,
    )


@pytest.fixture(scope="module")
def checkpoints(collection, tmp_path_factory):
    torch.set_num_threads(1)
    data_dir, _ = collection
    return {
        key: train(data_dir, tmp_path_factory.mktemp(f"freq-{key}"), tiny_config(*rates), False)
        for key, rates in RATES.items()
    }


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


# ----------------------------------------------------------------------------- configs
def test_defaults_are_the_paper_rates_and_follow_the_frequency():
    ctrl, dp = ControlDecoderConfig(), DiffusionPolicyConfig()
    assert (ctrl.frequency_hz, ctrl.steps, ctrl.target_field) == (2, 4, "ctrl")
    assert (dp.frequency_hz, dp.horizon, dp.target_field) == (10, 10, "ctrl_seq")
    fast, slow = ControlDecoderConfig(frequency_hz=10), DiffusionPolicyConfig(frequency_hz=2)
    assert (fast.steps, fast.period_s, fast.target_field) == (10, 0.1, "ctrl_seq")
    assert (slow.horizon, slow.period_s, slow.target_field) == (4, 0.5, "ctrl")
    assert (hold_steps(2), hold_steps(10), hold_steps_for(2), HOLD_STEPS) == (5, 1, 5, 5)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: ControlDecoderConfig(frequency_hz=5), "frequency_hz.*5"),
        (lambda: ControlDecoderConfig(frequency_hz=2.0), r"frequency_hz.*2\.0"),
        (lambda: DiffusionPolicyConfig(frequency_hz=True), "frequency_hz.*True"),
        (lambda: DiffusionPolicyConfig(frequency_hz=20), "frequency_hz.*20"),
        (lambda: ModelConfig.sized(ctrl_hz=4), "ctrl_hz.*4"),
        (lambda: ModelConfig.from_json({"dp": {"frequency_hz": 3}}), "frequency_hz.*3"),
        (lambda: TrainConfig(ctrl_hz=1), "ctrl_hz.*1"),
        (lambda: TrainConfig(dp_hz="10"), "dp_hz.*'10'"),
        (lambda: hold_steps_for(4, "ctrl_hz"), "ctrl_hz.*4"),
        (lambda: to_policy_rate(np.zeros((4, 3)), 3), "frequency_hz.*3"),
        (lambda: refine(None, np.zeros((4, 3)), None, None, 1.0, proposal_hz=0), "proposal_hz"),
    ],
)
def test_bad_frequencies_are_named(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_old_config_without_the_field_loads_with_the_defaults():
    record = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())
    old = json.loads(json.dumps(record["model"]))
    for part in ("ctrl", "dp"):
        old[part].pop("frequency_hz", None)
    cfg = ModelConfig.from_json(old)
    assert (cfg.ctrl.frequency_hz, cfg.ctrl.steps) == (2, 4)
    assert (cfg.dp.frequency_hz, cfg.dp.horizon) == (10, 10)
    assert cfg == ModelConfig.from_json(record["model"])
    written = cfg.to_json()
    assert (written["ctrl"]["frequency_hz"], written["dp"]["frequency_hz"]) == (2, 10)
    other = ModelConfig.sized(32, 16, ctrl_hz=10, dp_hz=2)
    assert ModelConfig.from_json(json.loads(json.dumps(other.to_json()))) == other
    # a training state saved before the fields existed still resumes
    assert "ctrl_hz" not in _resume_config(TrainConfig())
    assert _resume_config(TrainConfig(ctrl_hz=10))["ctrl_hz"] == 10


def test_shipped_checkpoint_drives_as_before(scene, monkeypatch):
    """The default path equals the pre-frequency formula: 2 Hz C held 5 steps, 10 Hz proposals."""
    observation, context = scene
    plain, named = make_policy("hydranext"), make_policy(f"hydranext@ckpt={DEFAULT_CHECKPOINT}")
    outs = []
    for policy in (plain, named):
        policy.reset(context)
        outs.append(policy.act(observation, context))
    assert outs[0].control == outs[1].control and "fallback" not in outs[0].info
    last = plain.last
    assert last.ctrl_seq.shape == (4, 3) and last.proposals.shape == (10, 10, 3)
    assert last.refinement.ctrl_rollout.shape == (21, 4)
    again = refine(
        last.trajectory,
        last.ctrl_seq,
        last.proposals,
        last.pid_control,
        float(observation.ego_state[3]),
        plain.refinement,
    )
    assert again.control == last.control and (again.i, again.j) == (
        last.refinement.i,
        last.refinement.j,
    )
    sha = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())["weights_sha256"]
    named_version = policy_version(f"hydranext@ckpt={DEFAULT_CHECKPOINT}")
    assert named_version == policy_version("hydranext")  # the same checkpoint and config
    assert policy_version("traj+pid").startswith(sha + "+model-")


# ----------------------------------------------------------------------------- hold
def test_hold_expansion_is_exact():
    rng = np.random.default_rng(0)
    seqs = np.column_stack([rng.integers(0, 2, 24), rng.random(24), rng.uniform(-1, 1, 24)])
    seqs = seqs.reshape(6, 4, 3)
    np.testing.assert_array_equal(to_policy_rate(seqs, 2), np.repeat(seqs, 5, axis=1))
    np.testing.assert_array_equal(to_policy_rate(seqs[0], 2), np.repeat(seqs[0], 5, axis=0))
    np.testing.assert_array_equal(hold_controls(seqs[0]), np.repeat(seqs[0], 5, axis=0))
    assert to_policy_rate(seqs, 10) is seqs  # 10 Hz: used as it is
    traj = np.column_stack([np.arange(1, 7) * 4.0, np.zeros(6)])
    result = refine(traj, seqs[0, :4], seqs, [0.0, 0.3, 0.0], 8.0, proposal_hz=2, ctrl_hz=10)
    (expected,) = rollout_batch([np.repeat(seqs, 5, axis=1)], 8.0)
    np.testing.assert_array_equal(result.proposal_rollouts, expected)
    assert result.ctrl_rollout.shape == (5, 4)  # four 10 Hz tuples, not held
    np.testing.assert_array_equal(result.candidates["ctrl"], seqs[0, 0])


# ----------------------------------------------------------------------------- trained
@pytest.mark.parametrize("key", list(RATES))
def test_trained_checkpoint_holds_its_rates_and_shapes(key, checkpoints, scene):
    ctrl_hz, dp_hz = RATES[key]
    steps, horizon = {2: 4, 10: 10}[ctrl_hz], {2: 4, 10: 10}[dp_hz]
    state, record = load_checkpoint(checkpoints[key])
    assert record["model"]["ctrl"]["frequency_hz"] == ctrl_hz
    assert record["model"]["dp"]["frequency_hz"] == dp_hz
    assert (record["train"]["ctrl_hz"], record["train"]["dp_hz"]) == (ctrl_hz, dp_hz)
    assert state["pi_ctrl.queries"].shape == (steps, 32)
    assert state["pi_dp.pos"].shape == (horizon, 32)
    model, _ = load_model(checkpoints[key])
    with torch.no_grad():
        tokens = model.encoder(observation_batch(scene[0]))
        decoded = model.pi_ctrl.decode(model.pi_ctrl(*tokens))
        actions = model.pi_dp.sample(*tokens, num_proposals=3)
    assert decoded["controls"].shape == (1, steps, 3)
    assert actions.shape == (1, 3, horizon, 2)


@pytest.mark.parametrize("key", list(RATES))
def test_ckpt_variant_drives_a_closed_loop_episode(key, checkpoints, short_episodes):
    torch.set_num_threads(1)
    ctrl_hz, dp_hz = RATES[key]
    name = f"hydranext@ckpt={checkpoints[key]}"
    policy = make_policy(name)
    assert policy.model.config.ctrl.frequency_hz == ctrl_hz
    result = run_episode(policy, SCENARIO, 100_000)
    controls = result.trace.controls
    assert controls.shape[0] >= 5 and np.isfinite(controls).all()
    last = policy.last
    assert last is not None and last.refinement is not None, last.fallbacks
    n, ctrl_len, dp_len = last.proposals.shape[0], {2: 4, 10: 10}[ctrl_hz], {2: 20, 10: 10}[dp_hz]
    assert last.ctrl_seq.shape == (ctrl_len, 3)
    assert last.proposals.shape == (n, dp_len, 3)  # 10 Hz controls
    assert last.refinement.proposal_rollouts.shape == (n, dp_len + 1, 4)
    assert last.refinement.ctrl_rollout.shape == (ctrl_len * hold_steps(ctrl_hz) + 1, 4)
    sha = load_checkpoint(checkpoints[key])[1]["weights_sha256"]
    assert policy_version(name).startswith(sha) and policy_version(name) != policy_version(
        "hydranext"
    )


# ----------------------------------------------------------------------------- CLI
def test_train_options_reach_the_config(monkeypatch, tmp_path):
    args = build_parser().parse_args(["train", "--ctrl-hz", "10", "--dp-hz", "2"])
    assert (args.ctrl_hz, args.dp_hz) == (10, 2)
    defaults = config_from_args(build_parser().parse_args(["train"]))
    assert defaults == TrainConfig()  # an option left out keeps TrainConfig's default
    short = config_from_args(build_parser().parse_args(["train", "--steps", "10"]))
    assert (short.log_every, short.eval_every, short.checkpoint_every) == (10, 10, 10)
    seen = {}

    def fake_train(data, out, config):
        seen["cfg"] = config
        return out

    monkeypatch.setattr("learned.train.train", fake_train)
    assert main(["train", "--out", str(tmp_path), "--ctrl-hz", "10", "--dp-hz", "2"]) == 0
    assert (seen["cfg"].ctrl_hz, seen["cfg"].dp_hz) == (10, 2)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--dp-hz", "5"])


def test_frequency_study_checks_its_checkpoints(checkpoints, tmp_path):
    fast, slow = str(checkpoints["10-10"]), str(checkpoints["2-2"])
    with pytest.raises(ValueError, match="three directories"):
        frequency_study(f"{slow},{fast}")
    missing = str(tmp_path / "freq-2-2")
    with pytest.raises(ValueError, match=r"hydranext train .*--ctrl-hz 2 --dp-hz 2"):
        frequency_study(f"{missing},{DEFAULT_CHECKPOINT},{fast}")
    with pytest.raises(ValueError, match="slot is 2/2 Hz"):
        frequency_study(f"{fast},{DEFAULT_CHECKPOINT},{slow}")
    with pytest.raises(ValueError, match="hydranext train --data data/train --out"):
        make_policy(f"hydranext@ckpt={missing}")
    policies, notes = frequency_study(f"{slow},{DEFAULT_CHECKPOINT},{fast}")
    assert policies == [f"hydranext@ckpt={p}" for p in (slow, DEFAULT_CHECKPOINT, fast)]
    assert any("different data" in note for note in notes)


def test_ablate_frequency_runs_the_three_checkpoints(checkpoints, tmp_path, short_episodes):
    fast, slow = str(checkpoints["10-10"]), str(checkpoints["2-2"])
    out = tmp_path / "ablate"
    argv = ["ablate", "frequency", "--scenarios", SCENARIO, "--episodes", "1", "--workers", "1"]
    argv += ["--checkpoints", f"{slow},{DEFAULT_CHECKPOINT},{fast}", "--out", str(out)]
    assert main(argv) == 0
    results = json.loads((out / "frequency" / "results.json").read_text())
    assert len(results["policies"]) == 3
    assert main(["ablate", "tau", "--checkpoints", slow]) == 2


def test_training_targets_follow_the_frequency():
    batch = {"ctrl": torch.rand(3, 4, 3), "ctrl_seq": torch.rand(3, 10, 3)}
    slow_ctrl, fast_ctrl = ControlDecoderConfig(), ControlDecoderConfig(frequency_hz=10)
    assert torch.equal(expert_sequence(batch, slow_ctrl), batch["ctrl"])
    assert torch.equal(expert_sequence(batch, fast_ctrl), batch["ctrl_seq"])
    slow_dp = DiffusionPolicyConfig(frequency_hz=2)
    assert torch.equal(expert_sequence(batch, slow_dp), batch["ctrl"])
    # ``dataclasses.replace`` keeps an explicit horizon: 10 tuples at 2 Hz is more than the data
    too_long = dataclasses.replace(DiffusionPolicyConfig(), frequency_hz=2)
    assert too_long.horizon == 10
    with pytest.raises(ValueError, match="'ctrl'.*10 tuples at 2 Hz"):
        expert_sequence(batch, too_long)
