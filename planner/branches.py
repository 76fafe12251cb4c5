"""Each learned branch alone as a closed-loop policy: ``traj+pid``, ``ctrl`` and ``dp-rand``.

A policy loads a checkpoint (the model owns its input normalisation), turns the observation
into a batch of one, and runs the branch under ``torch.inference_mode``. Should a network
return NaN or infinity, the policy brakes with the wheels straight and says so in the step's
``info["fallback"]`` (the episode trace records it); it never raises mid-episode.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from controllers.pid import PIDTracker
from dynamics import Control
from learned.checkpoint import load_cached_model
from learned.dataset import observation_batch
from learned.input_range import InputRangeMonitor
from learned.model import HydraModel
from learned.pi_dp import decode_actions
from sim.observation import Observation
from sim.policy import EpisodeContext, Policy, PolicyOutput

SAFE_CONTROL = Control(1, 0.0, 0.0)
"""Brake with the wheels straight: what a policy applies when its network fails."""


def _finite(*arrays: np.ndarray) -> bool:
    return all(np.isfinite(a).all() for a in arrays)


class LearnedPolicy(Policy):
    """Base of the learned policies: a model, from a checkpoint or given, and its branch calls.

    Parameters
    ----------
    checkpoint : path, optional
        Checkpoint directory (the shipped one by default); loaded once per process.
    model : HydraModel, optional
        Use this model instead of loading a checkpoint (timing, tests).
    """

    def __init__(
        self, checkpoint: str | os.PathLike | None = None, model: HydraModel | None = None
    ) -> None:
        if model is None:
            self.model, self.record = load_cached_model(checkpoint)
        else:
            if not isinstance(model, HydraModel):
                raise ValueError(f"model must be a HydraModel, got {type(model).__name__}")
            self.model, self.record = model.eval(), {}
        self.input_range = InputRangeMonitor(self.model.encoder.normalizer)

    def reset(self, context: EpisodeContext) -> None:
        """Forget the episode's record of out-of-range inputs."""
        self.input_range.reset()

    def summary(self) -> dict:
        """Return the episode's inputs out of the normaliser's fitted range (``input_range``)."""
        return {"input_range": self.input_range.summary()}

    def _inputs(self, observation: Observation) -> dict:
        """Return the model batch of one observation, recording inputs out of range."""
        batch = observation_batch(observation)
        self.input_range.update(batch)
        return batch

    def _fallback(self, why: str) -> PolicyOutput:
        return PolicyOutput(SAFE_CONTROL, info={"fallback": why})

    def _trajectory(self, scene) -> tuple[int, np.ndarray]:
        """pi_traj's selected anchor index and its ego-frame waypoints ``(6, 2)``."""
        index, traj = self.model.pi_traj.select(self.model.pi_traj(*scene))
        return int(index[0]), traj[0].numpy().astype(float)


class TrajectoryPIDPolicy(LearnedPolicy):
    """pi_traj's best-scored anchor tracked by the TCP PID (Hydra-MDP's way of driving)."""

    name = "traj+pid"

    def __init__(
        self, checkpoint: str | os.PathLike | None = None, model: HydraModel | None = None
    ) -> None:
        super().__init__(checkpoint, model)
        self.pid = PIDTracker()

    def reset(self, context: EpisodeContext) -> None:
        """Clear the PID windows."""
        super().reset(context)
        self.pid.reset()

    def plan(self, observation: Observation) -> tuple[int, np.ndarray]:
        """Return the selected anchor index and its ego-frame waypoints ``(6, 2)``."""
        with torch.inference_mode():
            return self._trajectory(self.model.encoder(self._inputs(observation)))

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
            scene = self.model.encoder(self._inputs(observation))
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
        super().reset(context)
        self.generator = torch.Generator().manual_seed(int(context.seed))
        self.rng = np.random.default_rng([int(context.seed), 31])

    def proposals(self, observation: Observation) -> np.ndarray:
        """Return the N decoded control sequences ``(N, horizon, 3)`` at pi_dp's rate.

        Ten 10 Hz steps by default (four 2 Hz ones for a 2 Hz pi_dp); only the first tuple is
        applied, which is the same control at either rate.
        """
        with torch.inference_mode():
            scene = self.model.encoder(self._inputs(observation))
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
