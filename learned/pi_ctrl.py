"""pi_ctrl: the control decoder of Hydra-NeXt, classifying control tuples at 2 Hz (or 10 Hz).

``steps`` learned control queries (plus the ego token) go through transformer decoder layers:
self-attention among the queries, cross-attention to the environment tokens. Per step, three
MLP heads give a brake logit, throttle-bin logits and steer-bin logits.

The rate of the decoded sequence is ``frequency_hz`` (:data:`FREQUENCIES_HZ`): 2 Hz by default
(4 queries 0.5 s apart, trained on the sample field ``ctrl``), or 10 Hz (10 queries 0.1 s apart,
trained on ``ctrl_seq``: 1 s), the paper's frequency ablation. :data:`SEQUENCE_FIELDS` and
:data:`SEQUENCE_STEPS` say which field holds the expert tuples at each rate and how many; the
diffusion policy uses the same tables.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from learned.encoder import (
    check_dropout,
    check_heads,
    check_positive_int,
    check_scene,
    check_shape,
    keep_mask,
    mlp,
)
from learned.schema import CTRL_STEPS, DP_STEPS, POLICY_DT

DEFAULT_STEER_BINS = (
    -1.0,
    -0.85,
    -0.7,
    -0.5,
    -0.3,
    -0.2,
    -0.1,
    0.0,
    0.1,
    0.2,
    0.3,
    0.5,
    0.7,
    0.85,
    1.0,
)
"""The release's steer bins made symmetric, extended to full lock.

The release stops at 0.7, but our tuple's steer is a fraction of a speed-dependent wheel-angle
budget and the expert turns at full lock in the roundabout (6 % of its samples there, 1 % of all
of them beyond 0.7): a decoder capped at 0.7 under-steers those turns in every step. Checkpoints
keep the bins they were trained with (``ControlDecoderConfig.steer_bins`` in their config)."""
DEFAULT_THROTTLE_BINS = (0.0, 0.3, 0.5, 0.7, 1.0)
FREQUENCIES_HZ = (2, 10)
"""Rates [Hz] a control sequence (pi_ctrl's or pi_dp's) can be predicted at."""
SEQUENCE_FIELDS = {2: "ctrl", 10: "ctrl_seq"}
"""Sample field (:mod:`learned.schema`) holding the expert's tuples at each rate."""
SEQUENCE_STEPS = {2: CTRL_STEPS, 10: DP_STEPS}
"""Tuples that field holds: 4 at 2 Hz (0 .. 1.5 s), 10 at 10 Hz (0 .. 0.9 s)."""


class SequenceRate:
    """What a decoder's sequence rate implies; mixed into the frozen configs of pi_ctrl and pi_dp.

    The config class must define ``frequency_hz`` (one of :data:`FREQUENCIES_HZ`).
    """

    frequency_hz: int

    @property
    def period_s(self) -> float:
        """Time between two decoded tuples [s] (0.5 at 2 Hz, 0.1 at 10 Hz)."""
        return 1.0 / self.frequency_hz

    @property
    def target_field(self) -> str:
        """The sample field whose first tuples (``steps`` or ``horizon``) are the targets."""
        return SEQUENCE_FIELDS[self.frequency_hz]


def check_frequency(name: str, value: object) -> int:
    """Return ``value`` if it is one of :data:`FREQUENCIES_HZ`, else raise naming it.

    Raises
    ------
    ValueError
        If ``value`` is not the integer 2 or 10 (a bool or a float such as 2.0 is refused too).
    """
    if isinstance(value, bool) or not isinstance(value, int) or value not in FREQUENCIES_HZ:
        raise ValueError(f"{name} must be one of {FREQUENCIES_HZ} [Hz], got {value!r}")
    return value


def hold_steps(frequency_hz: int) -> int:
    """Return the 10 Hz policy steps one tuple of a ``frequency_hz`` sequence lasts (5 or 1)."""
    return round(1.0 / (check_frequency("frequency_hz", frequency_hz) * POLICY_DT))


def _check_bins(name: str, bins: Sequence[float], low: float, high: float) -> None:
    if len(bins) < 2:
        raise ValueError(f"{name} needs at least two bins, got {bins}")
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in bins):
        raise ValueError(f"{name} must be finite numbers, got {bins}")
    if any(b <= a for a, b in zip(bins[:-1], bins[1:], strict=True)):
        raise ValueError(f"{name} must be strictly increasing, got {bins}")
    if bins[0] < low or bins[-1] > high:
        raise ValueError(f"{name} must lie in [{low}, {high}], got {bins}")


@dataclass(frozen=True)
class ControlDecoderConfig(SequenceRate):
    """Sizes and discretisation of :class:`ControlDecoder`.

    Parameters
    ----------
    d_model : int
        Width; equal to the encoder's.
    heads : int
    layers : int
        Transformer decoder layers.
    ffn_mult : int
        Feed-forward width as a multiple of ``d_model``.
    dropout : float
    steps : int, optional
        Control queries, ``1 / frequency_hz`` apart (the first applies now). Defaults to every
        tuple the data holds at that rate (:data:`SEQUENCE_STEPS`): 4 at 2 Hz, 10 at 10 Hz.
    steer_bins : tuple of float
        Steer bin values in [-1, 1], increasing.
    throttle_bins : tuple of float
        Throttle bin values in [0, 1], increasing.
    brake_threshold : float
        Brake when its probability exceeds this.
    frequency_hz : {2, 10}
        Rate of the decoded sequence: 2 Hz (the paper's default, trained on ``ctrl``) or 10 Hz
        (trained on the first ``steps`` tuples of ``ctrl_seq``). A checkpoint whose config lacks
        the field was trained at 2 Hz.
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    ffn_mult: int = 2
    dropout: float = 0.0
    steps: int | None = None
    steer_bins: tuple[float, ...] = DEFAULT_STEER_BINS
    throttle_bins: tuple[float, ...] = DEFAULT_THROTTLE_BINS
    brake_threshold: float = 0.6
    frequency_hz: int = 2

    def __post_init__(self) -> None:
        check_frequency("frequency_hz", self.frequency_hz)
        if self.steps is None:
            object.__setattr__(self, "steps", SEQUENCE_STEPS[self.frequency_hz])
        object.__setattr__(self, "steer_bins", tuple(self.steer_bins))
        object.__setattr__(self, "throttle_bins", tuple(self.throttle_bins))
        check_heads(self.d_model, self.heads)
        for name in ("layers", "ffn_mult", "steps"):
            check_positive_int(name, getattr(self, name))
        check_dropout(self.dropout)
        _check_bins("steer_bins", self.steer_bins, -1.0, 1.0)
        _check_bins("throttle_bins", self.throttle_bins, 0.0, 1.0)
        if not (isinstance(self.brake_threshold, int | float) and 0 < self.brake_threshold < 1):
            raise ValueError(f"brake_threshold must lie in (0, 1), got {self.brake_threshold!r}")


def control_targets(ctrl: Tensor, cfg: ControlDecoderConfig) -> dict[str, Tensor]:
    """Classification targets of control tuples.

    Parameters
    ----------
    ctrl : Tensor, shape (B, steps, 3)
        (brake, throttle, steer) per step, at ``cfg.frequency_hz``.
    cfg : ControlDecoderConfig
        The bins.

    Returns
    -------
    dict of str to Tensor
        ``brake`` (B, steps) float in {0, 1} (brake > 0.5); ``throttle_idx`` and ``steer_idx``
        (B, steps) int64, the nearest bin.
    """
    check_shape("ctrl", ctrl, (None, cfg.steps, 3))
    throttle_bins = torch.tensor(cfg.throttle_bins, dtype=ctrl.dtype, device=ctrl.device)
    steer_bins = torch.tensor(cfg.steer_bins, dtype=ctrl.dtype, device=ctrl.device)
    return {
        "brake": (ctrl[..., 0] > 0.5).to(ctrl.dtype),
        "throttle_idx": (ctrl[..., 1:2] - throttle_bins).abs().argmin(dim=-1),
        "steer_idx": (ctrl[..., 2:3] - steer_bins).abs().argmin(dim=-1),
    }


class ControlDecoder(nn.Module):
    """Predict discretised control tuples for ``steps`` future steps at ``cfg.frequency_hz``.

    Parameters
    ----------
    cfg : ControlDecoderConfig, optional
        Sizes (the defaults otherwise).
    """

    def __init__(self, cfg: ControlDecoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = c = cfg if cfg is not None else ControlDecoderConfig()
        d = c.d_model
        self.queries = nn.Parameter(torch.randn(c.steps, d) * 0.02)
        self.ego_proj = nn.Linear(d, d)
        layer = nn.TransformerDecoderLayer(
            d,
            c.heads,
            dim_feedforward=c.ffn_mult * d,
            dropout=c.dropout,
            activation="relu",
            batch_first=True,
            norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, c.layers, norm=nn.LayerNorm(d))
        self.brake_head = mlp(d, d, 1)
        self.throttle_head = mlp(d, d, len(c.throttle_bins))
        self.steer_head = mlp(d, d, len(c.steer_bins))
        self.register_buffer(
            "throttle_values", torch.tensor(c.throttle_bins, dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "steer_values", torch.tensor(c.steer_bins, dtype=torch.float32), persistent=False
        )

    def forward(self, tokens: Tensor, pad_mask: Tensor, ego_token: Tensor) -> dict[str, Tensor]:
        """Control logits per step.

        Parameters
        ----------
        tokens : Tensor, shape (B, T, d)
        pad_mask : Tensor of bool, shape (B, T)
            True marks padding.
        ego_token : Tensor, shape (B, d)

        Returns
        -------
        dict of str to Tensor
            ``brake`` (B, steps) logits, ``throttle`` (B, steps, n_throttle_bins) logits,
            ``steer`` (B, steps, n_steer_bins) logits.
        """
        check_scene(tokens, pad_mask, ego_token, self.cfg.d_model)
        q = self.queries[None] + self.ego_proj(ego_token)[:, None]
        h = self.decoder(q, tokens, memory_key_padding_mask=~keep_mask(pad_mask))
        return {
            "brake": self.brake_head(h)[..., 0],
            "throttle": self.throttle_head(h),
            "steer": self.steer_head(h),
        }

    def decode(
        self, outputs: Mapping[str, Tensor], brake_threshold: float | None = None
    ) -> dict[str, Tensor]:
        """Decode the most likely control tuple per step, with the class probabilities.

        Parameters
        ----------
        outputs : mapping of str to Tensor
            Output of :meth:`forward`.
        brake_threshold : float, optional
            Brake probability threshold in (0, 1) for this call (``cfg.brake_threshold``
            otherwise); the decoder itself is left as it is.

        Returns
        -------
        dict of str to Tensor
            ``controls`` (B, steps, 3): brake = 1 if its probability > ``brake_threshold``,
            throttle = value of the most likely bin (0 when braking), steer = value of the most
            likely bin; ``brake_prob`` (B, steps); ``throttle_prob`` (B, steps, n_throttle);
            ``steer_prob`` (B, steps, n_steer).
        """
        brake_prob = torch.sigmoid(outputs["brake"])
        throttle_prob = outputs["throttle"].softmax(dim=-1)
        steer_prob = outputs["steer"].softmax(dim=-1)
        if brake_threshold is None:
            brake_threshold = self.cfg.brake_threshold
        elif not (isinstance(brake_threshold, int | float) and 0 < brake_threshold < 1):
            raise ValueError(f"brake_threshold must lie in (0, 1), got {brake_threshold!r}")
        brake = brake_prob > brake_threshold
        throttle = self.throttle_values[throttle_prob.argmax(dim=-1)]
        throttle = torch.where(brake, torch.zeros_like(throttle), throttle)
        steer = self.steer_values[steer_prob.argmax(dim=-1)]
        controls = torch.stack([brake.to(throttle.dtype), throttle, steer], dim=-1)
        return {
            "controls": controls,
            "brake_prob": brake_prob,
            "throttle_prob": throttle_prob,
            "steer_prob": steer_prob,
        }

    def targets(self, ctrl: Tensor) -> dict[str, Tensor]:
        """Classification targets of expert controls (B, steps, 3); see :func:`control_targets`."""
        return control_targets(ctrl, self.cfg)
