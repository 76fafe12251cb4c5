"""The tuning file of the hydranext policy: loading, validation, and its effect on the planner."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from learned.checkpoint import DEFAULT_CHECKPOINT
from learned.dataset import observation_batch
from planner.hydranext import HydraNeXtConfig
from planner.registry import make_policy, parse_policy_name, policy_version
from planner.tuning import (
    DEFAULT_TUNING_FILE,
    TUNING_ENV,
    Tuning,
    load_tuning,
    tuning_path,
    write_tuning,
)


@pytest.fixture(autouse=True)
def _shipped_files(monkeypatch):
    monkeypatch.delenv(TUNING_ENV, raising=False)


def _file(tmp_path, content) -> str:
    path = tmp_path / "tuning.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(path)


def test_shipped_file_holds_the_defaults():
    tuning = load_tuning()
    assert tuning_path() == DEFAULT_TUNING_FILE
    assert (tuning.tau, tuning.brake_threshold) == (2, None)
    assert tuning.note  # says where the values come from


def test_shipped_file_is_package_data():
    tomllib = pytest.importorskip("tomllib")
    pyproject = DEFAULT_TUNING_FILE.parents[1] / "pyproject.toml"
    data = tomllib.loads(pyproject.read_text())
    assert DEFAULT_TUNING_FILE.name in data["tool"]["setuptools"]["package-data"]["planner"]


def test_write_then_load_round_trips(tmp_path):
    tuning = Tuning(tau=3, brake_threshold=0.45, note="sweep")
    path = write_tuning(tuning, tmp_path / "sub" / "tuning.json")
    assert load_tuning(path) == tuning
    assert json.loads(path.read_text()) == {"tau": 3, "brake_threshold": 0.45, "note": "sweep"}
    assert list(path.parent.iterdir()) == [path]  # no temporary file left behind


def test_environment_variable_selects_a_file_and_an_argument_wins(tmp_path, monkeypatch):
    env_file = _file(tmp_path, {"tau": 4, "brake_threshold": 0.3})
    monkeypatch.setenv(TUNING_ENV, env_file)
    assert load_tuning() == Tuning(4, 0.3)
    assert load_tuning(DEFAULT_TUNING_FILE).tau == 2


@pytest.mark.parametrize(
    "content, match",
    [
        ({"tau": 0}, r"tau must lie in \[1, 4\] \(the number of candidates\), got 0"),
        ({"tau": 5}, "got 5"),
        ({"tau": 2.0}, "tau must be an integer, got 2.0"),
        ({"tau": True}, "got True"),
        ({"tau": "2"}, "got '2'"),
        ({"brake_threshold": 0}, r"brake_threshold must lie in \(0, 1\), got 0"),
        ({"brake_threshold": 1.0}, "got 1.0"),
        ({"brake_threshold": "0.5"}, "brake_threshold must be a number or None, got '0.5'"),
        ({"brake_threshold": False}, "got False"),
        ({"brake": 0.5}, r"unknown keys \['brake'\]"),
        ([2, None], "must hold a JSON object"),
        ("{tau: 2", "not valid JSON"),
    ],
)
def test_bad_files_are_named(tmp_path, content, match):
    path = _file(tmp_path, content)
    with pytest.raises(ValueError, match=match) as info:
        load_tuning(path)
    assert path in str(info.value)


def test_non_finite_threshold_is_rejected():
    with pytest.raises(ValueError, match="nan"):
        Tuning(brake_threshold=math.nan)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="cannot read tuning file .*nowhere.json"):
        load_tuning(tmp_path / "nowhere.json")


def test_named_policy_reads_the_file_and_variants_override_it(tmp_path, monkeypatch):
    plain = make_policy("hydranext")
    assert plain.refinement.tau == 2 and plain.config.brake_threshold is None
    monkeypatch.setenv(TUNING_ENV, _file(tmp_path, {"tau": 3, "brake_threshold": 0.45}))
    tuned = make_policy("hydranext")
    assert (tuned.refinement.tau, tuned.config.brake_threshold) == (3, 0.45)
    partly = make_policy("hydranext@tau=1")
    assert (partly.refinement.tau, partly.config.brake_threshold) == (1, 0.45)
    both = make_policy("hydranext@tau=4,brake=0.7")
    assert (both.refinement.tau, both.config.brake_threshold) == (4, 0.7)
    # other policies ignore the file
    assert make_policy("traj+ctrl").refinement.tau == 1


def test_brake_variant_is_parsed_and_checked():
    assert parse_policy_name("hydranext@tau=2,brake=0.45") == (
        "hydranext",
        {"tau": 2, "brake": 0.45},
    )
    with pytest.raises(ValueError, match="bad value for 'brake'.*'x'"):
        parse_policy_name("hydranext@brake=x")
    with pytest.raises(ValueError, match=r"'brake'.*'1.5' \(brake_threshold must lie in \(0, 1\)"):
        parse_policy_name("hydranext@brake=1.5")


def test_policy_version_follows_the_tuning(tmp_path, monkeypatch):
    sha = json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())["weights_sha256"]
    base = policy_version("traj+pid")  # the checkpoint's hashes
    assert base.startswith(sha)
    shipped = policy_version("hydranext")
    assert shipped == f"{base}+config-{HydraNeXtConfig().version()}"
    monkeypatch.setenv(TUNING_ENV, _file(tmp_path, {"tau": 3, "brake_threshold": 0.45}))
    tuned = policy_version("hydranext")
    assert tuned.startswith(base) and tuned != shipped
    assert policy_version("hydranext@tau=3,brake=0.45") == tuned
    assert policy_version("hydranext@tau=2,brake=0.45") != tuned
    assert policy_version("traj+pid") == base


def _observation():
    from sim.observation import ObservationBuilder
    from sim.scenarios import make_env

    env = make_env("hydranext/brake-lead-v0")
    try:
        env.reset(seed=100_000)
        core = env.unwrapped
        return ObservationBuilder().build(core.road, core.ego, core.route)
    finally:
        env.close()


@pytest.mark.parametrize("threshold", [0.02, 0.5, 0.98])
def test_brake_threshold_decides_pi_ctrl_brake_without_changing_the_model(threshold):
    torch.set_num_threads(1)
    policy = make_policy(f"hydranext@brake={threshold}")
    model = policy.model
    calibrated = model.pi_ctrl.cfg.brake_threshold
    with torch.inference_mode():
        scene = model.encoder(observation_batch(_observation()))
        brake_prob = model.pi_ctrl.decode(model.pi_ctrl(*scene))["brake_prob"][0].numpy()
        controls = policy._controls(scene)
    np.testing.assert_array_equal(controls[:, 0], (brake_prob > threshold).astype(float))
    assert (controls[controls[:, 0] == 1, 1] == 0).all()  # no throttle while braking
    assert model.pi_ctrl.cfg.brake_threshold == calibrated  # the shared model is untouched
