"""The interface every driving policy keeps: observation in, control out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from dynamics import Control
from sim.observation import Observation


@dataclass
class EpisodeContext:
    """What a policy may know about the episode it drives.

    Attributes
    ----------
    scenario_id : str
        The scenario being driven.
    route : sim.route.Route
        The ego's route (centreline, speed limits, goal).
    dt : float
        Policy period [s].
    seed : int
        The episode's reset seed (policies that sample derive their generator from it).
    env : Any
        The unwrapped highway-env environment: privileged state for the expert and the
        IDM reference. Learned policies must not read it.
    """

    scenario_id: str
    route: Any
    dt: float
    seed: int
    env: Any = None


@dataclass
class PolicyOutput:
    """A policy's decision for one step.

    Either ``control`` (the paper's tuple, mapped to physical inputs by the actuation map) or
    both ``accel`` and ``wheel_angle`` (applied as they are; only outside references such as
    highway-env's own IDM driver use this) must be set.

    Attributes
    ----------
    control : Control or None
    accel, wheel_angle : float or None
        Physical command [m/s^2], [rad].
    info : dict
        Debug information (chosen proposal, solver status, fallbacks) for traces and plots.
        A ``"fallback"`` key marks a step that used a fallback, a ``"guard"`` or ``"emergency"``
        key one where a safety layer braked; each is recorded as an event of the trace.
    """

    control: Control | None = None
    accel: float | None = None
    wheel_angle: float | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        physical = self.accel is not None and self.wheel_angle is not None
        if (self.control is not None) == physical:
            raise ValueError("set exactly one of control or (accel and wheel_angle)")


class Policy(ABC):
    """A closed-loop driving policy.

    Subclasses set :attr:`name` and implement :meth:`act`; :meth:`reset` is called before each
    episode. One instance drives one episode at a time; a batched runner drives several
    episodes in lock-step, one instance each, and asks them together through
    :meth:`act_batch`, which a policy with networks overrides to run them once per batch.
    """

    name: str = "policy"

    def reset(self, context: EpisodeContext) -> None:
        """Prepare for a new episode (clear trackers, seed generators)."""
        return None

    def summary(self) -> dict:
        """Return what the policy has to say about the finished episode (none by default).

        The runner records a non-empty summary as the trace's last event (the learned
        policies: ``input_range``, the inputs that left their normaliser's fitted range).
        """
        return {}

    @abstractmethod
    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Return the decision for the current step."""

    @classmethod
    def act_batch(
        cls,
        policies: Sequence[Policy],
        observations: Sequence[Observation],
        contexts: Sequence[EpisodeContext],
    ) -> list[PolicyOutput]:
        """Return the decisions of several episodes' policies (instances of this class).

        The default asks each policy alone, so batching never changes a decision; a policy
        whose networks gain from a batch overrides it with one network call for all.

        Parameters
        ----------
        policies : sequence of Policy
            One instance per episode.
        observations, contexts : sequence
            Each episode's observation and context, aligned with ``policies``.
        """
        if not len(policies) == len(observations) == len(contexts):
            raise ValueError(
                f"act_batch needs aligned sequences, got {len(policies)} policies, "
                f"{len(observations)} observations and {len(contexts)} contexts"
            )
        return [p.act(o, c) for p, o, c in zip(policies, observations, contexts, strict=True)]
