"""Closed-loop speed: highway-env steps per second with and without a policy in the loop.

Run it with ``hydranext bench sim [--policies idm,expert] [--repeats 2] --json PATH``
(``--repeats`` is the number of episodes per scenario).
For each scenario it times (a) the simulator alone, stepping with a zero action, and (b) the
full closed loop of each policy: observation, policy, actuation and simulator step. Figures are
medians over episodes of steps per wall-clock second, threads pinned to one.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from bench.report import emit
from dynamics import ActuationMap
from planner.registry import make_policy
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.scenarios import SCENARIOS, make_env
from sim.seeds import EVAL_SEEDS


def _episode(scenario: str, seed: int, policy_name: str | None) -> tuple[int, float, float]:
    """Return (steps, seconds in the loop, seconds inside env.step) of one episode."""
    env = make_env(scenario)
    env.reset(seed=seed)
    core = env.unwrapped
    amap = ActuationMap()
    policy = builder = context = None
    if policy_name is not None:
        policy = make_policy(policy_name)
        context = EpisodeContext(scenario, core.route, 0.1, seed, env=core)
        policy.reset(context)
        builder = ObservationBuilder()
    steps, in_step = 0, 0.0
    start = time.perf_counter()
    while True:
        if policy is None:
            action = np.zeros(2)
        else:
            obs = builder.build(core.road, core.ego, core.route, time=steps * 0.1)
            out = policy.act(obs, context)
            if out.control is not None:
                accel, wheel = amap.to_physical(out.control.as_array(), core.ego.speed)
            else:
                accel, wheel = out.accel, out.wheel_angle
            action = amap.to_env_action(accel, wheel)
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        in_step += time.perf_counter() - t0
        steps += 1
        if terminated or truncated:
            break
    total = time.perf_counter() - start
    env.close()
    return steps, total, in_step


def run(policies: list[str], episodes: int = 2, scenarios: list[str] | None = None) -> dict:
    """Time every scenario with a zero action and with each policy."""
    torch.set_num_threads(1)
    names = scenarios if scenarios is not None else list(SCENARIOS)
    seeds = list(EVAL_SEEDS)[:episodes]
    results: dict[str, dict] = {}
    for scenario in names:
        row: dict[str, dict] = {}
        for policy in [None, *policies]:
            rates, shares = [], []
            for seed in seeds:
                steps, total, in_step = _episode(scenario, seed, policy)
                rates.append(steps / total)
                shares.append(in_step / total)
            row[policy or "zero-action"] = {
                "steps_per_s": float(np.median(rates)),
                "simulator_share": float(np.median(shares)),
            }
        results[scenario] = row
    return results


def format_table(results: dict) -> str:
    """Return a readable table of :func:`run`'s results."""
    columns = list(next(iter(results.values())))
    head = f"{'scenario':<36}" + "".join(f"{c:>22}" for c in columns)
    lines = [head, "-" * len(head)]
    for scenario, row in results.items():
        cells = "".join(
            f"{row[c]['steps_per_s']:>12.0f} st/s ({100 * row[c]['simulator_share']:>3.0f}%)"
            for c in columns
        )
        lines.append(f"{scenario:<36}{cells}")
    lines.append("(percent: share of the loop's time spent inside env.step)")
    return "\n".join(lines)


def main(json_path: str | None, policies: list[str], episodes: int) -> dict:
    """Run, print the table and JSON, optionally write the JSON atomically."""
    results = run(policies, episodes)
    return emit(results, format_table(results), json_path)
