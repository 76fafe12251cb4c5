"""The MPC projection baseline: make the learned plan kinematically feasible with an MPC.

Instead of matching diffusion proposals to T (Algorithm 1), project the plan onto the feasible
set of the bicycle by tracking it with a model-predictive tracker from :mod:`controllers` over
the tracker's horizon, and apply the first control of the optimised plan as a tuple.

Targets:

- ``"trajectory"`` (policy ``"mpc-projection"``): T itself, as a world-frame reference from the
  current state (waypoints 0.5 s apart, the current state at t = 0). With ``mpc-osqp`` this is
  the same control law as ``traj+mpc``; the point of the row is the comparison with matching.
- ``"matched"`` (``"mpc-projection-matched"``): the rollout of proposal ``i``, the pi_dp proposal
  nearest to T (as in :func:`planner.refinement.refine`), states every 0.1 s from t = 0 over the
  proposal's 1 s; beyond it the reference continues straight at the last speed
  (:meth:`ReferenceTrajectory.sample`).

A failed solve gives the tracker's own fallback (the shifted previous plan, then a controlled
stop), recorded in ``info["fallback"]``. A non-finite T means a safe brake; non-finite proposals
make the matched variant project T instead.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from controllers.base import ReferenceTrajectory
from controllers.registry import make_tracker
from dynamics.frames import ego_to_world
from learned.model import HydraModel
from learned.schema import POLICY_DT
from planner.branches import LearnedPolicy
from planner.hydranext import (
    ProposalSampling,
    SamplerConfig,
    all_finite,
    track_reference,
    trajectory_reference,
)
from planner.refinement import MATCHING, distances_to_trajectory, rollout_batch
from sim.observation import Observation
from sim.policy import EpisodeContext, PolicyOutput

SOLVERS = ("mpc-osqp", "mpc-casadi")
TARGETS = ("trajectory", "matched")


def rollout_reference(rollout: np.ndarray, state: np.ndarray) -> ReferenceTrajectory:
    """Return an ego-frame rollout (L+1, 4) from t = 0 as a world-frame reference."""
    world = np.empty_like(rollout)
    world[:, :2] = ego_to_world(rollout[:, :2], state[:3])
    world[:, 2] = rollout[:, 2] + state[2]
    world[:, 3] = rollout[:, 3]
    return ReferenceTrajectory.from_states(POLICY_DT * np.arange(rollout.shape[0]), world)


class MPCProjectionPolicy(ProposalSampling, LearnedPolicy):
    """Project T (or the matched proposal's rollout) with an MPC and apply its first control.

    Parameters
    ----------
    solver : {"mpc-osqp", "mpc-casadi"}
        The MPC tracker (:func:`controllers.registry.make_tracker`).
    target : {"trajectory", "matched"}
        What is projected (see the module docstring).
    checkpoint : path, optional
    matching : {"trajectory", "release"}
        Distance used to pick the matched proposal.
    sampling : SamplerConfig, optional
        pi_dp's N, sampler and steps (the checkpoint's by default).
    model : HydraModel, optional
        Use this model instead of loading a checkpoint.
    **tracker_kwargs
        Passed to the tracker (e.g. ``config=MPCConfig(...)``).
    """

    def __init__(
        self,
        solver: str = "mpc-osqp",
        target: str = "trajectory",
        checkpoint: str | os.PathLike | None = None,
        matching: str = "trajectory",
        sampling: SamplerConfig | None = None,
        model: HydraModel | None = None,
        **tracker_kwargs,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        if matching not in MATCHING:
            raise ValueError(f"matching must be one of {MATCHING}, got {matching!r}")
        super().__init__(checkpoint, model)
        self.solver, self.target, self.matching = solver, target, matching
        self.tracker = make_tracker(solver, **tracker_kwargs)
        self.name = "mpc-projection" if target == "trajectory" else "mpc-projection-matched"
        self._setup_sampler(SamplerConfig() if sampling is None else sampling)
        self.last: dict | None = None

    def reset(self, context: EpisodeContext) -> None:
        """Forget the tracker's plan and seed the sampler from the episode seed."""
        super().reset(context)
        self.tracker.reset()
        self._seed(context.seed)
        self.last = None

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Build the target reference and return the MPC's first control."""
        state = np.asarray(observation.ego_state, dtype=float)
        props = None
        notes: list[str] = []
        try:
            with torch.inference_mode():
                scene = self.model.encoder(self._inputs(observation))
                anchor, traj = self._trajectory(scene)
                if self.target == "matched":
                    try:
                        props = self._proposals(scene)
                    except Exception as exc:  # noqa: BLE001
                        notes.append(f"pi_dp failed: {type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - never raise mid-episode
            return self._fallback(f"pi_traj failed: {type(exc).__name__}: {exc}")
        if not all_finite(traj):
            return self._fallback("pi_traj returned a non-finite trajectory")
        info: dict = {"anchor": anchor}
        reference = None
        if self.target == "matched" and props is not None:
            good = np.isfinite(props).all(axis=(1, 2))
            if not good.all():
                notes.append(f"pi_dp returned {int((~good).sum())} non-finite proposals")
            if good.any():
                try:
                    kept = np.flatnonzero(good)
                    (rollouts,) = rollout_batch([props[kept]], float(state[3]))
                    dist = distances_to_trajectory(rollouts, traj, self.matching)
                    best = int(np.argmin(dist))
                    info.update(i=int(kept[best]), d_traj=round(float(dist[best]), 4))
                    reference = rollout_reference(rollouts[best], state)
                    self.last = {"proposals": props, "rollouts": rollouts, "i": int(kept[best])}
                except Exception as exc:  # noqa: BLE001
                    notes.append(f"matching failed: {type(exc).__name__}: {exc}")
        if self.target == "matched" and reference is None:
            notes.append("projecting T instead of the matched proposal")
        try:
            if reference is None:
                reference = trajectory_reference(traj, state)
            control, tracked = track_reference(self.tracker, state, reference, self.solver)
        except Exception as exc:  # noqa: BLE001
            return self._fallback(f"{self.solver} failed: {type(exc).__name__}: {exc}")
        if "fallback" in tracked:
            notes.append(tracked.pop("fallback"))
        info.update(tracked)
        if notes:
            info["fallback"] = "; ".join(notes)
        return PolicyOutput(control, info=info)
