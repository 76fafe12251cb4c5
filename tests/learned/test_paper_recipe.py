"""The paper's training recipe: its settings, the CLI that selects it, and its two new parts
(the ego status of speed and command, the throttle loss over every step)."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as nnf

from hydranext.cli import build_parser
from hydranext.commands.train import config_from_args
from learned.checkpoint import load_model
from learned.encoder import PAPER_EGO_FEATURES
from learned.losses import LossWeights, control_loss
from learned.pi_ctrl import ControlDecoderConfig, control_targets
from learned.train import TrainConfig, train
from tests.learned.test_train import tiny_config


def test_the_paper_recipe_holds_the_papers_training_settings() -> None:
    paper = TrainConfig.from_recipe("paper")
    assert paper.vocab_size == 4096 and paper.stop_anchors is False
    assert paper.metrics == ("no_collision", "lane_keeping", "progress")
    assert paper.progress_reference == "expert" and paper.ego_status == "paper"
    weights = paper.losses
    assert weights.throttle_all_steps is True
    assert (weights.imi, weights.col, weights.lane, weights.progress) == (1.0, 1.0, 1.0, 1.0)
    assert (weights.brake, weights.throttle, weights.steer, weights.dp) == (1.0, 1.0, 1.0, 1.0)
    assert TrainConfig.from_recipe("release") == TrainConfig()
    assert TrainConfig.from_recipe("paper", vocab_size=512).vocab_size == 512
    with pytest.raises(ValueError, match="'nips'"):
        TrainConfig.from_recipe("nips")


def test_the_command_line_takes_the_recipe_and_options_override_it() -> None:
    parse = build_parser().parse_args
    paper = config_from_args(parse(["train", "--recipe", "paper", "--steps", "10"]))
    assert paper.vocab_size == 4096 and paper.steps == 10 and paper.ego_status == "paper"
    mixed = config_from_args(parse(["train", "--recipe", "paper", "--ego-status", "status"]))
    assert mixed.ego_status == "status" and mixed.losses.throttle_all_steps
    assert config_from_args(parse(["train"])).losses == LossWeights()
    with pytest.raises(SystemExit):
        parse(["train", "--recipe", "nips"])


def test_throttle_loss_over_every_step_or_only_where_the_expert_does_not_brake() -> None:
    cfg = ControlDecoderConfig()
    gen = torch.Generator().manual_seed(0)
    batch, steps = 6, cfg.steps
    outputs = {
        "brake": torch.randn(batch, steps, generator=gen),
        "throttle": torch.randn(batch, steps, len(cfg.throttle_bins), generator=gen),
        "steer": torch.randn(batch, steps, len(cfg.steer_bins), generator=gen),
    }
    ctrl = torch.zeros(batch, steps, 3)
    ctrl[..., 1] = torch.rand(batch, steps, generator=gen)
    ctrl[:3, :, 0] = 1.0  # the expert brakes in half the samples
    targets = control_targets(ctrl, cfg)
    ce = nnf.cross_entropy(
        outputs["throttle"].flatten(0, 1), targets["throttle_idx"].flatten(), reduction="none"
    ).view(batch, steps)
    assert targets["brake"][:3].all() and not targets["brake"][3:].any()
    _, release = control_loss(outputs, ctrl, cfg, LossWeights())
    _, paper = control_loss(outputs, ctrl, cfg, LossWeights(throttle_all_steps=True))
    torch.testing.assert_close(release["throttle"], ce[3:].mean())
    torch.testing.assert_close(paper["throttle"], ce.mean())
    torch.testing.assert_close(release["steer"], paper["steer"])
    with pytest.raises(ValueError, match="throttle_all_steps"):
        LossWeights(throttle_all_steps=1)


def test_a_checkpoint_of_the_papers_ego_status_reads_speed_and_command(collection, tmp_path):
    data, _ = collection
    cfg = tiny_config(
        "paper", steps=2, vocab_size=16, log_every=2, eval_every=2, checkpoint_every=2
    )
    out = train(data, tmp_path / "paper", cfg, progress=False)
    record = json.loads((out / "config.json").read_text())
    assert record["train"]["losses"]["throttle_all_steps"] is True
    model, _ = load_model(out)
    assert tuple(model.config.encoder.ego_features) == PAPER_EGO_FEATURES
    assert model.config.traj.metrics == ("no_collision", "lane_keeping", "progress")
