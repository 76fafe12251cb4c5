"""The three learned branches on one shared scene encoder, and their joint configuration."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from learned.encoder import EncodedScene, SceneEncoder, SceneEncoderConfig
from learned.pi_ctrl import ControlDecoder, ControlDecoderConfig, check_frequency
from learned.pi_dp import DiffusionPolicy, DiffusionPolicyConfig
from learned.pi_traj import LEGACY_METRIC_HEADS, TrajectoryDecoder, TrajectoryDecoderConfig
from sim.observation import EGO_FEATURES


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of every part of :class:`HydraModel`, and the rates of pi_ctrl and pi_dp.

    The control decoder's and the diffusion policy's sequence rates are
    ``ctrl.frequency_hz`` (2 Hz by default) and ``dp.frequency_hz`` (10 Hz by default); the
    planner reads them from here (the loaded checkpoint's config), never from a global.
    """

    encoder: SceneEncoderConfig = field(default_factory=SceneEncoderConfig)
    traj: TrajectoryDecoderConfig = field(default_factory=TrajectoryDecoderConfig)
    ctrl: ControlDecoderConfig = field(default_factory=ControlDecoderConfig)
    dp: DiffusionPolicyConfig = field(default_factory=DiffusionPolicyConfig)

    def __post_init__(self) -> None:
        widths = {
            "encoder": self.encoder.d_model,
            "traj": self.traj.d_model,
            "ctrl": self.ctrl.d_model,
            "dp": self.dp.d_model,
        }
        if len(set(widths.values())) != 1:
            raise ValueError(f"all parts must share one d_model, got {widths}")

    def to_json(self) -> dict:
        """Return a JSON-serialisable dict (what the checkpoint stores, frequencies included)."""
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> ModelConfig:
        """Inverse of :meth:`to_json`; raises ``ValueError`` on unknown or invalid keys.

        A missing key takes its default: a checkpoint written before the frequency setting
        existed loads as pi_ctrl at 2 Hz and pi_dp at 10 Hz, which is how it was trained. One
        whose pi_traj section names no metric heads has the three of
        :data:`learned.pi_traj.LEGACY_METRIC_HEADS`, and one whose encoder section names no
        ego features reads all of ``sim.observation.EGO_FEATURES``.
        """
        parts = {"encoder": SceneEncoderConfig, "traj": TrajectoryDecoderConfig}
        parts.update({"ctrl": ControlDecoderConfig, "dp": DiffusionPolicyConfig})
        unknown = sorted(set(data) - set(parts))
        if unknown:
            raise ValueError(f"unknown model config sections {unknown}")
        sections = {name: dict(data.get(name, {})) for name in parts}
        sections["traj"].setdefault("metrics", LEGACY_METRIC_HEADS)
        sections["encoder"].setdefault("ego_features", EGO_FEATURES)
        built = {}
        for name, kind in parts.items():
            try:
                built[name] = kind(**_tuples(sections[name]))
            except TypeError as exc:
                raise ValueError(f"model config section {name!r}: {exc}") from exc
        return cls(**built)

    @classmethod
    def sized(
        cls, d_model: int = 64, vocab_size: int = 1024, ctrl_hz: int = 2, dp_hz: int = 10
    ) -> ModelConfig:
        """Return the default configuration at width ``d_model`` with ``vocab_size`` anchors.

        Parameters
        ----------
        d_model : int
            Token width of every part.
        vocab_size : int
            Anchors of pi_traj's vocabulary.
        ctrl_hz, dp_hz : {2, 10}
            Rates of pi_ctrl and pi_dp; each branch predicts every tuple the data holds at its
            rate (2 Hz: 4 tuples, 2 s; 10 Hz: 10 tuples, 1 s).

        Raises
        ------
        ValueError
            On a size that is not a positive integer or a rate other than 2 or 10 (named).
        """
        check_frequency("ctrl_hz", ctrl_hz)
        check_frequency("dp_hz", dp_hz)
        return cls(
            SceneEncoderConfig(d_model=d_model),
            TrajectoryDecoderConfig(d_model=d_model, vocab_size=vocab_size),
            ControlDecoderConfig(d_model=d_model, frequency_hz=ctrl_hz),
            DiffusionPolicyConfig(d_model=d_model, frequency_hz=dp_hz),
        )


def _tuples(data: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}


class HydraModel(nn.Module):
    """Scene encoder plus pi_traj, pi_ctrl and pi_dp.

    Parameters
    ----------
    config : ModelConfig
        Sizes.
    anchors : Tensor, shape (V, 6, 2), optional
        The trajectory vocabulary (zeros until a checkpoint is loaded otherwise).
    """

    def __init__(self, config: ModelConfig, anchors: torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config
        self.encoder = SceneEncoder(config.encoder)
        self.pi_traj = TrajectoryDecoder(config.traj, anchors)
        self.pi_ctrl = ControlDecoder(config.ctrl)
        self.pi_dp = DiffusionPolicy(config.dp)

    def encode(self, batch: dict[str, torch.Tensor]) -> EncodedScene:
        """Encode the model inputs of ``batch``."""
        return self.encoder(batch)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[EncodedScene, dict, dict]:
        """Return the encoding and the pi_traj and pi_ctrl outputs (pi_dp samples separately)."""
        scene = self.encoder(batch)
        return scene, self.pi_traj(*scene), self.pi_ctrl(*scene)
