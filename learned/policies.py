"""Each learned branch alone as a closed-loop policy: ``traj+pid``, ``ctrl`` and ``dp-rand``.

A policy loads a checkpoint (the model owns its input normalisation), turns the observation
into a batch of one, and runs the branch under ``torch.inference_mode``. Should a network
return NaN or infinity, the policy brakes with the wheels straight and says so in the step's
``info["fallback"]`` (the episode trace records it); it never raises mid-episode.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import torch

from controllers.pid import PIDTracker
from dynamics import Control
from learned.model import HydraModel
from learned.schema import MODEL_INPUTS
from planner.policy import EpisodeContext, Policy, PolicyOutput
from sim.observation import Observation

CHECKPOINT_ENV = "HYDRANEXT_CHECKPOINT"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "hydranext"
SAFE_CONTROL = Control(1, 0.0, 0.0)


def checkpoint_path(path: str | os.PathLike | None = None) -> Path:
    """Return ``path``, else ``$HYDRANEXT_CHECKPOINT``, else the shipped checkpoint."""
    if path is not None:
        return Path(path)
    env = os.environ.get(CHECKPOINT_ENV)
    return Path(env) if env else DEFAULT_CHECKPOINT


@functools.lru_cache(maxsize=4)
def _cached_model(path: str, mtime: float) -> tuple[HydraModel, dict]:
    from learned.train import load_model

    return load_model(path)


def load_cached_model(path: str | os.PathLike | None = None) -> tuple[HydraModel, dict]:
    """Load (once per process and file version) the model of a checkpoint directory.

    Raises
    ------
    ValueError
        If there is no checkpoint at the resolved path, or it fails its checks.
    """
    root = checkpoint_path(path)
    config = root / "config.json"
    if not config.exists():
        raise ValueError(
            f"no checkpoint at {root}: train one (`hydranext train --out {root}`) or set "
            f"{CHECKPOINT_ENV}"
        )
    return _cached_model(str(root), config.stat().st_mtime)


def observation_batch(observation: Observation) -> dict[str, torch.Tensor]:
    """Return the model inputs of one observation as a batch of one."""
    batch = {}
    for key in MODEL_INPUTS:
        value = np.asarray(getattr(observation, key))
        if value.dtype == np.bool_:
            batch[key] = torch.from_numpy(value.copy())[None]
        else:
            batch[key] = torch.from_numpy(value.astype(np.float32))[None]
    return batch


def _finite(*arrays: np.ndarray) -> bool:
    return all(np.isfinite(a).all() for a in arrays)


class LearnedPolicy(Policy):
    """Base of the learned policies: a loaded model and the observation-to-batch step.

    Parameters
    ----------
    checkpoint : path, optional
        Checkpoint directory (see :func:`checkpoint_path`).
    """

    def __init__(self, checkpoint: str | os.PathLike | None = None) -> None:
        self.model, self.record = load_cached_model(checkpoint)

    def _fallback(self, why: str) -> PolicyOutput:
        return PolicyOutput(SAFE_CONTROL, info={"fallback": why})


class TrajectoryPIDPolicy(LearnedPolicy):
    """pi_traj's best-scored anchor tracked by the TCP PID (Hydra-MDP's way of driving)."""

    name = "traj+pid"

    def __init__(self, checkpoint: str | os.PathLike | None = None) -> None:
        super().__init__(checkpoint)
        self.pid = PIDTracker()

    def reset(self, context: EpisodeContext) -> None:
        """Clear the PID windows."""
        self.pid.reset()

    def plan(self, observation: Observation) -> tuple[int, np.ndarray]:
        """Return the selected anchor index and its ego-frame waypoints ``(6, 2)``."""
        with torch.inference_mode():
            scene = self.model.encoder(observation_batch(observation))
            index, traj = self.model.pi_traj.select(self.model.pi_traj(*scene))
        return int(index[0]), traj[0].numpy().astype(float)

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Track the selected trajectory with the PID."""
        index, waypoints = self.plan(observation)
        if not _finite(waypoints):
            return self._fallback("pi_traj returned a non-finite trajectory")
        control = self.pid.control_from_waypoints(waypoints, float(observation.ego_state[3]))
        return PolicyOutput(control, info={"anchor": index})


class ControlDecoderPolicy(LearnedPolicy):
    """pi_ctrl's most likely control tuple for the current step."""

    name = "ctrl"

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Apply the first of the decoded controls (C^1, at either of pi_ctrl's rates)."""
        with torch.inference_mode():
            scene = self.model.encoder(observation_batch(observation))
            decoded = self.model.pi_ctrl.decode(self.model.pi_ctrl(*scene))
        first = decoded["controls"][0, 0].numpy()
        brake_prob = float(decoded["brake_prob"][0, 0])
        if not _finite(first, np.array([brake_prob])):
            return self._fallback("pi_ctrl returned a non-finite control")
        control = Control(int(first[0] > 0.5), float(first[1]), float(first[2]))
        return PolicyOutput(control, info={"brake_prob": brake_prob})


class DiffusionRandomPolicy(LearnedPolicy):
    """One of pi_dp's N proposals picked at random (the paper's ``pi_dp`` random-pick row).

    The proposals' noise and the pick are seeded from the episode seed.
    """

    name = "dp-rand"

    def reset(self, context: EpisodeContext) -> None:
        """Seed the sampler and the pick from the episode seed."""
        self.generator = torch.Generator().manual_seed(int(context.seed))
        self.rng = np.random.default_rng([int(context.seed), 31])

    def proposals(self, observation: Observation) -> np.ndarray:
        """Return the N decoded control sequences ``(N, horizon, 3)`` at pi_dp's rate.

        Ten 10 Hz steps by default (four 2 Hz ones for a 2 Hz pi_dp); only the first tuple is
        applied, which is the same control at either rate.
        """
        from learned.pi_dp import decode_actions

        with torch.inference_mode():
            scene = self.model.encoder(observation_batch(observation))
            actions = self.model.pi_dp.sample(*scene, generator=self.generator)
            return decode_actions(actions)[0].numpy()

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Apply the first control of a random proposal."""
        seqs = self.proposals(observation)
        if not _finite(seqs):
            return self._fallback("pi_dp returned a non-finite proposal")
        pick = int(self.rng.integers(seqs.shape[0]))
        first = seqs[pick, 0]
        control = Control(int(first[0] > 0.5), float(first[1]), float(first[2]))
        return PolicyOutput(control, info={"proposal": pick})
