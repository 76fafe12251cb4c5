"""Randomised configurations of highway-env's own environments, for training data.

A model trained on one configuration of a stock environment meets others in people's loops:
four or five lanes instead of two, twice the traffic. :func:`randomised_config` draws, per
environment and seed, the traffic and road keys that the environment's own config has, from
:data:`RANGES`; keys it lacks are left alone (``roundabout-v0``'s traffic is fixed, say).
The draw is a pure function of the id and the seed, so a collection's episodes can be driven
again.
"""

from __future__ import annotations

import zlib

import numpy as np

from sim.scenarios.stock import stock_class
from sim.scenarios.stock_ids import family

RANGES: dict[str, tuple[float, float]] = {
    "lanes_count": (2, 5),
    "vehicles_density": (0.5, 3.0),
    "vehicles_count": (10, 50),
    "initial_vehicle_count": (5, 15),
    "spawn_probability": (0.3, 0.8),
    "speed_limit": (20.0, 40.0),
}
"""Key -> inclusive range drawn uniformly (whole numbers for integer keys); ``speed_limit`` is
the adapter's key (:data:`sim.scenarios.stock.SPEED_LIMIT_FAMILIES`), not highway-env's."""

INTEGER_KEYS = ("lanes_count", "vehicles_count", "initial_vehicle_count")
"""Keys drawn as whole numbers."""

FAMILY_KEYS: dict[str, tuple[str, ...]] = {
    "highway": ("lanes_count", "vehicles_density", "vehicles_count", "speed_limit"),
    "merge": ("vehicles_count",),
    "intersection": ("initial_vehicle_count", "spawn_probability"),
    "exit": ("vehicles_density", "vehicles_count"),
}
"""Keys randomised per family. Others are not: the merge's and the exit's roads are built
for their lane counts, and the roundabout's, two-way's and u-turn's traffic is fixed."""


def randomised_config(env_id: str, seed: int) -> dict:
    """Return the config keys drawn for ``env_id`` at ``seed``.

    Parameters
    ----------
    env_id : str
        A supported highway-env id (``"highway-v0"``).
    seed : int
        The episode seed.

    Returns
    -------
    dict
        Key -> value for the keys of :data:`FAMILY_KEYS` that the environment's default config
        has; empty for a family without any.

    Raises
    ------
    ValueError
        For an id the harness cannot drive (naming it and why).
    """
    defaults = stock_class(env_id).default_config()
    keys = [k for k in FAMILY_KEYS.get(family(env_id), ()) if k in defaults]
    rng = np.random.default_rng([int(seed), zlib.crc32(env_id.encode())])
    config: dict = {}
    for key in keys:
        low, high = RANGES[key]
        if key in INTEGER_KEYS:
            config[key] = int(rng.integers(int(low), int(high) + 1))
        else:
            config[key] = round(float(rng.uniform(low, high)), 3)
    return config
