"""Scene encoder: vector scene tokens -> contextualised environment tokens F_env.

One token per agent, one per lane polyline (PointNet-style pooling over its points), one for the
ego status and one for the route; a learned type embedding says which is which, and a small
pre-norm transformer encoder mixes them. The token order is fixed:
``[ego, route, agent_1 .. agent_K, lane_1 .. lane_M]``.

The module also holds the attention building blocks the decoders share (:class:`Attention`,
:class:`CrossAttentionBlock`) and the shape checks of the decoders' common inputs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from learned.normalizer import FeatureNormalizer, NormalizerConfig
from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES, ObservationConfig

_OBS = ObservationConfig()
STATUS_EGO_FEATURES = tuple(
    f for f in EGO_FEATURES if f not in ("accel", "yaw_rate", "wheel_angle")
)
"""The ego features a new encoder reads (see ``SceneEncoderConfig.ego_features``)."""
PAPER_EGO_FEATURES = ("speed", "nav_left", "nav_straight", "nav_right")
"""The paper's ego status: "the current longitudinal velocity and a one-hot navigation
command" (no target point, no speed limit)."""
TYPE_EGO, TYPE_ROUTE, TYPE_AGENT, TYPE_LANE = range(4)
EGO_TOKEN = 0
"""Index of the ego token in the token sequence."""


# --------------------------------------------------------------------------- shared helpers
def check_positive_int(name: str, value: object) -> None:
    """Raise ValueError unless ``value`` is a positive int (bools excluded)."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def check_ordered_subset(name: str, values: tuple, universe: tuple) -> None:
    """Check that ``values`` is a non-empty subset of ``universe``, in its order, no repeats.

    Raises ``ValueError`` naming ``name`` otherwise.
    """
    if not values or list(values) != [u for u in universe if u in values]:
        raise ValueError(
            f"{name} must be a non-empty subset of {universe} in that order, got {values}"
        )


def check_dropout(value: object) -> None:
    """Raise ValueError unless ``value`` is a probability in [0, 1)."""
    if not (isinstance(value, int | float) and 0.0 <= value < 1.0):
        raise ValueError(f"dropout must lie in [0, 1), got {value!r}")


def check_heads(d_model: int, heads: int) -> None:
    """Raise ValueError unless ``heads`` divides ``d_model``."""
    check_positive_int("d_model", d_model)
    check_positive_int("heads", heads)
    if d_model % heads:
        raise ValueError(f"heads ({heads}) must divide d_model ({d_model})")


def check_shape(name: str, tensor: Tensor, expected: tuple[int | None, ...]) -> None:
    """Raise ValueError unless ``tensor`` has shape ``expected`` (None matches any size).

    Parameters
    ----------
    name : str
        Name put into the message.
    tensor : Tensor
        The tensor to check.
    expected : tuple of int or None
        Expected shape; ``None`` entries are free.
    """
    if not isinstance(tensor, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    if len(shape) != len(expected) or any(
        e is not None and s != e for s, e in zip(shape, expected, strict=True)
    ):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} has shape {shape}, expected {want}")


def check_scene(tokens: Tensor, pad_mask: Tensor, ego_token: Tensor, d_model: int) -> None:
    """Check the encoder outputs a decoder receives.

    Parameters
    ----------
    tokens : Tensor, shape (B, T, d_model)
    pad_mask : Tensor of bool, shape (B, T)
        True marks padding.
    ego_token : Tensor, shape (B, d_model)
    d_model : int
        The decoder's width.

    Raises
    ------
    ValueError
        On any shape or dtype mismatch.
    """
    check_shape("tokens", tokens, (None, None, d_model))
    b, t = tokens.shape[:2]
    check_shape("pad_mask", pad_mask, (b, t))
    if pad_mask.dtype != torch.bool:
        raise ValueError(f"pad_mask must be bool, got {pad_mask.dtype}")
    check_shape("ego_token", ego_token, (b, d_model))


def keep_mask(pad_mask: Tensor) -> Tensor:
    """Turn a padding mask into an attention mask, guarding all-padding rows.

    Parameters
    ----------
    pad_mask : Tensor of bool, shape (B, T)
        True marks padding.

    Returns
    -------
    Tensor of bool, shape (B, T)
        True where a query may attend. A row that is all padding attends to everything (its keys
        are zero tokens), instead of producing NaN.
    """
    keep = ~pad_mask
    return keep | ~keep.any(dim=-1, keepdim=True)


def attention_bias(pad_mask: Tensor, heads: int = 1, dtype: torch.dtype = torch.float32) -> Tensor:
    """Additive attention bias from a padding mask, guarding all-padding rows.

    Parameters
    ----------
    pad_mask : Tensor of bool, shape (B, T)
        True marks padding.
    heads : int
        Attention heads; the bias is repeated for each, in the (B * heads) layout of
        :func:`attend`.
    dtype : torch.dtype
        Dtype of the bias (that of the attention scores).

    Returns
    -------
    Tensor, shape (B * heads, 1, T)
        0 where a key may be attended, -inf at padding (see :func:`keep_mask`).
    """
    keep = keep_mask(pad_mask)
    bias = torch.zeros(keep.shape, dtype=dtype, device=keep.device).masked_fill(
        ~keep, float("-inf")
    )
    return bias.repeat_interleave(heads, dim=0)[:, None, :]


def attend(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None, dropout: float = 0.0) -> Tensor:
    """Scaled dot-product attention, heads folded into the batch axis.

    On CPU without dropout this is ``baddbmm``, ``softmax`` and ``bmm``: about twice as fast as
    ``torch.nn.functional.scaled_dot_product_attention`` for the short key sets here (tens of
    tokens), where per-operation overhead dominates. Elsewhere it calls that function.

    Parameters
    ----------
    q : Tensor, shape (N, Q, dh)
    k, v : Tensor, shape (N, S, dh)
    bias : Tensor or None
        Additive bias broadcastable to (N, Q, S), e.g. from :func:`attention_bias`.
    dropout : float
        Attention dropout probability.

    Returns
    -------
    Tensor, shape (N, Q, dh)
    """
    if bias is not None and bias.dtype != q.dtype:
        bias = bias.to(q.dtype)  # e.g. under autocast
    if q.is_cuda or dropout > 0.0:
        return nnf.scaled_dot_product_attention(q, k, v, attn_mask=bias, dropout_p=dropout)
    scale = q.shape[-1] ** -0.5
    if bias is None:
        scores = torch.bmm(q, k.transpose(1, 2)) * scale
    else:
        scores = torch.baddbmm(bias, q, k.transpose(1, 2), alpha=scale)
    return torch.bmm(scores.softmax(dim=-1), v)


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """Apply dropout when training with p > 0; otherwise return ``x`` at no cost."""
    return nnf.dropout(x, p, True) if training and p > 0.0 else x


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two-layer perceptron with a ReLU in between (the cheapest activation on CPU)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


class Attention(nn.Module):
    """Multi-head attention with keys and values that can be computed once and reused.

    Parameters
    ----------
    d_model : int
        Width of queries and output.
    heads : int
        Number of heads; divides ``d_model``.
    dropout : float
        Attention dropout (training only).
    """

    def __init__(self, d_model: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        check_heads(d_model, heads)
        self.heads = heads
        self.dropout = float(dropout)
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def project_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Project memory tokens (B, T, d) to keys and values, each (B * heads, T, d / heads)."""
        b, t, d = memory.shape
        h = self.heads
        kv = self.kv(memory).view(b, t, 2, h, d // h).permute(2, 0, 3, 1, 4)
        return kv[0].reshape(b * h, t, d // h), kv[1].reshape(b * h, t, d // h)

    def forward(self, x: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> Tensor:
        """Attend queries ``x`` (B, Q, d) to keys/values from :meth:`project_kv`.

        ``bias`` (B * heads, 1, T) from :func:`attention_bias`, or None. Returns (B, Q, d).
        """
        b, nq, d = x.shape
        h = self.heads
        q = self.q(x).view(b, nq, h, d // h).transpose(1, 2).reshape(b * h, nq, d // h)
        o = attend(q, k, v, bias, self.dropout if self.training else 0.0)
        return self.out(o.view(b, h, nq, d // h).transpose(1, 2).reshape(b, nq, d))


class CrossAttentionBlock(nn.Module):
    """Pre-norm block: queries attend to memory tokens (no self-attention), then an FFN.

    Every query is processed independently of the others, so a block over thousands of
    trajectory queries costs linear time in their number.

    Parameters
    ----------
    d_model : int
    heads : int
    ffn_dim : int
        Hidden width of the feed-forward network.
    dropout : float
    """

    def __init__(self, d_model: int, heads: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(d_model)
        self.attn = Attention(d_model, heads, dropout)
        self.norm_ffn = nn.LayerNorm(d_model)
        self.ffn = mlp(d_model, ffn_dim, d_model)
        self.dropout = float(dropout)

    def project_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of ``memory`` (B, T, d) for :meth:`forward`."""
        return self.attn.project_kv(memory)

    def forward(self, x: Tensor, k: Tensor, v: Tensor, bias: Tensor | None) -> Tensor:
        """Update queries ``x`` (B, Q, d) with keys/values from :meth:`project_kv`.

        ``bias`` comes from :func:`attention_bias` (or None). Returns (B, Q, d).
        """
        p, training = self.dropout, self.training
        x = x + dropout(self.attn(self.norm_q(x), k, v, bias), p, training)
        return x + dropout(self.ffn(self.norm_ffn(x)), p, training)


# --------------------------------------------------------------------------- the encoder
@dataclass(frozen=True)
class SceneEncoderConfig:
    """Sizes of :class:`SceneEncoder`.

    Parameters
    ----------
    d_model : int
        Token width.
    heads : int
        Attention heads; divides ``d_model``.
    layers : int
        Transformer encoder layers (0 keeps the per-type token MLPs only).
    dropout : float
        Dropout in the transformer.
    ffn_mult : int
        Feed-forward width as a multiple of ``d_model``.
    lane_hidden : int
        Hidden width of the per-point lane MLP.
    num_agents, num_lanes, lane_points, route_points : int
        K, M, P, R of the inputs (``sim.observation.ObservationConfig``).
    normalizer : NormalizerConfig
        Options of the input normaliser (a dict is converted).
    ego_features : tuple of str
        The ego features the ego token is built from, a subset of
        ``sim.observation.EGO_FEATURES`` in its order. The default is the paper's ego status
        (speed and navigation command) plus the route target point and the speed limit; the
        measured acceleration, yaw rate and wheel angle are left out, since they tell the model
        what the expert did a step ago (the copycat shortcut of closed-loop imitation).
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    dropout: float = 0.0
    ffn_mult: int = 2
    lane_hidden: int = 64
    num_agents: int = _OBS.num_agents
    num_lanes: int = _OBS.num_lanes
    lane_points: int = _OBS.lane_points
    route_points: int = _OBS.route_points
    normalizer: NormalizerConfig = field(default_factory=NormalizerConfig)
    ego_features: tuple[str, ...] = STATUS_EGO_FEATURES

    def __post_init__(self) -> None:
        object.__setattr__(self, "ego_features", tuple(self.ego_features))
        check_ordered_subset("ego_features", self.ego_features, EGO_FEATURES)
        if isinstance(self.normalizer, Mapping):
            object.__setattr__(self, "normalizer", NormalizerConfig(**self.normalizer))
        if not isinstance(self.normalizer, NormalizerConfig):
            raise ValueError(f"normalizer must be a NormalizerConfig, got {self.normalizer!r}")
        check_heads(self.d_model, self.heads)
        if not (isinstance(self.layers, int) and self.layers >= 0):
            raise ValueError(f"layers must be a non-negative integer, got {self.layers!r}")
        check_dropout(self.dropout)
        for name in ("ffn_mult", "lane_hidden", "num_agents", "num_lanes", "lane_points"):
            check_positive_int(name, getattr(self, name))
        check_positive_int("route_points", self.route_points)

    @property
    def num_tokens(self) -> int:
        """T = 2 + K + M: ego, route, agents, lanes."""
        return 2 + self.num_agents + self.num_lanes


class EncodedScene(NamedTuple):
    """What :class:`SceneEncoder` returns; unpacks into the decoders' arguments."""

    tokens: Tensor
    """(B, T, d) environment tokens; zero at padding."""
    pad_mask: Tensor
    """(B, T) bool, True marks padding (never the ego or route token)."""
    ego: Tensor
    """(B, d) the contextualised ego token, for conditioning the decoders."""


class SceneEncoder(nn.Module):
    """Encode a batch of model inputs into environment tokens.

    Parameters
    ----------
    cfg : SceneEncoderConfig, optional
        Sizes (the defaults otherwise).

    Notes
    -----
    The encoder owns a :class:`~learned.normalizer.FeatureNormalizer` (attribute
    ``normalizer``) and applies it first; fit it with ``encoder.normalizer.fit(arrays)``.
    """

    def __init__(self, cfg: SceneEncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = c = cfg if cfg is not None else SceneEncoderConfig()
        d = c.d_model
        self.normalizer = FeatureNormalizer(c.normalizer)
        self.ego_mlp = mlp(len(c.ego_features), d, d)
        self.register_buffer(
            "ego_columns",
            torch.tensor([EGO_FEATURES.index(f) for f in c.ego_features]),
            persistent=False,
        )
        self.route_mlp = mlp(2 * c.route_points, d, d)
        self.agent_mlp = mlp(len(AGENT_FEATURES), d, d)
        # per point: the lane features and the point's position along the polyline in [0, 1]
        self.point_mlp = mlp(len(LANE_FEATURES) + 1, c.lane_hidden, d)
        self.lane_out = nn.Sequential(nn.ReLU(), nn.Linear(d, d))
        self.type_embed = nn.Embedding(4, d)
        self.register_buffer(
            "point_position", torch.linspace(0.0, 1.0, c.lane_points), persistent=False
        )
        self.register_buffer(
            "token_type",
            torch.tensor(
                [TYPE_EGO, TYPE_ROUTE] + [TYPE_AGENT] * c.num_agents + [TYPE_LANE] * c.num_lanes
            ),
            persistent=False,
        )
        if c.layers > 0:
            layer = nn.TransformerEncoderLayer(
                d,
                c.heads,
                dim_feedforward=c.ffn_mult * d,
                dropout=c.dropout,
                activation="relu",
                batch_first=True,
                norm_first=True,
            )
            self.transformer: nn.Module | None = nn.TransformerEncoder(
                layer, c.layers, norm=nn.LayerNorm(d), enable_nested_tensor=False
            )
        else:
            self.transformer = None

    def check_batch(self, batch: Mapping[str, Tensor]) -> int:
        """Validate the model inputs of ``batch`` and return the batch size B.

        Raises
        ------
        ValueError
            On a missing field, a wrong shape, or a mask that is not bool; the message names the
            field.
        """
        c = self.cfg
        k, m, p, r = c.num_agents, c.num_lanes, c.lane_points, c.route_points
        expected: dict[str, tuple[int, ...]] = {
            "ego": (len(EGO_FEATURES),),
            "agents": (k, len(AGENT_FEATURES)),
            "agent_mask": (k,),
            "lanes": (m, p, len(LANE_FEATURES)),
            "lane_mask": (m, p),
            "route": (r, 2),
        }
        b = None
        for name, shape in expected.items():
            if name not in batch:
                raise ValueError(f"scene encoder: missing input field {name!r}")
            x = batch[name]
            check_shape(f"field {name!r}", x, (b, *shape))
            b = x.shape[0]
            if name.endswith("_mask"):
                if x.dtype != torch.bool:
                    raise ValueError(f"field {name!r} must be bool, got {x.dtype}")
            elif not x.is_floating_point():
                raise ValueError(f"field {name!r} must be floating point, got {x.dtype}")
        return int(b)

    def forward(self, batch: Mapping[str, Tensor]) -> EncodedScene:
        """Encode a batch.

        Parameters
        ----------
        batch : mapping of str to Tensor
            ``ego`` (B, 10), ``agents`` (B, K, 9), ``agent_mask`` (B, K) bool, ``lanes``
            (B, M, P, 5), ``lane_mask`` (B, M, P) bool, ``route`` (B, R, 2); unnormalised.

        Returns
        -------
        EncodedScene
            ``tokens`` (B, T, d), ``pad_mask`` (B, T) bool (True = padding), ``ego`` (B, d),
            with T = 2 + K + M.
        """
        b = self.check_batch(batch)
        x = self.normalizer(batch)
        agent_mask, lane_mask = x["agent_mask"], x["lane_mask"]
        ego = self.ego_mlp(x["ego"][:, self.ego_columns])
        route = self.route_mlp(x["route"].reshape(b, -1))
        agents = self.agent_mlp(x["agents"])
        pos = self.point_position.expand(*lane_mask.shape)[..., None]
        points = self.point_mlp(torch.cat([x["lanes"], pos], dim=-1))  # (B, M, P, d)
        points = points.masked_fill(~lane_mask[..., None], float("-inf"))
        lane_valid = lane_mask.any(dim=-1)  # (B, M)
        pooled = torch.where(lane_valid[..., None], points.amax(dim=2), 0.0)
        lanes = self.lane_out(pooled)
        tokens = torch.cat([ego[:, None], route[:, None], agents, lanes], dim=1)
        tokens = tokens + self.type_embed(self.token_type)
        always = torch.ones(b, 2, dtype=torch.bool, device=tokens.device)
        # the ego and route tokens are always valid, so no row is all padding
        pad_mask = ~torch.cat([always, agent_mask, lane_valid], dim=1)
        tokens = tokens.masked_fill(pad_mask[..., None], 0.0)
        if self.transformer is not None:
            tokens = self.transformer(tokens, src_key_padding_mask=pad_mask)
            tokens = tokens.masked_fill(pad_mask[..., None], 0.0)
        return EncodedScene(tokens, pad_mask, tokens[:, EGO_TOKEN])


def count_parameters(module: nn.Module) -> int:
    """Count the trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def sinusoidal_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding of (diffusion) time steps.

    Parameters
    ----------
    t : Tensor, shape (...)
        Time steps (any real values).
    dim : int
        Embedding width (even).
    max_period : float
        Longest period.

    Returns
    -------
    Tensor, shape (..., dim)
        ``[sin(t f_i), cos(t f_i)]`` with geometric frequencies ``f_i``.
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half
    )
    args = t.to(torch.float32)[..., None] * freqs
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
    if dim % 2:
        emb = nnf.pad(emb, (0, 1))
    return emb
