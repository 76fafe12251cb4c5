"""Episodes as jobs: what one is, the cache that makes an evaluation resume, and running them.

A :class:`Job` is one (policy, scenario, seed) episode with everything its result depends on:
the policy's version (:func:`planner.registry.policy_version`), the code version
(:func:`code_version`), the fault setting and the checkpoint. A finished episode is written
atomically under ``OUT/episodes/POLICY/SCENARIO__SEED.json`` (and its trace as ``.npz``); a
cached record is reused only when every one of those matches. :func:`run_job` drives one
episode, :func:`run_jobs` a chunk of one policy's episodes in lock-step batches, and
:func:`run_unit` what an executor hands a worker (:mod:`hydranext.executors`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from planner.registry import make_policy
from sim.faults import FaultConfig
from sim.files import atomic_write, atomic_write_text
from sim.metrics import EpisodeMetrics
from sim.observation import ObservationConfig
from sim.runner import EpisodeResult, run_batch, run_episode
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
    sensor: str = "full"
    """What the policy observes (:mod:`sim.sensor`); part of the cache key."""
    env_config: tuple[tuple[str, str], ...] = ()
    """Environment config keys of a stock environment, as ``(key, JSON value)`` pairs (sorted);
    part of the cache key."""
    checkpoint: str | None = None
    """The checkpoint the learned policies load (the shipped one if None); its hashes are in
    ``version``, so the path itself is not part of the cache key."""

    @property
    def key(self) -> str:
        """Return a file-name-safe identifier (with the fault setting, if any)."""
        key = f"{self.scenario_id.replace('/', '_')}__{self.seed}"
        if self.sensor != "full":
            key += f"__{self.sensor}"
        if self.env_config:
            text = json.dumps(self.env_config)
            key += f"__env-{hashlib.sha256(text.encode()).hexdigest()[:10]}"
        return key if self.faults is None else f"{key}__{self.faults.label}"

    def env_config_dict(self) -> dict:
        """Return the environment config keys as a dict (values decoded)."""
        return {key: json.loads(value) for key, value in self.env_config}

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


def dumps(data) -> str:
    """Return ``data`` as the indented, sorted JSON of the outputs (NumPy values allowed)."""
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
    if record.get("sensor", "full") != job.sensor:
        return None
    if record.get("env_config", {}) != job.env_config_dict():
        return None
    return record


def run_job(job: Job, out_dir: str | None) -> dict:
    """Run one episode and return its metrics (plus planning times); cache it under ``out_dir``.

    A valid cache file is reused (unless the job wants a video); a corrupted or incomplete one
    is recomputed and overwritten.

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
    return run_unit([job], out_dir, 1)[0]


def run_unit(jobs: list[Job], out_dir: str | None, batch: int) -> list[dict]:
    """Run a unit of :func:`chunks_for`, reusing cached episodes; return records in job order.

    A top-level function so that process pools can ship it. With ``batch > 1`` the jobs
    (of one policy, checkpoint and fault setting) are driven in lock-step batches
    (:func:`drive`); each finished episode is cached under ``out_dir`` as it ends.
    """
    torch.set_num_threads(1)
    records: list[dict | None] = [cached_record(job, out_dir) for job in jobs]
    todo = [k for k, record in enumerate(records) if record is None]
    for index, result in drive([jobs[k] for k in todo], batch):
        job = jobs[todo[index]]
        record = record_of(job, result)
        if out_dir is not None:
            write_cache(job, record, result.trace.to_arrays(), result.frames, out_dir)
        records[todo[index]] = {**record, "from_cache": False}
    return records  # type: ignore[return-value]


def run_jobs(jobs: list[Job], out_dir: str | None, batch: int) -> list[dict]:
    """Run one policy's episodes ``batch`` at a time in lock-step (:func:`run_unit`)."""
    return run_unit(jobs, out_dir, batch)


def drive(jobs: list[Job], batch: int) -> Iterator[tuple[int, EpisodeResult]]:
    """Drive ``jobs`` and yield ``(index, result)`` as each episode ends.

    One at a time with ``batch == 1``; otherwise ``batch`` in lock-step with one policy
    instance each, their policies deciding together (:func:`sim.runner.run_batch`). A job that
    wants a video runs alone.

    Raises
    ------
    ValueError
        For ``batch > 1`` over jobs of different policies, checkpoints or fault settings.
    """
    torch.set_num_threads(1)
    alone = [k for k, job in enumerate(jobs) if batch == 1 or job.video]
    for k in alone:
        job = jobs[k]
        policy = make_policy(job.policy, job.checkpoint)
        yield (
            k,
            run_episode(
                policy,
                job.scenario_id,
                job.seed,
                render=job.video,
                faults=job.faults,
                observation=_observation(job),
                env_config=job.env_config_dict() or None,
            ),
        )
    together = [k for k in range(len(jobs)) if k not in set(alone)]
    if not together:
        return
    if len({_batch_key(jobs[k]) for k in together}) > 1:
        raise ValueError("a batch needs jobs of one policy, checkpoint, faults and sensor")
    first = jobs[together[0]]
    results = run_batch(
        [(jobs[k].scenario_id, jobs[k].seed) for k in together],
        lambda: make_policy(first.policy, first.checkpoint),
        batch,
        faults=first.faults,
        observation=_observation(first),
        env_config=first.env_config_dict() or None,
    )
    for index, result in results:
        yield together[index], result


def _observation(job: Job) -> ObservationConfig | None:
    return None if job.sensor == "full" else ObservationConfig(sensor=job.sensor)


def _batch_key(job: Job) -> tuple:
    """Return what the episodes of one batch share."""
    return job.policy, job.checkpoint, job.faults, job.sensor, job.env_config


def cached_record(job: Job, out_dir: str | None) -> dict | None:
    """Return ``job``'s valid cached record (marked ``from_cache``), or None."""
    if out_dir is None or not job.use_cache or job.video:
        return None
    cached = load_cached_record(_cache_path(job, out_dir), job)
    return None if cached is None else {**cached, "from_cache": True}


def policy_file_name(policy: str) -> str:
    """Return ``policy`` as one file or directory name.

    A ``/`` (a variant's checkpoint path, ``hydranext@ckpt=checkpoints/paper``) is written
    ``%2F``, a ``%`` ``%25``.
    """
    return policy.replace("%", "%25").replace("/", "%2F")


def policy_dir(out_dir: str | Path, policy: str) -> Path:
    """Return the directory of ``policy``'s episodes in an evaluation output directory."""
    return Path(out_dir) / "episodes" / policy_file_name(policy)


def _cache_path(job: Job, out_dir: str) -> Path:
    return policy_dir(out_dir, job.policy) / f"{job.key}.json"


def record_of(job: Job, result: EpisodeResult) -> dict:
    """Return the record of a driven episode: its metrics, planning times, events, versions."""
    record = result.metrics.to_dict()
    record["planning_ms"] = result.trace.planning_ms.tolist()
    record["events"] = result.trace.events
    record["policy_version"] = job.version
    record["code_version"] = job.code
    if job.faults is not None:
        record["faults"] = job.fault_record
    if job.sensor != "full":
        record["sensor"] = job.sensor
    if job.env_config:
        record["env_config"] = job.env_config_dict()
    return record


def write_cache(
    job: Job, record: dict, arrays: dict, frames: list, out_dir: str | os.PathLike
) -> None:
    """Write an episode's record and trace arrays (and its video, if any) under ``out_dir``."""
    cache = _cache_path(job, str(out_dir))
    atomic_write(cache.with_suffix(".npz"), lambda tmp: np.savez_compressed(tmp, **arrays))
    if job.video and frames:
        write_video(
            frames, Path(out_dir) / "videos" / f"{policy_file_name(job.policy)}__{job.key}.gif"
        )
    atomic_write_text(cache, dumps(record))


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
        groups.setdefault(_batch_key(job), []).append(k)
    units = []
    for members in groups.values():
        size = max(1, min(2 * batch, math.ceil(len(members) / workers)))
        units += [members[i : i + size] for i in range(0, len(members), size)]
    return units
