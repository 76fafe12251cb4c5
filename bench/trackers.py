"""Closed-loop tracker benchmark: four references, every tracker, errors, comfort, solve times.

Run it with ``hydranext bench trackers --json PATH`` (threads are pinned to one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bench.report import emit
from controllers.base import ReferenceTrajectory
from controllers.mpc_common import MPCConfig
from controllers.registry import make_tracker
from dynamics import KinematicBicycle, VehicleParams
from sim.comfort import comfort_signals, comfort_violations

DT = 0.1
WINDOW_S = 6.0  # reference window handed to a tracker each step (covers N = 50 at 0.1 s)


def _smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic 0 -> 1 with zero velocity and acceleration at both ends, and its derivatives."""
    u = np.clip(u, 0.0, 1.0)
    inside = (u > 0) & (u < 1)
    value = 10 * u**3 - 15 * u**4 + 6 * u**5
    first = np.where(inside, 30 * u**2 - 60 * u**3 + 30 * u**4, 0.0)
    second = np.where(inside, 60 * u - 180 * u**2 + 120 * u**3, 0.0)
    return value, first, second


def _states_from_path(x, dx, y, dy, speed=None) -> np.ndarray:
    yaw = np.arctan2(dy, dx)
    v = np.hypot(dx, dy) if speed is None else speed
    return np.column_stack([x, y, yaw, v])


def straight(t: np.ndarray) -> np.ndarray:
    """25 m/s along +x."""
    return _states_from_path(25.0 * t, np.full_like(t, 25.0), np.zeros_like(t), np.zeros_like(t))


def lane_change(t: np.ndarray) -> np.ndarray:
    """A 3.5 m lane change towards +y at 25 m/s between t = 2 s and t = 6 s."""
    s, ds, _ = _smoothstep((t - 2.0) / 4.0)
    return _states_from_path(25.0 * t, np.full_like(t, 25.0), 3.5 * s, 3.5 * ds / 4.0)


def s_curve(t: np.ndarray) -> np.ndarray:
    """A sinusoidal S-curve: 4 m amplitude, 150 m wavelength, 15 m/s forward speed."""
    x = 15.0 * t
    k = 2 * math.pi / 150.0
    return _states_from_path(
        x, np.full_like(t, 15.0), 4.0 * np.sin(k * x), 4.0 * k * 15.0 * np.cos(k * x)
    )


def stop(t: np.ndarray) -> np.ndarray:
    """20 m/s, then a jerk-limited-ish stop: -2.5 m/s^2 (smoothed) from t = 2 s to standstill."""
    t_stop = 2.0 + 20.0 / 2.5
    speed = np.where(t < 2.0, 20.0, np.maximum(0.0, 20.0 - 2.5 * (t - 2.0)))
    x = np.where(
        t < 2.0,
        20.0 * t,
        np.where(t < t_stop, 40.0 + 20.0 * (t - 2.0) - 1.25 * (t - 2.0) ** 2, 40.0 + 80.0),
    )
    return np.column_stack([x, np.zeros_like(t), np.zeros_like(t), speed])


@dataclass(frozen=True)
class Scenario:
    """One benchmark reference: a function of time and the run length."""

    name: str
    reference: Callable[[np.ndarray], np.ndarray]
    duration_s: float


SCENARIOS = (
    Scenario("straight", straight, 10.0),
    Scenario("lane_change", lane_change, 10.0),
    Scenario("s_curve", s_curve, 20.0),
    Scenario("stop", stop, 15.0),
)

TRACKERS = {
    "pid": ("pid", {}),
    "lqr": ("lqr", {}),
    "lqr-dlqr": ("lqr-dlqr", {}),
    "mpc-osqp-n20": ("mpc-osqp", {"horizon": 20}),
    "mpc-osqp-n50": ("mpc-osqp", {"horizon": 50}),
    "mpc-casadi-sqp-n20": ("mpc-casadi", {"horizon": 20}),
    "mpc-casadi-ipopt-n20": ("mpc-casadi-ipopt", {"horizon": 20}),
}
"""Benchmark name -> (registered tracker, options); ``horizon`` becomes an ``MPCConfig``."""


def run_closed_loop(tracker, scenario: Scenario, params: VehicleParams) -> dict[str, np.ndarray]:
    """Drive the bicycle with ``tracker`` along ``scenario``; return the trace."""
    plant = KinematicBicycle(params)
    tracker.reset()
    steps = round(scenario.duration_s / DT)
    window = np.arange(0.0, WINDOW_S + 1e-9, DT)
    state = scenario.reference(np.array([0.0]))[0].copy()
    global_times = np.arange(0.0, scenario.duration_s + WINDOW_S + 1e-9, DT)
    path = ReferenceTrajectory.from_states(global_times, scenario.reference(global_times))
    states, inputs, solve, ok = [state], [], [], []
    for k in range(steps):
        t = k * DT
        ref = ReferenceTrajectory.from_states(window, scenario.reference(t + window))
        out = tracker.track(state, ref)
        state = plant.step(state, out.accel, out.wheel_angle, DT)
        states.append(state)
        inputs.append((out.accel, out.wheel_angle))
        solve.append(out.status.solve_time_s)
        ok.append(out.status.success)
    states = np.array(states)
    times = DT * np.arange(steps + 1)
    lateral = np.array([path.project(s[:2])[1] for s in states])
    speed_ref = scenario.reference(times)[:, 3]
    return {
        "states": states,
        "inputs": np.array(inputs),
        "lateral_error": lateral,
        "speed_error": states[:, 3] - speed_ref,
        "solve_s": np.array(solve),
        "success": np.array(ok),
    }


def summarise(trace: dict[str, np.ndarray]) -> dict[str, float]:
    """Reduce a closed-loop trace to the benchmark's figures."""
    signals = comfort_signals(trace["states"], DT)
    violations = comfort_violations(signals)
    solve_ms = 1e3 * trace["solve_s"]
    return {
        "lateral_error_mean_m": float(np.mean(np.abs(trace["lateral_error"]))),
        "lateral_error_max_m": float(np.max(np.abs(trace["lateral_error"]))),
        "speed_error_mean_mps": float(np.mean(np.abs(trace["speed_error"]))),
        "comfort_violations": int(violations.sum()),
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solver_failures": int((~trace["success"]).sum()),
    }


def run(trackers: list[str] | None = None, repeats: int = 3) -> dict[str, dict]:
    """Benchmark ``trackers`` (keys of :data:`TRACKERS`) on every reference.

    Each reference is driven ``repeats`` times; errors come from the first run (the runs are
    deterministic) and solve times are medians and 95th percentiles over all calls of all runs.
    """
    params = VehicleParams.highway_env()
    names = list(TRACKERS) if trackers is None else trackers
    results: dict[str, dict] = {}
    for name in names:
        if name not in TRACKERS:
            raise ValueError(f"unknown benchmark tracker {name!r}; choose from {list(TRACKERS)}")
        registry_name, options = TRACKERS[name]
        kwargs = dict(options)
        if "horizon" in kwargs:
            kwargs["config"] = MPCConfig(horizon=kwargs.pop("horizon"))
        tracker = make_tracker(registry_name, params=params, dt=DT, **kwargs)
        per_ref = {}
        all_solve = []
        for scenario in SCENARIOS:
            traces = [run_closed_loop(tracker, scenario, params) for _ in range(repeats)]
            per_ref[scenario.name] = summarise(traces[0])
            solves = np.concatenate([tr["solve_s"] for tr in traces])
            per_ref[scenario.name]["solve_ms_median"] = float(1e3 * np.median(solves))
            per_ref[scenario.name]["solve_ms_p95"] = float(1e3 * np.percentile(solves, 95))
            all_solve.append(solves)
        solves = 1e3 * np.concatenate(all_solve)
        refs = per_ref.values()
        results[name] = {
            "lateral_error_mean_m": float(np.mean([r["lateral_error_mean_m"] for r in refs])),
            "lateral_error_max_m": float(np.max([r["lateral_error_max_m"] for r in refs])),
            "speed_error_mean_mps": float(np.mean([r["speed_error_mean_mps"] for r in refs])),
            "references": per_ref,
            "solve_ms_median": float(np.median(solves)),
            "solve_ms_p95": float(np.percentile(solves, 95)),
        }
    return results


def format_table(results: dict[str, dict]) -> str:
    """Return a readable table of :func:`run`'s results."""
    header = (
        f"{'tracker':<22} {'reference':<12} {'lat mean':>9} {'lat max':>8} {'v err':>7} "
        f"{'comfort':>8} {'fail':>5} {'ms med':>7} {'ms p95':>7}"
    )
    lines = [header, "-" * len(header)]
    for name, res in results.items():
        for ref, r in res["references"].items():
            lines.append(
                f"{name:<22} {ref:<12} {r['lateral_error_mean_m']:>9.3f} "
                f"{r['lateral_error_max_m']:>8.3f} {r['speed_error_mean_mps']:>7.3f} "
                f"{r['comfort_violations']:>8d} {r['solver_failures']:>5d} "
                f"{r['solve_ms_median']:>7.3f} {r['solve_ms_p95']:>7.3f}"
            )
    return "\n".join(lines)


def main(json_path: str | None = None, trackers: list[str] | None = None, repeats: int = 3) -> dict:
    """Run the benchmark, print the table and JSON, and optionally write the JSON."""
    results = run(trackers, repeats)
    return emit(results, format_table(results), json_path)
