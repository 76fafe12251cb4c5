"""Where jobs run: a local process pool, or Ray tasks on this machine or on a cluster.

Both executors hand workers the units of :func:`hydranext.jobs.chunks_for` (one job, or a chunk
of one policy's jobs run in lock-step batches) and return the records in the jobs' order, so
the outputs do not depend on the executor or the worker count.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed

from hydranext.jobs import Job, cached_record, chunks_for, run_unit, write_cache
from hydranext.shipping import bundle_for, run_shipped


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
    """Run jobs as Ray tasks: on a local Ray instance, or on a running cluster.

    The workers get the jobs' checkpoints and tuning file by content
    (:mod:`hydranext.shipping`), not by path, and return records and traces; this process
    reads and writes the episode cache, so that a cluster needs no shared disk. Every node must
    run the same code (the workers check :func:`hydranext.jobs.code_version`).

    Parameters
    ----------
    workers : int
        CPUs of the local instance started when none is running and no address is given.
    address : str, optional
        A running cluster: ``"auto"`` (the one started on this machine with ``ray start``)
        or ``"HOST:PORT"``; ``$RAY_ADDRESS`` when not given. Without either, a local
        instance with ``workers`` CPUs is started.
    """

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
        address = address or os.environ.get("RAY_ADDRESS") or None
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
        records: list[dict | None] = [cached_record(job, out_dir) for job in jobs]
        todo = [k for k, record in enumerate(records) if record is None]
        if len(todo) < len(jobs):
            progress(len(jobs) - len(todo))
        if not todo:
            return records  # type: ignore[return-value]
        remote = self.ray.remote(num_cpus=1)(run_shipped)
        bundle = self.ray.put(bundle_for([jobs[k] for k in todo]))
        units = [[todo[i] for i in unit] for unit in chunks_for([jobs[k] for k in todo], batch)]
        refs = [remote.remote([jobs[k] for k in unit], batch, bundle) for unit in units]
        index = {ref: unit for ref, unit in zip(refs, units, strict=True)}
        pending = list(refs)
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            for ref in done:
                unit = index[ref]
                for k, (record, arrays, frames) in zip(unit, self.ray.get(ref), strict=True):
                    if out_dir is not None:
                        write_cache(jobs[k], record, arrays, frames, out_dir)
                    records[k] = {**record, "from_cache": False}
                progress(len(unit))
        return records  # type: ignore[return-value]


def make_executor(name: str, workers: int, address: str | None = None):
    """Return the executor called ``name`` (``"local"`` or ``"ray"``, at ``address``)."""
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address needs --executor ray")
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(workers, address)
    raise ValueError(f"unknown executor {name!r}; choose 'local' or 'ray'")
