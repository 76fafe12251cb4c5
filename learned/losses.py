"""Training losses of the three branches (Hydra-NeXt supplementary, section "Details on Training").

Each function returns ``(total, components)``: the weighted scalar to back-propagate and a dict
of the unweighted scalar terms, detached, for logging. Terms are means over the batch (and over
anchors, steps or action entries where those apply).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as nnf
from torch import Tensor

from learned.encoder import check_shape
from learned.pi_ctrl import ControlDecoderConfig, control_targets
from learned.pi_dp import DiffusionPolicy, DiffusionPolicyConfig, encode_actions
from learned.pi_traj import METRIC_HEADS
from learned.schema import TRAJ_STEPS

try:  # torchvision is optional; the fallback below is the same formula
    from torchvision.ops import sigmoid_focal_loss as _tv_sigmoid_focal_loss
except ImportError:  # pragma: no cover - depends on the environment
    _tv_sigmoid_focal_loss = None

METRIC_WEIGHT = {
    "no_collision": "col",
    "lane_keeping": "lane",
    "progress": "progress",
    "speed_limit": "speed",
    "right_of_way": "right_of_way",
}
"""Metric head -> its field of :class:`LossWeights` (and its key in the components)."""


@dataclass(frozen=True)
class LossWeights:
    """Loss weights and constants (Hydra-NeXt release values).

    Parameters
    ----------
    imi, col, lane, progress, speed, right_of_way : float
        Imitation and metric-distillation weights of pi_traj (``speed``: the speed-limit head).
    brake, throttle, steer : float
        pi_ctrl weights.
    dp : float
        pi_dp weight.
    imitation_temperature : float
        Soft imitation target ``softmax(-sum (anchor - gt)^2 / imitation_temperature)``.
    focal_alpha, focal_gamma : float
        Sigmoid focal loss of the brake.
    throttle_all_steps : bool
        Average the throttle cross-entropy over every step, as the paper's
        ``L_throttle = sum_t CE`` does; by default it skips the steps where the expert brakes
        (the release's choice: the brake head decides those steps).
    """

    imi: float = 1.0
    col: float = 2.0
    lane: float = 1.0
    progress: float = 1.0
    speed: float = 1.0
    right_of_way: float = 1.0
    brake: float = 5.0
    throttle: float = 1.0
    steer: float = 1.0
    dp: float = 1.0
    imitation_temperature: float = 0.5
    focal_alpha: float = 0.728
    focal_gamma: float = 2.0
    throttle_all_steps: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.throttle_all_steps, bool):
            raise ValueError(f"throttle_all_steps must be a bool, got {self.throttle_all_steps!r}")
        for name, value in asdict(self).items():
            if name == "throttle_all_steps":
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"loss weight {name} must be finite and >= 0, got {value!r}")
        if self.imitation_temperature <= 0:
            raise ValueError(
                f"imitation_temperature must be positive, got {self.imitation_temperature!r}"
            )
        if not 0 <= self.focal_alpha <= 1:
            raise ValueError(f"focal_alpha must lie in [0, 1], got {self.focal_alpha!r}")


def expert_sequence(
    batch: Mapping[str, Tensor], cfg: ControlDecoderConfig | DiffusionPolicyConfig
) -> Tensor:
    """Return the expert's control tuples a branch trains on, at its ``frequency_hz``.

    pi_ctrl's ``steps`` or pi_dp's ``horizon`` first tuples of ``cfg.target_field``: ``ctrl``
    (2 Hz, 4 tuples over 0 .. 1.5 s) or ``ctrl_seq`` (10 Hz, 10 tuples over 0 .. 0.9 s).

    Parameters
    ----------
    batch : mapping of str to Tensor
        A training batch holding the field, each (B, K, 3).
    cfg : ControlDecoderConfig or DiffusionPolicyConfig
        The branch's configuration.

    Returns
    -------
    Tensor, shape (B, steps, 3)

    Raises
    ------
    ValueError
        If the field is missing or holds fewer tuples than the branch predicts.
    """
    steps = cfg.steps if isinstance(cfg, ControlDecoderConfig) else cfg.horizon
    name = cfg.target_field
    if name not in batch:
        raise ValueError(f"batch has no field {name!r} ({cfg.frequency_hz} Hz targets)")
    seq = batch[name]
    if seq.dim() != 3 or seq.shape[1] < steps or seq.shape[2] != 3:
        raise ValueError(
            f"field {name!r} has shape {tuple(seq.shape)}: fewer than the {steps} tuples at "
            f"{cfg.frequency_hz} Hz the branch predicts, or not (B, K, 3)"
        )
    return seq[:, :steps]


def sigmoid_focal_loss(
    logits: Tensor, targets: Tensor, alpha: float = 0.728, gamma: float = 2.0
) -> Tensor:
    """Elementwise sigmoid focal loss (Lin et al. 2017), as torchvision defines it.

    ``alpha_t (1 - p_t)^gamma BCE(logits, targets)`` with ``p_t = p`` for positives and
    ``1 - p`` for negatives, ``alpha_t = alpha`` for positives and ``1 - alpha`` for negatives.
    Uses ``torchvision.ops.sigmoid_focal_loss`` when torchvision is installed.

    Parameters
    ----------
    logits, targets : Tensor
        Same shape; targets in [0, 1].
    alpha, gamma : float

    Returns
    -------
    Tensor
        Unreduced loss, the shape of ``logits``.
    """
    if _tv_sigmoid_focal_loss is not None:
        return _tv_sigmoid_focal_loss(logits, targets, alpha=alpha, gamma=gamma, reduction="none")
    p = torch.sigmoid(logits)
    ce = nnf.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss


def imitation_target(anchors: Tensor, traj_xy: Tensor, temperature: float = 0.5) -> Tensor:
    """Soft imitation target over the vocabulary.

    Parameters
    ----------
    anchors : Tensor, shape (V, 6, 2)
    traj_xy : Tensor, shape (B, 6, 2)
        Expert waypoints (ego frame).
    temperature : float

    Returns
    -------
    Tensor, shape (B, V)
        ``softmax(-sum_{waypoints, xy} (anchor - gt)^2 / temperature)``.
    """
    d2 = (anchors[None] - traj_xy[:, None]).square().sum(dim=(-1, -2))
    return torch.softmax(-d2 / temperature, dim=-1)


def trajectory_loss(
    outputs: Mapping[str, Tensor],
    anchors: Tensor,
    traj_xy: Tensor,
    labels: Mapping[str, Tensor] | None,
    weights: LossWeights | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Loss of pi_traj: soft-target imitation plus metric distillation.

    Parameters
    ----------
    outputs : mapping of str to Tensor
        ``TrajectoryDecoder`` logits, each (B, V).
    anchors : Tensor, shape (V, 6, 2)
        The decoder's vocabulary.
    traj_xy : Tensor, shape (B, 6, 2) or (B, 6, 3)
        Expert trajectory; a third (yaw) column is ignored.
    labels : mapping of str to Tensor, or None
        Per-anchor metric labels in [0, 1], (B, V), keyed by metric head; every head present
        in ``outputs`` needs its label. None skips distillation.
    weights : LossWeights, optional

    Returns
    -------
    total : Tensor
        ``imi * L_imi + col * L_col + lane * L_lane + progress * L_progress
        + speed * L_speed`` (the metric terms of the heads present).
    components : dict of str to Tensor
        ``imi`` and, with labels, ``col``, ``lane``, ``progress``, ``speed`` (unweighted,
        detached; only the heads present).
    """
    w = weights if weights is not None else LossWeights()
    logits = outputs["imitation"]
    v = anchors.shape[0]
    check_shape("anchors", anchors, (v, TRAJ_STEPS, 2))
    check_shape("imitation logits", logits, (None, v))
    b = logits.shape[0]
    check_shape("traj_xy", traj_xy, (b, TRAJ_STEPS, None))
    if traj_xy.shape[-1] not in (2, 3):
        raise ValueError(f"traj_xy has shape {tuple(traj_xy.shape)}, expected (B, 6, 2 or 3)")
    target = imitation_target(anchors, traj_xy[..., :2], w.imitation_temperature)
    imi = -(target * nnf.log_softmax(logits, dim=-1)).sum(dim=-1).mean()
    total = w.imi * imi
    parts = {"imi": imi.detach()}
    if labels is not None:
        metrics = [m for m in METRIC_HEADS if m in outputs]
        missing = [m for m in metrics if m not in labels]
        if missing:
            raise ValueError(f"trajectory_loss: labels miss {missing}")
        for name in metrics:
            check_shape(f"labels[{name!r}]", labels[name], (b, v))
            term = nnf.binary_cross_entropy_with_logits(
                outputs[name], labels[name].to(outputs[name].dtype)
            )
            key = METRIC_WEIGHT[name]
            total = total + getattr(w, key) * term
            parts[key] = term.detach()
    return total, parts


def control_loss(
    outputs: Mapping[str, Tensor],
    ctrl: Tensor,
    cfg: ControlDecoderConfig,
    weights: LossWeights | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Loss of pi_ctrl: focal loss on brake, cross-entropy on the throttle and steer bins.

    Parameters
    ----------
    outputs : mapping of str to Tensor
        ``ControlDecoder`` logits: ``brake`` (B, S), ``throttle`` (B, S, nt), ``steer``
        (B, S, ns).
    ctrl : Tensor, shape (B, S, 3)
        Expert (brake, throttle, steer) per step, at ``cfg.frequency_hz`` (see
        :func:`expert_sequence`).
    cfg : ControlDecoderConfig
        The decoder's bins and steps.
    weights : LossWeights, optional

    Returns
    -------
    total : Tensor
        ``brake * L_brake + throttle * L_throttle + steer * L_steer``. The throttle term is
        averaged over the steps where the expert does not brake (0 if it brakes everywhere),
        or over every step with ``weights.throttle_all_steps``.
    components : dict of str to Tensor
        ``brake``, ``throttle``, ``steer`` (unweighted, detached).
    """
    w = weights if weights is not None else LossWeights()
    b = ctrl.shape[0]
    check_shape("brake logits", outputs["brake"], (b, cfg.steps))
    check_shape("throttle logits", outputs["throttle"], (b, cfg.steps, len(cfg.throttle_bins)))
    check_shape("steer logits", outputs["steer"], (b, cfg.steps, len(cfg.steer_bins)))
    tgt = control_targets(ctrl, cfg)
    brake = sigmoid_focal_loss(
        outputs["brake"], tgt["brake"].to(outputs["brake"].dtype), w.focal_alpha, w.focal_gamma
    ).mean()
    moving = tgt["brake"] < 0.5
    if w.throttle_all_steps:
        moving = torch.ones_like(moving)
    throttle_ce = nnf.cross_entropy(
        outputs["throttle"].flatten(0, 1), tgt["throttle_idx"].flatten(), reduction="none"
    )
    throttle = (throttle_ce * moving.flatten()).sum() / moving.sum().clamp(min=1)
    steer = nnf.cross_entropy(outputs["steer"].flatten(0, 1), tgt["steer_idx"].flatten())
    total = w.brake * brake + w.throttle * throttle + w.steer * steer
    return total, {"brake": brake.detach(), "throttle": throttle.detach(), "steer": steer.detach()}


def diffusion_loss(
    model: DiffusionPolicy,
    tokens: Tensor,
    pad: Tensor,
    ego_tok: Tensor,
    ctrl_seq: Tensor,
    generator: torch.Generator | None = None,
    weights: LossWeights | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Denoising loss of pi_dp: MSE between the model output and its target.

    A time step ``t`` uniform in [0, num_train_timesteps) and Gaussian noise are drawn per
    sample; ``model.noise_scheduler.add_noise`` noises the encoded expert actions. The target is
    the noise (``prediction_type="epsilon"``), the clean actions (``"sample"``) or the velocity
    (``"v_prediction"``).

    Parameters
    ----------
    model : DiffusionPolicy
    tokens : Tensor, shape (B, T, d)
    pad : Tensor of bool, shape (B, T)
        True marks padding.
    ego_tok : Tensor, shape (B, d)
    ctrl_seq : Tensor, shape (B, horizon, 3)
        Expert control tuples at the policy's ``frequency_hz`` (10 Hz by default; see
        :func:`expert_sequence`).
    generator : torch.Generator, optional
        Source of ``t`` and the noise.
    weights : LossWeights, optional

    Returns
    -------
    total : Tensor
        ``dp * L_dp``.
    components : dict of str to Tensor
        ``dp`` (unweighted, detached).
    """
    w = weights if weights is not None else LossWeights()
    c = model.cfg
    check_shape("ctrl_seq", ctrl_seq, (tokens.shape[0], c.horizon, 3))
    actions = encode_actions(ctrl_seq)
    b = actions.shape[0]
    gen_device = generator.device if generator is not None else actions.device
    t = torch.randint(0, c.num_train_timesteps, (b,), generator=generator, device=gen_device)
    noise = torch.randn(actions.shape, generator=generator, device=gen_device, dtype=actions.dtype)
    t, noise = t.to(actions.device), noise.to(actions.device)
    noisy = model.noise_scheduler.add_noise(actions, noise, t)
    pred = model(noisy, t, tokens, pad, ego_tok)
    if c.prediction_type == "epsilon":
        target = noise
    elif c.prediction_type == "sample":
        target = actions
    else:
        target = model.noise_scheduler.get_velocity(actions, noise, t)
    mse = nnf.mse_loss(pred, target)
    return w.dp * mse, {"dp": mse.detach()}
