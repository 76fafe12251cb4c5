"""Surveys of the scenario suite: the traffic on its own, and the baseline policies' outcomes.

- ``hydranext survey traffic --scenarios give_way,traffic_signs --seeds A-B [--json PATH]``
  (:func:`traffic_survey`) parks the ego at its start and counts the episodes in which two
  other vehicles collide: an episode the traffic ruins on its own says nothing about a planner.
  It also counts the episodes in which a traffic vehicle stands still for more than 8 s (a
  deadlock, or a long wait for a gap in priority traffic).
- ``hydranext survey outcomes`` (:func:`survey`) prints, per scenario, how often the IDM ego and
  the constant-speed follower arrive, crash or time out, and the env's steps per second with a
  zero action.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from planner.idm import ConstantSpeedPolicy, IDMEgoPolicy
from sim.scenarios import make_env, resolve_scenarios
from sim.seeds import EVAL_SEEDS, parse_seeds

POLICIES: dict[str, Callable[[], object]] = {
    "idm": IDMEgoPolicy,
    "constant": ConstantSpeedPolicy,
}
"""Baseline policy factories by name."""


def run_episode(scenario_id: str, seed: int, policy: object | None) -> tuple[str, int, float]:
    """Run one episode; a ``None`` policy means a zero action.

    Returns
    -------
    termination : str
        ``info["termination"]`` at the end.
    steps : int
        Policy steps taken.
    seconds : float
        Wall-clock time of the steps (reset excluded).
    """
    env = make_env(scenario_id)
    env.reset(seed=seed)
    if policy is not None:
        policy.reset(env)
    steps, done, info = 0, False, {}
    start = time.perf_counter()
    while not done:
        action = np.zeros(2) if policy is None else policy.act(env)
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        done = terminated or truncated
    seconds = time.perf_counter() - start
    env.close()
    return str(info["termination"]), steps, seconds


def survey(scenario_ids: list[str], seeds: list[int], policy_names: list[str]) -> None:
    """Print the outcome table and the zero-action steps per second."""
    header = f"{'scenario':34s}" + "".join(f" | {name:>22s}" for name in policy_names)
    print(header + " | zero-action steps/s")
    print("-" * len(header) + "-+--------------------")
    for scenario_id in scenario_ids:
        cells = []
        for name in policy_names:
            counts = Counter(run_episode(scenario_id, s, POLICIES[name]())[0] for s in seeds)
            cells.append(
                f"{counts['arrived']:2d} arr {counts['crashed']:2d} cra {counts['timeout']:2d} "
                f"tmo {counts['offroad']:2d} off"
            )
        steps = seconds = 0.0
        for seed in seeds:
            _, n, t = run_episode(scenario_id, seed, None)
            steps, seconds = steps + n, seconds + t
        short = scenario_id.removeprefix("hydranext/")
        print(
            f"{short:34s}" + "".join(f" | {c:>22s}" for c in cells) + f" | {steps / seconds:8.0f}"
        )


STANDSTILL_S = 8.0
"""A traffic vehicle standing still (below :data:`STANDSTILL_SPEED`) longer than this [s]
counts as a deadlock in :func:`traffic_survey`."""

STANDSTILL_SPEED = 0.1
"""Speed below which a vehicle stands still [m/s]."""


def parked_episode(scenario_id: str, seed: int, env_config: dict | None = None) -> dict:
    """Run one episode with the ego parked at its start; report the traffic's own collisions.

    ``env_config`` holds environment config keys (:func:`sim.scenarios.make_env`).

    The ego is stopped at reset and held with a zero action (it cannot roll). A collision
    between two other vehicles counts; one with the parked ego is reported apart. The longest
    time any uncrashed traffic vehicle stood still is measured at the policy frequency.

    Returns
    -------
    dict
        ``traffic_collision`` (bool), ``ego_hit`` (bool), ``time`` of the first traffic
        collision [s] (None without), ``steps``, ``max_standstill`` [s].
    """
    env = make_env(scenario_id, **(env_config or {}))
    try:
        env.reset(seed=seed)
        core = env.unwrapped
        ego = core.ego
        ego.speed = 0.0
        period = 1.0 / core.config["policy_frequency"]
        first, steps, done = None, 0, False
        standing: dict[int, float] = {}
        longest = 0.0
        while not done:
            _, _, terminated, truncated, _ = env.step(np.zeros(2))
            steps += 1
            crashed = [v for v in core.road.vehicles if v is not ego and v.crashed]
            if first is None and len(crashed) >= 2 - int(ego.crashed) and not ego.crashed:
                first = steps * period
            present = {}
            for vehicle in core.road.vehicles:
                if vehicle is ego or vehicle.crashed:
                    continue
                key = id(vehicle)
                still = vehicle.speed < STANDSTILL_SPEED
                present[key] = standing.get(key, 0.0) + period if still else 0.0
                longest = max(longest, present[key])
            standing = present
            done = terminated or truncated
        return {
            "traffic_collision": first is not None,
            "ego_hit": bool(ego.crashed),
            "time": first,
            "steps": steps,
            "max_standstill": round(longest, 3),
        }
    finally:
        env.close()


def traffic_survey(
    scenario_ids: list[str], seeds: list[int], env_config: dict | None = None
) -> dict:
    """Count, per scenario, the episodes in which the traffic collides on its own.

    ``env_config`` holds environment config keys applied to every scenario (highway-env's
    ``other_vehicles_type`` on a stock environment, say).

    Returns
    -------
    dict
        ``{scenario_id: {"seeds": N, "traffic_collisions": K, "ego_hit": H, "deadlocks": D,
        "collided_seeds": [...], "deadlock_seeds": [...], "max_standstill": S}}``; a deadlock
        is an episode in which a traffic vehicle stood still for more than
        :data:`STANDSTILL_S`, ``max_standstill`` the longest standstill over the episodes [s].
    """
    out = {}
    for scenario_id in scenario_ids:
        runs = {seed: parked_episode(scenario_id, seed, env_config) for seed in seeds}
        bad = [seed for seed, run in runs.items() if run["traffic_collision"]]
        stuck = [seed for seed, run in runs.items() if run["max_standstill"] > STANDSTILL_S]
        out[scenario_id] = {
            "seeds": len(seeds),
            "traffic_collisions": len(bad),
            "ego_hit": sum(run["ego_hit"] for run in runs.values()),
            "deadlocks": len(stuck),
            "collided_seeds": bad,
            "deadlock_seeds": stuck,
            "max_standstill": max((run["max_standstill"] for run in runs.values()), default=0.0),
        }
    return out


def format_traffic(results: dict) -> str:
    """Return the markdown table of :func:`traffic_survey`."""
    lines = [
        "| scenario | seeds | traffic collisions | parked ego hit "
        f"| standstill > {STANDSTILL_S:g} s | longest standstill [s] |",
        "|---|---|---|---|---|---|",
    ]
    for scenario_id, row in results.items():
        lines.append(
            f"| {scenario_id} | {row['seeds']} | {row['traffic_collisions']} | {row['ego_hit']} "
            f"| {row['deadlocks']} | {row['max_standstill']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point of the outcome survey (``python -m hydranext.survey``)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenarios", default="all", help="all, a group, ids (comma list)")
    first = EVAL_SEEDS.start
    parser.add_argument("--seeds", default=f"{first}-{first + 9}", help="'A-B' or 'A,B,C'")
    parser.add_argument("--policies", default="idm,constant", help="comma list of idm,constant")
    args = parser.parse_args(argv)
    names = [name.strip() for name in args.policies.split(",")]
    unknown = [name for name in names if name not in POLICIES]
    if unknown:
        parser.error(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
    survey(resolve_scenarios(args.scenarios), parse_seeds(args.seeds), names)


if __name__ == "__main__":
    main()
