"""``hydranext train``: vocabulary, metric labels and the joint training of the three branches.

The recipe: load a collection (hashes verified), build the k-means vocabulary over the expert
trajectories, label every sample against every anchor, split the episodes into training and
validation, fit the input normaliser, then minimise L_traj + L_ctrl + L_dp with AdamW and a
cosine schedule, keeping an exponential moving average of the diffusion weights (the EMA copy
is what the checkpoint ships). The vocabulary and labels are cached next to the output, and a
training state is saved every ``checkpoint_every`` steps, so an interrupted run resumes.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as nnf
from tqdm.auto import tqdm

from learned.checkpoint import load_model, save_checkpoint, write_config
from learned.collection import CODE_VERSION, load_collections
from learned.dataset import LABEL_KEYS, TrainingSet, episode_split
from learned.encoder import PAPER_EGO_FEATURES, STATUS_EGO_FEATURES
from learned.labels import LabelConfig, metric_labels
from learned.losses import (
    LossWeights,
    control_loss,
    diffusion_loss,
    expert_sequence,
    trajectory_loss,
)
from learned.model import HydraModel, ModelConfig
from learned.pi_ctrl import check_frequency
from learned.pi_traj import (
    LEGACY_METRIC_HEADS,
    METRIC_HEADS,
    ScoreWeights,
    TrajectoryDecoderConfig,
)
from learned.vocabulary import build_vocabulary, stop_anchors
from sim.files import atomic_write
from sim.observation import EGO_FEATURES
from sim.scenarios import DATA_IDS
from sim.seeds import HELD_OUT, check_seeds

EGO_STATUS_CHOICES = {
    "status": STATUS_EGO_FEATURES,
    "all": EGO_FEATURES,
    "paper": PAPER_EGO_FEATURES,
}
"""``TrainConfig.ego_status``: the ego features the encoder reads."""

RECIPES: dict[str, dict] = {
    "release": {},
    "paper": {
        "vocab_size": 4096,
        "stop_anchors": False,
        "metrics": LEGACY_METRIC_HEADS,
        "progress_reference": "expert",
        "ego_status": "paper",
        "losses": {"col": 1.0, "brake": 1.0, "throttle_all_steps": True},
    },
}
"""Named training recipes (:meth:`TrainConfig.from_recipe`). ``release``: the defaults.
``paper``: the paper's training settings: 4096 k-means anchors, the three metric heads
collision, soft lane keeping and ego progress, progress normalised by the expert's, the ego
status of speed and one-hot command, and the losses summed with weight 1 each (the release's
code weights collision 2 and brake 5), the throttle over every step."""

POSITIVE_INT_FIELDS = (
    "steps",
    "batch_size",
    "traj_batch_size",
    "vocab_size",
    "d_model",
    "log_every",
    "eval_every",
    "checkpoint_every",
    "threads",
)
"""The :class:`TrainConfig` fields that must be integers >= 1."""


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe.

    Parameters
    ----------
    steps : int
        Optimiser steps.
    batch_size : int
        Samples per step for the encoder, pi_ctrl and pi_dp.
    traj_batch_size : int
        Samples of each batch that also train pi_traj (its loss scores every anchor of the
        vocabulary for every sample, which dominates the cost of a step on a CPU).
    lr, weight_decay : float
        AdamW settings. The paper trains at 2e-4 for many GPU epochs; on this recipe's CPU
        budget 1e-3 reaches a lower validation loss at every step measured (at step 500:
        6.52 against 7.38), so it is the default here.
    warmup_steps : int
        Linear warm-up before the cosine decay.
    ema_decay : float
        Decay of the moving average of the pi_dp weights.
    vocab_size : int
        Anchors of the vocabulary (k-means clusters, and the stop anchors if any).
    stop_anchors : bool
        Add :func:`learned.vocabulary.stop_anchors` (straight stops at 2-30 m) to the
        vocabulary: k-means over expert data gives none that stops beyond 5 m, so no anchor
        could wait at a stop line. Checkpoints before this option had none.
    d_model : int
        Token width of every part.
    val_fraction : float
        Fraction of episodes held out for validation.
    seed : int
        Seeds the vocabulary, the split, the initialisation, the batches and the noise.
    log_every, eval_every, checkpoint_every : int
        Intervals in steps.
    threads : int
        torch intra-op threads.
    losses : LossWeights
        Loss weights.
    ctrl_hz : {2, 10}
        Rate of pi_ctrl's sequence: 2 Hz (4 queries 0.5 s apart, on ``ctrl``) or 10 Hz (10
        queries 0.1 s apart, on ``ctrl_seq``). Stored in the checkpoint's model config.
    dp_hz : {2, 10}
        Rate of pi_dp's sequences: 10 Hz (10 steps, 1 s, on ``ctrl_seq``) or 2 Hz (4 steps,
        2 s, on ``ctrl``). Stored in the checkpoint's model config.
    exclude_failed : bool
        Train only on the episodes in which the expert succeeded (``manifest.json``'s
        per-episode ``success``); validation keeps every held-out episode.
    ego_status : {"status", "all", "paper"}
        The encoder's ego features: ``"status"`` (speed, navigation, target point, speed
        limit; :data:`learned.encoder.STATUS_EGO_FEATURES`) or ``"all"`` (also the measured
        acceleration, yaw rate and wheel angle, as checkpoints before this option read) or
        ``"paper"`` (speed and the one-hot command, :data:`learned.encoder.PAPER_EGO_FEATURES`).
    metrics : tuple of str
        pi_traj's metric heads, a subset of :data:`learned.pi_traj.METRIC_HEADS` in its order
        (all five by default; the first three are the checkpoints before ``speed_limit``, the
        first four those before ``right_of_way``).
    progress_reference : {"best", "expert"}
        What the progress label measures against (:class:`learned.labels.LabelConfig`).
    allow_held_out : bool
        Train on a collection that holds validation, evaluation or test seeds (refused
        otherwise; ``hydranext train --allow-eval-seeds``, for reports only). Recorded in the
        checkpoint's ``train`` config.
    """

    steps: int = 5000
    batch_size: int = 128
    traj_batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    ema_decay: float = 0.995
    vocab_size: int = 1024
    stop_anchors: bool = True
    d_model: int = 64
    val_fraction: float = 0.05
    seed: int = 0
    log_every: int = 25
    eval_every: int = 250
    checkpoint_every: int = 250
    threads: int = 1
    losses: LossWeights = field(default_factory=LossWeights)
    ctrl_hz: int = 2
    dp_hz: int = 10
    exclude_failed: bool = False
    ego_status: str = "status"
    metrics: tuple[str, ...] = METRIC_HEADS
    progress_reference: str = "best"
    allow_held_out: bool = False

    @classmethod
    def from_recipe(cls, recipe: str = "release", **overrides) -> TrainConfig:
        """Return the config of a named recipe (:data:`RECIPES`), with ``overrides`` on top.

        Raises
        ------
        ValueError
            For an unknown recipe, naming it and the known ones.
        """
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}; known: {', '.join(RECIPES)}")
        values = dict(RECIPES[recipe])
        if "losses" in values:
            values["losses"] = LossWeights(**values["losses"])
        return cls(**{**values, **overrides})

    def label_config(self) -> LabelConfig:
        """Return the metric-label parameters this recipe trains on."""
        return LabelConfig(progress_reference=self.progress_reference)

    def __post_init__(self) -> None:
        self.label_config()  # validates progress_reference, naming it
        object.__setattr__(self, "metrics", tuple(self.metrics))
        TrajectoryDecoderConfig(metrics=self.metrics)  # validates, naming the field
        if self.ego_status not in EGO_STATUS_CHOICES:
            raise ValueError(
                f"ego_status must be one of {sorted(EGO_STATUS_CHOICES)}, got {self.ego_status!r}"
            )
        if isinstance(self.losses, dict):
            object.__setattr__(self, "losses", LossWeights(**self.losses))
        check_frequency("ctrl_hz", self.ctrl_hz)
        check_frequency("dp_hz", self.dp_hz)
        for name in ("exclude_failed", "stop_anchors"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name in POSITIVE_INT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("warmup_steps", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        for name in ("lr", "weight_decay", "ema_decay", "val_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a real number, got {value!r}")
        if self.traj_batch_size > self.batch_size:
            raise ValueError(
                f"traj_batch_size {self.traj_batch_size} exceeds batch_size {self.batch_size}"
            )
        if not (isinstance(self.warmup_steps, int) and self.warmup_steps >= 0):
            raise ValueError(
                f"warmup_steps must be a non-negative integer, got {self.warmup_steps}"
            )
        for name in ("lr", "weight_decay"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def vocabulary_and_labels(
    arrays: dict,
    config: TrainConfig,
    cache_dir: Path,
    data_hash: str,
    progress: bool = True,
    fit_indices: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Build (or load from the cache) the vocabulary and the per-anchor labels.

    Parameters
    ----------
    arrays : dict
        The collection's samples.
    config : TrainConfig
    cache_dir : Path
        Where the cache file goes.
    data_hash : str
        The collection's content hash (part of the cache key).
    progress : bool
        Print timings.
    fit_indices : ndarray of int, optional
        The samples k-means is fitted on (the training episodes, so that the held-out
        calibration episodes never shape the vocabulary); every sample when None (how
        checkpoints recording ``vocabulary_fit = "all"`` were built). The labels cover every
        sample either way.
    """
    label_config = config.label_config()
    label_key = hashlib.sha256(json.dumps(asdict(label_config), sort_keys=True).encode())
    key = f"{data_hash[:16]}-v{config.vocab_size}-s{config.seed}-l{label_key.hexdigest()[:8]}"
    if config.stop_anchors:
        key += "-stops"
    if fit_indices is not None:
        fit = np.asarray(fit_indices, dtype=np.int64)
        key += f"-f{hashlib.sha256(fit.tobytes()).hexdigest()[:8]}"
    path = cache_dir / f"labels-{key}.npz"
    if path.exists():
        try:
            with np.load(path) as data:
                cached = {k: data[k] for k in data.files}
            if cached["anchors"].shape == (config.vocab_size, 6, 2):
                return cached["anchors"], {k: cached[k] for k in LABEL_KEYS}
        except Exception:  # a corrupt cache is rebuilt
            pass
    start = time.perf_counter()
    trajectories = arrays["traj"] if fit_indices is None else arrays["traj"][fit]
    extra = stop_anchors() if config.stop_anchors else None
    anchors = build_vocabulary(trajectories, config.vocab_size, seed=config.seed, extra=extra)
    if progress:
        print(f"vocabulary: {config.vocab_size} anchors in {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    labels = metric_labels(anchors, arrays, label_config)
    if progress:
        rates = ", ".join(f"{k} {labels[k].mean():.2f}" for k in LABEL_KEYS)
        took = time.perf_counter() - start
        print(f"labels: {arrays['step'].shape[0]} samples in {took:.1f} s ({rates})")
    halves = {k: labels[k].astype(np.float16) for k in LABEL_KEYS}
    atomic_write(path, lambda tmp: np.savez(tmp, anchors=anchors, **halves))
    return anchors, labels


def _losses(
    model: HydraModel, batch: dict, weights: LossWeights, traj_count: int, generator
) -> tuple[torch.Tensor, dict[str, float]]:
    scene = model.encoder(batch)
    nt = min(traj_count, batch["traj"].shape[0])
    sub = type(scene)(scene.tokens[:nt], scene.pad_mask[:nt], scene.ego[:nt])
    traj_out = model.pi_traj(*sub)
    labels = {k: batch[k][:nt] for k in LABEL_KEYS if k in batch} or None
    anchors = model.pi_traj.anchors
    lt, parts_t = trajectory_loss(traj_out, anchors, batch["traj"][:nt], labels, weights)
    ctrl_cfg, dp_cfg = model.pi_ctrl.cfg, model.pi_dp.cfg
    lc, parts_c = control_loss(
        model.pi_ctrl(*scene), expert_sequence(batch, ctrl_cfg), ctrl_cfg, weights
    )
    ld, parts_d = diffusion_loss(
        model.pi_dp,
        scene.tokens,
        scene.pad_mask,
        scene.ego,
        expert_sequence(batch, dp_cfg),
        generator,
        weights,
    )
    parts = {**parts_t, **parts_c, **parts_d}
    return lt + lc + ld, {k: float(v) for k, v in parts.items()}


def successful_samples(arrays: dict, manifest: dict, indices: np.ndarray) -> np.ndarray:
    """Return the ``indices`` whose episode the expert completed without infraction.

    Parameters
    ----------
    arrays : dict
        Collection arrays (``scenario`` index and ``seed`` per sample).
    manifest : dict
        The collection's manifest (per-episode ``scenario`` id, ``seed`` and ``success``).
    indices : ndarray of int
        Sample indices to filter.

    Raises
    ------
    ValueError
        If no sample is left.
    """
    position = {sid: k for k, sid in enumerate(DATA_IDS)}
    good = {
        (position[e["scenario"]], int(e["seed"]))
        for shard in manifest["shards"]
        for e in shard["episodes"]
        if e["success"]
    }
    keys = zip(arrays["scenario"][indices].tolist(), arrays["seed"][indices].tolist(), strict=True)
    kept = np.asarray([i for i, key in zip(indices, keys, strict=True) if key in good], dtype=int)
    if kept.size == 0:
        raise ValueError(
            "exclude_failed leaves no training sample: the expert failed every episode"
        )
    return kept


@torch.no_grad()
def validate(model: HydraModel, data: TrainingSet, config: TrainConfig, seed: int) -> dict:
    """Return the mean validation losses over ``data`` (every sample, fixed diffusion noise)."""
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    n = len(data)
    for start in range(0, n, config.batch_size):
        index = torch.arange(start, min(n, start + config.batch_size))
        total, parts = _losses(model, data.batch(index), config.losses, len(index), generator)
        parts["total"] = float(total)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v * len(index)
    model.train()
    return {k: v / n for k, v in sums.items()}


def train(
    data_dir: str | os.PathLike | list,
    out_dir: str | os.PathLike,
    config: TrainConfig | None = None,
    progress: bool = True,
) -> Path:
    """Train the three branches on a collection and write a checkpoint.

    Parameters
    ----------
    data_dir : path, comma list of paths, or list of paths
        A complete collection (``hydranext collect``), or several trained on as one
        (:func:`learned.collection.load_collections`).
    out_dir : path
        The checkpoint directory; ``train_state.pt``, ``log.csv`` and the label cache live in
        ``<out_dir>/work`` (resumed from when present and the config matches).
    config : TrainConfig, optional
        The recipe (defaults otherwise).
    progress : bool
        Show a progress bar and summaries.

    Returns
    -------
    pathlib.Path
        The checkpoint directory.
    """
    cfg = config if config is not None else TrainConfig()
    torch.set_num_threads(cfg.threads)
    out = Path(out_dir)
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    arrays, manifest = load_collections(data_dir)
    if not cfg.allow_held_out:
        check_seeds(manifest["config"]["seeds"], HELD_OUT, "hydranext train", "--allow-eval-seeds")
    train_idx, val_idx = episode_split(arrays, cfg.val_fraction, cfg.seed)
    anchors, labels = vocabulary_and_labels(
        arrays, cfg, work, manifest["content_hash"], progress, fit_indices=train_idx
    )
    if cfg.exclude_failed:
        train_idx = successful_samples(arrays, manifest, train_idx)
        if progress:
            print(f"training on {train_idx.size} samples of episodes the expert completed")
    train_set = TrainingSet(arrays, labels, train_idx)
    val_set = TrainingSet(arrays, labels, val_idx) if val_idx.size else None

    torch.manual_seed(cfg.seed)
    model_cfg = ModelConfig.sized(cfg.d_model, cfg.vocab_size, cfg.ctrl_hz, cfg.dp_hz)
    model_cfg = dataclasses.replace(
        model_cfg,
        encoder=dataclasses.replace(
            model_cfg.encoder, ego_features=EGO_STATUS_CHOICES[cfg.ego_status]
        ),
        traj=dataclasses.replace(model_cfg.traj, metrics=cfg.metrics),
    )
    model = HydraModel(model_cfg, torch.from_numpy(anchors))
    model.encoder.normalizer.fit({k: arrays[k][train_idx] for k in arrays})
    del arrays
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, cfg.warmup_steps, cfg.steps)
    )
    ema = torch.optim.swa_utils.AveragedModel(
        model.pi_dp, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay)
    )
    generator = torch.Generator().manual_seed(cfg.seed)
    step = 0
    state_path = work / "train_state.pt"
    run_key = {
        "train": _resume_config(cfg),
        "data": manifest["content_hash"],
        "vocabulary_fit": "train",
    }
    if state_path.exists():
        state = torch.load(state_path, weights_only=False)
        if state.get("run_key") == run_key:
            model.load_state_dict(state["model"])
            ema.load_state_dict(state["ema"])
            optimizer.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["schedule"])
            generator.set_state(state["generator"])
            step = int(state["step"])
            if progress:
                print(f"resuming from step {step}")
        elif progress:
            print(
                f"not resuming {state_path} ({run_key_difference(state.get('run_key'), run_key)}); "
                "starting from step 0"
            )
    log_path = work / "log.csv"
    batches = train_set.batches(cfg.batch_size, generator)
    bar = None
    if progress:
        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step")
    writer = _log_writer(log_path, fresh=step == 0)
    val_metrics: dict = {}
    model.train()
    try:
        while step < cfg.steps:
            batch = next(batches)
            loss, parts = _losses(model, batch, cfg.losses, cfg.traj_batch_size, generator)
            if not math.isfinite(float(loss.detach())):
                raise FloatingPointError(f"loss became {float(loss)} at step {step}: {parts}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            schedule.step()
            ema.update_parameters(model.pi_dp)
            step += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {"step": step, "split": "train", "lr": schedule.get_last_lr()[0]}
                writer(row | {"total": float(loss.detach())} | parts)
                if bar is not None:
                    bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            if val_set is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                val_metrics = validate(model, val_set, cfg, cfg.seed + 1)
                writer(
                    {"step": step, "split": "val", "lr": schedule.get_last_lr()[0]} | val_metrics
                )
            if step % cfg.checkpoint_every == 0 and step < cfg.steps:
                snapshot = {
                    "run_key": run_key,
                    "step": step,
                    "model": model.state_dict(),
                    "ema": ema.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "schedule": schedule.state_dict(),
                    "generator": generator.get_state(),
                }
                atomic_write(state_path, lambda tmp, snap=snapshot: torch.save(snap, tmp))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    model.pi_dp.load_state_dict(ema.module.state_dict())
    calibration, score_calibration = {}, {}
    if val_set is not None:
        model_cfg, calibration, score_calibration = calibrate(model, model_cfg, val_set)
    record = {
        "code_version": CODE_VERSION,
        "model": model_cfg.to_json(),
        "train": _json_config(cfg),
        "label_config": asdict(cfg.label_config()),
        "vocab_size": cfg.vocab_size,
        "vocabulary_fit": "train",
        "data": {
            "content_hash": manifest["content_hash"],
            "samples": manifest["samples"],
            "train_samples": int(train_idx.size),
            "val_samples": int(val_idx.size),
            "scenarios": manifest["config"]["scenarios"],
            "seeds": [min(manifest["config"]["seeds"]), max(manifest["config"]["seeds"])],
            **({"parts": manifest["parts"]} if "parts" in manifest else {}),
        },
        "validation": val_metrics,
        "brake_calibration": calibration,
        "score_calibration": score_calibration,
        "parameters": int(sum(p.numel() for p in model.parameters())),
    }
    save_checkpoint(out, model.state_dict(), record)
    return out


@torch.no_grad()
def calibrate_brake_threshold(model: HydraModel, data: TrainingSet) -> dict:
    """Pick pi_ctrl's brake probability threshold on held-out episodes.

    The rule: the threshold on a 0.05 grid in [0.05, 0.95] that maximises the F1 score of the
    first control step's brake decision on the validation episodes (focal loss leaves the
    probabilities uncalibrated, so the release's 0.6 is not a given). Ties go to the lower
    threshold, the one that brakes sooner.

    Returns
    -------
    dict
        ``threshold``, its ``f1``, ``precision``, ``recall`` and the number of braking samples.
    """
    model.eval()
    probs, labels = [], []
    n = len(data)
    for start in range(0, n, 256):
        batch = data.batch(torch.arange(start, min(n, start + 256)))
        scene = model.encoder(batch)
        probs.append(torch.sigmoid(model.pi_ctrl(*scene)["brake"][:, 0]))
        labels.append(batch["ctrl"][:, 0, 0] > 0.5)
    p = torch.cat(probs).numpy()
    y = torch.cat(labels).numpy()
    best = {"threshold": model.pi_ctrl.cfg.brake_threshold, "f1": -1.0}
    if not y.any():  # nothing to calibrate on: keep the configured threshold
        model.train()
        return {**best, "f1": float("nan"), "braking_samples": 0}
    for threshold in np.round(np.arange(0.05, 0.951, 0.05), 2):
        pred = p > threshold
        tp = float((pred & y).sum())
        precision = tp / max(1.0, float(pred.sum()))
        recall = tp / max(1.0, float(y.sum()))
        f1 = 2 * precision * recall / max(1e-9, precision + recall)
        if f1 > best["f1"] + 1e-9:
            best = {"threshold": float(threshold), "f1": f1, "precision": precision}
            best["recall"] = recall
    best["braking_samples"] = int(y.sum())
    model.train()
    return best


SCORE_WEIGHT_GRID = (0.1, 0.3, 1.0, 3.0)
"""Values tried for each metric head's weight (the imitation weight stays at 0.5)."""

MAX_L2_RATIO = 1.2
"""Largest mean L2 to the expert, relative to the release weights', a calibrated score may have."""


@torch.no_grad()
def calibrate_score_weights(
    model: HydraModel, data: TrainingSet, max_l2_ratio: float = MAX_L2_RATIO
) -> dict:
    """Pick pi_traj's inference-score weights on held-out episodes.

    The rule: with the imitation weight at the release's 0.5, every combination of
    ``SCORE_WEIGHT_GRID`` for the model's metric heads is scored by the fraction of validation
    samples whose selected anchor passes all of their labels (no collision, lane keeping,
    progress and speed limit: the per-anchor labels computed from the logged futures). Among the
    combinations whose mean L2 distance to the expert's trajectory stays within
    ``max_l2_ratio`` of the release weights' (0.1 each), the one with the highest pass rate
    wins, ties going to the smaller L2. Without the distance bound the heaviest metric weights
    win and the selected anchors leave the expert far behind (3.3 m mean L2 against 0.8 m on
    the first collection it was tried on): the labels judge an anchor against the logged
    futures of traffic that reacted to the expert, not to that anchor. The release's weights
    are always admissible, so calibration never scores worse than them on the validation set.

    Returns
    -------
    dict
        ``weights`` (a ``ScoreWeights`` as a dict), its ``pass_rate`` and ``l2``, and the
        ``release`` weights' ``pass_rate`` and ``l2`` for comparison.
    """
    model.eval()
    metrics = model.pi_traj.cfg.metrics
    missing = [m for m in metrics if m not in data.tensors]
    if missing:
        raise ValueError(f"calibrate_score_weights: the validation set has no labels {missing}")
    outputs: dict[str, list[torch.Tensor]] = {k: [] for k in ("imitation", *metrics)}
    n = len(data)
    for start in range(0, n, 256):
        batch = data.batch(torch.arange(start, min(n, start + 256)))
        out = model.pi_traj(*model.encoder(batch))
        for key in outputs:
            outputs[key].append(out[key])
    logits = {k: torch.cat(v) for k, v in outputs.items()}
    log_imitation = torch.log_softmax(logits["imitation"], dim=-1)
    log_metric = {k: nnf.logsigmoid(logits[k]) for k in metrics}
    passed = torch.ones_like(log_imitation)
    for key in metrics:
        passed = passed * (data.tensors[key] > 0.5).float()
    anchors = model.pi_traj.anchors  # (V, 6, 2)
    gt = data.tensors["traj"][..., :2]  # (S, 6, 2): positions, without the heading
    rows = torch.arange(n)

    def evaluate(weights: tuple[float, ...]) -> tuple[float, float]:
        score = 0.5 * log_imitation
        for w, key in zip(weights, metrics, strict=True):
            score = score + w * log_metric[key]
        chosen = score.argmax(dim=-1)
        pass_rate = float(passed[rows, chosen].mean())
        l2 = float(torch.linalg.norm(anchors[chosen] - gt, dim=-1).mean())
        return pass_rate, l2

    release_weights = (0.1,) * len(metrics)
    release = evaluate(release_weights)
    best_weights, best = release_weights, release
    for weights in itertools.product(SCORE_WEIGHT_GRID, repeat=len(metrics)):
        result = evaluate(weights)
        if result[1] > max_l2_ratio * release[1] + 1e-9:
            continue
        if result[0] > best[0] + 1e-9 or (abs(result[0] - best[0]) <= 1e-9 and result[1] < best[1]):
            best_weights, best = weights, result
    model.train()
    chosen_weights = ScoreWeights(0.5, **dict(zip(metrics, best_weights, strict=True)))
    return {
        "weights": asdict(chosen_weights),
        "pass_rate": best[0],
        "l2": best[1],
        "release": {"pass_rate": release[0], "l2": release[1]},
        "max_l2_ratio": float(max_l2_ratio),
        "samples": n,
    }


def calibrate(
    model: HydraModel, model_cfg: ModelConfig, val_set: TrainingSet
) -> tuple[ModelConfig, dict, dict]:
    """Calibrate the brake threshold and, with labels, the score weights on ``val_set``.

    Returns
    -------
    model_cfg : ModelConfig
        ``model_cfg`` with the chosen threshold and weights.
    brake, score : dict
        What :func:`calibrate_brake_threshold` and :func:`calibrate_score_weights` report
        (``score`` is empty when ``val_set`` holds no labels).
    """
    brake = calibrate_brake_threshold(model, val_set)
    model_cfg = dataclasses.replace(
        model_cfg, ctrl=dataclasses.replace(model_cfg.ctrl, brake_threshold=brake["threshold"])
    )
    score: dict = {}
    if val_set.has_labels:
        score = calibrate_score_weights(model, val_set)
        weights = ScoreWeights(**score["weights"])
        model_cfg = dataclasses.replace(
            model_cfg, traj=dataclasses.replace(model_cfg.traj, score=weights)
        )
    return model_cfg, brake, score


def recalibrate(
    checkpoint_dir: str | os.PathLike, data_dir: str | os.PathLike | list, progress: bool = True
) -> dict:
    """Redo a checkpoint's calibrations on its validation episodes and rewrite its config.

    The brake threshold (:func:`calibrate_brake_threshold`) and the inference-score weights
    (:func:`calibrate_score_weights`) are chosen again with the current rules; the weights file
    is left as it is. The validation episodes are the ones training held out (same split seed
    and fraction), so ``data_dir`` must be the collection the checkpoint was trained on.

    Parameters
    ----------
    checkpoint_dir : path
        A checkpoint directory (``hydranext train``).
    data_dir : path, comma list of paths, or list of paths
        Its training collection(s), in the order it was trained on.
    progress : bool
        Print what was chosen.

    Returns
    -------
    dict
        ``brake_calibration`` and ``score_calibration``.

    Raises
    ------
    ValueError
        If ``data_dir`` is not the checkpoint's collection, or it holds no validation episodes.
    """
    model, record = load_model(checkpoint_dir)
    arrays, manifest = load_collections(data_dir)
    if manifest["content_hash"] != record["data"]["content_hash"]:
        raise ValueError(
            f"{data_dir} holds collection {manifest['content_hash'][:12]}, but "
            f"{checkpoint_dir} was trained on {record['data']['content_hash'][:12]}"
        )
    train_cfg = record["train"]
    cfg = TrainConfig(
        vocab_size=int(train_cfg["vocab_size"]),
        stop_anchors=bool(train_cfg.get("stop_anchors", False)),
        seed=int(train_cfg["seed"]),
        val_fraction=float(train_cfg["val_fraction"]),
        progress_reference=record.get("label_config", {}).get("progress_reference", "best"),
    )
    check_seeds(manifest["config"]["seeds"], ("eval", "test"), "hydranext calibrate")
    work = Path(checkpoint_dir) / "work"
    work.mkdir(parents=True, exist_ok=True)
    train_idx, val_idx = episode_split(arrays, cfg.val_fraction, cfg.seed)
    fit = train_idx if record.get("vocabulary_fit", "all") == "train" else None
    anchors, labels = vocabulary_and_labels(
        arrays, cfg, work, manifest["content_hash"], progress, fit_indices=fit
    )
    if not np.allclose(anchors, model.pi_traj.anchors.numpy(), atol=1e-5):
        raise ValueError(f"the vocabulary rebuilt from {data_dir} differs from the checkpoint's")
    if val_idx.size == 0:
        raise ValueError(f"{checkpoint_dir} was trained without validation episodes")
    val_set = TrainingSet(arrays, labels, val_idx)
    model_cfg, brake, score = calibrate(model, ModelConfig.from_json(record["model"]), val_set)
    record = {**record, "model": model_cfg.to_json()}
    record["brake_calibration"], record["score_calibration"] = brake, score
    write_config(checkpoint_dir, record)
    if progress:
        print(f"brake threshold {brake['threshold']} (F1 {brake['f1']:.3f})")
        print(
            f"score weights {score['weights']}: pass rate {score['pass_rate']:.3f}, "
            f"L2 {score['l2']:.2f} m (release weights {score['release']['pass_rate']:.3f}, "
            f"{score['release']['l2']:.2f} m)"
        )
    return {"brake_calibration": brake, "score_calibration": score}


def _json_config(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def _resume_config(cfg: TrainConfig) -> dict:
    """Return the recipe a saved training state must match to be resumed.

    The frequencies, ``exclude_failed``, ``ego_status``, ``metrics``, ``progress_reference``
    and ``stop_anchors`` enter only when they differ from what training did before they
    existed, so that a training state saved then (same recipe) still resumes.
    """
    record = _json_config(cfg)
    defaults = (
        ("ctrl_hz", 2),
        ("dp_hz", 10),
        ("exclude_failed", False),
        ("ego_status", "all"),
        ("metrics", list(LEGACY_METRIC_HEADS)),
        ("progress_reference", "best"),
        ("allow_held_out", False),
        ("stop_anchors", False),
    )
    for name, default in defaults:
        if record.get(name) == default:
            del record[name]
    return record


def run_key_difference(saved: dict | None, current: dict) -> str:
    """Return why a saved training state cannot resume this run.

    Each setting that differs, as ``"name: saved X, now Y"``, joined by ``"; "``.
    """
    if not isinstance(saved, dict):
        return "it records no run key"
    flat_saved = {**saved.get("train", {}), **{k: v for k, v in saved.items() if k != "train"}}
    flat_now = {**current.get("train", {}), **{k: v for k, v in current.items() if k != "train"}}
    names = sorted(set(flat_saved) | set(flat_now))
    differ = [
        f"{name}: saved {flat_saved.get(name)!r}, now {flat_now.get(name)!r}"
        for name in names
        if flat_saved.get(name) != flat_now.get(name)
    ]
    return "; ".join(differ) if differ else "its run key differs"


def _log_writer(path: Path, fresh: bool):
    columns: list[str] = []
    if fresh and path.exists():
        path.unlink()

    def write(row: dict) -> None:
        nonlocal columns
        exists = path.exists()
        if not columns:
            columns = [
                "step", "split", "lr", "total", "imi", "col", "lane", "progress", "speed",
                "brake", "throttle", "steer", "dp",
            ]  # fmt: skip
        with open(path, "a", newline="") as handle:
            out = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
            if not exists:
                out.writeheader()
            out.writerow(row)

    return write
