"""Pair the episodes of two evaluation runs and compare them, overall and per ability group.

Two ``hydranext eval`` output directories (or a policy in each) that ran on overlapping
scenarios and seeds, for instance the shipped checkpoint and a retrained one in separate runs:
the episodes they share (same scenario id and seed) are compared with
:func:`sim.stats.paired_comparison` (driving score) and the success counts with their Wilson
intervals, overall and per group.

Run: ``python -m bench.compare_runs runs/new runs/old [--first-policy P] [--second-policy P]
[--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.report import emit
from hydranext.jobs import policy_dir
from sim.stats import paired_comparison, wilson_interval


def episode_records(run_dir: str | Path, policy: str | None = None) -> dict[tuple, dict]:
    """Return ``{(scenario_id, seed): record}`` of a run's episodes.

    Parameters
    ----------
    run_dir : str or Path
        An ``hydranext eval`` output directory (its ``episodes/<policy>/*.json``).
    policy : str, optional
        The policy's directory name; required when the run holds several.

    Raises
    ------
    ValueError
        If the directory has no episodes, or several policies and none is named, or the
        named one is not there.
    """
    root = Path(run_dir) / "episodes"
    if not root.is_dir():
        raise ValueError(f"{run_dir}: no episodes/ directory (not an evaluation run?)")
    folders = sorted(p.name for p in root.iterdir() if p.is_dir())
    if policy is None:
        if len(folders) != 1:
            raise ValueError(f"{run_dir} holds policies {folders}: name one")
        folder = root / folders[0]
    else:
        folder = policy_dir(run_dir, policy)
        if not folder.is_dir():
            raise ValueError(f"{run_dir} has no policy {policy!r} (it has {folders})")
    records = {}
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        records[(record["scenario_id"], int(record["seed"]))] = record
    if not records:
        raise ValueError(f"{run_dir}: no episodes of {policy!r}")
    return records


def compare(first: dict[tuple, dict], second: dict[tuple, dict]) -> dict:
    """Compare two runs' shared episodes, overall and per group.

    Returns
    -------
    dict
        ``{"all": row, "<group>": row, ...}``; a row holds ``episodes``, each run's success
        count, rate and Wilson interval, and ``driving_score``: the paired comparison
        (first minus second).
    """
    shared = sorted(set(first) & set(second))
    if not shared:
        raise ValueError("the two runs share no episode (scenario and seed)")
    groups: dict[str, list[tuple]] = {"all": shared}
    for key in shared:
        groups.setdefault(first[key]["group"], []).append(key)
    out = {}
    for name, keys in groups.items():
        row: dict = {"episodes": len(keys)}
        for label, run in (("first", first), ("second", second)):
            wins = sum(bool(run[k]["success"]) for k in keys)
            low, high = wilson_interval(wins, len(keys))
            row[label] = {
                "successes": wins,
                "success_rate": 100.0 * wins / len(keys),
                "success_ci": [100.0 * low, 100.0 * high],
                "driving_score": sum(run[k]["driving_score"] for k in keys) / len(keys),
            }
        row["driving_score"] = paired_comparison(
            [first[k]["driving_score"] for k in keys], [second[k]["driving_score"] for k in keys]
        )
        out[name] = row
    return out


def table(result: dict, names: tuple[str, str]) -> str:
    """Return a markdown table of :func:`compare`'s result."""
    a, b = names
    lines = [
        f"| group | episodes | {a} SR % | {b} SR % | {a} DS | {b} DS | paired DS "
        "| won / lost / tied |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result.items():
        d = row["driving_score"]
        cells = []
        for label in ("first", "second"):
            r = row[label]
            low, high = r["success_ci"]
            cells.append(f"{r['success_rate']:.1f} [{low:.1f}, {high:.1f}]")
        ds = f"{d['mean_difference']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}]"
        lines.append(
            f"| {name} | {row['episodes']} | {cells[0]} | {cells[1]} | "
            f"{row['first']['driving_score']:.1f} | {row['second']['driving_score']:.1f} | {ds} | "
            f"{d['won']} / {d['lost']} / {d['tied']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """Command-line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", help="evaluation output directory (compared as first - second)")
    parser.add_argument("second", help="evaluation output directory")
    parser.add_argument("--first-policy", default=None, help="policy in the first run")
    parser.add_argument("--second-policy", default=None, help="policy in the second run")
    parser.add_argument("--json", default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        first = episode_records(args.first, args.first_policy)
        second = episode_records(args.second, args.second_policy)
        result = compare(first, second)
    except ValueError as exc:
        parser.exit(2, f"compare_runs: {exc}\n")
    names = (Path(args.first).name, Path(args.second).name)
    return emit(
        {"first": args.first, "second": args.second, "groups": result},
        table(result, names),
        args.json,
    )


if __name__ == "__main__":
    main()
