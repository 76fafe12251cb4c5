"""Per-feature standardisation of the model inputs, fitted once on the training set.

The statistics live in registered buffers, so they travel in the model's ``state_dict`` (and
therefore in the checkpoint) and follow the model across devices. Besides the means and
standard deviations, :meth:`FeatureNormalizer.fit` keeps each feature's range in the training
set, so that a policy can say which inputs it meets out of that range
(:mod:`learned.input_range`); a checkpoint saved before ranges were kept loads with none.
Masked entries (padding agents and lane points) are ignored by :meth:`FeatureNormalizer.fit`
and stay exactly zero in the output of :meth:`FeatureNormalizer.forward`, whatever they held
before.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES

ROUTE_FEATURES = ("x", "y")
FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "ego": EGO_FEATURES,
    "agents": AGENT_FEATURES,
    "lanes": LANE_FEATURES,
    "route": ROUTE_FEATURES,
}
"""Normalised input field -> names of its last-axis features."""
GROUP_MASKS: dict[str, str | None] = {
    "ego": None,
    "agents": "agent_mask",
    "lanes": "lane_mask",
    "route": None,
}
"""Normalised input field -> the boolean mask field that marks its valid entries (None: all)."""
DEFAULT_UNSCALED = (
    "ego.nav_left",
    "ego.nav_straight",
    "ego.nav_right",
    "agents.cos_yaw",
    "agents.sin_yaw",
    "agents.is_static",
    "lanes.cos_yaw",
    "lanes.sin_yaw",
)
"""Features left as they are: one-hot, binary, or already bounded in [-1, 1]. Standardising a
nearly constant one (the cosine of a lane heading on a straight road) would blow it up."""


@dataclass(frozen=True)
class NormalizerConfig:
    """Options of :class:`FeatureNormalizer`.

    Parameters
    ----------
    std_floor : float
        Lower bound on a fitted standard deviation.
    unscaled : tuple of str
        Features kept unscaled (mean 0, std 1), named ``"<field>.<feature>"`` with the field one
        of ``ego``, ``agents``, ``lanes``, ``route`` and the feature one of its names in
        :data:`FEATURE_GROUPS`.
    """

    std_floor: float = 1e-3
    unscaled: tuple[str, ...] = DEFAULT_UNSCALED

    def __post_init__(self) -> None:
        object.__setattr__(self, "unscaled", tuple(self.unscaled))
        if not (isinstance(self.std_floor, int | float) and math.isfinite(self.std_floor)):
            raise ValueError(f"std_floor must be a finite number, got {self.std_floor!r}")
        if self.std_floor <= 0:
            raise ValueError(f"std_floor must be positive, got {self.std_floor!r}")
        for name in self.unscaled:
            group, _, feature = str(name).partition(".")
            if group not in FEATURE_GROUPS or feature not in FEATURE_GROUPS[group]:
                raise ValueError(
                    f"unscaled feature {name!r} is not '<field>.<feature>' with field in "
                    f"{sorted(FEATURE_GROUPS)} and a feature of that field"
                )


class FeatureNormalizer(nn.Module):
    """Standardise ``ego``, ``agents``, ``lanes`` and ``route`` feature by feature.

    Parameters
    ----------
    cfg : NormalizerConfig, optional
        Options (the defaults otherwise).

    Notes
    -----
    Buffers ``<field>_mean``, ``<field>_std``, ``<field>_min`` and ``<field>_max`` (one entry
    per feature), ``fitted`` and ``range_fitted`` (bool scalars) are persistent. Before
    :meth:`fit` the transform is the identity (apart from zeroing masked entries). A state dict
    without the range buffers (saved before they existed) is completed with these unfitted ones
    by ``learned.checkpoint``, so that it loads with ``range_fitted`` false.
    """

    RANGE_BUFFERS = ("min", "max")

    def __init__(self, cfg: NormalizerConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else NormalizerConfig()
        for group, names in FEATURE_GROUPS.items():
            self.register_buffer(f"{group}_mean", torch.zeros(len(names)))
            self.register_buffer(f"{group}_std", torch.ones(len(names)))
            self.register_buffer(f"{group}_min", torch.full((len(names),), -math.inf))
            self.register_buffer(f"{group}_max", torch.full((len(names),), math.inf))
        self.register_buffer("fitted", torch.tensor(False))
        self.register_buffer("range_fitted", torch.tensor(False))

    @staticmethod
    def range_buffer_names() -> tuple[str, ...]:
        """Return the names of the range buffers (absent from checkpoints saved before them)."""
        bounds = FeatureNormalizer.RANGE_BUFFERS
        return (*(f"{g}_{b}" for g in FEATURE_GROUPS for b in bounds), "range_fitted")

    def _unscaled_index(self, group: str) -> list[int]:
        names = FEATURE_GROUPS[group]
        return [names.index(n.split(".", 1)[1]) for n in self.cfg.unscaled if n.startswith(group)]

    @torch.no_grad()
    def fit(self, arrays: Mapping[str, np.ndarray]) -> FeatureNormalizer:
        """Fit the means and standard deviations on stacked samples.

        Parameters
        ----------
        arrays : mapping of str to ndarray
            At least ``ego`` (S, E), ``agents`` (S, K, 9), ``agent_mask`` (S, K), ``lanes``
            (S, M, P, 5), ``lane_mask`` (S, M, P) and ``route`` (S, R, 2).

        Returns
        -------
        FeatureNormalizer
            ``self``, fitted. A field without any valid entry keeps mean 0 and std 1 (and no
            range: minus to plus infinity).

        Raises
        ------
        ValueError
            On a missing field, a wrong feature count, or a mask whose shape does not match.
        """
        for group, names in FEATURE_GROUPS.items():
            if group not in arrays:
                raise ValueError(f"fit: missing field {group!r}")
            values = np.asarray(arrays[group], dtype=np.float64)
            if values.ndim < 2 or values.shape[-1] != len(names):
                raise ValueError(
                    f"fit: field {group!r} has shape {values.shape}, expected (..., {len(names)})"
                )
            mask_name = GROUP_MASKS[group]
            if mask_name is not None:
                if mask_name not in arrays:
                    raise ValueError(f"fit: missing mask field {mask_name!r}")
                mask = np.asarray(arrays[mask_name], dtype=bool)
                if mask.shape != values.shape[:-1]:
                    raise ValueError(
                        f"fit: mask {mask_name!r} has shape {mask.shape}, expected "
                        f"{values.shape[:-1]} to match {group!r}"
                    )
                rows = values[mask]
            else:
                rows = values.reshape(-1, len(names))
            mean = np.zeros(len(names))
            std = np.ones(len(names))
            low = np.full(len(names), -np.inf)
            high = np.full(len(names), np.inf)
            if rows.shape[0] > 0:
                mean = rows.mean(axis=0)
                std = np.maximum(rows.std(axis=0), self.cfg.std_floor)
                low, high = rows.min(axis=0), rows.max(axis=0)
            keep = self._unscaled_index(group)
            mean[keep] = 0.0
            std[keep] = 1.0
            getattr(self, f"{group}_mean").copy_(torch.as_tensor(mean))
            getattr(self, f"{group}_std").copy_(torch.as_tensor(std))
            getattr(self, f"{group}_min").copy_(torch.as_tensor(low))
            getattr(self, f"{group}_max").copy_(torch.as_tensor(high))
        self.fitted.fill_(True)
        self.range_fitted.fill_(True)
        return self

    @torch.no_grad()
    def extremes(self, batch: Mapping[str, Tensor]) -> dict[str, tuple[Tensor, Tensor]]:
        """Return each field's smallest and largest valid value per feature and batch row.

        Parameters
        ----------
        batch : mapping of str to Tensor
            Model inputs with a leading batch axis (as for :meth:`forward`).

        Returns
        -------
        dict of str to (Tensor, Tensor)
            Field -> ``(low, high)``, each ``(B, features)``; a row without a valid entry
            holds ``+inf`` and ``-inf``.
        """
        out = {}
        for group, names in FEATURE_GROUPS.items():
            x = batch[group].reshape(batch[group].shape[0], -1, len(names))
            mask_name = GROUP_MASKS[group]
            valid = (
                torch.ones(x.shape[:2], dtype=torch.bool)
                if mask_name is None
                else batch[mask_name].reshape(x.shape[0], -1)
            )[..., None]
            low = torch.where(valid, x, torch.full_like(x, math.inf)).amin(dim=1)
            high = torch.where(valid, x, torch.full_like(x, -math.inf)).amax(dim=1)
            out[group] = (low, high)
        return out

    def forward(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Return a normalised shallow copy of ``batch``.

        Parameters
        ----------
        batch : mapping of str to Tensor
            Model inputs (see ``learned.schema.MODEL_INPUTS``) with a leading batch axis; other
            keys are passed through untouched.

        Returns
        -------
        dict of str to Tensor
            ``ego``, ``agents``, ``lanes`` and ``route`` replaced by ``(x - mean) / std``, masked
            entries set to zero.

        Raises
        ------
        ValueError
            On a missing field or a wrong feature count.
        """
        out = dict(batch)
        for group, names in FEATURE_GROUPS.items():
            if group not in batch:
                raise ValueError(f"normalizer: missing field {group!r}")
            x = batch[group]
            if x.dim() < 2 or x.shape[-1] != len(names):
                raise ValueError(
                    f"normalizer: field {group!r} has shape {tuple(x.shape)}, "
                    f"expected (B, ..., {len(names)})"
                )
            y = (x - getattr(self, f"{group}_mean")) / getattr(self, f"{group}_std")
            mask_name = GROUP_MASKS[group]
            if mask_name is not None:
                if mask_name not in batch:
                    raise ValueError(f"normalizer: missing mask field {mask_name!r}")
                y = torch.where(batch[mask_name][..., None], y, torch.zeros_like(y))
            out[group] = y
        return out
