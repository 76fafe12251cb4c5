"""Seed ranges and seed-selection parsing."""

import pytest

from sim.seeds import EVAL_SEEDS, TRAIN_SEEDS, parse_seeds, seed_split


def test_ranges_are_documented_and_disjoint():
    assert TRAIN_SEEDS == range(0, 10_000)
    assert EVAL_SEEDS == range(100_000, 101_000)
    assert not set(TRAIN_SEEDS) & set(EVAL_SEEDS)
    assert seed_split(5) == "train"
    assert seed_split(100_500) == "eval"
    assert seed_split(50_000) is None


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("100000-100002", [100000, 100001, 100002]),
        ("7", [7]),
        ("3, 1,2", [3, 1, 2]),
        (" 4 - 4 ", [4]),
    ],
)
def test_parse_valid(text, expected):
    assert parse_seeds(text) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("   ", "empty"),
        ("a", "invalid seed"),
        ("1.5", "invalid seed"),
        ("5-3", "before start"),
        ("1-2-3", "invalid seed range"),
        ("1-3,5", "cannot mix"),
        ("1,1", "duplicated"),
        ("1,,2", "invalid seed"),
        ("-3", "invalid seed"),
        ("0-2000000", "more than"),
    ],
)
def test_parse_invalid(text, message):
    with pytest.raises(ValueError, match=message):
        parse_seeds(text)


def test_parse_rejects_non_strings():
    with pytest.raises(ValueError, match="string"):
        parse_seeds(5)  # type: ignore[arg-type]
