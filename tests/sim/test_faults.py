"""Fault injection (sim/faults.py): noise statistics, seeding, drops, delay, the EKF, wiring.

Statistical tolerances are stated next to each check; every draw is seeded, so the tests are
deterministic. Closed-loop checks use cheap policies (lane-pid, idm, a scripted recorder) on
episodes cut to a few seconds.
"""

from __future__ import annotations

import functools
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

import hydranext.evaluate
import hydranext.jobs
import sim.runner
import sim.scenarios
from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from hydranext.cli import main
from hydranext.evaluate import evaluate
from hydranext.jobs import Job, load_cached_record
from planner.registry import make_policy
from sim.faults import FaultConfig, FaultInjector, parse_fault_settings
from sim.policy import Policy, PolicyOutput
from sim.runner import run_episode
from sim.seeds import EVAL_SEEDS

SCENARIO = "hydranext/brake-lead-v0"
SEED = EVAL_SEEDS[0]
SIGMA = np.array([0.5, 0.5, 0.02, 0.5])  # the defaults: x, y [m], heading [rad], speed [m/s]


@pytest.fixture
def short_episodes(monkeypatch):
    """Cut run_episode's environments to 3 s."""
    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=3.0)
    )


class StubBuilder:
    """Stands in for ObservationBuilder: returns what it was asked to build."""

    def build(self, road, ego, route=None, time=0.0, dt=0.1, *, ego_state=None, agent_sensor=None):
        return SimpleNamespace(ego_state=np.array(ego_state), time=time, dt=dt)


def stub_ego(state):
    return SimpleNamespace(position=np.array(state[:2]), heading=state[2], speed=state[3])


class Scripted(Policy):
    """A policy that outputs a known, step-varying control and keeps what it returned."""

    name = "scripted"

    def reset(self, context):
        self.outputs, self.observations = [], []

    def act(self, observation, context):
        k = len(self.outputs)
        control = Control(0, 0.3 + 0.2 * math.sin(0.7 * k), 0.05 * math.sin(0.3 * k))
        self.outputs.append(control.as_array())
        self.observations.append(observation)
        return PolicyOutput(control)


# ----------------------------------------------------------------------------- config
def test_defaults_are_the_issue_values():
    cfg = FaultConfig.from_name("all")
    assert (cfg.noise, cfg.drop, cfg.delay, cfg.ekf) == (True, True, True, False)
    assert (cfg.position_std, cfg.speed_std, cfg.heading_std) == (0.5, 0.5, 0.02)
    assert (cfg.drop_rate, cfg.delay_s, cfg.delay_steps) == (0.1, 0.1, 1)
    assert FaultConfig.from_name("noise+delay", ekf=True).label == "noise+delay+ekf"
    assert FaultConfig.from_name("all+ekf") == FaultConfig.from_name("all", ekf=True)
    assert not FaultConfig().active and FaultConfig.from_name("drop").label == "drop"


@pytest.mark.parametrize(
    ("build", "named"),
    [
        (lambda: FaultConfig.from_name("jitter"), "'jitter'"),
        (lambda: FaultConfig.from_name("noise+"), r"'noise\+'"),
        (lambda: FaultConfig(noise=True, position_std=-0.1), "position_std.*-0.1"),
        (lambda: FaultConfig(speed_std=float("nan")), "speed_std.*nan"),
        (lambda: FaultConfig(heading_std=-1e-3), "heading_std.*-0.001"),
        (lambda: FaultConfig(drop=True, drop_rate=1.0), "drop_rate.*1.0"),
        (lambda: FaultConfig(drop_rate=-0.2), "drop_rate.*-0.2"),
        (lambda: FaultConfig(delay=True, delay_s=0.15), "delay_s.*0.15"),
        (lambda: FaultConfig(delay_s=-0.1), "delay_s.*-0.1"),
        (lambda: FaultConfig(ego_process_std=(0.1, 0.1)), r"ego_process_std.*\(0.1, 0.1\)"),
        (lambda: FaultConfig(ego_process_std=(0.1, -0.1, 0, 0)), "ego_process_std.*-0.1"),
        (lambda: FaultConfig(agent_accel_std=0.0), "agent_accel_std.*0.0"),
        (lambda: parse_fault_settings("none,warp"), "'warp'"),
        (lambda: parse_fault_settings(" , "), "empty fault selection"),
        (lambda: parse_fault_settings("noise", ekf="maybe"), "'maybe'"),
        (lambda: parse_fault_settings("noise,noise"), "duplicated fault setting 'noise'"),
    ],
)
def test_bad_fault_settings_raise_naming_the_value(build, named):
    with pytest.raises(ValueError, match=named):
        build()


def test_non_bool_switch_is_a_type_error():
    with pytest.raises(TypeError, match="noise.*'yes'"):
        FaultConfig(noise="yes")
    with pytest.raises(TypeError, match="ekf_agents.*1"):
        FaultConfig(ekf_agents=1)
    with pytest.raises(TypeError, match="ego_process_std.*'a'"):
        FaultConfig(ego_process_std=(0.1, 0.1, "a", 0))


def test_config_record_round_trips_through_json():
    cfg = FaultConfig.from_name("noise+ekf", ego_process_std=[0.01, 0.01, 0.002, 0.03])
    assert cfg.ego_process_std == (0.01, 0.01, 0.002, 0.03)
    record = cfg.to_dict()
    assert json.loads(json.dumps(record)) == record  # the episode cache compares these


def test_parse_settings_expands_the_ekf_only_where_there_is_noise():
    settings = parse_fault_settings("none,noise,drop,delay,all", ekf="both")
    labels = [s.label if s is not None else "none" for s in settings]
    assert labels == ["none", "noise", "noise+ekf", "drop", "delay", "all", "all+ekf"]
    assert settings[0] is None
    on = parse_fault_settings("noise,delay", ekf="on")
    assert [s.label for s in on] == ["noise+ekf", "delay"]


# ----------------------------------------------------------------------------- noise
def test_noise_statistics_match_the_sigmas():
    injector = FaultInjector(FaultConfig(noise=True), seed=11)
    truth = np.array([100.0, 4.0, 0.3, 20.0])
    n = 20_000
    draws = np.array([injector.measure(truth) for _ in range(n)]) - truth
    # standard error of a sample std is sigma / sqrt(2n) = 0.5 %: allow 3 %
    np.testing.assert_allclose(draws.std(axis=0), SIGMA, rtol=0.03)
    # means zero within 4 standard errors; components uncorrelated (|r| < 0.03)
    assert np.all(np.abs(draws.mean(axis=0)) < 4 * SIGMA / math.sqrt(n))
    corr = np.corrcoef(draws.T)
    assert np.abs(corr - np.eye(4)).max() < 0.03
    agents = injector.measure_agents(np.tile(truth, (n, 1))) - truth
    np.testing.assert_allclose(agents.std(axis=0), SIGMA, rtol=0.03)


def test_same_seed_same_noise_other_seed_other_noise():
    cfg = FaultConfig(noise=True)
    truth = np.zeros(4)

    def draws(seed):
        injector = FaultInjector(cfg, seed)
        return np.array([injector.measure(truth) for _ in range(50)])

    np.testing.assert_array_equal(draws(5), draws(5))
    assert not np.array_equal(draws(5), draws(6))
    assert np.array_equal(FaultInjector(FaultConfig(), 5).measure(truth), truth)  # noise off


def test_noisy_observation_is_built_at_the_noisy_pose(short_episodes):
    noisy = run_episode(make_policy("lane-pid"), SCENARIO, SEED, faults=FaultConfig(noise=True))
    clean = run_episode(make_policy("lane-pid"), SCENARIO, SEED)
    assert not np.array_equal(noisy.trace.controls, clean.trace.controls)
    (summary,) = [e["faults"] for e in noisy.trace.events if "faults" in e]
    # 30 steps: the RMS error of what the policy saw is the sigma within 40 %
    assert summary["ego_position_error_rms"] == pytest.approx(math.hypot(0.5, 0.5), rel=0.4)
    assert summary["ego_speed_error_rms"] == pytest.approx(0.5, rel=0.4)


# ----------------------------------------------------------------------------- drops
def test_drop_rate_and_redelivery():
    injector = FaultInjector(FaultConfig(drop=True), seed=3)
    builder, ego = StubBuilder(), stub_ego([0.0, 0.0, 0.0, 10.0])
    n = 5000
    seen = [injector.observe(builder, None, ego, None, 0.1 * k, k) for k in range(n)]
    dropped = [k for k in range(1, n) if seen[k] is seen[k - 1]]
    # binomial: standard error sqrt(0.09 / 5000) = 0.42 %; allow 1.5 %
    assert abs(len(dropped) / n - 0.1) < 0.015
    assert injector.dropped == len(dropped)
    events = injector.pop_events()
    assert [e["step"] for e in events] == dropped and injector.pop_events() == []
    # after a drop the builder is told the time since the last delivered observation
    k = next(k for k in range(1, n - 1) if k in dropped and k + 1 not in dropped)
    assert seen[k + 1].dt == pytest.approx(seen[k + 1].time - seen[k].time)


def test_dropped_observation_is_predict_only_with_the_ekf():
    cfg = FaultConfig(noise=True, drop=True, drop_rate=0.999, ekf=True)
    injector = FaultInjector(cfg, seed=0)
    builder, model = StubBuilder(), KinematicBicycle(VehicleParams.highway_env())
    first = injector.observe(builder, None, stub_ego([0.0, 0.0, 0.0, 15.0]), None, 0.0, 0)
    state = first.ego_state.copy()
    for k in range(1, 6):
        injector.applied(0.5, 0.01)
        state = model.step(state, 0.5, 0.01, 0.1)
        assert injector.observe(builder, None, stub_ego(state), None, 0.1 * k, k) is first
    assert injector.dropped == 5
    np.testing.assert_allclose(injector.estimator.state, state, rtol=1e-12)


def test_closed_loop_drops_are_recorded(short_episodes):
    policy = Scripted()
    result = run_episode(policy, SCENARIO, SEED, faults=FaultConfig(drop=True))
    drops = [e["step"] for e in result.trace.events if e.get("fault") == "observation dropped"]
    assert drops, "30 steps at 10 % should drop some (seeded: it does)"
    for k in drops:
        assert policy.observations[k] is policy.observations[k - 1]
    (summary,) = [e["faults"] for e in result.trace.events if "faults" in e]
    assert summary["dropped_observations"] == len(drops)
    assert summary["setting"] == "drop" and summary["steps"] == result.trace.controls.shape[0]


# ----------------------------------------------------------------------------- delay
def test_delay_applies_the_previous_step_control(short_episodes):
    policy = Scripted()
    result = run_episode(policy, SCENARIO, SEED, faults=FaultConfig(delay=True))
    applied, outputs = result.trace.controls, np.array(policy.outputs)
    assert applied.shape == outputs.shape and applied.shape[0] >= 20
    np.testing.assert_array_equal(applied[1:], outputs[:-1])
    # the first step holds speed and lane: zero acceleration, wheels straight
    amap = ActuationMap(VehicleParams.highway_env())
    v0 = result.trace.states[0, 3]
    np.testing.assert_allclose(applied[0], amap.to_control_tuple(0.0, 0.0, v0), atol=1e-12)
    assert {"step": 0, "fault": "delay: safe control (zero accel, straight)"} in (
        result.trace.events
    )
    undelayed = run_episode(Scripted(), SCENARIO, SEED)
    np.testing.assert_array_equal(undelayed.trace.controls, outputs)


# ----------------------------------------------------------------------------- EKF
def test_ekf_error_is_below_the_measurement_noise_on_a_straight_drive():
    model = KinematicBicycle(VehicleParams.highway_env())
    builder = StubBuilder()
    runs = {}
    for ekf in (False, True):
        injector = FaultInjector(FaultConfig(noise=True, ekf=ekf), seed=21)
        state, errors = np.array([0.0, 4.0, 0.0, 22.0]), []
        for k in range(300):
            seen = injector.observe(builder, None, stub_ego(state), None, 0.1 * k, k).ego_state
            errors.append(seen - state)
            injector.applied(0.0, 0.0)
            state = model.step(state, 0.0, 0.0, 0.1)
        err = np.array(errors[20:])  # after the filter has settled
        runs[ekf] = (
            math.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)),
            np.sqrt(np.mean(err**2, 0)),
        )
    raw_pos, raw = runs[False]
    ekf_pos, ekf = runs[True]
    assert raw_pos == pytest.approx(math.hypot(0.5, 0.5), rel=0.1)  # the raw noise itself
    # measured: position 0.22 m vs 0.73 m, heading 0.0095 vs 0.019 rad, speed 0.13 vs 0.51 m/s
    # (the EKF's default yaw process noise, 0.01 rad a step, limits the heading gain)
    assert ekf_pos < 0.4 * raw_pos
    assert ekf[2] < 0.6 * raw[2] and ekf[3] < 0.4 * raw[3]


def test_ekf_in_closed_loop_sees_a_smaller_error(short_episodes):
    errors = {}
    for ekf in (False, True):
        result = run_episode(
            make_policy("lane-pid"), SCENARIO, SEED, faults=FaultConfig(noise=True, ekf=ekf)
        )
        (summary,) = [e["faults"] for e in result.trace.events if "faults" in e]
        errors[ekf] = summary["ego_position_error_rms"], summary["ego_speed_error_rms"]
    assert errors[True][0] < 0.6 * errors[False][0]
    assert errors[True][1] < 0.6 * errors[False][1]


def test_agent_tracks_in_closed_loop_see_a_smaller_agent_error(short_episodes):
    errors = {}
    for name, cfg in {
        "raw": FaultConfig(noise=True),
        "ego ekf only": FaultConfig(noise=True, ekf=True, ekf_agents=False),
        "tracked": FaultConfig(noise=True, ekf=True),
    }.items():
        result = run_episode(make_policy("idm"), SCENARIO, SEED, faults=cfg)
        (summary,) = [e["faults"] for e in result.trace.events if "faults" in e]
        errors[name] = summary["agent_position_error_rms"], summary["agent_speed_error_rms"]
    # untracked agents are seen with the raw noise (sqrt(2) * 0.5 m, 0.5 m/s) within 30 %
    for name in ("raw", "ego ekf only"):
        assert errors[name][0] == pytest.approx(math.hypot(0.5, 0.5), rel=0.3)
        assert errors[name][1] == pytest.approx(0.5, rel=0.3)
    # 30 steps, tracks start at their first measurement: the position error is well below the
    # raw noise (0.28 against 0.68 m measured). Not the speed: in the first seconds of this
    # scenario the traffic brakes harder than the tracks' 2 m/s^2 of unknown acceleration and
    # their speed lags (0.63 against 0.47 m/s measured; 0.36 against 0.50 over the whole
    # episode). Constant-speed tracks are checked in tests/controllers/test_estimation.py.
    assert errors["tracked"][0] < 0.6 * errors["raw"][0]


# ----------------------------------------------------------------------------- wiring
def test_no_faults_is_the_plain_runner(short_episodes):
    plain = run_episode(make_policy("lane-pid"), SCENARIO, SEED)
    explicit = run_episode(make_policy("lane-pid"), SCENARIO, SEED, faults=None)
    inactive = run_episode(make_policy("lane-pid"), SCENARIO, SEED, faults=FaultConfig())
    for other in (explicit, inactive):
        np.testing.assert_array_equal(other.trace.states, plain.trace.states)
        np.testing.assert_array_equal(other.trace.controls, plain.trace.controls)
    assert plain.trace.events == explicit.trace.events == []
    # the injector path with nothing switched on only adds its summary
    assert [e["faults"]["setting"] for e in inactive.trace.events] == ["none"]


def test_same_seed_same_faulted_episode(short_episodes):
    cfg = FaultConfig.from_name("all", ekf=True)
    a, b = (run_episode(make_policy("lane-pid"), SCENARIO, SEED, faults=cfg) for _ in range(2))
    np.testing.assert_array_equal(a.trace.states, b.trace.states)
    np.testing.assert_array_equal(a.trace.controls, b.trace.controls)
    assert a.trace.events == b.trace.events


def test_fault_setting_is_part_of_the_cache_key(tmp_path):
    from hydranext.jobs import RECORD_KEYS

    noise = FaultConfig.from_name("noise")
    assert Job("idm", "s", 1).key == "s__1"
    assert Job("idm", "s", 1, faults=noise).key == "s__1__noise"
    record = {key: 0 for key in RECORD_KEYS}
    record.update(
        policy="idm",
        scenario_id="s",
        seed=1,
        policy_version="",
        code_version="",
        faults=noise.to_dict(),
    )
    path = tmp_path / "r.json"
    path.write_text(json.dumps(record))
    assert load_cached_record(path, Job("idm", "s", 1, faults=noise)) is not None
    assert load_cached_record(path, Job("idm", "s", 1)) is None
    assert (
        load_cached_record(path, Job("idm", "s", 1, faults=FaultConfig.from_name("drop"))) is None
    )


def test_faulted_evaluation_is_the_same_for_one_and_two_workers(tmp_path):
    """Determinism of faulted runs across worker counts: episodes.json byte for byte, and
    results.json apart from the wall-clock ``latency_ms``. Full-length episodes: a patched
    time limit would not reach the spawned workers."""
    cfg = FaultConfig.from_name("all", ekf=True)
    args = (["idm", "lane-pid"], ["hydranext/overtake-slow-v0"], [SEED], None)
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        evaluate(*args, str(out), workers=workers, show_progress=False, faults=cfg)
        outs.append(out)
    a, b = (json.loads((o / "results.json").read_text()) for o in outs)
    for res in (a, b):
        for policy in res["policies"].values():
            policy.pop("latency_ms")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert a["config"]["faults"] == cfg.to_dict()
    assert (outs[0] / "episodes.json").read_bytes() == (outs[1] / "episodes.json").read_bytes()
    episodes = json.loads((outs[0] / "episodes.json").read_text())
    assert all(e["faults"]["label"] == "all+ekf" for e in episodes)
    assert all(any("faults" in ev for ev in e["events"]) for e in episodes)


def test_cli_runs_every_setting_and_writes_the_summary(tmp_path, capsys):
    out = tmp_path / "eval"
    # lane-pid crashes early on this scenario: short episodes
    argv = ["eval", "--policy", "lane-pid", "--scenarios", "overtake-slow-v0"]
    argv += ["--seeds", str(SEED), "--faults", "none,noise", "--ekf", "both", "--out", str(out)]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    faults = results["faults"]
    assert faults["settings"] == ["none", "noise", "noise+ekf"]
    assert faults["configs"]["none"] is None and faults["configs"]["noise+ekf"]["ekf"] is True
    assert set(faults["driving_score"]["lane-pid"]) == {"none", "noise", "noise+ekf"}
    assert faults["ds_loss"]["lane-pid"]["none"] == 0.0
    for label in ("none", "noise", "noise+ekf"):
        sub = json.loads((out / label / "results.json").read_text())
        assert (
            sub["policies"]["lane-pid"]["driving_score"]
            == faults["driving_score"]["lane-pid"][label]
        )
        assert ("faults" in sub["config"]) == (label != "none")
    stdout = capsys.readouterr().out
    assert "| policy | none | noise | noise+ekf |" in stdout
    assert stdout.count("| lane-pid |") == 4  # three settings and the summary
    assert "| policy | none | noise | noise+ekf |" in (out / "report.md").read_text()


@pytest.mark.parametrize(
    ("args", "named"), [(["--faults", "none,lag"], "'lag'"), (["--faults", ","], "empty")]
)
def test_cli_bad_faults_exit_2(args, named, tmp_path, capsys, monkeypatch):
    def must_not_run(*a, **k):
        raise AssertionError("run_episode called for invalid arguments")

    monkeypatch.setattr(hydranext.jobs, "run_episode", must_not_run)
    out = tmp_path / "out"
    assert main(["eval", "--policy", "idm", "--out", str(out), *args]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()
