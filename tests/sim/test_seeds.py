"""Seed ranges and seed-selection parsing."""

import pytest

from sim.seeds import (
    EVAL_SEEDS,
    HELD_OUT,
    SPLITS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VALIDATION_SEEDS,
    check_seeds,
    parse_seeds,
    seed_split,
    split_seeds,
)


def test_ranges_are_documented_and_disjoint():
    assert TRAIN_SEEDS == range(0, 10_000)
    assert EVAL_SEEDS == range(100_000, 101_000)
    assert TEST_SEEDS == range(200_000, 300_000)
    assert not set(TRAIN_SEEDS) & set(EVAL_SEEDS)
    assert not (set(TRAIN_SEEDS) | set(EVAL_SEEDS)) & set(TEST_SEEDS)
    assert seed_split(5) == "train"
    assert seed_split(5_500) == "validation"
    assert seed_split(100_500) == "eval"
    assert seed_split(250_000) == "test"
    assert seed_split(50_000) is None


def test_splits_partition_their_ranges():
    seeds = {split: split_seeds(split) for split in SPLITS}
    assert seeds["train"][:2] == [0, 1] and 5_000 not in seeds["train"]
    assert len(seeds["train"]) + len(seeds["validation"]) == len(TRAIN_SEEDS)
    assert seeds["validation"] == list(VALIDATION_SEEDS)
    assert seeds["test"][0] == 200_000
    for split, members in seeds.items():
        assert {seed_split(s) for s in members[:50] + members[-50:]} == {split}
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        split_seeds("dev")


@pytest.mark.parametrize(
    "seed, split", [(5_001, "validation"), (100_003, "eval"), (200_007, "test")]
)
def test_held_out_seeds_are_refused_by_name(seed, split):
    check_seeds([1, 2, 3], HELD_OUT, "collect")  # training seeds pass
    with pytest.raises(ValueError, match=f"collect: seed {seed} lies in the {split} split"):
        check_seeds([1, seed], HELD_OUT, "collect", "--allow-eval-seeds")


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
