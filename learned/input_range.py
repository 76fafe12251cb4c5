"""Which model inputs leave the range the normaliser was fitted on, over one episode.

A learned policy meets inputs its training set never held (a 30 m/s speed limit against at
most 25, a fifth lane, fifty vehicles) without any sign of it in its outputs. The normaliser
keeps each feature's range in the training set (:class:`~learned.normalizer.FeatureNormalizer`);
:class:`InputRangeMonitor` compares every step's valid inputs with it and keeps, per feature,
the steps it was out of range and the value farthest out. The learned policies report its
:meth:`InputRangeMonitor.summary` at the end of an episode (``sim.policy.Policy.summary``),
and ``report.md`` lists the features.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from torch import Tensor

from learned.normalizer import FEATURE_GROUPS, FeatureNormalizer


class InputRangeMonitor:
    """Per-episode record of inputs outside the normaliser's fitted range.

    Parameters
    ----------
    normalizer : FeatureNormalizer
        The model's normaliser. If it has no fitted range (a checkpoint saved before ranges
        were kept), nothing is recorded and :meth:`summary` says so.
    """

    def __init__(self, normalizer: FeatureNormalizer) -> None:
        self.known = bool(normalizer.range_fitted)
        self.bounds = {
            group: (
                getattr(normalizer, f"{group}_min").numpy().astype(float),
                getattr(normalizer, f"{group}_max").numpy().astype(float),
                getattr(normalizer, f"{group}_std").numpy().astype(float),
            )
            for group in FEATURE_GROUPS
        }
        self.normalizer = normalizer
        self.reset()

    def reset(self) -> None:
        """Forget the episode so far."""
        self.steps = 0
        self.out: dict[str, dict] = {}

    def update(self, batch: Mapping[str, Tensor], row: int = 0) -> None:
        """Record one step: row ``row`` of the raw (not yet normalised) model inputs ``batch``."""
        self.record(self.normalizer.extremes(batch) if self.known else {}, row)

    def record(self, extremes: Mapping[str, tuple[Tensor, Tensor]], row: int = 0) -> None:
        """Record one step from a batch's per-field extremes (:meth:`FeatureNormalizer.extremes`).

        A batched policy computes the extremes once for all its episodes and gives each
        episode's monitor its ``row``.
        """
        self.steps += 1
        if not self.known:
            return
        for group, (low, high) in extremes.items():
            fit_low, fit_high, std = self.bounds[group]
            seen_low = low[row].numpy().astype(float)
            seen_high = high[row].numpy().astype(float)
            below = np.where(np.isfinite(seen_low), fit_low - seen_low, 0.0)
            above = np.where(np.isfinite(seen_high), seen_high - fit_high, 0.0)
            for index in np.flatnonzero((below > 0) | (above > 0)):
                name = f"{group}.{FEATURE_GROUPS[group][index]}"
                excess, value = (
                    (below[index], seen_low[index])
                    if below[index] >= above[index]
                    else (above[index], seen_high[index])
                )
                entry = self.out.setdefault(
                    name,
                    {
                        "steps": 0,
                        "excess": 0.0,
                        "value": float(value),
                        "fitted": [float(fit_low[index]), float(fit_high[index])],
                    },
                )
                entry["steps"] += 1
                if excess > entry["excess"]:
                    entry["excess"] = float(excess)
                    entry["excess_std"] = float(excess / std[index])
                    entry["value"] = float(value)

    def summary(self) -> dict:
        """Return the episode's record.

        Returns
        -------
        dict
            ``{"known": bool, "steps": int, "features": {name: {"steps", "value", "fitted",
            "excess", "excess_std"}}}``: per feature out of range, the steps it was, its value
            farthest out, the fitted ``[min, max]``, and by how much it left it (in the
            feature's unit and in fitted standard deviations).
        """
        features = {name: dict(entry) for name, entry in sorted(self.out.items())}
        return {"known": self.known, "steps": self.steps, "features": features}
