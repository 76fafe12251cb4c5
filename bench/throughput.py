"""Closed-loop throughput of an evaluation: env-steps per second, single path against batched.

Run it with ``hydranext bench throughput --policy hydranext [--batch 16] [--workers 2]
[--episodes 2] --json PATH``. Both paths run the same episodes (the first ``--episodes``
evaluation seeds of every scenario) through :func:`hydranext.evaluate.evaluate` with every
worker busy, without the cache, one after the other in the same run, so that the ratio holds
on any machine. Env-steps per second = the episodes' policy steps over the wall time. The two
paths' per-episode driving scores are compared too (the batched networks sum in another
order, so a learned policy may differ by float rounding).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from bench.report import emit
from hydranext.evaluate import evaluate
from sim.scenarios import resolve_scenarios
from sim.seeds import EVAL_SEEDS


def _timed(policy: str, scenarios: list[str], episodes: int, workers: int, batch: int) -> tuple:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        evaluate(
            [policy],
            scenarios,
            list(EVAL_SEEDS),
            episodes,
            out,
            workers=workers,
            batch=batch,
            show_progress=False,
            use_cache=False,
        )
        wall = time.perf_counter() - start
        records = json.loads((Path(out) / "episodes.json").read_text())
    steps = sum(int(r["steps"]) for r in records)
    scores = {(r["scenario_id"], r["seed"]): float(r["driving_score"]) for r in records}
    return steps, wall, scores


def main(
    json_path: str | None,
    policy: str = "hydranext",
    batch: int = 16,
    workers: int = 2,
    episodes: int = 2,
    scenarios: str = "all",
) -> dict:
    """Time ``policy``'s evaluation on the single and the batched path; print and return it.

    Returns
    -------
    dict
        ``single_steps_per_s``, ``batched_steps_per_s``, ``speedup`` (batched over single),
        ``batch``, ``workers``, ``episodes``, ``steps``, ``max_ds_difference`` (largest
        per-episode driving-score difference between the paths) and ``same_steps`` (whether
        the episodes lasted the same number of steps on both paths).
    """
    chosen = resolve_scenarios(scenarios)
    steps, single_wall, single = _timed(policy, chosen, episodes, workers, 1)
    batched_steps, batched_wall, batched = _timed(policy, chosen, episodes, workers, batch)
    difference = max(abs(single[k] - batched[k]) for k in single)
    results = {
        "policy": policy,
        "batch": batch,
        "workers": workers,
        "episodes": len(single),
        "steps": steps,
        "single_steps_per_s": steps / single_wall,
        "batched_steps_per_s": batched_steps / batched_wall,
        "speedup": (batched_steps / batched_wall) / (steps / single_wall),
        "max_ds_difference": difference,
        "same_steps": steps == batched_steps,
    }
    table = "\n".join(
        [
            f"| {policy} | env-steps/s | wall s |",
            "|---|---|---|",
            f"| single | {results['single_steps_per_s']:.1f} | {single_wall:.1f} |",
            f"| batched ({batch}) | {results['batched_steps_per_s']:.1f} | {batched_wall:.1f} |",
            f"| speed-up | {results['speedup']:.2f}x | |",
        ]
    )
    return emit(results, table, json_path)
