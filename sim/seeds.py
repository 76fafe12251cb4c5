"""Seed ranges for training and evaluation, and parsing of seed selections.

The two ranges are disjoint so that no evaluation episode is ever seen during training:

- ``TRAIN_SEEDS = range(0, 10_000)``: data collection and training rollouts.
- ``EVAL_SEEDS = range(100_000, 101_000)``: closed-loop evaluation only.
- ``VALIDATION_SEEDS = range(5_000, 6_000)``: a part of the training range that the shipped
  recipe never collects (it collects 0-89), for choosing settings in closed loop (T's tracker,
  the brake tuning) without looking at the evaluation seeds.

A seed is passed to ``env.reset(seed=...)``; every scenario is deterministic given its seed.
"""

from __future__ import annotations

TRAIN_SEEDS: range = range(0, 10_000)
"""Seeds for data collection and training."""

EVAL_SEEDS: range = range(100_000, 101_000)
"""Seeds for closed-loop evaluation; disjoint from :data:`TRAIN_SEEDS`."""

VALIDATION_SEEDS: range = range(5_000, 6_000)
"""Seeds for closed-loop model selection: inside :data:`TRAIN_SEEDS`, never collected by the
shipped recipe (docs/results.md, "T's tracker")."""

MAX_SEEDS = 1_000_000
"""Largest number of seeds one selection may expand to."""


def _parse_int(token: str, text: str) -> int:
    token = token.strip()
    if not token.isdigit():
        raise ValueError(
            f"invalid seed {token!r} in {text!r}: seeds are non-negative integers, "
            "given as 'A-B' (inclusive) or 'A,B,C'"
        )
    return int(token)


def parse_seeds(text: str) -> list[int]:
    """Parse a seed selection.

    Parameters
    ----------
    text : str
        ``"A-B"`` for the inclusive range ``A, A+1, ..., B``; ``"A,B,C"`` for a list; ``"A"``
        for one seed. Whitespace around numbers is ignored.

    Returns
    -------
    list of int
        The seeds, in the order given.

    Raises
    ------
    ValueError
        On an empty selection, a non-integer or negative seed, a range whose end lies before
        its start, a range larger than :data:`MAX_SEEDS`, mixing ranges and lists, or
        duplicated seeds.

    Examples
    --------
    >>> parse_seeds("100000-100002")
    [100000, 100001, 100002]
    >>> parse_seeds("3, 1,2")
    [3, 1, 2]
    """
    if not isinstance(text, str):
        raise ValueError(f"seed selection must be a string, got {type(text).__name__}")
    body = text.strip()
    if not body:
        raise ValueError("empty seed selection: give 'A-B' (inclusive) or 'A,B,C'")
    if "-" in body:
        if "," in body:
            raise ValueError(f"cannot mix a range and a list in {text!r}")
        parts = body.split("-")
        if len(parts) != 2:
            raise ValueError(f"invalid seed range {text!r}: expected 'A-B' with A <= B")
        start, stop = (_parse_int(part, text) for part in parts)
        if stop < start:
            raise ValueError(f"invalid seed range {text!r}: end {stop} is before start {start}")
        if stop - start + 1 > MAX_SEEDS:
            raise ValueError(f"seed range {text!r} has more than {MAX_SEEDS} seeds")
        return list(range(start, stop + 1))
    seeds = [_parse_int(part, text) for part in body.split(",")]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"duplicated seeds in {text!r}")
    return seeds


def seed_split(seed: int) -> str | None:
    """Return ``"train"`` or ``"eval"`` for a seed in one of the ranges, ``None`` otherwise."""
    if seed in TRAIN_SEEDS:
        return "train"
    if seed in EVAL_SEEDS:
        return "eval"
    return None
