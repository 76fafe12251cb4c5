"""pi_traj: the trajectory decoder of Hydra-MDP, scoring a fixed vocabulary of anchors.

Each anchor (6 waypoints, 3 s at 2 Hz, ego frame) is embedded into a query; the queries attend
to the environment tokens through cross-attention only, so every anchor is scored independently
of the others and the cost grows linearly with the vocabulary size V. Heads give an imitation
logit and one logit per rule-based metric (distilled from per-anchor labels).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from learned.encoder import (
    CrossAttentionBlock,
    attention_bias,
    check_dropout,
    check_heads,
    check_ordered_subset,
    check_positive_int,
    check_scene,
    check_shape,
    mlp,
)
from learned.schema import TRAJ_STEPS

METRIC_HEADS = ("no_collision", "lane_keeping", "progress", "speed_limit", "right_of_way")
"""Metric heads, in output order; each logit is the log-odds that the anchor passes the metric."""
LEGACY_METRIC_HEADS = METRIC_HEADS[:3]
"""The heads of a checkpoint whose config names none (written before ``speed_limit``)."""
OUTPUT_KEYS = ("imitation", *METRIC_HEADS)


@dataclass(frozen=True)
class ScoreWeights:
    """Weights of the inference score (Hydra-NeXt release: 0.5 and 0.1 each).

    ``score = imitation * log_softmax(imi) + sum_m w_m * log sigmoid(metric_m)``.
    """

    imitation: float = 0.5
    no_collision: float = 0.1
    lane_keeping: float = 0.1
    progress: float = 0.1
    speed_limit: float = 0.1
    right_of_way: float = 0.1

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"score weight {name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class TrajectoryDecoderConfig:
    """Sizes of :class:`TrajectoryDecoder`.

    Parameters
    ----------
    d_model : int
        Query width; equal to the encoder's.
    heads : int
        Attention heads.
    layers : int
        Cross-attention blocks (1 or 2 is plenty).
    ffn_mult : int
        Feed-forward width as a multiple of ``d_model``.
    dropout : float
    vocab_size : int
        V, the number of anchors.
    anchor_scale : tuple of float
        (x, y) divisors applied to the anchor coordinates [m] before the embedding MLP.
    score : ScoreWeights
        Default weights of :meth:`TrajectoryDecoder.score` (a dict is converted).
    metrics : tuple of str
        The metric heads, a subset of :data:`METRIC_HEADS` in its order.
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 1
    ffn_mult: int = 2
    dropout: float = 0.0
    vocab_size: int = 4096
    anchor_scale: tuple[float, float] = (30.0, 3.0)
    score: ScoreWeights = field(default_factory=ScoreWeights)
    metrics: tuple[str, ...] = METRIC_HEADS

    def __post_init__(self) -> None:
        object.__setattr__(self, "anchor_scale", tuple(self.anchor_scale))
        object.__setattr__(self, "metrics", tuple(self.metrics))
        check_ordered_subset("metrics", self.metrics, METRIC_HEADS)
        if isinstance(self.score, Mapping):
            object.__setattr__(self, "score", ScoreWeights(**self.score))
        if not isinstance(self.score, ScoreWeights):
            raise ValueError(f"score must be ScoreWeights, got {self.score!r}")
        check_heads(self.d_model, self.heads)
        for name in ("layers", "ffn_mult", "vocab_size"):
            check_positive_int(name, getattr(self, name))
        check_dropout(self.dropout)
        if len(self.anchor_scale) != 2 or not all(
            isinstance(s, int | float) and math.isfinite(s) and s > 0 for s in self.anchor_scale
        ):
            raise ValueError(f"anchor_scale must be two positive numbers, got {self.anchor_scale}")


class TrajectoryDecoder(nn.Module):
    """Score a vocabulary of trajectory anchors against the scene.

    Parameters
    ----------
    cfg : TrajectoryDecoderConfig, optional
        Sizes (the defaults otherwise).
    anchors : Tensor, shape (V, 6, 2), optional
        The vocabulary (x, y in the ego frame, 0.5 .. 3 s), stored in the persistent buffer
        ``anchors``. Without it the buffer is zeros, to be filled by ``load_state_dict``.

    Raises
    ------
    ValueError
        If ``anchors`` does not have shape (cfg.vocab_size, 6, 2) or is not finite.
    """

    def __init__(self, cfg: TrajectoryDecoderConfig | None = None, anchors: Tensor | None = None):
        super().__init__()
        self.cfg = c = cfg if cfg is not None else TrajectoryDecoderConfig()
        if anchors is None:
            anchors = torch.zeros(c.vocab_size, TRAJ_STEPS, 2)
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        check_shape("anchors", anchors, (c.vocab_size, TRAJ_STEPS, 2))
        if not torch.isfinite(anchors).all():
            raise ValueError("anchors must be finite")
        self.register_buffer("anchors", anchors.clone())
        self.register_buffer(
            "anchor_scale", torch.tensor(c.anchor_scale, dtype=torch.float32), persistent=False
        )
        d = c.d_model
        self.anchor_mlp = mlp(TRAJ_STEPS * 2, d, d)
        self.ego_proj = nn.Linear(d, d)
        self.blocks = nn.ModuleList(
            CrossAttentionBlock(d, c.heads, c.ffn_mult * d, c.dropout) for _ in range(c.layers)
        )
        self.norm = nn.LayerNorm(d)
        self.output_keys = ("imitation", *c.metrics)
        self.head = nn.Linear(d, len(self.output_keys))

    def anchor_embedding(self) -> Tensor:
        """Embedding of every anchor, (V, d); independent of the scene."""
        return self.anchor_mlp((self.anchors / self.anchor_scale).flatten(1))

    def forward(self, tokens: Tensor, pad_mask: Tensor, ego_token: Tensor) -> dict[str, Tensor]:
        """Score every anchor.

        Parameters
        ----------
        tokens : Tensor, shape (B, T, d)
            Environment tokens.
        pad_mask : Tensor of bool, shape (B, T)
            True marks padding tokens (ignored).
        ego_token : Tensor, shape (B, d)
            Conditioning vector.

        Returns
        -------
        dict of str to Tensor
            ``imitation`` and one entry per metric head of ``cfg.metrics``: logits (B, V).
        """
        check_scene(tokens, pad_mask, ego_token, self.cfg.d_model)
        queries = self.anchor_embedding()[None] + self.ego_proj(ego_token)[:, None]
        bias = attention_bias(pad_mask, self.cfg.heads, queries.dtype)
        for block in self.blocks:
            k, v = block.project_kv(tokens)
            queries = block(queries, k, v, bias)
        logits = self.head(self.norm(queries))  # (B, V, 1 + metrics)
        return {name: logits[..., i] for i, name in enumerate(self.output_keys)}

    def score(self, outputs: Mapping[str, Tensor], weights: ScoreWeights | None = None) -> Tensor:
        """Inference score of every anchor, (B, V); higher is better.

        Parameters
        ----------
        outputs : mapping of str to Tensor
            Output of :meth:`forward`.
        weights : ScoreWeights, optional
            Defaults to ``cfg.score``.
        """
        w = weights if weights is not None else self.cfg.score
        total = w.imitation * nnf.log_softmax(outputs["imitation"], dim=-1)
        for name in self.cfg.metrics:
            total = total + getattr(w, name) * nnf.logsigmoid(outputs[name])
        return total

    def select(
        self, outputs: Mapping[str, Tensor], weights: ScoreWeights | None = None
    ) -> tuple[Tensor, Tensor]:
        """Pick the best anchor per sample.

        Returns
        -------
        index : Tensor of int64, shape (B,)
        trajectory : Tensor, shape (B, 6, 2)
            The selected anchors (ego frame).
        """
        index = self.score(outputs, weights).argmax(dim=-1)
        return index, self.anchors[index]
