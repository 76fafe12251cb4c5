"""The table of scenarios, their groups, and selection by name."""

from __future__ import annotations

from sim.scenarios.spec import GROUP_NAMES, ScenarioSpec, SpeedLimitZone
from sim.scenarios.stock_ids import STOCK_DATA_IDS, STOCK_DEFAULT, check_supported, is_stock

_SPEED_ZONE = SpeedLimitZone(200.0, 320.0, 15.0)

_SPECS: tuple[ScenarioSpec, ...] = (
    ScenarioSpec(
        id="hydranext/merge-onramp-v0",
        group="merging",
        description="Enter the main road from an on-ramp into dense right-lane traffic.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.merging:MergeOnrampEnv",
    ),
    ScenarioSpec(
        id="hydranext/merge-ramp-cut-in-v0",
        group="merging",
        description="Drive past an on-ramp while a ramp vehicle merges a few metres ahead.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.merging:MergeRampCutInEnv",
    ),
    ScenarioSpec(
        id="hydranext/overtake-stalled-v0",
        group="overtaking",
        description="Pass a broken-down vehicle in the ego lane through left-lane traffic "
        "and return to the ego lane.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.overtaking:OvertakeStalledEnv",
    ),
    ScenarioSpec(
        id="hydranext/overtake-slow-v0",
        group="overtaking",
        description="Overtake a slow vehicle (9-12 m/s) and return to the ego lane; "
        "following it misses the time limit.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.overtaking:OvertakeSlowEnv",
    ),
    ScenarioSpec(
        id="hydranext/brake-lead-v0",
        group="emergency_brake",
        description="The lead vehicle brakes at 6.5-8 m/s^2 at a scripted time.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.emergency_brake:BrakeLeadEnv",
    ),
    ScenarioSpec(
        id="hydranext/brake-cut-in-v0",
        group="emergency_brake",
        description="A slower vehicle cuts in 6-14 m ahead of the ego and then brakes.",
        time_limit_s=20.0,
        entry_point="sim.scenarios.emergency_brake:BrakeCutInEnv",
    ),
    ScenarioSpec(
        id="hydranext/brake-reveal-v0",
        group="emergency_brake",
        description="The lead swerves late around a stopped vehicle in the ego lane.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.emergency_brake:BrakeRevealEnv",
    ),
    ScenarioSpec(
        id="hydranext/giveway-left-turn-v0",
        group="give_way",
        description="Unprotected left turn from the priority road across oncoming traffic.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.give_way:LeftTurnEnv",
        priority_traffic=True,
    ),
    ScenarioSpec(
        id="hydranext/giveway-roundabout-v0",
        group="give_way",
        description="Enter a roundabout and give way to the circulating traffic.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.give_way:RoundaboutEntryEnv",
        priority_traffic=True,
    ),
    ScenarioSpec(
        id="hydranext/signs-speed-zone-v0",
        group="traffic_signs",
        description="Obey a 15 m/s zone on a 25 m/s road, with traffic ahead and behind.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.traffic_signs:SpeedZoneEnv",
        speed_limit_zones=(_SPEED_ZONE,),
    ),
    ScenarioSpec(
        id="hydranext/signs-yield-v0",
        group="traffic_signs",
        description="Cross the priority road from a yield-controlled minor road.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.traffic_signs:YieldJunctionEnv",
        priority_traffic=True,
    ),
    ScenarioSpec(
        id="hydranext/overtake-roadworks-v0",
        group="overtaking",
        description="Cones (solid highway-env obstacles) close the ego lane over 30 m; merge "
        "left through traffic, pass and return.",
        time_limit_s=25.0,
        entry_point="sim.scenarios.overtaking:OvertakeRoadworksEnv",
    ),
)

SCENARIOS: dict[str, ScenarioSpec] = {spec.id: spec for spec in _SPECS}
"""Every scenario, by gymnasium id."""

SCENARIO_IDS: tuple[str, ...] = tuple(SCENARIOS)
"""The project's scenario ids in a fixed order."""

DATA_IDS: tuple[str, ...] = SCENARIO_IDS + STOCK_DATA_IDS
"""Every environment a collection can hold, in a fixed order (a sample stores its scenario as
its index here): the project's scenarios, then the stock environments."""

GROUPS: dict[str, list[str]] = {
    group: [spec.id for spec in _SPECS if spec.group == group] for group in GROUP_NAMES
}
"""Scenario ids per ability group."""


def resolve_scenarios(selector: str) -> list[str]:
    """Expand a scenario selection into ids.

    Parameters
    ----------
    selector : str
        ``"all"``, a group name, a scenario id (with or without the ``"hydranext/"``
        namespace), a registered highway-env id (``"highway-v0"``: the stock environment,
        :mod:`sim.scenarios.stock`), ``"stock"`` (highway-v0, merge-v0, roundabout-v0,
        intersection-v1), or a comma-separated list of those.

    Returns
    -------
    list of str
        Scenario ids, in registry order within each item, without duplicates.

    Raises
    ------
    ValueError
        On an empty selection or an unknown name, listing the valid names.
    """
    if not isinstance(selector, str) or not selector.strip():
        raise ValueError(f"empty scenario selection; valid names: {_valid_names()}")
    ids: list[str] = []
    for item in (part.strip() for part in selector.split(",")):
        if item == "all":
            found = list(SCENARIOS)
        elif item in GROUPS:
            found = GROUPS[item]
        elif item in SCENARIOS:
            found = [item]
        elif f"hydranext/{item}" in SCENARIOS:
            found = [f"hydranext/{item}"]
        elif item == "stock":
            found = list(STOCK_DEFAULT)
        elif is_stock(item):
            check_supported(item)  # names an environment the harness cannot drive, and why
            found = [item]
        else:
            raise ValueError(f"unknown scenario or group {item!r}; valid names: {_valid_names()}")
        ids.extend(found)
    return list(dict.fromkeys(ids))


def _valid_names() -> str:
    return ", ".join(["all", *GROUPS, *SCENARIOS, "stock", "or a highway-env id"])
