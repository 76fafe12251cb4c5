"""Episodes on other machines: the checkpoints and the tuning file travel by content.

A Ray cluster's workers cannot read the driver's files. :func:`bundle_for` packs what the jobs
read from disk besides the code (every checkpoint directory they name, and the tuning file)
with each file's SHA-256; :func:`run_shipped` runs on a worker: it checks that the worker runs
the driver's code (:func:`hydranext.jobs.code_version`), writes the bundle once per content into
its temporary directory (verifying the hashes), points :func:`learned.checkpoint.checkpoint_path`
and the tuning file at the copies, and drives the jobs without touching the driver's disk. The
driver writes the returned records and traces into its own cache.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from hydranext.jobs import Job, code_version, drive, record_of
from learned.checkpoint import DEFAULT_CHECKPOINT, checkpoint_path, use_shipped
from planner.registry import parse_policy_name
from planner.tuning import TUNING_ENV, tuning_path
from sim.files import atomic_write


def checkpoint_names(jobs: list[Job]) -> list[str]:
    """Return the checkpoint names the jobs load (the run's, and any ``@ckpt=`` variant's)."""
    names = []
    for job in jobs:
        _, settings = parse_policy_name(job.policy)
        name = str(settings.get("ckpt", job.checkpoint or DEFAULT_CHECKPOINT))
        if name not in names:
            names.append(name)
    return names


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def bundle_for(jobs: list[Job]) -> dict:
    """Return the content the jobs read from disk: their checkpoints and the tuning file.

    Returns
    -------
    dict
        ``{"checkpoints": {NAME: {FILE: bytes}}, "tuning": bytes or None, "sha256": {...}}``
        (a checkpoint directory's files, without its ``work/`` directory; the hashes of every
        file, by ``NAME/FILE`` and ``tuning``).
    """
    checkpoints = {}
    for name in checkpoint_names(jobs):
        directory = checkpoint_path(name)
        if directory.is_dir():
            checkpoints[name] = _files(directory)
    tuning_file = tuning_path()
    tuning = tuning_file.read_bytes() if tuning_file.is_file() else None
    sha = {
        f"{name}/{file}": hashlib.sha256(data).hexdigest()
        for name, files in checkpoints.items()
        for file, data in files.items()
    }
    if tuning is not None:
        sha["tuning"] = hashlib.sha256(tuning).hexdigest()
    return {"checkpoints": checkpoints, "tuning": tuning, "sha256": sha}


def materialise(bundle: dict, root: str | os.PathLike | None = None) -> dict[str, Path]:
    """Write ``bundle`` under ``root`` (once per content) and make this process use it.

    Parameters
    ----------
    bundle : dict
        From :func:`bundle_for`.
    root : path, optional
        Where the copies go (the temporary directory by default).

    Returns
    -------
    dict of str to Path
        Each checkpoint name and the directory holding its copy.

    Raises
    ------
    ValueError
        If a file's content does not match its SHA-256 in the bundle.
    """
    base = Path(root or tempfile.gettempdir()) / "hydranext-shipped"
    placed = {}
    for name, files in bundle["checkpoints"].items():
        digest = hashlib.sha256()
        for file, data in sorted(files.items()):
            if hashlib.sha256(data).hexdigest() != bundle["sha256"][f"{name}/{file}"]:
                raise ValueError(f"shipped checkpoint {name}: {file} does not match its SHA-256")
            digest.update(f"{file}\0".encode() + data)
        directory = base / digest.hexdigest()[:16]
        for file, data in files.items():
            target = directory / file
            if not target.is_file() or target.read_bytes() != data:
                atomic_write(target, lambda tmp, data=data: Path(tmp).write_bytes(data))
        use_shipped(name, directory)
        placed[name] = directory
    if bundle["tuning"] is not None:
        data = bundle["tuning"]
        if hashlib.sha256(data).hexdigest() != bundle["sha256"]["tuning"]:
            raise ValueError("shipped tuning file does not match its SHA-256")
        target = base / f"tuning-{bundle['sha256']['tuning'][:16]}.json"
        atomic_write(target, lambda tmp: Path(tmp).write_bytes(data))
        os.environ[TUNING_ENV] = str(target)
    return placed


def run_shipped(jobs: list[Job], batch: int, bundle: dict) -> list[tuple[dict, dict, list]]:
    """Drive ``jobs`` on a worker from ``bundle``; return each one's record, trace and frames.

    Raises
    ------
    RuntimeError
        If the worker's code is not the driver's (its :func:`code_version` differs from the
        jobs'): its episodes would not be the ones the cache key promises.
    """
    here = code_version()
    other = {job.code for job in jobs} - {here}
    if other:
        raise RuntimeError(
            f"this worker runs code version {here}, the driver {sorted(other)[0]}: install the "
            "same commit of the project on every node"
        )
    materialise(bundle)
    out: list[tuple[dict, dict, list] | None] = [None] * len(jobs)
    for index, result in drive(jobs, batch):
        out[index] = (record_of(jobs[index], result), result.trace.to_arrays(), result.frames)
    return out  # type: ignore[return-value]
