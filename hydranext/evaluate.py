"""Closed-loop evaluation: many (policy, scenario, seed) episodes, executed locally or on Ray.

Outputs, all under one directory and written atomically:

- ``results.json``: ``{"policies": {NAME: {driving_score, driving_score_ci, success_rate,
  success_rate_ci, efficiency, comfort, abilities, groups, latency_ms, episodes}}, "paired":
  [...], "config": {...}}`` (95 % intervals: :mod:`sim.stats`);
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
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hydranext.executors import make_executor
from hydranext.jobs import Job, code_version, dumps
from hydranext.report import write_report
from hydranext.studies import DEFAULT_REFERENCE
from planner.registry import make_policy, policy_version
from sim.faults import FaultConfig, fault_label
from sim.files import atomic_write_text
from sim.metrics import ABILITY_GROUPS, EpisodeMetrics, aggregate
from sim.scenarios import SCENARIOS
from sim.scenarios.base import validate_frequencies
from sim.scenarios.stock import check_config_keys, config_for
from sim.scenarios.stock_ids import check_supported, is_stock
from sim.sensor import SENSORS
from sim.stats import paired_comparison


def build_jobs(
    policies: Iterable[str],
    scenarios: Iterable[str],
    seeds: list[int],
    episodes: int | None,
    videos: int = 0,
    faults: FaultConfig | None = None,
    checkpoint: str | None = None,
    use_cache: bool = True,
    sensor: str = "full",
    env_config: dict | None = None,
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
    sensor : {"full", "occluded"}
        What the policies observe (:mod:`sim.sensor`).
    env_config : dict, optional
        Config keys applied to every stock (highway-env) environment of the run.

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
                        sensor=sensor,
                        env_config=_env_pairs(scenario, env_config),
                        checkpoint=checkpoint,
                    )
                )
    return jobs


def _metrics_from_record(record: dict) -> EpisodeMetrics:
    fields = EpisodeMetrics.__dataclass_fields__
    return EpisodeMetrics(**{k: record[k] for k in fields})


def _env_pairs(scenario: str, env_config: dict | None) -> tuple[tuple[str, str], ...]:
    """Return the run's environment keys ``scenario`` has, as sorted ``(key, JSON)`` pairs."""
    if not env_config or not is_stock(scenario):
        return ()
    mine = config_for(scenario, env_config)
    return tuple(sorted((k, json.dumps(v, sort_keys=True)) for k, v in mine.items()))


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
    ray_address: str | None = None,
    sensor: str = "full",
    env_config: dict | None = None,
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
    ray_address : str, optional
        With ``executor="ray"``: a running cluster (``"auto"`` or ``"HOST:PORT"``;
        ``$RAY_ADDRESS`` otherwise), to which the checkpoints and the tuning file are shipped
        by content (:mod:`hydranext.shipping`).
    sensor : {"full", "occluded"}
        What the policies observe: every agent within range, or those in line of sight
        (:mod:`sim.sensor`); recorded as ``config["sensor"]`` when occluded.
    env_config : dict, optional
        Config keys applied to every stock environment (``highway-v0``, ...) of the run
        (``lanes_count``, ``vehicles_density``, ``duration``, ...); checked against each
        one's keys before any episode runs, recorded as ``config["env_config"]``.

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
        if scenario not in SCENARIOS and not is_stock(scenario):
            raise ValueError(f"unknown scenario {scenario!r}; valid ids: {', '.join(SCENARIOS)}")
        if is_stock(scenario):
            check_supported(scenario)
        canonical.append(scenario)
    scenarios = canonical
    stock = [s for s in scenarios if is_stock(s)]
    if env_config and not stock:
        raise ValueError("--env-config applies to stock environments; the run has none")
    if env_config:
        check_config_keys(stock, env_config)
        validate_frequencies(env_config.get("simulation_frequency", 10), 10)
    if faults is not None and not isinstance(faults, FaultConfig):
        raise TypeError(f"faults must be a FaultConfig or None, got {faults!r}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    jobs = build_jobs(
        policies,
        scenarios,
        seeds,
        episodes,
        videos,
        faults,
        checkpoint,
        use_cache=use_cache,
        sensor=sensor,
        env_config=env_config,
    )
    runner = make_executor(executor, workers, ray_address)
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
    if sensor != "full":
        results["config"]["sensor"] = sensor
    if env_config:
        results["config"]["env_config"] = env_config
    if out_dir is not None:
        out = Path(out_dir)
        hidden = ("planning_ms", "from_cache")
        episodes_public = [{k: v for k, v in r.items() if k not in hidden} for r in records]
        atomic_write_text(out / "episodes.json", dumps(episodes_public))
        atomic_write_text(out / "results.json", dumps(results))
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
    ray_address: str | None = None,
    sensor: str = "full",
    env_config: dict | None = None,
) -> dict:
    """Run :func:`evaluate` once per fault setting and summarise the driving scores.

    Every setting writes a full evaluation under ``out_dir/LABEL/`` (its own ``results.json``,
    report and episode cache); ``out_dir/results.json`` holds the comparison under
    ``"faults"`` and ``out_dir/report.md`` the summary table and one table per setting.

    Parameters
    ----------
    policies, scenarios, seeds, episodes, workers, executor, videos, show_progress, checkpoint,
    use_cache, reference, batch, ray_address, sensor, env_config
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
            ray_address=ray_address,
            sensor=sensor,
            env_config=env_config,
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
        atomic_write_text(out / "results.json", dumps(summary))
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
