"""Bad input at the learned-side configurations (training, collection, model): each must raise
a ValueError or TypeError naming the offending field or value (hypothesis generates them)."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydranext.collect import CollectConfig
from learned.encoder import SceneEncoderConfig
from learned.model import ModelConfig
from learned.pi_ctrl import ControlDecoderConfig
from learned.pi_dp import DiffusionPolicyConfig
from learned.train import POSITIVE_INT_FIELDS, TrainConfig
from sim.scenarios.stock_ids import is_stock

SETTINGS = settings(max_examples=40, deadline=None)
SCENARIO = "hydranext/brake-lead-v0"
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])

POSITIVE_INTS = POSITIVE_INT_FIELDS
not_positive_int = st.one_of(
    st.integers(-100, 0), st.floats(0.5, 50.5), st.just(True), st.just("10"), st.none()
)


@SETTINGS
@given(st.sampled_from(POSITIVE_INTS), not_positive_int)
def test_train_config_counts_must_be_positive_integers(field, value):
    kwargs = {field: value}
    if field == "traj_batch_size":
        kwargs["batch_size"] = 128
    with pytest.raises(ValueError, match=field):
        TrainConfig(**kwargs)


@SETTINGS
@given(
    st.sampled_from(["warmup_steps", "seed"]),
    st.one_of(st.integers(-100, -1), st.floats(0.5, 9.5), st.just(False), st.just("0")),
)
def test_train_config_seed_and_warmup_must_be_non_negative_integers(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


@SETTINGS
@given(
    st.sampled_from(["lr", "weight_decay"]),
    st.one_of(non_finite, st.floats(-1.0, -1e-9), st.just("1e-3"), st.none()),
)
def test_train_config_rates_must_be_finite_and_non_negative(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


@SETTINGS
@given(
    st.sampled_from(["ema_decay", "val_fraction"]),
    st.one_of(non_finite, st.floats(-1.0, -1e-9), st.floats(1.0, 10.0), st.just("0.5")),
)
def test_train_config_fractions_must_lie_in_unit_interval(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


@SETTINGS
@given(st.integers(2, 512))
def test_train_config_traj_batch_may_not_exceed_the_batch(batch):
    with pytest.raises(ValueError, match=f"traj_batch_size {batch + 1} exceeds batch_size"):
        TrainConfig(batch_size=batch, traj_batch_size=batch + 1)


@SETTINGS
@given(
    st.one_of(st.text(max_size=8).filter(lambda t: t not in ("status", "all", "paper")), st.none())
)
def test_train_config_ego_status_is_a_choice(value):
    with pytest.raises(ValueError, match="ego_status"):
        TrainConfig(ego_status=value)


@SETTINGS
@given(
    st.one_of(
        st.just(()),
        st.permutations(["no_collision", "lane_keeping"]).filter(lambda m: m[0] != "no_collision"),
        st.lists(st.sampled_from(["speed", "ttc", "comfort"]), min_size=1, max_size=3),
    )
)
def test_train_config_metrics_are_known_heads_in_order(metrics):
    with pytest.raises(ValueError, match="metrics"):
        TrainConfig(metrics=tuple(metrics))


def test_train_config_takes_the_legacy_heads():
    assert TrainConfig(metrics=["no_collision", "lane_keeping", "progress"]).metrics == (
        "no_collision",
        "lane_keeping",
        "progress",
    )


# ----------------------------------------------------------------------------- collection
@SETTINGS
@given(st.one_of(st.integers(-1000, -1), st.floats(0.5, 9.5), st.just("7"), st.just(True)))
def test_collect_config_seeds_must_be_non_negative_integers(seed):
    with pytest.raises(
        ValueError, match=re.escape(f"seeds must be non-negative integers, got {seed!r}")
    ):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1, seed))


@SETTINGS
@given(st.text(min_size=1, max_size=20).filter(lambda s: "/" not in s and not is_stock(s)))
def test_collect_config_names_an_unknown_scenario(name):
    # hypothesis also draws string constants from the code under test: "merge-v0" is a known id
    with pytest.raises(ValueError, match=re.escape(f"unknown scenario {name!r}")):
        CollectConfig(scenarios=(SCENARIO, name), seeds=(1,))


@SETTINGS
@given(st.sampled_from(["scenarios", "seeds"]), st.sampled_from(["abc", 5, None]))
def test_collect_config_wants_sequences(field, value):
    kwargs = {"scenarios": (SCENARIO,), "seeds": (1,), field: value}
    with pytest.raises(ValueError, match=field):
        CollectConfig(**kwargs)


@SETTINGS
@given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz-", min_size=1, max_size=12))
def test_collect_config_names_an_unknown_policy(policy):
    if policy in ("idm", "expert") or policy.startswith("lane-"):
        return
    with pytest.raises(ValueError, match=re.escape(f"'{policy}'")):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1,), policy=policy)


@SETTINGS
@given(st.sampled_from(["sample_every", "shard_episodes"]), not_positive_int)
def test_collect_config_counts_must_be_positive(field, value):
    with pytest.raises(ValueError, match=field):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1,), **{field: value})


# ----------------------------------------------------------------------------- model
@SETTINGS
@given(st.sampled_from([16, 32, 48, 128]), st.sampled_from(["encoder", "traj", "ctrl", "dp"]))
def test_model_config_parts_must_share_d_model(width, part):
    base = ModelConfig.sized(d_model=64)
    kind = type(getattr(base, part))
    with pytest.raises(ValueError, match="d_model"):
        ModelConfig(**{**base.__dict__, part: kind(d_model=width)})


@SETTINGS
@given(st.sampled_from(["d_model", "vocab_size"]), st.integers(-64, 0))
def test_model_config_sizes_must_be_positive(field, value):
    with pytest.raises(ValueError, match=field):
        ModelConfig.sized(**{field: value})


@SETTINGS
@given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz", min_size=1, max_size=10))
def test_model_config_from_json_names_unknown_keys(key):
    if key in ("encoder", "traj", "ctrl", "dp") or key in SceneEncoderConfig.__dataclass_fields__:
        return
    with pytest.raises(ValueError, match=re.escape(repr(key))):
        ModelConfig.from_json({key: {}})
    with pytest.raises(ValueError, match=f"encoder.*{key}"):
        ModelConfig.from_json({"encoder": {key: 1}})


@SETTINGS
@given(st.one_of(non_finite, st.floats(-1.0, -1e-9), st.floats(1.0, 5.0)))
def test_encoder_dropout_must_lie_in_unit_interval(dropout):
    with pytest.raises(ValueError, match="dropout"):
        SceneEncoderConfig(dropout=dropout)


@SETTINGS
@given(st.integers(1, 200), st.integers(1, 16))
def test_heads_must_divide_d_model(d_model, heads):
    if d_model % heads == 0:
        return
    with pytest.raises(ValueError, match="heads"):
        SceneEncoderConfig(d_model=d_model, heads=heads)


@SETTINGS
@given(
    st.sampled_from(["num_proposals", "inference_steps", "horizon"]),
    st.one_of(st.integers(-10, 0), st.floats(0.5, 5.5)),
)
def test_diffusion_counts_must_be_positive(field, value):
    with pytest.raises(ValueError, match=field):
        DiffusionPolicyConfig(**{field: value})


@SETTINGS
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=6, unique=True))
def test_control_bins_must_increase(bins):
    descending = tuple(sorted(bins, reverse=True))
    with pytest.raises(ValueError, match="throttle_bins"):
        ControlDecoderConfig(throttle_bins=descending)
