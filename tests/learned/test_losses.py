"""Losses of pi_traj, pi_ctrl and pi_dp: hand computations and learning on a fixed batch."""

from __future__ import annotations

import math

import pytest
import torch

from learned.encoder import SceneEncoder, SceneEncoderConfig
from learned.losses import (
    LossWeights,
    control_loss,
    diffusion_loss,
    imitation_target,
    sigmoid_focal_loss,
    trajectory_loss,
)
from learned.pi_ctrl import ControlDecoder, ControlDecoderConfig
from learned.pi_dp import DiffusionPolicy, DiffusionPolicyConfig, encode_actions
from learned.pi_traj import METRIC_HEADS, TrajectoryDecoder, TrajectoryDecoderConfig
from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES

D = 16


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models: intra-op threads only add synchronisation (20x slower on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_batch(b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "ego": torch.randn(b, len(EGO_FEATURES), generator=g),
        "agents": torch.randn(b, 16, len(AGENT_FEATURES), generator=g),
        "agent_mask": torch.rand(b, 16, generator=g) < 0.5,
        "lanes": torch.randn(b, 10, 20, len(LANE_FEATURES), generator=g),
        "lane_mask": torch.rand(b, 10, 20, generator=g) < 0.7,
        "route": torch.randn(b, 10, 2, generator=g),
    }


def tiny_encoder() -> SceneEncoder:
    return SceneEncoder(SceneEncoderConfig(d_model=D, heads=2, layers=1, lane_hidden=8))


# ------------------------------------------------------------------ hand computations
def test_imitation_target_matches_hand_computation():
    anchors = torch.zeros(3, 6, 2)
    anchors[1, :, 0] = 0.5  # every x off by 0.5 -> squared distance 6 * 0.25 = 1.5
    anchors[2, 0, 1] = 1.0  # one y off by 1 -> squared distance 1
    gt = torch.zeros(1, 6, 2)
    target = imitation_target(anchors, gt, temperature=0.5)
    logits = [0.0, -1.5 / 0.5, -1.0 / 0.5]
    z = sum(math.exp(v) for v in logits)
    expected = torch.tensor([[math.exp(v) / z for v in logits]])
    torch.testing.assert_close(target, expected)


def test_trajectory_loss_terms():
    g = torch.Generator().manual_seed(0)
    anchors = torch.randn(5, 6, 2, generator=g)
    traj = torch.randn(2, 6, 3, generator=g)  # yaw column ignored
    outputs = {k: torch.randn(2, 5, generator=g) for k in ("imitation", *METRIC_HEADS)}
    labels = {k: (torch.rand(2, 5, generator=g) > 0.5).float() for k in METRIC_HEADS}
    w = LossWeights()
    total, parts = trajectory_loss(outputs, anchors, traj, labels, w)
    y = imitation_target(anchors, traj[..., :2])
    imi = -(y * torch.log_softmax(outputs["imitation"], -1)).sum(-1).mean()
    torch.testing.assert_close(parts["imi"], imi)
    # BCE by hand for the collision head
    p = torch.sigmoid(outputs["no_collision"])
    lab = labels["no_collision"]
    bce = -(lab * torch.log(p) + (1 - lab) * torch.log(1 - p)).mean()
    torch.testing.assert_close(parts["col"], bce)
    expected = w.imi * imi + w.col * parts["col"] + w.lane * parts["lane"]
    expected = expected + w.progress * parts["progress"] + w.speed * parts["speed"]
    expected = expected + w.right_of_way * parts["right_of_way"]
    torch.testing.assert_close(total, expected)
    # a decoder with the legacy heads only needs (and uses) their labels
    legacy = {k: outputs[k] for k in ("imitation", *METRIC_HEADS[:3])}
    legacy_labels = {k: labels[k] for k in METRIC_HEADS[:3]}
    total3, parts3 = trajectory_loss(legacy, anchors, traj, legacy_labels, w)
    assert "speed" not in parts3
    only3 = expected - w.speed * parts["speed"] - w.right_of_way * parts["right_of_way"]
    torch.testing.assert_close(total3, only3)
    # without labels only the imitation term
    total2, parts2 = trajectory_loss(outputs, anchors, traj, None, w)
    assert set(parts2) == {"imi"}
    torch.testing.assert_close(total2, imi)
    with pytest.raises(ValueError, match="progress"):
        trajectory_loss(outputs, anchors, traj, {k: labels[k] for k in METRIC_HEADS[:2]}, w)
    with pytest.raises(ValueError, match="traj_xy"):
        trajectory_loss(outputs, anchors, traj[:, :4], None, w)


def test_focal_loss_matches_hand_formula():
    logits = torch.tensor([2.0, -1.0, 0.3, -0.7])
    targets = torch.tensor([1.0, 1.0, 0.0, 0.0])
    alpha, gamma = 0.728, 2.0
    expected = []
    for x, t in zip(logits.tolist(), targets.tolist(), strict=True):
        p = 1 / (1 + math.exp(-x))
        if t == 1.0:
            expected.append(-alpha * (1 - p) ** gamma * math.log(p))
        else:
            expected.append(-(1 - alpha) * p**gamma * math.log(1 - p))
    out = sigmoid_focal_loss(logits, targets, alpha, gamma)
    torch.testing.assert_close(out, torch.tensor(expected))


def test_control_loss_terms_and_brake_mask():
    cfg = ControlDecoderConfig(d_model=D, heads=2, layers=1)
    g = torch.Generator().manual_seed(1)
    outputs = {
        "brake": torch.randn(2, 4, generator=g),
        "throttle": torch.randn(2, 4, len(cfg.throttle_bins), generator=g),
        "steer": torch.randn(2, 4, len(cfg.steer_bins), generator=g),
    }
    ctrl = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.1], [0.0, 0.3, -0.2], [1.0, 0.0, 0.0]])
    ctrl = ctrl.expand(2, 4, 3)
    w = LossWeights()
    total, parts = control_loss(outputs, ctrl, cfg, w)
    moving = torch.tensor([False, True, True, False])
    ce = torch.nn.functional.cross_entropy
    th = ce(outputs["throttle"][:, moving].flatten(0, 1), torch.tensor([2, 1]).repeat(2))
    torch.testing.assert_close(parts["throttle"], th)
    brake = sigmoid_focal_loss(outputs["brake"], ctrl[..., 0], 0.728, 2.0).mean()
    torch.testing.assert_close(parts["brake"], brake)
    torch.testing.assert_close(total, 5 * brake + th + parts["steer"])
    # braking everywhere: no throttle term
    all_brake = torch.tensor([1.0, 0.0, 0.0]).expand(2, 4, 3)
    _, parts = control_loss(outputs, all_brake, cfg, w)
    assert parts["throttle"].item() == 0.0


def test_loss_weights_validation():
    with pytest.raises(ValueError, match="brake"):
        LossWeights(brake=-1.0)
    with pytest.raises(ValueError, match="imitation_temperature"):
        LossWeights(imitation_temperature=0.0)


# ------------------------------------------------------------------ learning on a fixed batch
def fit(params, loss_fn, steps: int = 40, lr: float = 3e-3) -> tuple[float, float]:
    opt = torch.optim.Adam(params, lr=lr)
    first = last = None
    for _ in range(steps):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
        last = loss.item()
    return first, last


def test_trajectory_branch_learns():
    torch.manual_seed(0)
    enc = tiny_encoder()
    v = 32
    anchors = torch.randn(v, 6, 2) * 3
    dec = TrajectoryDecoder(TrajectoryDecoderConfig(d_model=D, heads=2, vocab_size=v), anchors)
    batch = make_batch()
    traj = anchors[torch.tensor([0, 5, 9, 20])] + 0.1 * torch.randn(4, 6, 2)
    labels = {k: (torch.rand(4, v) > 0.5).float() for k in METRIC_HEADS}

    def loss():
        return trajectory_loss(dec(*enc(batch)), dec.anchors, traj, labels)[0]

    first, last = fit([*enc.parameters(), *dec.parameters()], loss)
    assert last < 0.7 * first


def test_control_branch_learns():
    torch.manual_seed(0)
    enc = tiny_encoder()
    dec = ControlDecoder(ControlDecoderConfig(d_model=D, heads=2, layers=1))
    batch = make_batch()
    g = torch.Generator().manual_seed(3)
    ctrl = torch.stack(
        [
            (torch.rand(4, 4, generator=g) > 0.6).float(),
            torch.rand(4, 4, generator=g),
            torch.rand(4, 4, generator=g) * 2 - 1,
        ],
        dim=-1,
    )

    def loss():
        return control_loss(dec(*enc(batch)), ctrl, dec.cfg)[0]

    first, last = fit([*enc.parameters(), *dec.parameters()], loss)
    assert last < 0.7 * first


def test_diffusion_branch_learns():
    torch.manual_seed(0)
    enc = tiny_encoder()
    dp = DiffusionPolicy(DiffusionPolicyConfig(d_model=D, heads=2))
    batch = make_batch()
    g0 = torch.Generator().manual_seed(5)
    ctrl_seq = torch.stack(
        [
            torch.zeros(4, 10),
            torch.linspace(0, 1, 10).expand(4, 10),
            (torch.rand(4, 1, generator=g0) - 0.5).expand(4, 10),
        ],
        dim=-1,
    )

    def loss():
        scene = enc(batch)  # the same t and noise every step: a fixed objective
        return diffusion_loss(dp, *scene, ctrl_seq, torch.Generator().manual_seed(0))[0]

    first, last = fit([*enc.parameters(), *dp.parameters()], loss, steps=50)
    assert last < 0.7 * first


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_diffusion_loss_target(prediction_type):
    """With a model that returns the target exactly, the loss is zero."""
    torch.manual_seed(0)
    dp = DiffusionPolicy(DiffusionPolicyConfig(d_model=D, heads=2, prediction_type=prediction_type))
    tokens, pad, ego = torch.randn(3, 5, D), torch.zeros(3, 5, dtype=torch.bool), torch.randn(3, D)
    ctrl_seq = torch.rand(3, 10, 3)

    def fake_forward(noisy, t, *_):
        g = torch.Generator().manual_seed(11)
        tt = torch.randint(0, 100, (3,), generator=g)
        noise = torch.randn(noisy.shape, generator=g)
        torch.testing.assert_close(t, tt)
        x0 = encode_actions(ctrl_seq)
        if prediction_type == "epsilon":
            return noise
        if prediction_type == "sample":
            return x0
        return dp.noise_scheduler.get_velocity(x0, noise, tt)

    dp.forward = fake_forward  # type: ignore[method-assign]
    total, parts = diffusion_loss(dp, tokens, pad, ego, ctrl_seq, torch.Generator().manual_seed(11))
    assert total.item() == pytest.approx(0.0, abs=1e-10)
    assert set(parts) == {"dp"}
