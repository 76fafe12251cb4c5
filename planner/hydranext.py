"""The Hydra-NeXt planner on a checkpoint, and the policies that take it apart for comparison.

One step of :class:`HydraNeXtPolicy` (``"hydranext"``), under ``torch.inference_mode``:

1. one encoder pass over the observation;
2. pi_traj selects T (6 ego-frame waypoints, 0.5 .. 3.0 s);
3. pi_ctrl decodes C^1 .. C^4 (2 Hz);
4. pi_dp samples N proposals (10 Hz), its noise drawn from a ``torch.Generator`` seeded from the
   episode seed, so that the same seed gives the same controls;
5. T's candidate control: LQR(T) in the shipped planner, PID(T) with the TCP waypoint PID as
   in the paper (``HydraNeXtConfig.tracker``);
6. :func:`planner.refinement.refine`: nearest-neighbour matching and the brake-vote ensemble;
7. the collision guard on the final control (:mod:`planner.guard`; an extension, on by default).

Every setting lives in one :class:`HydraNeXtConfig`, whose default is the shipped planner.

The rates in 3. and 4. are the loaded model's (``model.config.ctrl.frequency_hz``, 2 Hz by
default, and ``model.config.dp.frequency_hz``, 10 Hz by default; the paper's frequency
ablation trains the other combinations). A 2 Hz sequence becomes 10 Hz controls by holding
each tuple for 5 steps before the rollouts and the matching (:func:`planner.refinement.
to_policy_rate`); a 10 Hz one is used as it is. C^1 is the first tuple at either rate.

Only the branches the configured candidates use are run (``traj+ctrl`` does not sample pi_dp).

Fallbacks (never raise mid-episode; ``info["fallback"]`` says what happened): a branch that
raises or returns NaN or infinity is dropped (non-finite diffusion proposals are dropped one by
one) and the remaining candidates are ensembled with :meth:`RefinementConfig.restricted`;
if no configured candidate is left, or the refinement itself fails, PID(T); without a finite T,
a safe brake (brake, wheels straight).

:class:`TrajectoryTrackerPolicy` (``"traj+lqr"``, ``"traj+mpc"``) tracks T with a tracker from
:mod:`controllers` instead.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from controllers.base import ReferenceTrajectory, Tracker
from controllers.pid import PIDTracker
from controllers.registry import TRACKER_NAMES, make_tracker
from dynamics import Control
from dynamics.frames import ego_to_world
from learned.dataset import collate, observation_batch
from learned.model import HydraModel
from learned.pi_dp import SAMPLERS, decode_actions
from learned.pi_traj import ScoreWeights
from learned.schema import TRAJ_DT, TRAJ_STEPS
from planner.branches import SAFE_CONTROL, LearnedPolicy
from planner.comfort import ComfortConfig, ComfortStage
from planner.guard import (
    GuardConfig,
    crossing_braked,
    emergency_accel,
    emergency_brake,
    guard_control,
)
from planner.refinement import (
    POLICY_HZ,
    RefinementConfig,
    RefinementResult,
    default_models,
    refine,
    to_policy_rate,
)
from planner.token_forecast import observed_accelerations
from sim.observation import Observation
from sim.policy import EpisodeContext, PolicyOutput

TRAJ_TIMES = TRAJ_DT * np.arange(1, TRAJ_STEPS + 1)
"""Times [s] of pi_traj's waypoints."""


@dataclass
class StepRecord:
    """What one planning step computed, kept as ``policy.last`` for plots and debugging.

    Attributes
    ----------
    control : Control
        The applied control.
    refinement : RefinementResult or None
        The matching and ensemble (None when a fallback skipped it).
    trajectory : ndarray (6, 2) or None
        T, ego frame.
    ctrl_seq : ndarray (K, 3) or None
        pi_ctrl's tuples at its own rate (four at 2 Hz by default, ten at 10 Hz).
    proposals : ndarray (N, L, 3) or None
        pi_dp's finite proposals (decoded tuples) at 10 Hz: ten steps by default; a 2 Hz
        pi_dp's four tuples held for 5 steps each (20).
    pid_control : Control or None
        PID(T).
    timings_ms : dict of str to float
        Wall time per stage: ``encoder``, ``pi_traj``, ``pi_ctrl``, ``pi_dp``, ``pid``,
        ``refine`` (rollout + matching + ensemble).
    fallbacks : list of str
        What went wrong this step.
    """

    control: Control
    refinement: RefinementResult | None = None
    trajectory: np.ndarray | None = None
    ctrl_seq: np.ndarray | None = None
    proposals: np.ndarray | None = None
    pid_control: Control | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    fallbacks: list[str] = field(default_factory=list)


def all_finite(array: np.ndarray | None) -> bool:
    """Return whether ``array`` is given and holds only finite values."""
    return array is not None and bool(np.isfinite(array).all())


def control_decoder_proposals(decoded: dict, count: int, horizon: int) -> np.ndarray:
    """Top-``count`` control tuples of pi_ctrl's first step, each held for ``horizon`` steps.

    The ablation that replaces pi_dp's proposals by the control decoder's own (the paper's
    "top-N pi_ctrl" row). Every (brake, throttle bin, steer bin) combination of the first step
    is scored by its probability under pi_ctrl's independent heads: ``(1 - p_brake) p_throttle
    p_steer`` without braking and ``p_brake p_steer`` with it; the ``count`` most likely become
    constant sequences (at pi_dp's rate; :meth:`ProposalSampling._proposals` holds them at
    10 Hz like pi_dp's own).

    Parameters
    ----------
    decoded : dict
        :meth:`learned.pi_ctrl.ControlDecoder.decode` output for a batch of one.
    count : int
        Proposals wanted.
    horizon : int
        Steps per proposal (pi_dp's ``horizon``).

    Returns
    -------
    ndarray, shape (count, horizon, 3)
    """
    p_brake = float(decoded["brake_prob"][0, 0])
    p_throttle = decoded["throttle_prob"][0, 0].numpy().astype(float)
    p_steer = decoded["steer_prob"][0, 0].numpy().astype(float)
    throttle_bins = np.asarray(decoded["throttle_bins"], dtype=float)
    steer_bins = np.asarray(decoded["steer_bins"], dtype=float)
    tuples, scores = [], []
    for j, steer in enumerate(steer_bins):
        tuples.append((1.0, 0.0, steer))
        scores.append(p_brake * p_steer[j])
        for i, throttle in enumerate(throttle_bins):
            tuples.append((0.0, throttle, steer))
            scores.append((1.0 - p_brake) * p_throttle[i] * p_steer[j])
    order = np.argsort(-np.asarray(scores), kind="stable")[:count]
    chosen = np.asarray(tuples)[order]
    if chosen.shape[0] < count:  # fewer combinations than asked: repeat the best ones
        chosen = np.resize(chosen, (count, 3))
    return np.repeat(chosen[:, None, :], horizon, axis=1)


TRACKER_POLICY_NAMES = {"lqr": "traj+lqr", "mpc-osqp": "traj+mpc"}
"""Named policies of :class:`TrajectoryTrackerPolicy` per tracker."""

T_BRAKE_RULES = ("tracker", "tcp")
"""How T's candidate votes to brake under another tracker than the PID (``t_brake``)."""

PROPOSAL_SOURCES = ("dp", "ctrl")
"""Where the N proposals come from: pi_dp, or pi_ctrl's top-N first-step tuples."""


def _positive_int_or_none(name: str, value: object) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer or None, got {value!r}")


@dataclass(frozen=True)
class SamplerConfig:
    """Run-time settings of pi_dp's sampling; ``None`` keeps the checkpoint's value.

    Parameters
    ----------
    num_proposals : int, optional
        N.
    sampler : {"ddim", "ddpm"}, optional
        The diffusers scheduler.
    inference_steps : int, optional
        Denoising steps (at most the checkpoint's training steps, checked when a policy is
        built on a checkpoint).
    """

    num_proposals: int | None = None
    sampler: str | None = None
    inference_steps: int | None = None

    def __post_init__(self) -> None:
        _positive_int_or_none("num_proposals", self.num_proposals)
        _positive_int_or_none("inference_steps", self.inference_steps)
        if self.sampler is not None and self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")

    def overrides(self) -> dict:
        """Return the settings that are given, as ``DiffusionPolicyConfig`` keywords."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclass(frozen=True)
class HydraNeXtConfig:
    """Everything a :class:`HydraNeXtPolicy` does beyond its checkpoint; the default is shipped.

    A variant (``hydranext@tau=3``, :mod:`planner.registry`) is ``dataclasses.replace`` of the
    default, validated here once; :meth:`version` names it in the episode cache.

    Parameters
    ----------
    refinement : RefinementConfig
        Matching and ensembling (the paper's four candidates, tau = 2).
    sampling : SamplerConfig
        pi_dp's N, sampler and steps (the checkpoint's by default).
    proposal_source : {"dp", "ctrl"}
        Proposals from pi_dp, or pi_ctrl's top-N first-step tuples (the paper's ablation).
    brake_threshold : float, optional
        pi_ctrl's brake probability threshold in (0, 1); the checkpoint's calibrated one when
        ``None``.
    tracker : str
        What turns T into its candidate control: ``"pid"``, the paper's TCP waypoint PID, or
        any other tracker of :data:`controllers.registry.TRACKER_NAMES` fed T as a world-frame
        reference (an extension; the candidate keeps the key ``"pid"`` in the refinement).
        The shipped ``"lqr"`` follows T's curvature at every speed, where the TCP PID steers
        about a third of what a junction turn at 5-9 m/s needs (docs/results.md, "T's
        tracker").
    t_brake : {"tracker", "tcp"}
        How T's candidate votes to brake under another tracker than the PID: as that
        tracker's control tuple says (``"tracker"``), or also whenever TCP's rule on T says so
        (``"tcp"``: T's mean speed under 0.4 m/s or the car more than 10 % faster than it).
    guard : GuardConfig or None
        The collision guard on the final control (:mod:`planner.guard`, an extension: brake
        when holding the control for a second hits an agent extrapolated at its observed
        velocity and braking would not; and its emergency brake, at 5 m/s^2 when the ordinary
        4 m/s^2 brake still hits); ``None`` switches it off.
    score_weights : ScoreWeights or None
        pi_traj's inference-score weights; the checkpoint's calibrated ones when ``None``
        (``ScoreWeights()`` are the public release's: 0.5 on imitation, 0.1 on each metric).
    score_overrides : tuple of (str, float)
        ``(name, weight)`` pairs that replace single weights (names of
        :class:`~learned.pi_traj.ScoreWeights` fields) in whichever score weights are in use,
        those of ``score_weights`` or the checkpoint's; empty keeps them.
    sync_tracker : bool
        Tell T's tracker the input that was applied each step (it integrates its own output,
        while the car follows the ensemble); ``False`` lets its state drift, as before the
        fix (for the comparison).
    comfort : ComfortConfig or None
        A comfort stage after the guard (:mod:`planner.comfort`, an extension, off by
        default): the final control's acceleration through ruckig's jerk limits and its wheel
        angle rate-limited; the guard's emergency brake passes unfiltered.
    """

    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    sampling: SamplerConfig = field(default_factory=SamplerConfig)
    proposal_source: str = "dp"
    brake_threshold: float | None = None
    tracker: str = "lqr"
    t_brake: str = "tracker"
    guard: GuardConfig | None = field(default_factory=GuardConfig)
    score_weights: ScoreWeights | None = None
    score_overrides: tuple[tuple[str, float], ...] = ()
    sync_tracker: bool = True
    comfort: ComfortConfig | None = None

    def __post_init__(self) -> None:
        for name, kind in (("refinement", RefinementConfig), ("sampling", SamplerConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if self.guard is not None and not isinstance(self.guard, GuardConfig):
            raise ValueError(f"guard must be a GuardConfig or None, got {self.guard!r}")
        if self.score_weights is not None and not isinstance(self.score_weights, ScoreWeights):
            raise ValueError(
                f"score_weights must be ScoreWeights or None, got {self.score_weights!r}"
            )
        names = {f.name for f in dataclasses.fields(ScoreWeights)}
        for pair in self.score_overrides:
            if not (isinstance(pair, tuple) and len(pair) == 2):
                raise ValueError(f"score_overrides must hold (name, weight) pairs, got {pair!r}")
            name, weight = pair
            if name not in names:
                raise ValueError(
                    f"score_overrides names {name!r}, not a score weight ({sorted(names)})"
                )
            if (
                isinstance(weight, bool)
                or not isinstance(weight, int | float)
                or not (math.isfinite(weight) and weight >= 0)
            ):
                raise ValueError(
                    f"score_overrides: the weight of {name!r} must be a finite number >= 0, "
                    f"got {weight!r}"
                )
        if not isinstance(self.sync_tracker, bool):
            raise ValueError(f"sync_tracker must be a bool, got {self.sync_tracker!r}")
        if self.comfort is not None and not isinstance(self.comfort, ComfortConfig):
            raise ValueError(f"comfort must be a ComfortConfig or None, got {self.comfort!r}")
        if self.proposal_source not in PROPOSAL_SOURCES:
            raise ValueError(
                f"proposal_source must be one of {PROPOSAL_SOURCES}, got {self.proposal_source!r}"
            )
        threshold = self.brake_threshold
        if threshold is not None:
            if isinstance(threshold, bool) or not isinstance(threshold, int | float):
                raise ValueError(f"brake_threshold must be a number or None, got {threshold!r}")
            if not 0.0 < threshold < 1.0:
                raise ValueError(f"brake_threshold must lie in (0, 1), got {threshold!r}")
        if self.tracker not in TRACKER_NAMES:
            raise ValueError(
                f"tracker must be one of {', '.join(TRACKER_NAMES)}, got {self.tracker!r}"
            )
        if self.t_brake not in T_BRAKE_RULES:
            raise ValueError(f"t_brake must be one of {T_BRAKE_RULES}, got {self.t_brake!r}")

    def to_dict(self) -> dict:
        """Return a JSON-serialisable form (nested configs as dicts; the guard None when off)."""
        return dataclasses.asdict(self)

    def version(self) -> str:
        """Return a short hash of :meth:`to_dict`: changes whenever a setting does."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


class ProposalSampling:
    """pi_dp sampling with a :class:`SamplerConfig` applied, without changing the model.

    The model (shared through the checkpoint cache) is never changed: an overridden sampler or
    step count is a scheduler of this policy's own, built from the model's schedule with
    :meth:`DiffusionPolicyConfig.make_scheduler` and passed to each sampling call.
    """

    model: HydraModel

    def _setup_sampler(self, sampling: SamplerConfig) -> None:
        if not isinstance(sampling, SamplerConfig):
            raise ValueError(f"sampling must be a SamplerConfig, got {sampling!r}")
        base = self.model.pi_dp.cfg
        self.dp_config = dataclasses.replace(base, **sampling.overrides())  # validates them
        if (self.dp_config.sampler, self.dp_config.inference_steps) == (
            base.sampler,
            base.inference_steps,
        ):
            self._scheduler = None
        else:
            self._scheduler = self.dp_config.make_scheduler(self.dp_config.sampler)
            self._scheduler.set_timesteps(self.dp_config.inference_steps)
        self.generator = torch.Generator().manual_seed(0)

    def _seed(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(int(seed))

    def _proposals(self, scene) -> np.ndarray:
        """Return the N decoded proposals of a batch of one as 10 Hz controls (may hold NaN).

        ``(N, horizon * hold, 3)``: pi_dp's sequences at its own rate
        (``dp_config.frequency_hz``), each tuple held for ``hold`` = 10 / rate steps of 0.1 s
        (:func:`planner.refinement.to_policy_rate`), so that every consumer rolls them out as
        10 Hz controls.
        """
        return self._proposal_batch([self], scene)[0]

    def _proposal_batch(self, policies, scene) -> np.ndarray:
        """Return each episode's N proposals as 10 Hz controls, ``(B, N, horizon * hold, 3)``.

        ``policies`` are the batch's episodes (sharing this policy's model and settings); each
        one's noise comes from its own generator, so an episode gets the proposals it would get
        alone. A stochastic sampler (DDPM) is sampled episode by episode for that reason.
        """
        raw = self._raw_proposal_batch(policies, scene)
        return np.stack([to_policy_rate(r, self.dp_config.frequency_hz) for r in raw])

    def _raw_proposal_batch(self, policies, scene) -> np.ndarray:
        """Return each episode's N decoded proposals ``(B, N, horizon, 3)`` at pi_dp's rate."""
        n = self.dp_config.num_proposals
        if getattr(self, "proposal_source", "dp") == "ctrl":
            ctrl = self.model.pi_ctrl
            decoded = dict(ctrl.decode(ctrl(*scene)))
            out = []
            for b in range(len(policies)):
                one = {k: v[b : b + 1] for k, v in decoded.items()}
                one["throttle_bins"] = ctrl.cfg.throttle_bins
                one["steer_bins"] = ctrl.cfg.steer_bins
                out.append(control_decoder_proposals(one, n, self.dp_config.horizon))
            return np.stack(out)
        dp = self.model.pi_dp
        deterministic = self.dp_config.sampler == "ddim" and self.dp_config.ddim_eta == 0
        if len(policies) == 1 or deterministic:
            generator = (
                policies[0].generator if len(policies) == 1 else [p.generator for p in policies]
            )
            actions = dp.sample(
                *scene, num_proposals=n, generator=generator, scheduler=self._scheduler
            )
        else:
            actions = torch.cat(
                [
                    dp.sample(
                        *(part[b : b + 1] for part in scene),
                        num_proposals=n,
                        generator=p.generator,
                        scheduler=self._scheduler,
                    )
                    for b, p in enumerate(policies)
                ]
            )
        return decode_actions(actions).numpy().astype(float)

    def _raw_proposals(self, scene) -> np.ndarray:
        """Return the N decoded proposals ``(N, horizon, 3)`` of a batch of one."""
        return self._raw_proposal_batch([self], scene)[0]


class HydraNeXtPolicy(ProposalSampling, LearnedPolicy):
    """The full system: pi_traj, pi_ctrl and pi_dp refined by matching and ensembling.

    Parameters
    ----------
    config : HydraNeXtConfig, optional
        The settings (:meth:`default_config` otherwise: the shipped planner for this class).
    checkpoint : path, optional
        Checkpoint directory (the shipped one by default).
    model : HydraModel, optional
        Use this model instead of loading a checkpoint (timing, tests).

    Attributes
    ----------
    config : HydraNeXtConfig
    last : StepRecord or None
        The last step's intermediate results.
    """

    name = "hydranext"

    @classmethod
    def default_config(cls) -> HydraNeXtConfig:
        """Return the settings used when none are given (the shipped ``hydranext``)."""
        return HydraNeXtConfig()

    def __init__(
        self,
        config: HydraNeXtConfig | None = None,
        checkpoint: str | os.PathLike | None = None,
        model: HydraModel | None = None,
    ) -> None:
        if config is None:
            config = self.default_config()
        if not isinstance(config, HydraNeXtConfig):
            raise ValueError(f"config must be a HydraNeXtConfig, got {config!r}")
        super().__init__(checkpoint, model)
        self.config = config
        self.refinement = config.refinement
        self.proposal_source = config.proposal_source
        self._setup_sampler(config.sampling)
        self.pid = PIDTracker()
        self._tracker = None if config.tracker == "pid" else make_tracker(config.tracker)
        self._comfort = None if config.comfort is None else ComfortStage(config.comfort)
        self.last: StepRecord | None = None
        self._previous_observation: Observation | None = None  # for the guard's agent_braking
        self._crossing_braking = False  # the previous step was the crossing check's brake

    def reset(self, context: EpisodeContext) -> None:
        """Clear the PID windows (and the T tracker) and seed the sampler from the episode seed."""
        super().reset(context)
        self.pid.reset()
        if self._tracker is not None:
            self._tracker.reset()
        if self._comfort is not None:
            self._comfort.reset()
        self._seed(context.seed)
        self.last = None
        self._previous_observation = None
        self._crossing_braking = False

    # ------------------------------------------------------------------ branches
    @staticmethod
    def _branch(name: str, fn, fallbacks: list[list[str]], timings: dict, key: str):
        """Run ``fn`` for the batch; a failure is every episode's fallback, never an exception."""
        start = time.perf_counter()
        try:
            value = fn()
        except Exception as exc:  # noqa: BLE001 - a failing branch must not end the episode
            for lane in fallbacks:
                lane.append(f"{name} failed: {type(exc).__name__}: {exc}")
            value = None
        timings[key] = 1e3 * (time.perf_counter() - start)
        return value

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Run the branches, refine, and fall back as described in the module docstring."""
        return self.act_batch([self], [observation], [context])[0]

    @classmethod
    def act_batch(cls, policies, observations, contexts) -> list[PolicyOutput]:
        """Decide for several episodes with one network pass per branch for all of them.

        The encoder, pi_traj, pi_ctrl and pi_dp run once on the stacked observations; each
        episode's proposals come from its own generator (as a batch of one draws them); T's
        tracker, the refinement and the guard run per episode, on that episode's slice. A
        batch of one is :meth:`act`. Episodes whose policies differ in model, config or class
        are decided in groups of equals. The network stages' wall time is shared equally
        among the episodes of the batch in their ``last.timings_ms``.

        Parameters
        ----------
        policies : sequence of HydraNeXtPolicy
            One per episode.
        observations, contexts : sequence
            Aligned with ``policies``.
        """
        outs: list[PolicyOutput | None] = [None] * len(policies)
        groups: dict[tuple, list[int]] = {}
        for b, (policy, observation) in enumerate(zip(policies, observations, strict=True)):
            if not np.isfinite(float(observation.ego_state[3])):
                record = StepRecord(SAFE_CONTROL, fallbacks=["non-finite ego speed"])
                outs[b] = policy._finish(record, {})
                continue
            key = (type(policy), id(policy.model), policy.config)
            groups.setdefault(key, []).append(b)
        for members in groups.values():
            lanes = [policies[b] for b in members]
            stages = cls._networks(lanes, [observations[b] for b in members])
            for b, policy, stage in zip(members, lanes, stages, strict=True):
                outs[b] = policy._decide(observations[b], *stage)
        return outs  # type: ignore[return-value]

    @staticmethod
    def _networks(policies, observations) -> list[tuple]:
        """Run the branches for a batch of episodes whose policies share model and config.

        Returns, per episode, ``(anchor, traj, ctrl, props, fallbacks, timings)``; a branch
        that failed or was not needed gives None.
        """
        lead = policies[0]
        cfg, model, count = lead.refinement, lead.model, len(policies)
        fallbacks: list[list[str]] = [[] for _ in policies]
        timings: dict[str, float] = {}
        picked = ctrl = props = None
        with torch.inference_mode():
            batch = collate([observation_batch(o) for o in observations])
            known = lead.input_range.known  # one model (one normaliser) for the whole group
            extremes = model.encoder.normalizer.extremes(batch) if known else {}
            for row, policy in enumerate(policies):
                policy.input_range.record(extremes, row)
            scene = lead._branch(
                "encoder", lambda: model.encoder(batch), fallbacks, timings, "encoder"
            )
            if scene is not None:
                picked = lead._branch(
                    "pi_traj", lambda: lead._trajectories(scene), fallbacks, timings, "pi_traj"
                )
                if cfg.needs_ctrl:
                    ctrl = lead._branch(
                        "pi_ctrl", lambda: lead._control_batch(scene), fallbacks, timings, "pi_ctrl"
                    )
                if cfg.needs_proposals:
                    props = lead._branch(
                        "pi_dp",
                        lambda: lead._proposal_batch(policies, scene),
                        fallbacks,
                        timings,
                        "pi_dp",
                    )
        shared = {key: value / count for key, value in timings.items()}
        return [
            (
                None if picked is None else int(picked[0][b]),
                None if picked is None else picked[1][b],
                None if ctrl is None else ctrl[b],
                None if props is None else props[b],
                fallbacks[b],
                dict(shared),
            )
            for b in range(count)
        ]

    def _trajectories(self, scene) -> tuple[np.ndarray, np.ndarray]:
        """pi_traj's selected anchors ``(B,)`` and their ego-frame waypoints ``(B, 6, 2)``."""
        decoder = self.model.pi_traj
        weights = self.config.score_weights
        if self.config.score_overrides:
            weights = dataclasses.replace(
                weights or decoder.cfg.score, **dict(self.config.score_overrides)
            )
        index, traj = decoder.select(decoder(*scene), weights)
        return index.numpy(), traj.numpy().astype(float)

    def _control_batch(self, scene) -> np.ndarray:
        """pi_ctrl's tuples ``(B, steps, 3)`` at this policy's brake threshold."""
        ctrl = self.model.pi_ctrl
        decoded = ctrl.decode(ctrl(*scene), brake_threshold=self.config.brake_threshold)
        return decoded["controls"].numpy().astype(float)

    def _controls(self, scene) -> np.ndarray:
        """pi_ctrl's tuples for a batch of one, ``(steps, 3)``."""
        return self._control_batch(scene)[0]

    def _decide(
        self,
        observation: Observation,
        anchor: int | None,
        traj: np.ndarray | None,
        ctrl: np.ndarray | None,
        props: np.ndarray | None,
        fallbacks: list[str],
        timings: dict[str, float],
    ) -> PolicyOutput:
        """Track T, refine and guard for one episode, from its slice of the branches."""
        cfg = self.refinement
        speed = float(observation.ego_state[3])
        if traj is not None and not all_finite(traj):
            fallbacks.append("pi_traj returned a non-finite trajectory")
            traj = None
        if ctrl is not None and not all_finite(ctrl):
            fallbacks.append("pi_ctrl returned a non-finite control")
            ctrl = None
        if props is not None:
            good = np.isfinite(props).all(axis=(1, 2))
            if not good.all():
                fallbacks.append(f"pi_dp returned {int((~good).sum())} non-finite proposals")
                props = props[good] if good.any() else None

        pid = None
        t_name = "PID(T)" if self._tracker is None else f"{self.config.tracker}(T)"
        if traj is not None:
            lane = [fallbacks]
            pid = self._branch(
                t_name, lambda: self._track_t(traj, observation, speed), lane, timings, "pid"
            )
        record = StepRecord(SAFE_CONTROL, None, traj, ctrl, props, pid, timings, fallbacks)
        info: dict = {"anchor": anchor}

        available = set()
        if pid is not None:
            available.add("pid")
        if ctrl is not None:
            available.add("ctrl")
        if props is not None and traj is not None:
            available.add("dp_traj")
        if props is not None and ctrl is not None:
            available.add("dp_ctrl")
        restricted = cfg.restricted(available)
        if restricted is not None:
            if restricted is not cfg:
                dropped = [c for c in cfg.candidates if c not in restricted.candidates]
                fallbacks.append(f"ensemble without {dropped} (tau {restricted.tau})")
            start = time.perf_counter()
            try:
                result = refine(
                    traj,
                    ctrl if restricted.needs_ctrl else None,
                    props if restricted.needs_proposals else None,
                    pid if "pid" in restricted.candidates else None,
                    speed,
                    restricted,
                    ctrl_hz=self.model.pi_ctrl.cfg.frequency_hz,
                    proposal_hz=POLICY_HZ,  # _proposals already holds them at 10 Hz
                )
            except Exception as exc:  # noqa: BLE001
                fallbacks.append(f"refinement failed: {type(exc).__name__}: {exc}")
                result = None
            timings["refine"] = 1e3 * (time.perf_counter() - start)
            if result is not None:
                record.refinement = result
                record.control = result.control
                info.update(result.to_info())
                record = self._guarded(record, observation, speed, info)
                return self._output(record, speed, info)
        if pid is not None:
            fallbacks.append(f"using {t_name}")
            record.control = pid
            record = self._guarded(record, observation, speed, info)
        else:
            fallbacks.append("safe brake")
        return self._output(record, speed, info)

    def _guarded(
        self, record: StepRecord, observation: Observation, speed: float, info: dict
    ) -> StepRecord:
        """Apply the collision guard to ``record.control`` when it is on (reason in ``info``)."""
        if self.config.guard is None:
            return record
        actuation, bicycle = default_models()
        scene = (observation.agents, observation.agent_mask, speed, self.config.guard)
        lanes = (observation.lanes, observation.lane_mask)
        start = time.perf_counter()
        previous, self._previous_observation = self._previous_observation, observation
        accelerations = None
        try:
            if self.config.guard.agent_braking and previous is not None:
                accelerations = observed_accelerations(previous, observation)
            control, reason = guard_control(
                record.control,
                *scene,
                actuation,
                bicycle,
                lanes,
                accelerations,
                observation.route,
                self._crossing_braking,
            )
            self._crossing_braking = crossing_braked(reason)
        except Exception as exc:  # noqa: BLE001 - the guard must never end an episode
            self._crossing_braking = False
            record.fallbacks.append(f"guard failed: {type(exc).__name__}: {exc}")
            return record
        finally:
            record.timings_ms["guard"] = 1e3 * (time.perf_counter() - start)
        if reason is not None:
            info["guard"] = reason
            record.control = control
        start = time.perf_counter()
        try:
            emergency = emergency_brake(
                record.control, *scene, actuation, bicycle, lanes, accelerations
            )
        except Exception as exc:  # noqa: BLE001 - keep the ordinary brake on a failure
            record.fallbacks.append(f"emergency check failed: {type(exc).__name__}: {exc}")
            emergency = None
        record.timings_ms["guard"] += 1e3 * (time.perf_counter() - start)
        if emergency is not None:
            info["emergency"] = emergency
        return record

    def _track_t(self, traj: np.ndarray, observation: Observation, speed: float) -> Control:
        """T's candidate control: PID(T), or the configured tracker's first control."""
        if self._tracker is None:
            return self.pid.control_from_waypoints(traj, speed)
        state = np.asarray(observation.ego_state, dtype=float)
        control, info = track_reference(
            self._tracker, state, trajectory_reference(traj, state), self.config.tracker
        )
        if "fallback" in info:
            raise RuntimeError(info["fallback"])
        if self.config.t_brake == "tcp" and not control.brake:
            if self.pid.brakes(self.pid.desired_speed(traj), speed):  # as PID(T) reads T
                return Control(1, 0.0, control.steer)
        return control

    def _output(self, record: StepRecord, speed: float, info: dict) -> PolicyOutput:
        """Apply the comfort stage (if on), tell T's tracker what is applied, and finish.

        T's tracker integrates its own output; the car is steered by the ensemble's (and the
        comfort stage's) input, so the tracker's state is set to that.
        """
        if not np.isfinite(speed):
            return self._finish(record, info)
        actuation, _ = default_models()
        accel, wheel = actuation.to_physical(record.control.as_array(), speed)
        physical = None
        if "emergency" in info:
            accel = emergency_accel(speed, self.config.guard, actuation)
            physical = (float(accel), float(wheel))
        if self._comfort is not None:
            urgent = "guard" in info or "emergency" in info
            accel, wheel = self._comfort.apply(accel, wheel, speed, emergency=urgent)
            physical = (float(accel), float(wheel))
        if self._tracker is not None and self.config.sync_tracker:
            self._tracker.set_applied_input(float(accel), float(wheel))
        return self._finish(record, info, physical)

    def _finish(
        self, record: StepRecord, info: dict, physical: tuple[float, float] | None = None
    ) -> PolicyOutput:
        if record.fallbacks:
            info["fallback"] = "; ".join(record.fallbacks)
        self.last = record
        if physical is not None:
            return PolicyOutput(accel=physical[0], wheel_angle=physical[1], info=info)
        return PolicyOutput(record.control, info=info)


class TrajectoryControlPolicy(HydraNeXtPolicy):
    """The two-branch ensemble: PID(T) and C^1, braking when either brakes (tau = 1).

    Same parameters as :class:`HydraNeXtPolicy`; pi_dp is not run. T is tracked by the
    paper's TCP PID and there is no collision guard, as in the paper's two-branch row.
    """

    name = "traj+ctrl"

    @classmethod
    def default_config(cls) -> HydraNeXtConfig:
        """Use PID(T) and C^1 with tau = 1, without the guard."""
        refinement = RefinementConfig(tau=1, candidates=("pid", "ctrl"))
        return HydraNeXtConfig(refinement=refinement, tracker="pid", guard=None)


class DiffusionTrajectoryPolicy(HydraNeXtPolicy):
    """The first control of the proposal nearest to T, alone (the paper's matched pi_dp row).

    Same parameters as :class:`HydraNeXtPolicy`; by default the tuple is applied unchanged (no
    throttle clip, no turn cap), pi_ctrl is not run and there is no collision guard. PID(T)
    is computed only as the fallback when the matching fails.
    """

    name = "dp-traj"

    @classmethod
    def default_config(cls) -> HydraNeXtConfig:
        """Use the ``dp_traj`` candidate alone, unclipped, without the guard."""
        refinement = RefinementConfig(
            tau=1, candidates=("dp_traj",), throttle_clip=(0.0, 1.0), turn_throttle_cap=None
        )
        return HydraNeXtConfig(refinement=refinement, tracker="pid", guard=None)


def track_reference(
    tracker: Tracker, state: np.ndarray, reference: ReferenceTrajectory, label: str
) -> tuple[Control, dict]:
    """Track ``reference`` from world ``state``; return the first control and its info.

    The tracker's own fallback (e.g. an MPC's shifted plan or stop) is reported in
    ``info["fallback"]``.
    """
    out = tracker.track(state, reference)
    control = tracker.control_tuple(out, float(state[3]))
    status = out.status
    info = {
        "tracker": label,
        "status": status.status,
        "solve_ms": round(1e3 * status.solve_time_s, 3),
    }
    if status.fallback is not None or not status.success:
        info["fallback"] = f"{label}: {status.fallback or 'failed'} ({status.status})"
    return control, info


def trajectory_reference(traj: np.ndarray, state: np.ndarray) -> ReferenceTrajectory:
    """Return T (ego frame, 0.5 s apart) as a world-frame reference from ``state``."""
    world = ego_to_world(traj, state[:3])
    return ReferenceTrajectory.from_waypoints(TRAJ_TIMES[: traj.shape[0]], world, start=state)


class TrajectoryTrackerPolicy(LearnedPolicy):
    """pi_traj's T tracked by a named tracker from :mod:`controllers`.

    T becomes a world-frame reference (waypoints 0.5 s apart from the current pose, the current
    state at t = 0); the tracker's first control is applied as a tuple.

    Parameters
    ----------
    tracker : str
        A tracker name (``"lqr"`` -> policy ``"traj+lqr"``, ``"mpc-osqp"`` -> ``"traj+mpc"``;
        any other registered name ``"traj+<name>"``).
    checkpoint : path, optional
    model : HydraModel, optional
    **tracker_kwargs
        Passed to :func:`controllers.registry.make_tracker`.
    """

    def __init__(
        self,
        tracker: str = "lqr",
        checkpoint: str | os.PathLike | None = None,
        model: HydraModel | None = None,
        **tracker_kwargs,
    ) -> None:
        super().__init__(checkpoint, model)
        self.tracker_name = tracker
        self.tracker = make_tracker(tracker, **tracker_kwargs)
        self.name = TRACKER_POLICY_NAMES.get(tracker, f"traj+{tracker}")

    def reset(self, context: EpisodeContext) -> None:
        """Forget the tracker's state."""
        super().reset(context)
        self.tracker.reset()

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Track T; brake safely if pi_traj or the tracker fails."""
        state = np.asarray(observation.ego_state, dtype=float)
        try:
            with torch.inference_mode():
                scene = self.model.encoder(self._inputs(observation))
                anchor, traj = self._trajectory(scene)
        except Exception as exc:  # noqa: BLE001
            return self._fallback(f"pi_traj failed: {type(exc).__name__}: {exc}")
        if not all_finite(traj):
            return self._fallback("pi_traj returned a non-finite trajectory")
        try:
            reference = trajectory_reference(traj, state)
            control, info = track_reference(self.tracker, state, reference, self.tracker_name)
        except Exception as exc:  # noqa: BLE001
            return self._fallback(f"{self.tracker_name} failed: {type(exc).__name__}: {exc}")
        info["anchor"] = anchor
        return PolicyOutput(control, info=info)
