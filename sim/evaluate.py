"""Closed-loop evaluation: many (policy, scenario, seed) episodes, executed locally or on Ray.

Outputs, all under one directory and written atomically:

- ``results.json``: ``{"policies": {NAME: {driving_score, success_rate, efficiency, comfort,
  abilities, latency_ms, episodes}}, "config": {...}}``;
- ``episodes.json``: every episode's metrics;
- ``episodes/POLICY/SCENARIO__SEED.json`` and ``.npz``: per-episode metrics and trace (the
  cache that makes an interrupted evaluation resume where it stopped);
- ``report.md`` and ``plots/``; ``videos/`` when asked for.

Everything but the planning latency is a deterministic function of the seeds.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.metrics import EpisodeMetrics, aggregate


@dataclass(frozen=True)
class Job:
    """One episode to run."""

    policy: str
    scenario_id: str
    seed: int
    video: bool = False

    @property
    def key(self) -> str:
        """Return a file-name-safe identifier."""
        return f"{self.scenario_id.replace('/', '_')}__{self.seed}"


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _dumps(data) -> str:
    return json.dumps(data, indent=2, sort_keys=True, default=_json_default, allow_nan=True)


def run_job(job: Job, out_dir: str | None) -> dict:
    """Run one episode and return its metrics (plus planning times); cache it under ``out_dir``.

    A top-level function so that process pools and Ray can ship it.
    """
    import torch

    from planner.registry import make_policy
    from sim.runner import run_episode

    torch.set_num_threads(1)
    cache = None
    if out_dir is not None:
        cache = Path(out_dir) / "episodes" / job.policy / f"{job.key}.json"
        if cache.exists() and not job.video:
            return json.loads(cache.read_text())
    policy = make_policy(job.policy)
    result = run_episode(policy, job.scenario_id, job.seed, render=job.video)
    record = result.metrics.to_dict()
    record["planning_ms"] = result.trace.planning_ms.tolist()
    record["events"] = result.trace.events
    if cache is not None:
        arrays = result.trace.to_arrays()
        npz = cache.with_suffix(".npz")
        npz.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=npz.parent, suffix=".npz")
        os.close(fd)
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, npz)
        if job.video and result.frames:
            from sim.video import write_video

            write_video(result.frames, Path(out_dir) / "videos" / f"{job.policy}__{job.key}.gif")
        atomic_write_text(cache, _dumps(record))
    return record


def _metrics_from_record(record: dict) -> EpisodeMetrics:
    fields = EpisodeMetrics.__dataclass_fields__
    return EpisodeMetrics(**{k: record[k] for k in fields})


class LocalExecutor:
    """Run jobs in a process pool (or inline with one worker)."""

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = workers

    def map(self, jobs: list[Job], out_dir: str | None, progress: Callable[[], None]) -> list[dict]:
        """Return the records of ``jobs`` in their order."""
        if self.workers == 1:
            records = []
            for job in jobs:
                records.append(run_job(job, out_dir))
                progress()
            return records
        import multiprocessing as mp

        records: list[dict | None] = [None] * len(jobs)
        with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_job, job, out_dir): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                records[futures[future]] = future.result()
                progress()
        return records  # type: ignore[return-value]


class RayExecutor:
    """Run jobs as Ray tasks (a local Ray instance unless one is already initialised)."""

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - depends on the optional extra
            raise RuntimeError(
                "the ray executor needs the optional dependency: pip install -e '.[ray]'"
            ) from exc
        self.ray = ray
        self.workers = workers
        if not ray.is_initialized():
            ray.init(
                address=address,
                num_cpus=workers if address is None else None,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )

    def map(self, jobs: list[Job], out_dir: str | None, progress: Callable[[], None]) -> list[dict]:
        """Return the records of ``jobs`` in their order."""
        remote = self.ray.remote(num_cpus=1)(run_job)
        refs = [remote.remote(job, out_dir) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        records: list[dict | None] = [None] * len(jobs)
        pending = list(refs)
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            for ref in done:
                records[index[ref]] = self.ray.get(ref)
                progress()
        return records  # type: ignore[return-value]


def make_executor(name: str, workers: int):
    """Return the executor called ``name`` (``"local"`` or ``"ray"``)."""
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(workers)
    raise ValueError(f"unknown executor {name!r}; choose 'local' or 'ray'")


def build_jobs(
    policies: Iterable[str],
    scenarios: Iterable[str],
    seeds: list[int],
    episodes: int | None,
    videos: int = 0,
) -> list[Job]:
    """Return the jobs: every policy on every scenario with the first ``episodes`` seeds."""
    chosen = seeds if episodes is None else seeds[:episodes]
    if not chosen:
        raise ValueError("no seeds selected")
    jobs = []
    for policy in policies:
        for scenario in scenarios:
            for k, seed in enumerate(chosen):
                jobs.append(Job(policy, scenario, int(seed), video=k < videos))
    return jobs


def summarise(records: list[dict]) -> dict:
    """Aggregate records into the ``results.json`` structure."""
    by_policy: dict[str, list[dict]] = {}
    for record in records:
        by_policy.setdefault(record["policy"], []).append(record)
    out = {}
    for policy, recs in by_policy.items():
        planning = np.concatenate([np.asarray(r["planning_ms"], dtype=float) for r in recs])
        out[policy] = aggregate([_metrics_from_record(r) for r in recs], planning)
    return {"policies": out}


def _fmt(value: float, digits: int = 1) -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else (f"{value:.{digits}f}")
    )


def format_table(results: dict) -> str:
    """Return a markdown table of the aggregated results."""
    from sim.metrics import ABILITY_GROUPS

    head = (
        ["policy", "DS", "SR %", "eff.", "comfort"]
        + [g for g in ABILITY_GROUPS]
        + ["mean abil.", "plan ms med", "plan ms p95", "episodes"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, res in results["policies"].items():
        abil = res["abilities"]
        row = [
            name,
            _fmt(res["driving_score"]),
            _fmt(res["success_rate"]),
            _fmt(res["efficiency"]),
            _fmt(res["comfort"]),
            *[_fmt(abil.get(g, math.nan)) for g in ABILITY_GROUPS],
            _fmt(abil.get("mean", math.nan)),
            _fmt(res["latency_ms"]["median"], 2),
            _fmt(res["latency_ms"]["p95"], 2),
            str(res["episodes"]),
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def evaluate(
    policies: list[str],
    scenarios: list[str],
    seeds: list[int],
    episodes: int | None,
    out_dir: str | None,
    workers: int = 1,
    executor: str = "local",
    videos: int = 0,
    show_progress: bool = True,
) -> dict:
    """Run the evaluation and write its outputs; return the ``results.json`` content."""
    from planner.registry import make_policy

    for name in policies:
        make_policy(name)  # fail fast on an unknown name
    jobs = build_jobs(policies, scenarios, seeds, episodes, videos)
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="episodes", unit="ep")
    records = make_executor(executor, workers).map(
        jobs, out_dir, (lambda: bar.update(1)) if bar else (lambda: None)
    )
    if bar:
        bar.close()
    results = summarise(records)
    results["config"] = {
        "policies": policies,
        "scenarios": scenarios,
        "seeds": sorted({j.seed for j in jobs}),
        "episodes_per_scenario": len({j.seed for j in jobs}),
    }
    if out_dir is not None:
        out = Path(out_dir)
        episodes_public = [{k: v for k, v in r.items() if k != "planning_ms"} for r in records]
        atomic_write_text(out / "episodes.json", _dumps(episodes_public))
        atomic_write_text(out / "results.json", _dumps(results))
        from sim.report import write_report

        write_report(out, results, episodes_public, format_table(results))
    return results
