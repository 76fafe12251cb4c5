"""Training tensors from a collection: model inputs, targets and per-anchor labels.

Held-out validation is split by episode (scenario, seed), never by sample, because samples of
one episode are nearly identical.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from learned.labels import LABEL_KEYS
from learned.schema import MODEL_INPUTS
from sim.observation import Observation

TARGETS = ("traj", "ctrl", "ctrl_seq")


def to_tensors(arrays: dict[str, np.ndarray], keys: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """Return the named arrays as tensors (float32, bool masks kept bool)."""
    out = {}
    for key in keys:
        value = np.asarray(arrays[key])
        if value.dtype == np.bool_:
            out[key] = torch.from_numpy(value.copy())
        else:
            out[key] = torch.from_numpy(value.astype(np.float32))
    return out


def observation_batch(observation: Observation) -> dict[str, torch.Tensor]:
    """Return the model inputs of one :class:`sim.observation.Observation` as a batch of one."""
    arrays = {key: getattr(observation, key) for key in MODEL_INPUTS}
    return {key: value[None] for key, value in to_tensors(arrays, MODEL_INPUTS).items()}


def collate(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack model-input batches along the batch axis (one batch is returned as it is)."""
    if len(batches) == 1:
        return batches[0]
    return {key: torch.cat([b[key] for b in batches]) for key in batches[0]}


def episode_split(
    arrays: dict[str, np.ndarray], val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Split sample indices into train and validation by whole episodes.

    Parameters
    ----------
    arrays : dict
        Collection arrays (needs ``scenario`` and ``seed``).
    val_fraction : float
        Fraction of episodes held out, in [0, 1).
    seed : int
        Seed of the split.

    Returns
    -------
    train, val : ndarray of int
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    episode = arrays["scenario"].astype(np.int64) * 10_000_000 + arrays["seed"].astype(np.int64)
    unique = np.unique(episode)
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * unique.size))
    if val_fraction > 0 and unique.size > 1:
        n_val = min(max(n_val, 1), unique.size - 1)  # at least one episode on each side
    held = rng.choice(unique, size=n_val, replace=False) if n_val else np.array([], np.int64)
    is_val = np.isin(episode, held)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


class TrainingSet:
    """Samples as tensors with random mini-batches.

    Parameters
    ----------
    arrays : dict of str to ndarray
        Collection arrays.
    labels : dict of str to ndarray, optional
        Per-anchor metric labels ``(S, V)`` (see :func:`learned.labels.metric_labels`).
    indices : ndarray of int, optional
        The subset of samples to use (all otherwise).
    """

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        labels: dict[str, np.ndarray] | None = None,
        indices: np.ndarray | None = None,
    ) -> None:
        idx = np.arange(arrays["step"].shape[0]) if indices is None else np.asarray(indices)
        if idx.size == 0:
            raise ValueError("the training set holds no samples")
        subset = {k: arrays[k][idx] for k in (*MODEL_INPUTS, *TARGETS)}
        self.tensors = to_tensors(subset, (*MODEL_INPUTS, *TARGETS))
        if labels is not None:
            for key in LABEL_KEYS:
                if labels[key].shape[0] != arrays["step"].shape[0]:
                    raise ValueError(
                        f"labels[{key!r}] hold {labels[key].shape[0]} samples, the data "
                        f"{arrays['step'].shape[0]}"
                    )
                self.tensors[key] = torch.from_numpy(labels[key][idx].astype(np.float32))
        self.has_labels = labels is not None

    def __len__(self) -> int:
        return int(self.tensors["traj"].shape[0])

    def batch(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """Return the samples at ``index``."""
        return {k: v[index] for k, v in self.tensors.items()}

    def batches(self, batch_size: int, generator: torch.Generator) -> Iterator[dict]:
        """Yield random mini-batches forever (a fresh permutation per epoch)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        n = len(self)
        while True:
            order = torch.randperm(n, generator=generator)
            for start in range(0, n - min(batch_size, n) + 1, min(batch_size, n)):
                yield self.batch(order[start : start + batch_size])
