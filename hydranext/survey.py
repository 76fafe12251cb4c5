"""Survey the scenario suite with the baseline policies: outcomes per scenario and env speed.

Run ``python -m hydranext.survey --scenarios all --seeds 100000-100009`` to print, per scenario,
how often the IDM ego and the constant-speed follower arrive, crash or time out, and the env's
steps per second with a zero action.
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


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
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
