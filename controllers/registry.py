"""Trackers by name, so that notebooks, benchmarks and planners switch with one string."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from typing import Any

from controllers.base import Tracker

# name -> (module, class, default keyword arguments)
_TRACKERS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "pid": ("controllers.pid", "PIDTracker", {}),
    "lqr": ("controllers.lqr", "LQRTracker", {}),
    "lqr-dlqr": ("controllers.lqr", "InfiniteHorizonLQRTracker", {}),
    "mpc-osqp": ("controllers.mpc_osqp", "OSQPMPCTracker", {}),
    "mpc-casadi": ("controllers.mpc_casadi", "CasadiNMPCTracker", {"solver": "sqpmethod"}),
    "mpc-casadi-ipopt": ("controllers.mpc_casadi", "CasadiNMPCTracker", {"solver": "ipopt"}),
}

TRACKER_NAMES: tuple[str, ...] = tuple(_TRACKERS)


def tracker_class(name: str) -> Callable[..., Tracker]:
    """Return the class registered under ``name``."""
    if name not in _TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKER_NAMES)}")
    module, cls, _ = _TRACKERS[name]
    return getattr(import_module(module), cls)


def make_tracker(name: str, **kwargs: Any) -> Tracker:
    """Build the tracker registered under ``name``.

    Parameters
    ----------
    name : str
        One of :data:`TRACKER_NAMES`.
    **kwargs
        Constructor arguments; they override the registered defaults.
    """
    defaults = dict(_TRACKERS[name][2]) if name in _TRACKERS else {}
    defaults.update(kwargs)
    return tracker_class(name)(**defaults)
