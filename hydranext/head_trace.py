"""Trace pi_traj's decision along a closed-loop episode: the imitation head against the score.

At every step of an episode driven by a learned policy, the scene is encoded again and pi_traj
scored, and the trace keeps the speed of the imitation head's favourite anchor, the speed of the
anchor the inference score selects (imitation plus weighted metric heads), and the metric heads'
pass probabilities of the selected anchor. Where the two anchors differ, the metric heads
overrode the imitation head; ``hydranext heads`` prints it (for example the left turn of
``giveway-left-turn-v0``, where the heads turn a wait into a go).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from learned.dataset import observation_batch
from learned.speed_labels import anchor_segment_speeds
from planner.branches import LearnedPolicy
from planner.registry import make_policy
from sim.runner import run_episode


@dataclass
class HeadStep:
    """One step of a head trace (speeds in m/s, from an anchor's 0.5 s segments)."""

    time: float
    route_s: float
    speed: float
    imitation_anchor: int
    imitation_speed_1s: float
    imitation_speed_3s: float
    selected_anchor: int
    selected_speed_1s: float
    selected_speed_3s: float
    selected_pass: dict[str, float]


def head_trace(policy_name: str, scenario_id: str, seed: int) -> list[HeadStep]:
    """Drive one episode with ``policy_name`` and trace pi_traj at every step.

    Parameters
    ----------
    policy_name : str
        A learned policy (``traj+pid``, ``hydranext``, ``hydranext@ckpt=DIR``, ...).
    scenario_id : str
        A registered scenario id.
    seed : int
        Episode seed.

    Returns
    -------
    list of HeadStep
        One per policy step, in order.

    Raises
    ------
    ValueError
        If the policy has no learned model (the name is in the message).
    """
    policy = make_policy(policy_name)
    if not isinstance(policy, LearnedPolicy):
        raise ValueError(f"policy {policy_name!r} has no learned model to trace")
    model = policy.model
    decoder = model.pi_traj
    speeds = anchor_segment_speeds(decoder.anchors.numpy().astype(float))  # (V, 6)
    steps: list[HeadStep] = []
    act = policy.act

    def traced(observation, context):
        output = act(observation, context)
        with torch.inference_mode():
            outputs = decoder(*model.encoder(observation_batch(observation)))
            imitation = int(outputs["imitation"][0].argmax())
            selected = int(decoder.score(outputs)[0].argmax())
            passes = {
                name: float(torch.sigmoid(outputs[name][0, selected]))
                for name in decoder.cfg.metrics
            }
        imi, sel = speeds[imitation], speeds[selected]
        steps.append(
            HeadStep(
                float(observation.time),
                float("nan"),
                float(observation.ego_state[3]),
                imitation,
                float(imi[1]),
                float(imi[-1]),
                selected,
                float(sel[1]),
                float(sel[-1]),
                passes,
            )
        )
        return output

    policy.act = traced
    result = run_episode(policy, scenario_id, int(seed))
    route_s = np.asarray(result.trace.route_s, dtype=float)
    for k, step in enumerate(steps):
        step.route_s = float(route_s[k]) if k < route_s.size else float("nan")
    return steps


def format_trace(steps: list[HeadStep], every: int = 1) -> str:
    """Return a markdown table of every ``every``-th step.

    ``*`` marks the steps where the inference score selected another anchor than the imitation
    head's favourite.
    """
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    metrics = list(steps[0].selected_pass) if steps else []
    head = ["t s", "route s m", "v", "imitation v@1s/3s", "selected v@1s/3s", *metrics, ""]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for step in steps[::every]:
        differs = step.imitation_anchor != step.selected_anchor
        row = [
            f"{step.time:.1f}",
            f"{step.route_s:.1f}",
            f"{step.speed:.1f}",
            f"{step.imitation_speed_1s:.1f} / {step.imitation_speed_3s:.1f}",
            f"{step.selected_speed_1s:.1f} / {step.selected_speed_3s:.1f}",
            *(f"{step.selected_pass[m]:.2f}" for m in metrics),
            "*" if differs else "",
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def trace_json(steps: list[HeadStep]) -> list[dict]:
    """Return the trace as JSON-serialisable dicts."""
    return [asdict(step) for step in steps]


__all__ = ["HeadStep", "format_trace", "head_trace", "trace_json"]
