"""Counts of a collection's samples per ability group, scenario and junction situation.

Used to see where the training data is thin before a retrain (``hydranext data-stats``):
junction situations (:mod:`sim.situations`) are a small share of a collection whose
scenarios mostly drive straight roads.
"""

from __future__ import annotations

import numpy as np

from sim.scenarios import DATA_IDS, SCENARIOS
from sim.scenarios.stock_ids import stock_group
from sim.situations import SITUATIONS


def _group(scenario_id: str) -> str:
    if scenario_id in SCENARIOS:
        return SCENARIOS[scenario_id].group
    return stock_group(scenario_id)


def sample_counts(arrays: dict[str, np.ndarray]) -> dict:
    """Return the sample counts of a collection's arrays.

    Parameters
    ----------
    arrays : dict of str to ndarray
        At least ``scenario`` (index into :data:`sim.scenarios.DATA_IDS`) and ``situation``
        (index into :data:`sim.situations.SITUATIONS`) per sample.

    Returns
    -------
    dict
        ``{"samples": N, "scenarios": {id: {situation: n, ..., "total": n}},
        "groups": {group: {situation: n, ..., "total": n}}}`` (situations with no sample
        are left out of a row).
    """
    scenario = np.asarray(arrays["scenario"], dtype=int)
    where = np.asarray(arrays["situation"], dtype=int)
    scenarios: dict[str, dict[str, int]] = {}
    groups: dict[str, dict[str, int]] = {}
    for index in np.unique(scenario):
        sid = DATA_IDS[index]
        rows = where[scenario == index]
        counts = {SITUATIONS[k]: int((rows == k).sum()) for k in np.unique(rows)}
        counts["total"] = int(rows.size)
        scenarios[sid] = counts
        group = groups.setdefault(_group(sid), {})
        for name, value in counts.items():
            group[name] = group.get(name, 0) + value
    return {"samples": int(scenario.size), "scenarios": scenarios, "groups": groups}


def format_counts(counts: dict) -> str:
    """Return the markdown tables (per group, then per scenario) of :func:`sample_counts`."""
    columns = [*SITUATIONS, "total"]

    def table(title: str, rows: dict[str, dict[str, int]]) -> list[str]:
        lines = [f"| {title} | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
        for name, row in rows.items():
            cells = [str(row.get(column, 0)) for column in columns]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        return lines

    lines = table("group", counts["groups"]) + [""] + table("scenario", counts["scenarios"])
    lines.append(f"\n{counts['samples']} samples")
    return "\n".join(lines)
