"""``hydranext collect``: expert demonstrations as sharded, hashed, resumable sample files.

A collection is a directory (:mod:`learned.collection` reads it)::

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

import json
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from hydranext.recorder import PerturbationConfig, RecordingPolicy, episode_samples
from learned.collection import CODE_VERSION, MANIFEST, content_hash, load_shard, shard_name
from learned.schema import (
    FUTURE_STEPS,
    POLICY_DT,
    SCHEMA_VERSION,
    sample_fields,
    validate_sample_arrays,
)
from planner.registry import make_policy, parse_policy_name
from sim.files import atomic_write, atomic_write_text, file_sha256
from sim.runner import run_episode
from sim.scenarios import DATA_IDS, SCENARIOS
from sim.scenarios.stock_ids import check_supported, family, is_stock
from sim.scenarios.stock_random import randomised_config
from sim.seeds import HELD_OUT, check_seeds

ARRIVAL_RUNOUT_S = FUTURE_STEPS * POLICY_DT
"""How long a project scenario's episode runs on past its goal while collecting [s]: a step
becomes a sample only with this much logged future, so without it the last 3 s before the goal
(the roundabout's exit turn) are never in the data. Stock environments get it too."""

STOCK_DURATION_S: dict[str, float] = {"roundabout": 25.0, "intersection": 25.0}
"""Stock families collected with a longer ``duration`` than highway-env's [s]: roundabout-v0's
11 s ends every episode of a driver that yields before it leaves the ring (the expert needs
13-16 s), so its exit would never be in the data; intersection-v1's 13 s leave about a second
over the expert's 11.7 s drive to the goal on an empty road, so any wait for a gap ends it."""


@dataclass(frozen=True)
class CollectConfig:
    """What to collect.

    Parameters
    ----------
    scenarios : tuple of str
        Scenario ids: the project's, and highway-env's own environments (``"highway-v0"``).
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
    allow_held_out : bool
        Collect validation, evaluation or test seeds (refused otherwise: held-out data for
        open-loop reports only; ``--allow-eval-seeds``). Recorded in the manifest.
    randomise_stock : bool
        Drive each stock environment episode in a configuration drawn from its seed
        (:func:`sim.scenarios.stock_random.randomised_config`: lanes, traffic density and
        count); false: the environment's defaults. Each episode's keys are in the manifest.
    """

    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    sample_every: int = 1
    shard_episodes: int = 8
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    policy: str = "expert"
    allow_held_out: bool = False
    randomise_stock: bool = True

    def __post_init__(self) -> None:
        for name in ("scenarios", "seeds"):
            if not isinstance(getattr(self, name), (tuple, list)):
                raise ValueError(f"{name} must be a tuple, got {getattr(self, name)!r}")
        if not self.scenarios:
            raise ValueError("scenarios must not be empty")
        for sid in self.scenarios:
            if sid not in DATA_IDS:
                if is_stock(sid):
                    check_supported(sid)  # a stock one the harness cannot drive: says why
                raise ValueError(f"unknown scenario {sid!r}; valid ids: {', '.join(DATA_IDS)}")
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        for seed in self.seeds:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seeds must be non-negative integers, got {seed!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds must not repeat")
        for name in ("allow_held_out", "randomise_stock"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if not self.allow_held_out:
            check_seeds(self.seeds, HELD_OUT, "hydranext collect", "--allow-eval-seeds")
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

    def env_config(self, scenario_id: str, seed: int) -> dict:
        """Return the environment config keys of one episode.

        Every episode runs :data:`ARRIVAL_RUNOUT_S` past its goal, so that the steps before
        the goal have their logged future too; stock environments also get their randomised
        configuration (unless ``randomise_stock`` is off) and the durations of
        :data:`STOCK_DURATION_S`.
        """
        config: dict = {"arrival_runout_s": ARRIVAL_RUNOUT_S}
        if scenario_id in SCENARIOS:
            return config
        if family(scenario_id) in STOCK_DURATION_S:
            config["duration"] = STOCK_DURATION_S[family(scenario_id)]
        if self.randomise_stock:
            config.update(randomised_config(scenario_id, seed))
        return config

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
            allow_held_out=bool(data.get("allow_held_out", False)),
            randomise_stock=bool(data.get("randomise_stock", True)),
        )


def _write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def collect_shard(config_json: dict, index: int, out_dir: str) -> dict:
    """Drive the episodes of shard ``index`` and write it; return its manifest entry.

    A top-level function so that a process pool can ship it.
    """
    torch.set_num_threads(1)
    config = CollectConfig.from_json(config_json)
    episodes = config.shards()[index]
    chunks, summary = [], []
    for scenario_id, seed in episodes:
        recorder = RecordingPolicy(make_policy(config.policy), config.perturbation, seed=index)
        env_config = config.env_config(scenario_id, seed)
        result = run_episode(recorder, scenario_id, seed, env_config=env_config or None)
        arrays = episode_samples(
            recorder.log, DATA_IDS.index(scenario_id), seed, config.sample_every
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
                **({"env_config": env_config} if env_config else {}),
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
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(collect_shard, cfg_json, i, str(out)): i for i in todo}
                for future in as_completed(futures):
                    finish(futures[future], future.result())
    finally:
        if bar is not None:
            bar.close()
    return _manifest(config, done)


def _adopt(config: CollectConfig, index: int, path: Path, arrays: dict) -> dict:
    episodes = []
    for sid, seed in config.shards()[index]:
        sel = (arrays["scenario"] == DATA_IDS.index(sid)) & (arrays["seed"] == seed)
        episodes.append({"scenario": sid, "seed": seed, "samples": int(sel.sum())})
    return {
        "name": path.name,
        "samples": int(arrays["step"].shape[0]),
        "sha256": file_sha256(path),
        "episodes": episodes,
    }
