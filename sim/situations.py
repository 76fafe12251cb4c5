"""What the ego is doing at a junction, for counting training samples by situation.

A junction scenario marks the stretch of route in which the ego is in the way of priority
traffic (``env.conflict_zone_s``). Relative to it, a step is one of :data:`SITUATIONS`:

- ``"free"``: no conflict zone, or more than :data:`APPROACH_DISTANCE` before it, or past it;
- ``"approaching"``: within that distance before the zone, moving;
- ``"waiting"``: there, slower than :data:`WAITING_SPEED`;
- ``"crossing"``: inside the zone of an intersection;
- ``"ring_entry"``: inside the zone of a roundabout (the ring's lanes have priority).

It reads the simulator (privileged state), so it labels data; no policy uses it.
"""

from __future__ import annotations

from highway_env.envs.roundabout_env import RoundaboutEnv

SITUATIONS: tuple[str, ...] = ("free", "approaching", "waiting", "crossing", "ring_entry")
"""Situation names; a sample stores its index."""

APPROACH_DISTANCE = 30.0
"""How far before the conflict zone a step counts as approaching it [m]."""

WAITING_SPEED = 0.5
"""Below this speed before the zone the ego is waiting [m/s]."""


def situation(env, route_s: float, speed: float) -> int:
    """Return the index in :data:`SITUATIONS` of the ego's situation.

    Parameters
    ----------
    env : highway_env.envs.common.abstract.AbstractEnv
        The unwrapped environment (its ``conflict_zone_s``, if any, and its road network).
    route_s : float
        The ego's route arc length [m].
    speed : float
        The ego's speed [m/s].
    """
    zone = getattr(env, "conflict_zone_s", None)
    if zone is None or route_s > zone[1] or route_s < zone[0] - APPROACH_DISTANCE:
        return SITUATIONS.index("free")
    if route_s < zone[0]:
        return SITUATIONS.index("waiting" if speed < WAITING_SPEED else "approaching")
    return SITUATIONS.index("ring_entry" if isinstance(env, RoundaboutEnv) else "crossing")
