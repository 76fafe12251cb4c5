"""``hydranext collect``: expert demonstrations as sharded, hashed, resumable sample files.

A collection is a directory::

    manifest.json        config, schema version, code version, per-shard hashes, content hash
    shard-00000.npz      samples of a fixed group of episodes (uncompressed npz)
    ...

Each shard is written under a temporary name and renamed, and the manifest is rewritten
(atomically) after every finished shard, so an interrupted collection resumes where it stopped:
a shard listed in the manifest with a matching hash is kept, a shard file that finished but was
not yet listed is validated and adopted, anything else is redone. The episodes of a shard are a
pure function of the config, so a resumed run neither loses nor duplicates samples.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from learned.recorder import PerturbationConfig
from learned.schema import SCHEMA_VERSION, sample_fields, validate_sample_arrays
from sim.files import atomic_write, atomic_write_text, file_sha256

MANIFEST = "manifest.json"
CODE_VERSION = "hydranext-0.1.0"


@dataclass(frozen=True)
class CollectConfig:
    """What to collect.

    Parameters
    ----------
    scenarios : tuple of str
        Scenario ids.
    seeds : tuple of int
        Reset seeds; every scenario is driven once from each.
    sample_every : int
        Keep every n-th step of an episode as a sample.
    shard_episodes : int
        Episodes per shard.
    perturbation : PerturbationConfig
        Control perturbations during recording.
    policy : str
        The demonstrating policy (a registered name).
    """

    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    sample_every: int = 1
    shard_episodes: int = 8
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    policy: str = "expert"

    def __post_init__(self) -> None:
        from planner.registry import parse_policy_name
        from sim.scenarios import SCENARIOS

        for name in ("scenarios", "seeds"):
            if not isinstance(getattr(self, name), (tuple, list)):
                raise ValueError(f"{name} must be a tuple, got {getattr(self, name)!r}")
        if not self.scenarios:
            raise ValueError("scenarios must not be empty")
        for sid in self.scenarios:
            if sid not in SCENARIOS:
                raise ValueError(f"unknown scenario {sid!r}; valid ids: {', '.join(SCENARIOS)}")
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        for seed in self.seeds:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seeds must be non-negative integers, got {seed!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds must not repeat")
        parse_policy_name(self.policy)  # raises naming an unknown policy
        for name in ("sample_every", "shard_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    def episodes(self) -> list[tuple[str, int]]:
        """All (scenario, seed) pairs, seed-major so every shard mixes scenarios."""
        return [(sid, int(seed)) for seed in self.seeds for sid in self.scenarios]

    def shards(self) -> list[list[tuple[str, int]]]:
        """Return the episodes of each shard, in order."""
        eps = self.episodes()
        n = self.shard_episodes
        return [eps[i : i + n] for i in range(0, len(eps), n)]

    def to_json(self) -> dict:
        """Return a JSON-serialisable form (what the manifest stores)."""
        data = asdict(self)
        data["scenarios"] = list(self.scenarios)
        data["seeds"] = list(self.seeds)
        data["perturbation"]["duration"] = list(self.perturbation.duration)
        return data

    @classmethod
    def from_json(cls, data: dict) -> CollectConfig:
        """Inverse of :meth:`to_json`."""
        pert = dict(data["perturbation"])
        pert["duration"] = tuple(pert["duration"])
        return cls(
            scenarios=tuple(data["scenarios"]),
            seeds=tuple(int(s) for s in data["seeds"]),
            sample_every=int(data["sample_every"]),
            shard_episodes=int(data["shard_episodes"]),
            perturbation=PerturbationConfig(**pert),
            policy=str(data["policy"]),
        )


def _write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def shard_name(index: int) -> str:
    """File name of shard ``index``."""
    return f"shard-{index:05d}.npz"


def collect_shard(config_json: dict, index: int, out_dir: str) -> dict:
    """Drive the episodes of shard ``index`` and write it; return its manifest entry.

    A top-level function so that a process pool can ship it.
    """
    import torch

    from learned.recorder import RecordingPolicy, episode_samples
    from planner.registry import make_policy
    from sim.runner import run_episode
    from sim.scenarios import SCENARIO_IDS

    torch.set_num_threads(1)
    config = CollectConfig.from_json(config_json)
    episodes = config.shards()[index]
    chunks, summary = [], []
    for scenario_id, seed in episodes:
        recorder = RecordingPolicy(make_policy(config.policy), config.perturbation, seed=index)
        result = run_episode(recorder, scenario_id, seed)
        arrays = episode_samples(
            recorder.log, SCENARIO_IDS.index(scenario_id), seed, config.sample_every
        )
        count = 0 if arrays is None else int(arrays["step"].shape[0])
        if arrays is not None:
            chunks.append(arrays)
        summary.append(
            {
                "scenario": scenario_id,
                "seed": seed,
                "steps": len(recorder.log.steps),
                "samples": count,
                "termination": result.trace.termination,
                "driving_score": result.metrics.driving_score,
                "success": bool(result.metrics.success),
            }
        )
    fields = sample_fields()
    if chunks:
        merged = {name: np.concatenate([c[name] for c in chunks]) for name in fields}
    else:
        merged = {
            name: np.zeros((0, *spec.shape), dtype=spec.dtype) for name, spec in fields.items()
        }
    validate_sample_arrays(merged, shard_name(index))
    path = Path(out_dir) / shard_name(index)
    atomic_write(path, lambda tmp: np.savez(tmp, **merged))
    return {
        "name": shard_name(index),
        "samples": int(merged["step"].shape[0]),
        "sha256": file_sha256(path),
        "episodes": summary,
    }


def content_hash(shards: list[dict]) -> str:
    """Hash of the shard hashes in shard order: identifies a collection's content."""
    digest = hashlib.sha256()
    for entry in sorted(shards, key=lambda e: e["name"]):
        digest.update(f"{entry['name']}:{entry['sha256']}\n".encode())
    return digest.hexdigest()


def _manifest(config: CollectConfig, shards: dict[int, dict]) -> dict:
    entries = [shards[i] for i in sorted(shards)]
    total = len(config.shards())
    return {
        "schema_version": SCHEMA_VERSION,
        "code_version": CODE_VERSION,
        "config": config.to_json(),
        "complete": len(entries) == total,
        "shards_total": total,
        "shards": entries,
        "samples": int(sum(e["samples"] for e in entries)),
        "content_hash": content_hash(entries),
    }


def _load_manifest(out: Path, config: CollectConfig) -> dict[int, dict]:
    path = out / MANIFEST
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt manifest ({exc}); remove it to start over") from exc
    if data.get("config") != config.to_json():
        raise ValueError(
            f"{out} holds a collection with a different config; use another --out directory "
            "(or remove it) to collect with these settings"
        )
    names = {shard_name(i): i for i in range(len(config.shards()))}
    return {names[e["name"]]: e for e in data["shards"] if e["name"] in names}


def collect(
    config: CollectConfig,
    out_dir: str | os.PathLike,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Collect (or finish collecting) ``config`` into ``out_dir``; return the manifest.

    Parameters
    ----------
    config : CollectConfig
        What to collect.
    out_dir : path
        The collection directory (created if needed).
    workers : int
        Worker processes (episodes of different shards run in parallel).
    progress : bool
        Show a progress bar over shards.

    Returns
    -------
    dict
        The manifest as written.
    """
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = _load_manifest(out, config)
    for index in list(done):
        path = out / done[index]["name"]
        if not path.exists() or file_sha256(path) != done[index]["sha256"]:
            del done[index]  # missing or changed: redo it
    todo = []
    for index in range(len(config.shards())):
        if index in done:
            continue
        path = out / shard_name(index)
        if path.exists():  # finished before the manifest was updated: adopt if valid
            try:
                arrays = load_shard(path)
            except ValueError:
                todo.append(index)
                continue
            done[index] = _adopt(config, index, path, arrays)
        else:
            todo.append(index)
    _write_json(out / MANIFEST, _manifest(config, done))
    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="collect", unit="shard")
    cfg_json = config.to_json()

    def finish(index: int, entry: dict) -> None:
        done[index] = entry
        _write_json(out / MANIFEST, _manifest(config, done))
        if bar is not None:
            bar.update(1)

    try:
        if workers == 1 or len(todo) <= 1:
            for index in todo:
                finish(index, collect_shard(cfg_json, index, str(out)))
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(collect_shard, cfg_json, i, str(out)): i for i in todo}
                for future in as_completed(futures):
                    finish(futures[future], future.result())
    finally:
        if bar is not None:
            bar.close()
    return _manifest(config, done)


def _adopt(config: CollectConfig, index: int, path: Path, arrays: dict) -> dict:
    from sim.scenarios import SCENARIO_IDS

    episodes = []
    for sid, seed in config.shards()[index]:
        sel = (arrays["scenario"] == SCENARIO_IDS.index(sid)) & (arrays["seed"] == seed)
        episodes.append({"scenario": sid, "seed": seed, "samples": int(sel.sum())})
    return {
        "name": path.name,
        "samples": int(arrays["step"].shape[0]),
        "sha256": file_sha256(path),
        "episodes": episodes,
    }


def load_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load and validate one shard.

    Raises
    ------
    ValueError
        If the file cannot be read or violates the schema; the message names the shard.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except Exception as exc:  # zip, header and truncation errors all mean a corrupt shard
        raise ValueError(f"{path}: unreadable shard ({type(exc).__name__}: {exc})") from exc
    validate_sample_arrays(arrays, str(path))
    return arrays


def load_collection(
    directory: str | os.PathLike, verify: bool = True, allow_partial: bool = False
) -> tuple[dict[str, np.ndarray], dict]:
    """Load every shard of a collection.

    Parameters
    ----------
    directory : path
        The collection directory.
    verify : bool
        Check every shard's SHA-256 against the manifest.
    allow_partial : bool
        Accept an unfinished collection.

    Returns
    -------
    arrays : dict of str to ndarray
        All samples, concatenated in shard order.
    manifest : dict

    Raises
    ------
    ValueError
        On a missing or incomplete manifest, a schema version mismatch, a missing shard or a
        hash mismatch (naming the shard).
    """
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.exists():
        raise ValueError(f"{directory}: no {MANIFEST}; run `hydranext collect --out {directory}`")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt manifest ({exc})") from exc
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema version {manifest.get('schema_version')} but this code reads "
            f"{SCHEMA_VERSION}; collect the data again"
        )
    if not manifest.get("complete") and not allow_partial:
        raise ValueError(
            f"{directory}: collection incomplete ({len(manifest['shards'])} of "
            f"{manifest['shards_total']} shards); rerun the same collect command to finish it"
        )
    chunks = []
    for entry in manifest["shards"]:
        shard = directory / entry["name"]
        if not shard.exists():
            raise ValueError(f"{shard}: listed in the manifest but missing")
        if verify and file_sha256(shard) != entry["sha256"]:
            raise ValueError(f"{shard}: SHA-256 does not match the manifest (corrupt or modified)")
        chunks.append(load_shard(shard))
    fields = sample_fields()
    if not chunks:
        raise ValueError(f"{directory}: the collection holds no shards")
    arrays = {name: np.concatenate([c[name] for c in chunks]) for name in fields}
    if math.prod(arrays["step"].shape) == 0:
        raise ValueError(f"{directory}: the collection holds no samples")
    return arrays, manifest


def parse_collection_dirs(value: str | os.PathLike | list) -> list[Path]:
    """Read ``--data``: one collection directory, a comma list of them, or a list.

    Raises
    ------
    ValueError
        If no directory is named or one is named twice.
    """
    if isinstance(value, (str, os.PathLike)):
        parts = [p.strip() for p in str(value).split(",")]
    else:
        parts = [str(p).strip() for p in value]
    if not parts or any(not p for p in parts):
        raise ValueError(f"collection directories must be non-empty names, got {value!r}")
    paths = [Path(p) for p in parts]
    if len({p.resolve() for p in paths}) != len(paths):
        raise ValueError(f"a collection directory is named twice in {value!r}")
    return paths


def load_collections(
    directories: str | os.PathLike | list, verify: bool = True
) -> tuple[dict[str, np.ndarray], dict]:
    """Load one collection, or several as one training set.

    One directory gives exactly :func:`load_collection`'s result. Several are concatenated in
    the order given; their manifest lists every shard (with its episodes), the union of the
    scenarios and seeds, and the parts. Its ``content_hash`` is the SHA-256 of the parts'
    hashes in order, so it names the combination. Episodes must not repeat across the parts
    (the same scenario and seed in two collections would leak between the training and the
    validation episodes).

    Parameters
    ----------
    directories : path, comma list of paths, or list of paths
        The collection directories.
    verify : bool
        Check every shard's SHA-256 against its manifest.

    Returns
    -------
    arrays : dict of str to ndarray
    manifest : dict

    Raises
    ------
    ValueError
        On a bad directory list, any error of :func:`load_collection` (naming the directory),
        or an episode held by two of the collections.
    """
    paths = parse_collection_dirs(directories)
    if len(paths) == 1:
        return load_collection(paths[0], verify=verify)
    loaded = [load_collection(p, verify=verify) for p in paths]
    seen: dict[tuple[str, int], Path] = {}
    for path, (_, manifest) in zip(paths, loaded, strict=True):
        for shard in manifest["shards"]:
            for episode in shard["episodes"]:
                key = (episode["scenario"], int(episode["seed"]))
                if key in seen:
                    raise ValueError(
                        f"episode {key[0]} seed {key[1]} is in both {seen[key]} and {path}"
                    )
                seen[key] = path
    from sim.scenarios import SCENARIO_IDS

    arrays = {name: np.concatenate([a[name] for a, _ in loaded]) for name in loaded[0][0]}
    manifests = [m for _, m in loaded]
    scenarios = {s for m in manifests for s in m["config"]["scenarios"]}
    digest = hashlib.sha256("+".join(m["content_hash"] for m in manifests).encode())
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "complete": True,
        "content_hash": digest.hexdigest(),
        "samples": int(sum(m["samples"] for m in manifests)),
        "shards": [s for m in manifests for s in m["shards"]],
        "config": {
            "scenarios": [s for s in SCENARIO_IDS if s in scenarios],
            "seeds": sorted({int(s) for m in manifests for s in m["config"]["seeds"]}),
        },
        "parts": [
            {"directory": str(p), "content_hash": m["content_hash"], "samples": m["samples"]}
            for p, m in zip(paths, manifests, strict=True)
        ],
    }
    return arrays, manifest
