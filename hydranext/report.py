"""The markdown report and plots of an evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.files import atomic_write_text
from sim.metrics import ABILITY_GROUPS


def _plot_abilities(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = list(results["policies"])
    groups = [
        g for g in ABILITY_GROUPS if any(g in r["abilities"] for r in results["policies"].values())
    ]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [1, 2.5]})
    ds = [results["policies"][p]["driving_score"] for p in policies]
    axes[0].bar(policies, ds, color="tab:blue")
    axes[0].set_ylabel("driving score")
    axes[0].set_ylim(0, 100)
    axes[0].tick_params(axis="x", rotation=45)
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(groups))
    for i, p in enumerate(policies):
        values = [results["policies"][p]["abilities"].get(g, np.nan) for g in groups]
        axes[1].bar(x + i * width, values, width, label=p)
    axes[1].set_xticks(x + 0.4 - width / 2, groups)
    axes[1].set_ylabel("success rate %")
    axes[1].set_ylim(0, 100)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scenario_table(episodes: list[dict]) -> str:
    """Return the markdown table of success, mean speed and crashes per scenario and policy.

    One row per scenario (in the order first met), one column per policy (likewise); a cell is
    ``SR % / mean speed m/s / crashes`` over that policy's episodes of that scenario, where a
    crash is an episode that ended ``crashed``.
    """
    policies = list(dict.fromkeys(e["policy"] for e in episodes))
    scenarios = list(dict.fromkeys(e["scenario_id"] for e in episodes))
    lines = [
        "| scenario | " + " | ".join(policies) + " |",
        "|---|" + "---|" * len(policies),
    ]
    for scenario in scenarios:
        cells = []
        for policy in policies:
            runs = [e for e in episodes if e["policy"] == policy and e["scenario_id"] == scenario]
            if not runs:
                cells.append("-")
                continue
            success = 100.0 * np.mean([e["success"] for e in runs])
            speeds = [e["mean_speed"] for e in runs if e.get("mean_speed") is not None]
            speed = f"{np.mean(speeds):.1f}" if speeds else "-"
            crashes = sum(e["termination"] == "crashed" for e in runs)
            cells.append(f"{success:.0f} / {speed} / {crashes}")
        lines.append(f"| {scenario} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def input_range_table(episodes: list[dict]) -> str:
    """Return the markdown lines on model inputs outside the normaliser's fitted range.

    Reads each episode's ``input_range`` event (the learned policies'
    :class:`~learned.input_range.InputRangeMonitor` summary). One row per policy and feature:
    the episodes and steps it was out of range in, its value farthest out, the fitted range,
    and the excess in fitted standard deviations; a policy whose checkpoint has no fitted
    range is named apart. Empty when no episode holds such an event.
    """
    rows: dict[tuple[str, str], dict] = {}
    unknown: set[str] = set()
    counted: dict[str, int] = {}
    for episode in episodes:
        for event in episode.get("events", []):
            record = event.get("input_range")
            if record is None:
                continue
            policy = episode["policy"]
            counted[policy] = counted.get(policy, 0) + 1
            if not record["known"]:
                unknown.add(policy)
            for name, entry in record["features"].items():
                row = rows.setdefault(
                    (policy, name),
                    {"episodes": 0, "steps": 0, "excess_std": 0.0, "scenarios": set()},
                )
                row["episodes"] += 1
                row["steps"] += entry["steps"]
                row["scenarios"].add(episode["scenario_id"].removeprefix("hydranext/"))
                if entry["excess_std"] >= row["excess_std"]:
                    row.update(excess_std=entry["excess_std"], value=entry["value"])
                    row["fitted"] = entry["fitted"]
    if not counted:
        return ""
    lines = []
    if rows:
        lines += [
            "| policy | feature | episodes | steps | farthest value | fitted range | excess (std) "
            "| scenarios |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for (policy, name), row in sorted(rows.items(), key=lambda kv: -kv[1]["excess_std"]):
            low, high = row["fitted"]
            lines.append(
                f"| {policy} | {name} | {row['episodes']} of {counted[policy]} | {row['steps']} "
                f"| {row['value']:.3g} | [{low:.3g}, {high:.3g}] | {row['excess_std']:.2f} "
                f"| {', '.join(sorted(row['scenarios']))} |"
            )
    else:
        lines.append("No input left its fitted range.")
    for policy in sorted(unknown):
        lines.append(
            f"\n{policy}: its checkpoint was saved before the normaliser kept its fitted ranges, "
            "so nothing could be checked; retrain it to get them."
        )
    return "\n".join(lines)


def write_report(
    out_dir: Path,
    results: dict,
    episodes: list[dict],
    table: str,
    paired: str = "",
    notes: list[str] | None = None,
) -> None:
    """Write ``report.md`` and ``plots/abilities.png`` under ``out_dir``.

    Parameters
    ----------
    out_dir : Path
    results : dict
        The ``results.json`` content.
    episodes : list of dict
        The episode records.
    table : str
        The markdown table of the policies (DS and SR with their 95 % intervals).
    paired : str
        The markdown table of paired differences against the reference policy (left out when
        empty).
    notes : list of str, optional
        Lines printed under the table (where the episodes came from).
    """
    out_dir = Path(out_dir)
    _plot_abilities(results, out_dir / "plots" / "abilities.png")
    lines = ["# Closed-loop evaluation", "", table, ""]
    lines += [
        "DS and SR % with their 95 % intervals: percentile bootstrap over episodes for DS, "
        "Wilson for SR. A target is met only when the interval's low end clears it.",
        "",
    ]
    lines += [*(notes or []), "", "![abilities](plots/abilities.png)", ""]
    if paired:
        lines += [
            "## Paired differences in DS",
            "",
            "Each policy against the reference on the same episodes (paired bootstrap); "
            '"not resolved" where the interval contains 0.',
            "",
            paired,
            "",
        ]
    if episodes:
        lines += [
            "## Per scenario",
            "",
            "Success rate %, mean speed [m/s] and crashed episodes of each policy "
            f"({len(episodes)} episodes).",
            "",
            scenario_table(episodes),
            "",
        ]
    inputs = input_range_table(episodes)
    if inputs:
        lines += [
            "## Inputs outside the training range",
            "",
            "Model inputs of the learned policies outside the range their normaliser was "
            "fitted on (the training set's minimum and maximum), per feature.",
            "",
            inputs,
            "",
        ]
    failures = [e for e in episodes if not e["success"]]
    if failures:
        lines += [
            "## Episodes that did not succeed",
            "",
            "| policy | scenario | seed | termination | DS | infractions |",
            "|---|---|---|---|---|---|",
        ]
        for e in failures:
            kinds = (
                ", ".join(
                    i["kind"] + ("" if i.get("at_fault", True) else " (not at fault)")
                    for i in e["infractions"]
                )
                or "-"
            )
            lines.append(
                f"| {e['policy']} | {e['scenario_id']} | {e['seed']} | {e['termination']} | "
                f"{e['driving_score']:.1f} | {kinds} |"
            )
    atomic_write_text(out_dir / "report.md", "\n".join(lines) + "\n")
