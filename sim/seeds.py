"""Seed ranges by use, and parsing of seed selections.

Seeds are split by use, so that no decision looks at the episodes it is judged on:

- ``train``: ``TRAIN_SEEDS = range(0, 10_000)`` without the validation seeds: data collection
  and training rollouts;
- ``validation``: ``VALIDATION_SEEDS = range(5_000, 6_000)``: never collected; choosing
  settings in closed loop (T's tracker, the brake tuning, the guard);
- ``eval``: ``EVAL_SEEDS = range(100_000, 101_000)``: the development table;
- ``test``: ``TEST_SEEDS = range(200_000, 300_000)``: the published table only; no decision
  ever looks at it.

:func:`seed_split` names a seed's split and :func:`check_seeds` is the guard the commands use
(collection refuses held-out seeds, calibration and tuning refuse evaluation and test seeds).
A seed is passed to ``env.reset(seed=...)``; every scenario is deterministic given its seed.
"""

from __future__ import annotations

TRAIN_SEEDS: range = range(0, 10_000)
"""Seeds for data collection and training."""

EVAL_SEEDS: range = range(100_000, 101_000)
"""Seeds for closed-loop evaluation; disjoint from :data:`TRAIN_SEEDS`."""

VALIDATION_SEEDS: range = range(5_000, 6_000)
"""Seeds for closed-loop model selection: inside :data:`TRAIN_SEEDS`, never collected (the
collection refuses them)."""

TEST_SEEDS: range = range(200_000, 300_000)
"""Seeds for the published table only; disjoint from every other range."""

SPLITS: tuple[str, ...] = ("train", "validation", "eval", "test")
"""The names of the splits, as ``--split`` takes them."""

HELD_OUT: tuple[str, ...] = ("validation", "eval", "test")
"""Splits no collection or training may hold."""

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
    """Return the split of ``seed`` (one of :data:`SPLITS`), or ``None`` outside every range."""
    if seed in VALIDATION_SEEDS:
        return "validation"
    if seed in TRAIN_SEEDS:
        return "train"
    if seed in EVAL_SEEDS:
        return "eval"
    if seed in TEST_SEEDS:
        return "test"
    return None


def split_seeds(split: str) -> list[int]:
    """Return the seeds of ``split`` in increasing order.

    Raises
    ------
    ValueError
        For an unknown split name.
    """
    if split == "train":
        return [s for s in TRAIN_SEEDS if s not in VALIDATION_SEEDS]
    ranges = {"validation": VALIDATION_SEEDS, "eval": EVAL_SEEDS, "test": TEST_SEEDS}
    if split not in ranges:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return list(ranges[split])


def check_seeds(seeds, refused: tuple[str, ...], what: str, override: str | None = None) -> None:
    """Raise unless no seed of ``seeds`` lies in one of the ``refused`` splits.

    Parameters
    ----------
    seeds : iterable of int
        The seeds to check.
    refused : tuple of str
        Splits (:data:`SPLITS`) that ``what`` may not use.
    what : str
        What is being refused, for the message (``"hydranext collect"``).
    override : str, optional
        The flag that allows it anyway, named in the message.

    Raises
    ------
    ValueError
        Naming the first offending seed, its split, and how many seeds are refused.
    """
    bad = [(int(s), seed_split(int(s))) for s in seeds if seed_split(int(s)) in refused]
    if bad:
        seed, split = bad[0]
        hint = f"; pass {override} to allow it (recorded with the outputs)" if override else ""
        raise ValueError(
            f"{what}: seed {seed} lies in the {split} split ({len(bad)} such seeds); "
            f"{what} may not use {', '.join(refused)} seeds{hint}"
        )
