"""pi_dp: a conditional diffusion policy proposing N smooth 10 Hz (or 2 Hz) control sequences.

Actions are (throttle, steer) per step of ``1 / frequency_hz`` s with braking encoded as
throttle = -1, the Hydra-NeXt release's encoding, so that every action lies in [-1, 1] and
``clip_sample`` applies. The denoiser is a small pre-norm transformer over the ``horizon``
noisy action steps (input projection + position embedding + conditioning vector). In every
block the action tokens of a proposal attend, in one softmax, to that proposal's steps
(self-attention) and to the environment tokens (cross-attention); the conditioning vector
(sinusoidal diffusion-time embedding through an MLP, plus a projection of the ego token) is
added at the input and, through a per-block projection, at the start of every block.

Sampling denoises all N proposals of all B samples in one batched call per denoising step (the
only Python loop is over denoising steps). The N proposals share their condition: the scene keys
and values are computed once per sample and broadcast to all proposals (the same result as
repeating the tokens N times, without recomputing them), and the conditioning vectors of all
denoising steps are computed before the loop. On CPU a planning step is dominated by
per-operation overhead, so the block is kept to few tensor operations.

The sequence rate is ``frequency_hz`` (:data:`learned.pi_ctrl.FREQUENCIES_HZ`): 10 Hz by default
(``horizon`` 10, 1 s, trained on the sample field ``ctrl_seq``), or 2 Hz for the paper's
frequency ablation (``horizon`` 4, 2 s, trained on ``ctrl``: the 2 Hz tuples the data holds).
The planner holds each 2 Hz tuple for five 0.1 s steps before rolling it out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from learned.encoder import (
    attend,
    attention_bias,
    check_dropout,
    check_heads,
    check_positive_int,
    check_scene,
    check_shape,
    dropout,
    mlp,
    sinusoidal_embedding,
)
from learned.pi_ctrl import SEQUENCE_STEPS, SequenceRate, check_frequency

SAMPLERS = ("ddim", "ddpm")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
VARIANCE_TYPES = ("fixed_small", "fixed_small_log", "fixed_large", "fixed_large_log")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
BRAKE_THROTTLE = -1.0
"""Throttle value that encodes a brake."""


@dataclass(frozen=True)
class DiffusionPolicyConfig(SequenceRate):
    """Sizes and noise schedule of :class:`DiffusionPolicy`.

    Parameters
    ----------
    horizon : int, optional
        Action steps per sequence, ``1 / frequency_hz`` apart. Defaults to every tuple the data
        holds at that rate (:data:`learned.pi_ctrl.SEQUENCE_STEPS`): 10 at 10 Hz (1 s), 4 at
        2 Hz (2 s).
    action_dim : int
        2: (throttle with brake as -1, steer).
    d_model : int
        Width; equal to the encoder's.
    layers : int
        Denoiser blocks. One by default: sampling is dominated by per-operation overhead on
        CPU, and each block adds about 0.2 ms per denoising step (2 ms for DDIM-10) there.
    heads : int
    ffn_mult : int
        Feed-forward width as a multiple of ``d_model``.
    dropout : float
    num_train_timesteps : int
        Diffusion steps of the training schedule.
    beta_schedule, variance_type, clip_sample, prediction_type
        diffusers scheduler options (``variance_type`` is DDPM-only).
    sampler : {"ddim", "ddpm"}
        Scheduler used by :meth:`DiffusionPolicy.sample`.
    inference_steps : int
        Denoising steps when sampling (at most ``num_train_timesteps``).
    num_proposals : int
        Default N of :meth:`DiffusionPolicy.sample`.
    ddim_eta : float
        DDIM noise scale (0: deterministic given the initial noise).
    frequency_hz : {2, 10}
        Rate of the action sequences: 10 Hz (the paper's default, trained on ``ctrl_seq``) or
        2 Hz (trained on the first ``horizon`` tuples of ``ctrl``). A checkpoint whose config
        lacks the field was trained at 10 Hz.
    """

    horizon: int | None = None
    action_dim: int = 2
    d_model: int = 64
    layers: int = 1
    heads: int = 4
    ffn_mult: int = 2
    dropout: float = 0.0
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    variance_type: str = "fixed_small"
    clip_sample: bool = True
    prediction_type: str = "epsilon"
    sampler: str = "ddim"
    inference_steps: int = 10
    num_proposals: int = 10
    ddim_eta: float = 0.0
    frequency_hz: int = 10

    def __post_init__(self) -> None:
        check_frequency("frequency_hz", self.frequency_hz)
        if self.horizon is None:
            object.__setattr__(self, "horizon", SEQUENCE_STEPS[self.frequency_hz])
        check_heads(self.d_model, self.heads)
        for name in ("horizon", "layers", "ffn_mult", "num_train_timesteps", "inference_steps"):
            check_positive_int(name, getattr(self, name))
        check_positive_int("num_proposals", self.num_proposals)
        if self.action_dim != 2:
            raise ValueError(f"action_dim must be 2 (throttle, steer), got {self.action_dim!r}")
        check_dropout(self.dropout)
        for name, allowed in (
            ("beta_schedule", BETA_SCHEDULES),
            ("variance_type", VARIANCE_TYPES),
            ("prediction_type", PREDICTION_TYPES),
            ("sampler", SAMPLERS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not isinstance(self.clip_sample, bool):
            raise ValueError(f"clip_sample must be a bool, got {self.clip_sample!r}")
        if self.inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"inference_steps ({self.inference_steps}) must not exceed num_train_timesteps "
                f"({self.num_train_timesteps})"
            )
        if not (isinstance(self.ddim_eta, int | float) and math.isfinite(self.ddim_eta)):
            raise ValueError(f"ddim_eta must be a finite number, got {self.ddim_eta!r}")
        if self.ddim_eta < 0:
            raise ValueError(f"ddim_eta must be >= 0, got {self.ddim_eta!r}")

    def make_scheduler(self, kind: str) -> DDPMScheduler | DDIMScheduler:
        """Build a fresh diffusers scheduler of ``kind`` ("ddpm" or "ddim") with this schedule."""
        common = {
            "num_train_timesteps": self.num_train_timesteps,
            "beta_schedule": self.beta_schedule,
            "clip_sample": self.clip_sample,
            "prediction_type": self.prediction_type,
        }
        if kind == "ddpm":
            return DDPMScheduler(variance_type=self.variance_type, **common)
        if kind == "ddim":
            return DDIMScheduler(**common)
        raise ValueError(f"scheduler kind must be one of {SAMPLERS}, got {kind!r}")


def _deterministic_ddim(sched: DDIMScheduler, eta: float) -> list[tuple] | None:
    """Per-step coefficients of diffusers' ``DDIMScheduler.step`` for eta = 0, or None.

    The step's arithmetic on the scheduler's own 0-dim tensors, computed once per timestep
    schedule instead of at every call (the call's Python overhead was about a tenth of a
    planning step); ``sample`` then applies ``prev = sqrt(a_prev) * x0 + direction * eps`` with
    ``x0 = (x - sqrt(1 - a_t) * eps) / sqrt(a_t)``, the same operations in the same order, so
    the samples are bit-identical (tested). None where that shortcut does not hold (eta > 0,
    another prediction type, thresholding).
    """
    cfg = sched.config
    if eta != 0 or cfg.prediction_type != "epsilon" or cfg.thresholding:
        return None
    key = (tuple(int(t) for t in sched.timesteps), sched.num_inference_steps)
    cached = getattr(sched, "_hydranext_ddim", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    clip = cfg.clip_sample_range if cfg.clip_sample else None
    coefficients = []
    for timestep in sched.timesteps:
        prev_timestep = timestep - cfg.num_train_timesteps // sched.num_inference_steps
        alpha_prod_t = sched.alphas_cumprod[timestep]
        alpha_prod_t_prev = (
            sched.alphas_cumprod[prev_timestep] if prev_timestep >= 0 else sched.final_alpha_cumprod
        )
        beta_prod_t = 1 - alpha_prod_t
        variance = sched._get_variance(timestep, prev_timestep)
        std_dev_t = eta * variance ** (0.5)
        coefficients.append(
            (
                beta_prod_t ** (0.5),
                alpha_prod_t ** (0.5),
                alpha_prod_t_prev ** (0.5),
                (1 - alpha_prod_t_prev - std_dev_t**2) ** (0.5),
                clip,
            )
        )
    sched._hydranext_ddim = (key, coefficients)
    return coefficients


def _initial_noise(shape: tuple, generator, tokens: Tensor) -> Tensor:
    """Draw the initial noise, from one generator or one generator per sample."""
    if not isinstance(generator, list):
        device = generator.device if generator is not None else tokens.device
        return torch.randn(shape, generator=generator, device=device, dtype=tokens.dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"need one generator per sample ({shape[0]}), got {len(generator)}")
    return torch.cat(
        [
            torch.randn((1, *shape[1:]), generator=g, device=g.device, dtype=tokens.dtype)
            for g in generator
        ]
    )


def encode_actions(ctrl_seq: Tensor) -> Tensor:
    """Control tuples (..., 3) = (brake, throttle, steer) -> actions (..., 2).

    Braking (brake > 0.5) becomes throttle = -1; steer is kept.
    """
    if ctrl_seq.shape[-1:] != (3,):
        raise ValueError(f"ctrl_seq has shape {tuple(ctrl_seq.shape)}, expected (..., 3)")
    throttle = torch.where(
        ctrl_seq[..., 0] > 0.5, torch.full_like(ctrl_seq[..., 1], BRAKE_THROTTLE), ctrl_seq[..., 1]
    )
    return torch.stack([throttle, ctrl_seq[..., 2]], dim=-1)


def decode_actions(actions: Tensor) -> Tensor:
    """Actions (..., 2) -> control tuples (..., 3) = (brake, throttle, steer).

    brake = 1 where throttle < -0.5; throttle clipped to [0, 1]; steer clipped to [-1, 1].
    """
    if actions.shape[-1:] != (2,):
        raise ValueError(f"actions have shape {tuple(actions.shape)}, expected (..., 2)")
    brake = (actions[..., 0] < 0.5 * BRAKE_THROTTLE).to(actions.dtype)
    throttle = actions[..., 0].clamp(0.0, 1.0)
    steer = actions[..., 1].clamp(-1.0, 1.0)
    return torch.stack([brake, throttle, steer], dim=-1)


class DenoiserBlock(nn.Module):
    """Conditioning shift, attention to the proposal's own steps and to the scene, then an FFN.

    The action tokens of one proposal attend, in one softmax, to the proposal's own steps
    (self-attention) and to the scene tokens (cross-attention). The scene keys and values are
    computed once per sample (:meth:`scene_kv`) and shared, by broadcasting, by all proposals and
    denoising steps.

    Parameters
    ----------
    d_model : int
    heads : int
    ffn_dim : int
    dropout : float
    """

    def __init__(self, d_model: int, heads: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        check_heads(d_model, heads)
        self.heads = heads
        self.dropout = float(dropout)
        self.cond = nn.Linear(d_model, d_model)
        self.norm_attn = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.scene = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.norm_ffn = nn.LayerNorm(d_model)
        self.ffn = mlp(d_model, ffn_dim, d_model)

    def scene_kv(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of the scene tokens (B, T, d), each (B, heads, T, d / heads)."""
        b, t, d = tokens.shape
        kv = self.scene(tokens).view(b, t, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    def forward(self, x: Tensor, shift: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
        """Update action tokens.

        Parameters
        ----------
        x : Tensor, shape (B, N, L, d)
        shift : Tensor, shape (B, N or 1, d)
            This block's conditioning shift (``self.cond`` of the conditioning vector).
        k, v : Tensor, shape (B, heads, T, d / heads)
            From :meth:`scene_kv`.
        bias : Tensor, shape (B * N * heads, 1, L + T)
            Additive attention bias: 0 for the proposal's own steps and the valid scene tokens,
            -inf at scene padding.
        """
        b, n, length, d = x.shape
        h, dh = self.heads, d // self.heads
        t = k.shape[2]
        x = x + shift[:, :, None]
        qkv = self.qkv(self.norm_attn(x)).view(b, n, length, 3, h, dh).permute(3, 0, 1, 4, 2, 5)
        q = qkv[0].reshape(b * n * h, length, dh)
        ks = torch.cat([qkv[1], k[:, None].expand(b, n, h, t, dh)], dim=3).view(b * n * h, -1, dh)
        vs = torch.cat([qkv[2], v[:, None].expand(b, n, h, t, dh)], dim=3).view(b * n * h, -1, dh)
        o = attend(q, ks, vs, bias, self.dropout if self.training else 0.0)
        o = o.view(b, n, h, length, dh).transpose(2, 3).reshape(b, n, length, d)
        p, training = self.dropout, self.training
        x = x + dropout(self.out(o), p, training)
        return x + dropout(self.ffn(self.norm_ffn(x)), p, training)


class DiffusionPolicy(nn.Module):
    """Conditional denoiser over action sequences, with diffusers schedulers.

    Parameters
    ----------
    cfg : DiffusionPolicyConfig, optional
        Sizes and schedule (the defaults otherwise).

    Attributes
    ----------
    noise_scheduler : diffusers.DDPMScheduler
        The training schedule (``add_noise``).
    sampler : diffusers.DDPMScheduler or diffusers.DDIMScheduler
        The sampling schedule, set to ``cfg.inference_steps``.
    """

    def __init__(self, cfg: DiffusionPolicyConfig | None = None) -> None:
        super().__init__()
        self.cfg = c = cfg if cfg is not None else DiffusionPolicyConfig()
        d = c.d_model
        self.in_proj = nn.Linear(c.action_dim, d)
        self.pos = nn.Parameter(torch.randn(c.horizon, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.ego_proj = nn.Linear(d, d)
        self.blocks = nn.ModuleList(
            DenoiserBlock(d, c.heads, c.ffn_mult * d, c.dropout) for _ in range(c.layers)
        )
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, c.action_dim)
        self.noise_scheduler = c.make_scheduler("ddpm")
        self.sampler = c.make_scheduler(c.sampler)
        self.sampler.set_timesteps(c.inference_steps)

    # ---------------------------------------------------------------- denoiser
    def _scene(
        self, tokens: Tensor, pad_mask: Tensor, n: int
    ) -> tuple[list[tuple[Tensor, Tensor]], Tensor]:
        """Per-block scene keys/values and the attention bias (B * n * heads, 1, L + T)."""
        kvs = [block.scene_kv(tokens) for block in self.blocks]
        b, t = pad_mask.shape
        scene_bias = attention_bias(pad_mask, 1, tokens.dtype).view(b, 1, 1, t)
        own = torch.zeros(b, 1, 1, self.cfg.horizon, dtype=tokens.dtype, device=tokens.device)
        bias = torch.cat([own, scene_bias], dim=-1).expand(b, n, self.cfg.heads, -1)
        return kvs, bias.reshape(b * n * self.cfg.heads, 1, -1)

    def _conditions(self, t: Tensor, ego_token: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Input offsets (B, S, L, d) and block shifts (B, S, d) for time steps (S,) or (B, S).

        The input offset is the position embedding plus the conditioning vector (time-step
        embedding plus ego projection); each block adds its own projection of the latter.
        """
        emb = self.time_mlp(sinusoidal_embedding(t, self.cfg.d_model))
        cond = emb + self.ego_proj(ego_token)[:, None]
        return self.pos + cond[:, :, None], [block.cond(cond) for block in self.blocks]

    def _denoise(
        self,
        x: Tensor,
        offset: Tensor,
        shifts: list[Tensor],
        kvs: list[tuple[Tensor, Tensor]],
        bias: Tensor,
    ) -> Tensor:
        """Model output for ``x`` (B, N, L, A); offsets (B, N or 1, L, d), shifts (B, N or 1, d)."""
        h = self.in_proj(x) + offset
        for block, shift, (k, v) in zip(self.blocks, shifts, kvs, strict=True):
            h = block(h, shift, k, v, bias)
        return self.out(self.norm(h))

    def forward(
        self,
        noisy: Tensor,
        timesteps: Tensor,
        tokens: Tensor,
        pad_mask: Tensor,
        ego_token: Tensor,
    ) -> Tensor:
        """Predict the model output (epsilon by default) for noisy action sequences.

        Parameters
        ----------
        noisy : Tensor, shape (B, L, A) or (B, N, L, A)
            Noisy actions; N sequences per sample share its scene.
        timesteps : Tensor, shape (), (B,) or (B, N)
            Diffusion time steps in [0, num_train_timesteps).
        tokens : Tensor, shape (B, T, d)
        pad_mask : Tensor of bool, shape (B, T)
            True marks padding.
        ego_token : Tensor, shape (B, d)

        Returns
        -------
        Tensor
            Same shape as ``noisy``.
        """
        c = self.cfg
        check_scene(tokens, pad_mask, ego_token, c.d_model)
        b = tokens.shape[0]
        squeeze = noisy.dim() == 3
        x = noisy[:, None] if squeeze else noisy
        check_shape("noisy", x, (b, None, c.horizon, c.action_dim))
        n = x.shape[1]
        t = torch.as_tensor(timesteps, device=x.device)
        if t.dim() == 0:
            t = t.expand(b, 1)
        elif t.dim() == 1:
            check_shape("timesteps", t, (b,))
            t = t[:, None]
        elif t.dim() == 2:
            check_shape("timesteps", t, (b, n))
        else:
            raise ValueError(f"timesteps has shape {tuple(t.shape)}, expected (), (B,) or (B, N)")
        kvs, bias = self._scene(tokens, pad_mask, n)
        offset, shifts = self._conditions(t, ego_token)
        out = self._denoise(x, offset, shifts, kvs, bias)
        return out[:, 0] if squeeze else out

    # ---------------------------------------------------------------- sampling
    @torch.no_grad()
    def sample(
        self,
        tokens: Tensor,
        pad_mask: Tensor,
        ego_token: Tensor,
        num_proposals: int | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        scheduler: DDPMScheduler | DDIMScheduler | None = None,
    ) -> Tensor:
        """Denoise N proposals per sample.

        Parameters
        ----------
        tokens : Tensor, shape (B, T, d)
        pad_mask : Tensor of bool, shape (B, T)
            True marks padding.
        ego_token : Tensor, shape (B, d)
        num_proposals : int, optional
            N (``cfg.num_proposals`` otherwise).
        generator : torch.Generator or list of torch.Generator, optional
            Source of the initial noise and of the DDPM step noise; the same seed gives the same
            proposals. A list holds one generator per sample: sample ``b``'s noise is drawn
            from ``generator[b]`` alone, as a batch of one would draw it, so that a batch of
            episodes gets each episode's own proposals (deterministic samplers only: DDIM with
            eta 0).
        scheduler : diffusers.DDPMScheduler or diffusers.DDIMScheduler, optional
            Sample with this scheduler, at the timesteps it is set to, instead of
            :attr:`sampler` (another sampler or step count for one caller, without changing
            the model; build it with :meth:`DiffusionPolicyConfig.make_scheduler`).

        Returns
        -------
        Tensor, shape (B, N, horizon, 2)
            Actions (throttle with brake as -1, steer); in [-1, 1] with ``clip_sample``.
        """
        c = self.cfg
        check_scene(tokens, pad_mask, ego_token, c.d_model)
        n = c.num_proposals if num_proposals is None else num_proposals
        check_positive_int("num_proposals", n)
        b = tokens.shape[0]
        shape = (b, n, c.horizon, c.action_dim)
        x = _initial_noise(shape, generator, tokens).to(tokens.device)
        x = x * self.sampler.init_noise_sigma
        if scheduler is None:
            sched = self.sampler
            if sched.num_inference_steps != c.inference_steps:
                sched.set_timesteps(c.inference_steps)
        else:
            if not isinstance(scheduler, DDPMScheduler | DDIMScheduler):
                raise ValueError(
                    f"scheduler must be a diffusers DDPMScheduler or DDIMScheduler, got "
                    f"{type(scheduler).__name__}"
                )
            if scheduler.num_inference_steps is None:
                raise ValueError("scheduler has no timesteps; call its set_timesteps first")
            sched = scheduler
        ddim = isinstance(sched, DDIMScheduler)
        if isinstance(generator, list) and not (ddim and c.ddim_eta == 0):
            raise ValueError(
                "one generator per sample needs a deterministic sampler (DDIM, eta 0): the "
                "scheduler's step noise takes one generator"
            )
        kvs, bias = self._scene(tokens, pad_mask, n)
        # the conditions of all denoising steps at once
        offset, shifts = self._conditions(sched.timesteps.to(x.device), ego_token)
        step_kwargs = {"eta": c.ddim_eta} if ddim else {}
        fast = _deterministic_ddim(sched, c.ddim_eta) if ddim else None
        for i, t in enumerate(sched.timesteps):
            step = slice(i, i + 1)
            out = self._denoise(x, offset[:, step], [s[:, step] for s in shifts], kvs, bias)
            if fast is None:
                x = sched.step(out, t, x, generator=generator, **step_kwargs).prev_sample
                continue
            sqrt_beta, sqrt_alpha, sqrt_alpha_prev, direction, clip = fast[i]
            original = (x - sqrt_beta * out) / sqrt_alpha
            if clip is not None:
                original = original.clamp(-clip, clip)
            x = sqrt_alpha_prev * original + direction * out
        if c.clip_sample:
            x = x.clamp(-1.0, 1.0)
        return x
