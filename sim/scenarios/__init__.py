"""The closed-loop scenario suite, after Bench2Drive's multi-ability evaluation.

Importing this package registers every scenario with gymnasium (ids ``"hydranext/..."``).
Each is short (one event, a 20-25 s limit), seeded, and has a route and goal:

=============================  ===============  ==============================================
id (``hydranext/...``)         group            event
=============================  ===============  ==============================================
``merge-onramp-v0``            merging          enter from an on-ramp into right-lane traffic
``merge-ramp-cut-in-v0``       merging          a ramp vehicle merges a few metres ahead
``overtake-stalled-v0``        overtaking       pass a stalled car through left-lane traffic
``overtake-slow-v0``           overtaking       pass a 9-12 m/s car, return to the lane
``brake-lead-v0``              emergency_brake  the lead brakes at 6.5-8 m/s^2
``brake-cut-in-v0``            emergency_brake  a slower car cuts in 6-14 m ahead and brakes
``brake-reveal-v0``            emergency_brake  the lead swerves late around a stopped car
``giveway-left-turn-v0``       give_way         unprotected left turn against oncoming traffic
``giveway-roundabout-v0``      give_way         roundabout entry with circulating traffic
``signs-speed-zone-v0``        traffic_signs    a 15 m/s zone on a 25 m/s road
``signs-yield-v0``             traffic_signs    cross the priority road from a yield sign
=============================  ===============  ==============================================

See :data:`SCENARIOS` for the specs and :func:`make_env` to build one; ``sim.scenarios.base``
documents termination, truncation and the highway-env defects worked around.
"""

from __future__ import annotations

import gymnasium as gym
from gymnasium.envs.registration import register
from gymnasium.envs.registration import registry as gym_registry

from sim.scenarios.registry import DATA_IDS, GROUPS, SCENARIO_IDS, SCENARIOS, resolve_scenarios
from sim.scenarios.spec import GROUP_NAMES, ScenarioSpec, SpeedLimitZone
from sim.scenarios.stock import make_stock_env
from sim.scenarios.stock_ids import is_stock

__all__ = [
    "DATA_IDS",
    "GROUPS",
    "GROUP_NAMES",
    "SCENARIOS",
    "SCENARIO_IDS",
    "ScenarioSpec",
    "SpeedLimitZone",
    "make_env",
    "register_scenarios",
    "resolve_scenarios",
]


def register_scenarios() -> None:
    """Register every scenario with gymnasium; calling it again does nothing."""
    for spec in SCENARIOS.values():
        if spec.id not in gym_registry:
            register(id=spec.id, entry_point=spec.entry_point)


def make_env(
    scenario_id: str,
    render_mode: str | None = None,
    simulation_frequency: int = 10,
    **config_overrides: object,
) -> gym.Env:
    """Build a scenario environment.

    Parameters
    ----------
    scenario_id : str
        A registered id (see :data:`SCENARIOS`); the ``"hydranext/"`` prefix may be omitted.
        A highway-env id (``"highway-v0"``) builds the stock environment for the harness
        (:func:`sim.scenarios.stock.make_stock_env`).
    render_mode : {None, "rgb_array", "human"}
        Passed to the environment.
    simulation_frequency : int
        Simulation steps per second; a whole multiple of the policy frequency (10 Hz unless
        ``policy_frequency`` is overridden).
    **config_overrides
        Other config keys of the environment (``time_limit_s``, ``offroad_duration_s``,
        ``observation``, ...); unknown keys raise ``ValueError``.

    Returns
    -------
    gymnasium.Env
        The wrapped environment; ``env.unwrapped`` has ``route``, ``scenario_spec``, ``ego``.

    Raises
    ------
    ValueError
        For an unknown id (listing the valid ones), unknown config keys or frequencies whose
        ratio is not whole.
    """
    if scenario_id not in SCENARIOS and f"hydranext/{scenario_id}" in SCENARIOS:
        scenario_id = f"hydranext/{scenario_id}"
    if scenario_id not in SCENARIOS and is_stock(scenario_id):
        return make_stock_env(
            scenario_id,
            render_mode=render_mode,
            simulation_frequency=simulation_frequency,
            **config_overrides,
        )
    if scenario_id not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario_id!r}; valid ids: {', '.join(SCENARIOS)}")
    register_scenarios()
    config = {"simulation_frequency": simulation_frequency, **config_overrides}
    return gym.make(scenario_id, render_mode=render_mode, config=config)


register_scenarios()
