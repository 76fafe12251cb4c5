"""Planning latency of the Hydra-NeXt step, per component, on one CPU thread.

Run it with ``hydranext bench planner [--repeats K] --json PATH``: the ``hydranext`` policy
(shipped checkpoint, N proposals, DDIM at the configured steps) drives K evaluation episodes
of every ability group in closed loop; every planning step's wall time is recorded per stage
(encoder, pi_traj, pi_ctrl, pi_dp, PID(T), refinement = batched rollouts + matching +
ensembling) together with the whole ``act()`` call, and the medians and 95th percentiles are
reported. torch and BLAS threads are pinned to one.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from bench.report import emit
from planner.hydranext import HydraNeXtPolicy
from planner.registry import make_policy
from sim.observation import Observation
from sim.policy import EpisodeContext, Policy, PolicyOutput
from sim.runner import run_episode
from sim.scenarios import GROUPS
from sim.seeds import EVAL_SEEDS

STAGES = ("encoder", "pi_traj", "pi_ctrl", "pi_dp", "pid", "refine", "guard")


class _Timed(Policy):
    """Wrap the planner and keep its per-stage timings and the whole call's."""

    name = "hydranext"

    def __init__(self, planner: HydraNeXtPolicy) -> None:
        self.planner = planner
        self.rows: list[dict[str, float]] = []

    def reset(self, context: EpisodeContext) -> None:
        self.planner.reset(context)

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        start = time.perf_counter()
        out = self.planner.act(observation, context)
        total = 1e3 * (time.perf_counter() - start)
        row = dict(self.planner.last.timings_ms) if self.planner.last is not None else {}
        row["total"] = total
        self.rows.append(row)
        return out


def main(
    json_path: str | None,
    repeats: int = 1,
    num_proposals: int = 10,
    sampler: str = "ddim",
    inference_steps: int = 10,
) -> dict:
    """Time the planner in closed loop and print/write the per-stage table."""
    torch.set_num_threads(1)
    # the shipped policy (its default T-tracker and tuning), at the requested sampler setting
    planner = make_policy(f"hydranext@n={num_proposals},sampler={sampler},steps={inference_steps}")
    timed = _Timed(planner)
    for scenarios in GROUPS.values():
        for scenario in scenarios[:1]:
            for seed in list(EVAL_SEEDS)[:repeats]:
                run_episode(timed, scenario, seed)
    rows = timed.rows[5:]  # the first calls warm up allocators and caches
    results: dict = {
        "setting": {
            "num_proposals": num_proposals,
            "sampler": sampler,
            "inference_steps": inference_steps,
            "steps_timed": len(rows),
            "threads": 1,
            "trajectory_tracker": planner.config.tracker,
        }
    }
    lines = [
        f"planning step, {sampler.upper()}-{inference_steps}, N = {num_proposals}, "
        f"{len(rows)} closed-loop steps, one thread; stage 'pid' is T's tracker "
        f"({planner.config.tracker})",
        "",
        "| stage | median ms | p95 ms |",
        "|---|---|---|",
    ]
    for stage in (*STAGES, "total"):
        values = np.array([r[stage] for r in rows if stage in r])
        if values.size == 0:
            continue
        med, p95 = float(np.median(values)), float(np.percentile(values, 95))
        results[stage] = {"median_ms": med, "p95_ms": p95}
        lines.append(f"| {stage} | {med:.2f} | {p95:.2f} |")
    return emit(results, "\n".join(lines), json_path)
