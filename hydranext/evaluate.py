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

import functools
import hashlib
import importlib.metadata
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
from hydranext.studies import DEFAULT_REFERENCE
from planner.registry import make_policy, policy_version
from sim.faults import FaultConfig, fault_label
from sim.files import atomic_write, atomic_write_text
from sim.metrics import ABILITY_GROUPS, EpisodeMetrics, aggregate
from sim.runner import run_batch, run_episode
from sim.scenarios import SCENARIOS
from sim.stats import paired_comparison
from sim.visual import write_video

PROJECT_ROOT = Path(__file__).resolve().parents[1]
"""The project's root directory (the packages' parent)."""


@dataclass(frozen=True)
class Job:
    """One episode to run."""

    policy: str
    scenario_id: str
    seed: int
    video: bool = False
    version: str = ""
    """What the policy's behaviour depends on beyond its name and the code (the checkpoint's
    and the config's hashes: :func:`planner.registry.policy_version`); a cached episode of
    another version is recomputed."""
    code: str = ""
    """The hash of everything else an episode depends on (:func:`code_version`); a cached
    episode of another code version is recomputed."""
    use_cache: bool = True
    """Reuse a valid cached episode (``--no-cache`` recomputes every one, and overwrites it)."""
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
    {
        *EpisodeMetrics.__dataclass_fields__,
        "planning_ms",
        "events",
        "policy_version",
        "code_version",
    }
)
"""The keys of an episode record (and of its cache file)."""

EPISODE_PACKAGES = ("dynamics", "controllers", "sim", "learned", "planner")
"""The packages whose source runs in an episode (the scenarios are in ``sim``)."""

SIMULATION = {"simulation_frequency": 10, "policy_frequency": 10}
"""The simulation settings every episode of an evaluation runs at."""


@functools.lru_cache(maxsize=1)
def code_version(root: Path = PROJECT_ROOT) -> str:
    """Return a hash of everything an episode depends on besides its policy's version.

    The content of every source file of :data:`EPISODE_PACKAGES` (and the packaged data files
    among them, such as the tuning file), the versions of the simulator and of the numerical
    libraries, and :data:`SIMULATION`. Any edit to a scenario, the metrics, the expert or the
    refinement changes it, so a cached episode can never outlive the code that produced it.

    Parameters
    ----------
    root : Path
        The project's root directory.
    """
    digest = hashlib.sha256()
    for package in EPISODE_PACKAGES:
        for path in sorted((root / package).rglob("*")):
            if path.is_file() and path.suffix in (".py", ".json"):
                digest.update(f"{path.relative_to(root).as_posix()}\0".encode())
                digest.update(path.read_bytes())
                digest.update(b"\0")
    for library in ("highway_env", "gymnasium", "numpy", "torch", "scipy", "osqp", "casadi"):
        digest.update(
            f"{library}={importlib.metadata.version(library.replace('_', '-'))}\n".encode()
        )
    digest.update(json.dumps(SIMULATION, sort_keys=True).encode())
    return digest.hexdigest()[:16]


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
        lacks one of :data:`RECORD_KEYS`, or describes another policy, scenario, seed, fault
        setting, policy version or code version.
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
    if record.get("code_version", "") != job.code:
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
        ``planning_ms`` (wall time per policy call), ``events``, the versions, and
        ``from_cache`` (whether the record was reused; not part of the cache file).
    """
    torch.set_num_threads(1)
    cached = _cached(job, out_dir)
    if cached is not None:
        return cached
    policy = make_policy(job.policy, job.checkpoint)
    faults = {} if job.faults is None else {"faults": job.faults}
    result = run_episode(policy, job.scenario_id, job.seed, render=job.video, **faults)
    return _store(job, result, out_dir)


def run_jobs(jobs: list[Job], out_dir: str | None, batch: int) -> list[dict]:
    """Run episodes of one policy in lock-step batches (:func:`sim.runner.run_batch`).

    A top-level function so that process pools and Ray can ship it. Cached episodes are reused
    as :func:`run_job` reuses them; the others are driven ``batch`` at a time with one policy
    instance each, their policies deciding together. A job that wants a video runs alone.

    Parameters
    ----------
    jobs : list of Job
        Episodes of the same policy, checkpoint and fault setting.
    out_dir : str or None
        The evaluation directory (the cache); ``None`` runs without one.
    batch : int
        Episodes stepped together.

    Returns
    -------
    list of dict
        The records, in the order of ``jobs``.
    """
    torch.set_num_threads(1)
    if len({(j.policy, j.checkpoint, j.faults) for j in jobs}) > 1:
        raise ValueError("run_jobs needs jobs of one policy, checkpoint and fault setting")
    records: list[dict | None] = [_cached(job, out_dir) for job in jobs]
    todo = [k for k, r in enumerate(records) if r is None and not jobs[k].video]
    for k, record in enumerate(records):
        if record is None and jobs[k].video:
            records[k] = run_job(jobs[k], out_dir)
    if todo:
        first = jobs[todo[0]]
        results = run_batch(
            [(jobs[k].scenario_id, jobs[k].seed) for k in todo],
            lambda: make_policy(first.policy, first.checkpoint),
            batch,
            faults=first.faults,
        )
        for index, result in results:
            k = todo[index]
            records[k] = _store(jobs[k], result, out_dir)
    return records  # type: ignore[return-value]


def _cached(job: Job, out_dir: str | None) -> dict | None:
    """Return ``job``'s valid cached record (marked ``from_cache``), or None."""
    if out_dir is None or not job.use_cache or job.video:
        return None
    cached = load_cached_record(_cache_path(job, out_dir), job)
    return None if cached is None else {**cached, "from_cache": True}


def _cache_path(job: Job, out_dir: str) -> Path:
    return Path(out_dir) / "episodes" / job.policy / f"{job.key}.json"


def _store(job: Job, result, out_dir: str | None) -> dict:
    """Return the record of a driven episode, written to the cache (with its trace) if any."""
    record = result.metrics.to_dict()
    record["planning_ms"] = result.trace.planning_ms.tolist()
    record["events"] = result.trace.events
    record["policy_version"] = job.version
    record["code_version"] = job.code
    if job.faults is not None:
        record["faults"] = job.fault_record
    if out_dir is not None:
        cache = _cache_path(job, out_dir)
        arrays = result.trace.to_arrays()
        atomic_write(cache.with_suffix(".npz"), lambda tmp: np.savez_compressed(tmp, **arrays))
        if job.video and result.frames:
            write_video(result.frames, Path(out_dir) / "videos" / f"{job.policy}__{job.key}.gif")
        atomic_write_text(cache, _dumps(record))
    return {**record, "from_cache": False}


def chunks_for(jobs: list[Job], batch: int, workers: int = 1) -> list[list[int]]:
    """Split job indices into the units a worker runs with :func:`run_jobs`.

    Jobs of one policy (and checkpoint and fault setting) are cut, in their order, into chunks
    of ``2 * batch``, or fewer so that every worker gets one when there are few jobs; a worker
    then keeps a full batch most of the time and the workers stay balanced. With
    ``batch == 1`` every job is its own unit.
    """
    if batch == 1:
        return [[k] for k in range(len(jobs))]
    groups: dict[tuple, list[int]] = {}
    for k, job in enumerate(jobs):
        groups.setdefault((job.policy, job.checkpoint, job.faults), []).append(k)
    units = []
    for members in groups.values():
        size = max(1, min(2 * batch, math.ceil(len(members) / workers)))
        units += [members[i : i + size] for i in range(0, len(members), size)]
    return units


def _metrics_from_record(record: dict) -> EpisodeMetrics:
    fields = EpisodeMetrics.__dataclass_fields__
    return EpisodeMetrics(**{k: record[k] for k in fields})


def run_unit(jobs: list[Job], out_dir: str | None, batch: int) -> list[dict]:
    """Run one unit of :func:`chunks_for`: a single job, or a chunk in lock-step batches."""
    if batch == 1:
        return [run_job(job, out_dir) for job in jobs]
    return run_jobs(jobs, out_dir, batch)


class LocalExecutor:
    """Run jobs in a process pool (or inline with one worker)."""

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = workers

    def map(
        self,
        jobs: list[Job],
        out_dir: str | None,
        progress: Callable[[int], None],
        batch: int = 1,
    ) -> list[dict]:
        """Return the records of ``jobs`` in their order (``batch`` episodes in lock-step)."""
        units = chunks_for(jobs, batch, self.workers)
        records: list[dict | None] = [None] * len(jobs)
        if self.workers == 1:
            for unit in units:
                done = run_unit([jobs[k] for k in unit], out_dir, batch)
                for k, record in zip(unit, done, strict=True):
                    records[k] = record
                progress(len(unit))
            return records  # type: ignore[return-value]
        with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {
                pool.submit(run_unit, [jobs[k] for k in unit], out_dir, batch): unit
                for unit in units
            }
            for future in as_completed(futures):
                unit = futures[future]
                for k, record in zip(unit, future.result(), strict=True):
                    records[k] = record
                progress(len(unit))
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

    def map(
        self,
        jobs: list[Job],
        out_dir: str | None,
        progress: Callable[[int], None],
        batch: int = 1,
    ) -> list[dict]:
        """Return the records of ``jobs`` in their order (``batch`` episodes in lock-step)."""
        remote = self.ray.remote(num_cpus=1)(run_unit)
        units = chunks_for(jobs, batch, self.workers)
        refs = [remote.remote([jobs[k] for k in unit], out_dir, batch) for unit in units]
        index = {ref: unit for ref, unit in zip(refs, units, strict=True)}
        records: list[dict | None] = [None] * len(jobs)
        pending = list(refs)
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            for ref in done:
                unit = index[ref]
                for k, record in zip(unit, self.ray.get(ref), strict=True):
                    records[k] = record
                progress(len(unit))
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
    use_cache: bool = True,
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
    use_cache : bool
        Reuse valid cached episodes.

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
    code = code_version()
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
                        code=code,
                        use_cache=use_cache,
                        faults=faults,
                        checkpoint=checkpoint,
                    )
                )
    return jobs


def summarise(records: list[dict]) -> dict:
    """Aggregate records into the ``results.json`` structure.

    Returns
    -------
    dict
        ``{"policies": {NAME: aggregate}, "paired": [...]}``: :func:`sim.metrics.aggregate` per
        policy (with the 95 % intervals), and :func:`paired_results` for every pair of policies
        driven on the same episodes.
    """
    by_policy: dict[str, list[dict]] = {}
    for record in records:
        by_policy.setdefault(record["policy"], []).append(record)
    out = {}
    for policy, recs in by_policy.items():
        planning = np.concatenate([np.asarray(r["planning_ms"], dtype=float) for r in recs])
        out[policy] = aggregate([_metrics_from_record(r) for r in recs], planning)
    return {"policies": out, "paired": paired_results(by_policy)}


def _episode_key(record: dict) -> tuple:
    faults = record.get("faults")
    return record["scenario_id"], int(record["seed"]), json.dumps(faults, sort_keys=True)


def paired_results(by_policy: dict[str, list[dict]]) -> list[dict]:
    """Compare every pair of policies on the episodes both drove (the same scenario and seed).

    Parameters
    ----------
    by_policy : dict of str to list of dict
        Episode records per policy, in the evaluation's policy order.

    Returns
    -------
    list of dict
        One entry per pair ``(first, second)`` in policy order that shares at least one
        episode: ``first``, ``second`` and :func:`sim.stats.paired_comparison` of their driving
        scores (``mean_difference`` = first minus second, its 95 % paired-bootstrap ``ci``,
        ``won`` / ``lost`` / ``tied`` by first, ``episodes``, ``resolved``).
    """
    scores = {
        policy: {_episode_key(r): float(r["driving_score"]) for r in recs}
        for policy, recs in by_policy.items()
    }
    names = list(scores)
    pairs = []
    for i, first in enumerate(names):
        for second in names[i + 1 :]:
            shared = sorted(set(scores[first]) & set(scores[second]))
            if not shared:
                continue
            a = [scores[first][k] for k in shared]
            b = [scores[second][k] for k in shared]
            pairs.append({"first": first, "second": second, **paired_comparison(a, b)})
    return pairs


def paired_against(results: dict, reference: str) -> list[dict]:
    """Return every policy's paired comparison with ``reference`` (policy minus reference)."""
    rows = []
    for pair in results.get("paired", []):
        if reference not in (pair["first"], pair["second"]):
            continue
        if pair["first"] == reference:  # flip to "other minus reference"
            low, high = pair["ci"]
            pair = {
                **pair,
                "first": pair["second"],
                "second": reference,
                "mean_difference": -pair["mean_difference"],
                "ci": [-high, -low],
                "won": pair["lost"],
                "lost": pair["won"],
            }
        rows.append(pair)
    return rows


def format_paired(results: dict, reference: str) -> str:
    """Return the markdown table of the paired DS differences against ``reference``.

    Empty when ``reference`` was not evaluated.
    """
    rows = paired_against(results, reference)
    if not rows:
        return ""
    lines = [
        f"| policy | DS - {reference} | 95 % interval | won / lost / tied | episodes | resolved |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        low, high = row["ci"]
        lines.append(
            f"| {row['first']} | {row['mean_difference']:+.1f} | [{low:+.1f}, {high:+.1f}] | "
            f"{row['won']} / {row['lost']} / {row['tied']} | {row['episodes']} | "
            f"{'yes' if row['resolved'] else 'not resolved'} |"
        )
    return "\n".join(lines)


def _fmt(value: float, digits: int = 1) -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else (f"{value:.{digits}f}")
    )


def _with_ci(value: float, ci: list[float] | None) -> str:
    if ci is None:
        return _fmt(value)
    return f"{_fmt(value)} [{_fmt(ci[0])}, {_fmt(ci[1])}]"


def format_table(results: dict) -> str:
    """Return a markdown table of the aggregated results.

    DS and SR % carry their 95 % intervals in brackets (:func:`sim.metrics.aggregate`).
    """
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
            _with_ci(res["driving_score"], res.get("driving_score_ci")),
            _with_ci(res["success_rate"], res.get("success_rate_ci")),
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
    use_cache: bool = True,
    reference: str = DEFAULT_REFERENCE,
    batch: int = 1,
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
    use_cache : bool
        Reuse valid cached episodes (``False``: recompute and overwrite every one).
    reference : str
        The policy ``report.md``'s paired table compares every other policy with (when it was
        evaluated).
    batch : int
        Episodes a worker steps in lock-step, their policies deciding together
        (:func:`sim.runner.run_batch`); 1 is the single path. The episodes are the same
        either way (bit for bit for the rule-based policies; to float rounding for the
        learned ones, whose batched networks sum in another order); only the planning
        latency, shared among the batch, differs.

    Returns
    -------
    dict
        ``{"policies": {NAME: aggregate}, "paired": [...], "config": {...}}`` (see
        :func:`summarise`).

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
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    jobs = build_jobs(
        policies, scenarios, seeds, episodes, videos, faults, checkpoint, use_cache=use_cache
    )
    runner = make_executor(executor, workers)
    bar = None
    if show_progress:
        bar = tqdm(total=len(jobs), desc="episodes", unit="ep")
    try:
        records = runner.map(
            jobs, out_dir, (lambda n: bar.update(n)) if bar else (lambda n: None), batch=batch
        )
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
        hidden = ("planning_ms", "from_cache")
        episodes_public = [{k: v for k, v in r.items() if k not in hidden} for r in records]
        atomic_write_text(out / "episodes.json", _dumps(episodes_public))
        atomic_write_text(out / "results.json", _dumps(results))
        cached = sum(1 for r in records if r.get("from_cache"))
        notes = [
            f"{cached} of {len(records)} episodes came from the cache "
            f"(code version {jobs[0].code})."
        ]
        paired = format_paired(results, reference)
        write_report(out, results, episodes_public, format_table(results), paired, notes)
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
    use_cache: bool = True,
    reference: str = DEFAULT_REFERENCE,
    batch: int = 1,
) -> dict:
    """Run :func:`evaluate` once per fault setting and summarise the driving scores.

    Every setting writes a full evaluation under ``out_dir/LABEL/`` (its own ``results.json``,
    report and episode cache); ``out_dir/results.json`` holds the comparison under
    ``"faults"`` and ``out_dir/report.md`` the summary table and one table per setting.

    Parameters
    ----------
    policies, scenarios, seeds, episodes, workers, executor, videos, show_progress, checkpoint,
    use_cache, reference, batch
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
            use_cache=use_cache,
            reference=reference,
            batch=batch,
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
