"""State-estimation benchmark: how well the EKFs of ``--faults noise --ekf on`` see the world.

Run it with ``hydranext bench estimation --json PATH``. The IDM reference drives every scenario
on validation seeds (it reads the simulator directly, so every row sees the same traffic and
only the estimates differ) under the issue's observation noise, and each row reports the RMS
error of what a policy would be shown: the ego state and the other agents' position and speed.
The rows are the raw measurement, the shipped estimator settings (:data:`sim.faults.
EGO_PROCESS_STD`, :data:`sim.faults.AGENT_ACCEL_STD`) and candidates around them, one knob at a
time; this is the table those settings were chosen from.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from tqdm import tqdm

from bench.report import emit
from planner.registry import make_policy
from sim.faults import AGENT_ACCEL_STD, EGO_PROCESS_STD, FaultConfig
from sim.runner import run_episode
from sim.scenarios import SCENARIO_IDS

EGO_CANDIDATES: tuple[tuple[float, float, float, float], ...] = (
    (0.1, 0.1, 0.02, 0.2),
    (0.05, 0.05, 0.01, 0.1),
    (0.01, 0.01, 0.002, 0.03),
    (0.002, 0.002, 0.0005, 0.01),
)
"""Ego process noise ``[x, y, yaw, v]`` per step tried besides the shipped one."""

AGENT_CANDIDATES: tuple[float, ...] = (0.5, 1.0, 3.0, 5.0)
"""Agent track accelerations [m/s^2] tried besides the shipped one."""

_KEYS = (
    "ego_position_error_rms",
    "ego_heading_error_rms",
    "ego_speed_error_rms",
    "agent_position_error_rms",
    "agent_speed_error_rms",
)


def settings() -> list[tuple[str, FaultConfig]]:
    """Return the benchmark's rows: ``(name, config)``, the raw measurement first."""
    rows = [
        ("raw measurement", FaultConfig(noise=True)),
        ("shipped", FaultConfig.from_name("noise+ekf")),
    ]
    for std in EGO_CANDIDATES:
        if std != EGO_PROCESS_STD:
            rows.append(
                (f"ego process {std}", FaultConfig(noise=True, ekf=True, ego_process_std=std))
            )
    for accel in AGENT_CANDIDATES:
        if accel != AGENT_ACCEL_STD:
            rows.append(
                (f"agent accel {accel}", FaultConfig(noise=True, ekf=True, agent_accel_std=accel))
            )
    return rows


def measure(config: FaultConfig, scenarios: Sequence[str], seeds: Sequence[int]) -> dict:
    """Return the mean over episodes of each RMS error for one fault setting."""
    errors: dict[str, list[float]] = {key: [] for key in _KEYS}
    for scenario in scenarios:
        for seed in seeds:
            result = run_episode(make_policy("idm"), scenario, int(seed), faults=config)
            (summary,) = [e["faults"] for e in result.trace.events if "faults" in e]
            for key in _KEYS:
                errors[key].append(summary[key])
    return {key: round(float(np.mean(values)), 4) for key, values in errors.items()}


def main(
    json_path: str | None,
    seeds: Sequence[int],
    scenarios: Sequence[str] | None = None,
    show_progress: bool = True,
) -> dict:
    """Run every row on every scenario and seed; print the table and the JSON.

    Parameters
    ----------
    json_path : str or None
        Where to write the JSON as well.
    seeds : sequence of int
        Episode seeds (validation seeds: :data:`sim.seeds.VALIDATION_SEEDS`).
    scenarios : sequence of str, optional
        Scenario ids; every scenario by default.
    show_progress : bool
        Show a progress bar over the rows.
    """
    scenarios = list(SCENARIO_IDS if scenarios is None else scenarios)
    results = {}
    for name, config in tqdm(settings(), desc="estimation", disable=not show_progress):
        results[name] = measure(config, scenarios, seeds)
    lines = [
        "| setting | ego pos m | ego heading rad | ego speed m/s | agent pos m | agent speed m/s |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[key]:g}" for key in _KEYS) + " |")
    payload = {
        "policy": "idm",
        "scenarios": scenarios,
        "seeds": [int(s) for s in seeds],
        "noise": {
            k: getattr(FaultConfig(), k) for k in ("position_std", "heading_std", "speed_std")
        },
        "rows": results,
    }
    return emit(payload, "\n".join(lines), json_path)
