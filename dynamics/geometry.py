"""Oriented-box overlap (separating-axis test), shared by the collision labels and the guard."""

from __future__ import annotations

from typing import Any


def boxes_overlap(
    dx: Any,
    dy: Any,
    c1: Any,
    s1: Any,
    l1: Any,
    w1: Any,
    c2: Any,
    s2: Any,
    l2: Any,
    w2: Any,
) -> Any:
    """Return whether oriented boxes overlap, elementwise; numpy arrays or torch tensors.

    Strict: boxes that only touch do not overlap.

    Parameters
    ----------
    dx, dy
        Centre of box 2 minus centre of box 1.
    c1, s1, c2, s2
        Cosine and sine of each box's heading (its long axis).
    l1, w1, l2, w2
        Half length and half width of each box.

    Returns
    -------
    Boolean array or tensor, the broadcast shape of the inputs.
    """
    cd = abs(c1 * c2 + s1 * s2)  # |cos(yaw2 - yaw1)|
    sd = abs(s1 * c2 - c1 * s2)  # |sin(yaw2 - yaw1)|
    ok = abs(dx * c1 + dy * s1) < l1 + l2 * cd + w2 * sd
    ok &= abs(dy * c1 - dx * s1) < w1 + l2 * sd + w2 * cd
    ok &= abs(dx * c2 + dy * s2) < l2 + l1 * cd + w1 * sd
    ok &= abs(dy * c2 - dx * s2) < w2 + l1 * sd + w1 * cd
    return ok
