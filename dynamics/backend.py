"""Array-library namespaces so that the vehicle equations are written once.

Each namespace offers the handful of operations the equations use. ``numpy`` and ``torch``
arrays carry any leading batch axes with the state or input on the last axis; CasADi
expressions are column vectors.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np


def _torch():
    import torch

    return torch


NUMPY = SimpleNamespace(
    name="numpy",
    sin=np.sin,
    cos=np.cos,
    tan=np.tan,
    atan=np.arctan,
    where=np.where,
    minimum=np.minimum,
    maximum=np.maximum,
    stack_last=lambda parts: np.stack(parts, axis=-1),
    get=lambda arr, i: arr[..., i],
)

CASADI = SimpleNamespace(
    name="casadi",
    sin=ca.sin,
    cos=ca.cos,
    tan=ca.tan,
    atan=ca.atan,
    where=ca.if_else,
    minimum=ca.fmin,
    maximum=ca.fmax,
    stack_last=lambda parts: ca.vertcat(*parts),
    get=lambda arr, i: arr[i],
)


def _torch_namespace() -> SimpleNamespace:
    torch = _torch()
    return SimpleNamespace(
        name="torch",
        sin=torch.sin,
        cos=torch.cos,
        tan=torch.tan,
        atan=torch.atan,
        where=torch.where,
        minimum=torch.minimum,
        maximum=torch.maximum,
        stack_last=lambda parts: torch.stack(parts, dim=-1),
        get=lambda arr, i: arr[..., i],
    )


_TORCH: SimpleNamespace | None = None


def namespace_for(value: Any) -> SimpleNamespace:
    """Return the operation namespace matching ``value``'s array library."""
    global _TORCH
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return CASADI
    module = type(value).__module__
    if module.startswith("torch"):
        if _TORCH is None:
            _TORCH = _torch_namespace()
        return _TORCH
    return NUMPY
