"""Closed-loop evaluation: many (policy, scenario, seed) episodes, executed locally or on Ray.

Outputs, all under one directory and written atomically:

- ``results.json``: ``{"policies": {NAME: {driving_score, success_rate, efficiency, comfort,
  abilities, latency_ms, episodes}}, "config": {...}}``;
- ``episodes.json``: every episode's metrics;
- ``episodes/POLICY/SCENARIO__SEED.json`` and ``.npz``: per-episode metrics and trace (the
  cache that makes an interrupted evaluation resume where it stopped);
- ``report.md`` and ``plots/``; ``videos/`` when asked for.

Everything but the planning latency is a deterministic function of the seeds: ``episodes.json``
does not depend on the machine, the worker count or the executor, and ``results.json`` differs
between runs only in ``latency_ms``. The wall-clock planning times themselves live in the
episode cache (``planning_ms``), and ``report.md`` prints the latency columns.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hydranext.report import write_report
from planner.registry import make_policy, policy_version
from sim.faults import FaultConfig, fault_label
from sim.files import atomic_write, atomic_write_text
from sim.metrics import ABILITY_GROUPS, EpisodeMetrics, aggregate
from sim.runner import run_episode
from sim.scenarios import SCENARIOS
from sim.visual import write_video


@dataclass(frozen=True)
class Job:
    """One episode to run."""

    policy: str
    scenario_id: str
    seed: int
    video: bool = False
    version: str = ""
    """What the policy's behaviour depends on beyond its name (a checkpoint hash); a cached
    episode of another version is recomputed."""
    faults: FaultConfig | None = None
    """Injected faults (:mod:`sim.faults`); part of the cache key, so that an episode cached
    under another fault setting is recomputed."""
    checkpoint: str | None = None
    """The checkpoint the learned policies load (the shipped one if None); its hashes are in
    ``version``, so the path itself is not part of the cache key."""

    @property
    def key(self) -> str:
        """Return a file-name-safe identifier (with the fault setting, if any)."""
        key = f"{self.scenario_id.replace('/', '_')}__{self.seed}"
        return key if self.faults is None else f"{key}__{self.faults.label}"

    @property
    def fault_record(self) -> dict | None:
        """Return the fault setting as the episode record stores it (``None`` without)."""
        return None if self.faults is None else self.faults.to_dict()


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _dumps(data) -> str:
    return json.dumps(data, indent=2, sort_keys=True, default=_json_default, allow_nan=True)


RECORD_KEYS: frozenset[str] = frozenset(
    {*EpisodeMetrics.__dataclass_fields__, "planning_ms", "events", "policy_version"}
)
"""The keys of an episode record (and of its cache file)."""


def load_cached_record(path: Path, job: Job) -> dict | None:
    """Return the cached record of ``job`` at ``path``, or ``None`` if it must be recomputed.

    Parameters
    ----------
    path : Path
        The cache file, ``episodes/POLICY/SCENARIO__SEED.json``.
    job : Job
        The episode the file should describe.

    Returns
    -------
    dict or None
        The record; ``None`` when the file is missing, unreadable, not JSON, not an object,
        lacks one of :data:`RECORD_KEYS`, or describes another policy, scenario or seed.
    """
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(record, dict) or not RECORD_KEYS <= record.keys():
        return None
    if (record["policy"], record["scenario_id"], record["seed"]) != (
        job.policy,
        job.scenario_id,
        job.seed,
    ):
        return None
    if record.get("policy_version", "") != job.version:
        return None
    if record.get("faults") != job.fault_record:
        return None
    return record


def run_job(job: Job, out_dir: str | None) -> dict:
    """Run one episode and return its metrics (plus planning times); cache it under ``out_dir``.

    A top-level function so that process pools and Ray can ship it. A valid cache file is
    reused (unless the job wants a video); a corrupted or incomplete one is recomputed and
    overwritten.

    Parameters
    ----------
    job : Job
        The episode.
    out_dir : str or None
        The evaluation directory; ``None`` runs without a cache.

    Returns
    -------
    dict
        The episode's metrics (:class:`~sim.metrics.EpisodeMetrics` fields) plus
        ``planning_ms`` (wall time per policy call) and ``events``.
    """
    torch.set_num_threads(1)
    cache = None
    if out_dir is not None:
        cache = Path(out_dir) / "episodes" / job.policy / f"{job.key}.json"
        if not job.video:
            cached = load_cached_record(cache, job)
            if cached is not None:
                return cached
    policy = make_policy(job.policy, job.checkpoint)
    faults = {} if job.faults is None else {"faults": job.faults}
    result = run_episode(policy, job.scenario_id, job.seed, render=job.video, **faults)
    record = result.metrics.to_dict()
    record["planning_ms"] = result.trace.planning_ms.tolist()
    record["events"] = result.trace.events
    record["policy_version"] = job.version
    if job.faults is not None:
        record["faults"] = job.fault_record
    if cache is not None:
        arrays = result.trace.to_arrays()
        atomic_write(cache.with_suffix(".npz"), lambda tmp: np.savez_compressed(tmp, **arrays))
        if job.video and result.frames:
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
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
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
    faults: FaultConfig | None = None,
    checkpoint: str | None = None,
) -> list[Job]:
    """Return the jobs: every policy on every scenario with the first ``episodes`` seeds.

    Parameters
    ----------
    policies, scenarios : iterable of str
        Policy names and scenario ids.
    seeds : list of int
        Reset seeds, in order.
    episodes : int or None
        Use the first ``episodes`` seeds (all of them if ``None``).
    videos : int
        Render the first ``videos`` episodes of every (policy, scenario).
    faults : FaultConfig, optional
        Faults injected in every episode.
    checkpoint : str, optional
        The learned policies' checkpoint (the shipped one by default).

    Returns
    -------
    list of Job

    Raises
    ------
    ValueError
        On no policies, no scenarios, no seeds, ``episodes < 1``, or duplicated policies,
        scenarios or seeds.
    """
    policies, scenarios = list(policies), list(scenarios)
    if not policies:
        raise ValueError("no policies selected")
    if not scenarios:
        raise ValueError("no scenarios selected")
    if episodes is not None and episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    chosen = [int(seed) for seed in (seeds if episodes is None else seeds[:episodes])]
    if not chosen:
        raise ValueError("no seeds selected")
    for what, items in (("policies", policies), ("scenarios", scenarios), ("seeds", chosen)):
        duplicated = sorted({item for item in items if items.count(item) > 1})
        if duplicated:
            raise ValueError(f"duplicated {what} {duplicated}: their episodes would count twice")
    jobs = []
    for policy in policies:
        version = policy_version(policy, checkpoint)
        for scenario in scenarios:
            for k, seed in enumerate(chosen):
                jobs.append(
                    Job(
                        policy,
                        scenario,
                        int(seed),
                        k < videos,
                        version=version,
                        faults=faults,
                        checkpoint=checkpoint,
                    )
                )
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
    faults: FaultConfig | None = None,
    checkpoint: str | None = None,
) -> dict:
    """Run the evaluation and write its outputs; return the ``results.json`` content.

    Parameters
    ----------
    policies : list of str
        Registered policy names (:data:`planner.registry.POLICY_NAMES`).
    scenarios : list of str
        Scenario ids; the ``"hydranext/"`` namespace may be omitted (it is added).
    seeds : list of int
        Reset seeds, in order.
    episodes : int or None
        Episodes per scenario: the first ``episodes`` seeds (all if ``None``).
    out_dir : str or None
        Where the outputs and the episode cache go; ``None`` writes nothing.
    workers : int
        Parallel episodes.
    executor : {"local", "ray"}
        A process pool on this machine, or Ray tasks.
    videos : int
        Save GIFs of the first ``videos`` episodes per policy and scenario.
    show_progress : bool
        Show a progress bar.
    faults : FaultConfig, optional
        Faults injected in every episode (:mod:`sim.faults`); recorded in the episode records
        and as ``config["faults"]``. ``None`` (no faults) leaves the outputs as they were.
    checkpoint : str, optional
        The checkpoint the learned policies load (the shipped one by default), passed to every
        worker with its jobs; recorded as ``config["checkpoint"]`` when given.

    Returns
    -------
    dict
        ``{"policies": {NAME: aggregate}, "config": {...}}`` (see :func:`sim.metrics.aggregate`).

    Raises
    ------
    ValueError
        On an unknown policy, scenario or executor, an invalid selection (see
        :func:`build_jobs`) or ``workers < 1``, before any episode runs.
    """
    for name in policies:
        make_policy(name, checkpoint)  # fail fast on an unknown name or a missing checkpoint
    canonical = []
    for scenario in scenarios:
        if scenario not in SCENARIOS and f"hydranext/{scenario}" in SCENARIOS:
            scenario = f"hydranext/{scenario}"
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; valid ids: {', '.join(SCENARIOS)}")
        canonical.append(scenario)
    scenarios = canonical
    if faults is not None and not isinstance(faults, FaultConfig):
        raise TypeError(f"faults must be a FaultConfig or None, got {faults!r}")
    jobs = build_jobs(policies, scenarios, seeds, episodes, videos, faults, checkpoint)
    runner = make_executor(executor, workers)
    bar = None
    if show_progress:
        bar = tqdm(total=len(jobs), desc="episodes", unit="ep")
    try:
        records = runner.map(jobs, out_dir, (lambda: bar.update(1)) if bar else (lambda: None))
    finally:
        if bar:
            bar.close()
    results = summarise(records)
    results["config"] = {
        "policies": policies,
        "scenarios": scenarios,
        "seeds": sorted({j.seed for j in jobs}),
        "episodes_per_scenario": len({j.seed for j in jobs}),
    }
    if faults is not None:
        results["config"]["faults"] = faults.to_dict()
    if checkpoint is not None:
        results["config"]["checkpoint"] = str(checkpoint)
    if out_dir is not None:
        out = Path(out_dir)
        episodes_public = [{k: v for k, v in r.items() if k != "planning_ms"} for r in records]
        atomic_write_text(out / "episodes.json", _dumps(episodes_public))
        atomic_write_text(out / "results.json", _dumps(results))
        write_report(out, results, episodes_public, format_table(results))
    return results


def evaluate_faults(
    policies: list[str],
    scenarios: list[str],
    seeds: list[int],
    episodes: int | None,
    out_dir: str | None,
    settings: list[FaultConfig | None],
    workers: int = 1,
    executor: str = "local",
    videos: int = 0,
    show_progress: bool = True,
    checkpoint: str | None = None,
) -> dict:
    """Run :func:`evaluate` once per fault setting and summarise the driving scores.

    Every setting writes a full evaluation under ``out_dir/LABEL/`` (its own ``results.json``,
    report and episode cache); ``out_dir/results.json`` holds the comparison under
    ``"faults"`` and ``out_dir/report.md`` the summary table and one table per setting.

    Parameters
    ----------
    policies, scenarios, seeds, episodes, workers, executor, videos, show_progress, checkpoint
        As for :func:`evaluate`.
    out_dir : str or None
        The sweep directory; ``None`` writes nothing.
    settings : list of FaultConfig or None
        The fault settings, ``None`` for no faults (see :func:`sim.faults.parse_fault_settings`).

    Returns
    -------
    dict
        ``{"faults": {"settings", "configs", "driving_score", "ds_loss", "results"},
        "config"}``: ``settings`` = the labels in order, ``configs[LABEL]`` = the
        :meth:`FaultConfig.to_dict` (``None`` for no faults), ``driving_score[POLICY][LABEL]``,
        ``ds_loss[POLICY][LABEL]`` = DS without faults minus
        DS with them (only when ``"none"`` is among the settings), ``results[LABEL]`` = that
        setting's ``results.json`` content.

    Raises
    ------
    ValueError
        For no settings or a duplicated one, and as :func:`evaluate`.
    """
    labels = [fault_label(setting) for setting in settings]
    if not labels:
        raise ValueError("no fault settings selected")
    duplicated = sorted({label for label in labels if labels.count(label) > 1})
    if duplicated:
        raise ValueError(f"duplicated fault setting {duplicated[0]!r}")
    by_label: dict[str, dict] = {}
    for label, setting in zip(labels, settings, strict=True):
        sub = None if out_dir is None else str(Path(out_dir) / label)
        by_label[label] = evaluate(
            policies,
            scenarios,
            seeds,
            episodes,
            sub,
            workers=workers,
            executor=executor,
            videos=videos,
            show_progress=show_progress,
            faults=setting,
            checkpoint=checkpoint,
        )
    first = next(iter(by_label.values()))
    names = list(first["policies"])
    ds = {
        p: {label: by_label[label]["policies"][p]["driving_score"] for label in labels}
        for p in names
    }
    loss = {}
    if "none" in by_label:
        loss = {p: {label: ds[p]["none"] - ds[p][label] for label in labels} for p in names}
    summary = {
        "faults": {
            "settings": labels,
            "configs": {
                label: None if s is None else s.to_dict()
                for label, s in zip(labels, settings, strict=True)
            },
            "driving_score": ds,
            "ds_loss": loss,
            "results": by_label,
        },
        "config": {k: v for k, v in first["config"].items() if k != "faults"},
    }
    if out_dir is not None:
        out = Path(out_dir)
        atomic_write_text(out / "results.json", _dumps(summary))
        lines = ["# Closed-loop evaluation under faults", "", format_fault_summary(summary), ""]
        for label in labels:
            lines += [f"## {label}", "", format_table(by_label[label]), ""]
        atomic_write_text(out / "report.md", "\n".join(lines))
    return summary


def format_fault_summary(summary: dict) -> str:
    """Return the markdown table of DS per policy (rows) and fault setting (columns).

    A cell reads ``DS (-LOSS)``: the loss against the no-fault column when there is one.
    """
    faults = summary["faults"]
    labels = list(faults["settings"])
    lines = ["| policy | " + " | ".join(labels) + " |", "|" + "---|" * (len(labels) + 1)]
    for policy, row in faults["driving_score"].items():
        cells = []
        for label in labels:
            cell = _fmt(row[label])
            loss = faults["ds_loss"].get(policy, {}).get(label)
            if label != "none" and loss is not None and not math.isnan(loss):
                cell += f" ({0.0 - loss:+.1f})".replace("-0.0", "+0.0")
            cells.append(cell)
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
