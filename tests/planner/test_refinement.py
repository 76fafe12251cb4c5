"""Nearest-neighbour matching and the brake-vote ensemble against direct computations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from planner.refinement import (
    CANDIDATES,
    RefinementConfig,
    ensemble,
    hold_controls,
    refine,
    rollout_batch,
)

PARAMS = VehicleParams.highway_env()
AMAP = ActuationMap(PARAMS)
BIKE = KinematicBicycle(PARAMS)
DT = 0.1


def random_controls(rng, shape, brake_p=0.2):
    out = np.zeros(shape + (3,))
    brake = rng.random(shape) < brake_p
    out[..., 0] = brake
    out[..., 1] = np.where(brake, 0.0, rng.uniform(0.0, 1.0, shape))
    out[..., 2] = rng.uniform(-0.6, 0.6, shape)
    return out


def loop_rollout(controls, speed):
    """One sequence (L, 3) step by step with KinematicBicycle.step: (L+1, 4)."""
    state = np.array([0.0, 0.0, 0.0, speed])
    states = [state]
    for c in controls:
        accel, wheel = AMAP.to_physical(c, state[3])
        state = BIKE.step(state, accel, wheel, DT)
        states.append(state)
    return np.array(states)


def direct_distance_to_traj(rollout, traj, matching):
    """Distance of one rollout (L+1, 4) to waypoints (6, 2), written out point by point."""
    if matching == "release":
        ks = [5, 10]
        targets = [traj[0], traj[1]]
    else:
        ks = list(range(1, rollout.shape[0]))
        targets = []
        for k in ks:
            t = 0.1 * k
            seg = int(np.floor(t / 0.5 + 1e-9))
            a = np.zeros(2) if seg == 0 else traj[seg - 1]
            b = traj[seg] if seg < len(traj) else traj[-1]
            w = (t - 0.5 * seg) / 0.5
            targets.append(a + w * (b - a) if seg < len(traj) else traj[-1])
    return np.mean([np.hypot(*(rollout[k, :2] - p)) for k, p in zip(ks, targets, strict=True)])


def direct_distance_to_rollout(rollout, reference, matching):
    steps = min(len(rollout), len(reference)) - 1
    ks = [5, 10] if matching == "release" else range(1, steps + 1)
    return np.mean([np.hypot(*(rollout[k, :2] - reference[k, :2])) for k in ks])


@pytest.fixture
def case():
    rng = np.random.default_rng(7)
    proposals = random_controls(rng, (12, 10))
    ctrl = random_controls(rng, (4,), brake_p=0.0)
    ctrl[:, 2] *= 0.3
    traj = np.column_stack([np.arange(1, 7) * 4.5, np.linspace(0.1, 1.5, 6)])
    pid = np.array([0.0, 0.4, 0.05])
    return traj, ctrl, proposals, pid, 9.0


def test_batched_rollout_equals_per_proposal_rollouts(case):
    traj, ctrl, proposals, pid, speed = case
    result = refine(traj, ctrl, proposals, pid, speed)
    assert result.proposal_rollouts.shape == (12, 11, 4)
    assert result.ctrl_rollout.shape == (21, 4)
    for n in range(proposals.shape[0]):
        np.testing.assert_allclose(
            result.proposal_rollouts[n], loop_rollout(proposals[n], speed), rtol=0, atol=1e-12
        )
    held = np.repeat(ctrl, 5, axis=0)
    np.testing.assert_allclose(result.ctrl_rollout, loop_rollout(held, speed), atol=1e-12)
    # and the library's own batched rollout, for groups of different lengths
    a, b = rollout_batch([proposals, hold_controls(ctrl)[None]], speed)
    ref = AMAP.rollout(BIKE, np.array([0, 0, 0, speed]), proposals, DT)
    np.testing.assert_array_equal(a, ref)
    np.testing.assert_allclose(b[0], result.ctrl_rollout, atol=0)


@pytest.mark.parametrize("speed", [0.0, 0.3, -0.5, 27.0])
def test_rollout_matches_at_low_and_negative_speed(speed):
    rng = np.random.default_rng(3)
    proposals = random_controls(rng, (5, 10), brake_p=0.5)
    (out,) = rollout_batch([proposals], speed)
    for n in range(5):
        np.testing.assert_allclose(out[n], loop_rollout(proposals[n], speed), atol=1e-12)


@pytest.mark.parametrize("matching", ["trajectory", "release"])
def test_i_and_j_are_the_argmins_of_direct_distances(case, matching):
    traj, ctrl, proposals, pid, speed = case
    result = refine(traj, ctrl, proposals, pid, speed, RefinementConfig(matching=matching))
    held = loop_rollout(np.repeat(ctrl, 5, axis=0), speed)
    d_traj, d_ctrl = [], []
    for n in range(proposals.shape[0]):
        rollout = loop_rollout(proposals[n], speed)
        d_traj.append(direct_distance_to_traj(rollout, traj, matching))
        d_ctrl.append(direct_distance_to_rollout(rollout, held, matching))
    np.testing.assert_allclose(result.distances_to_T, d_traj, atol=1e-10)
    np.testing.assert_allclose(result.distances_to_ctrl, d_ctrl, atol=1e-10)
    assert result.i == int(np.argmin(d_traj)) and result.j == int(np.argmin(d_ctrl))
    np.testing.assert_array_equal(result.candidates["dp_traj"], proposals[result.i, 0])
    np.testing.assert_array_equal(result.candidates["dp_ctrl"], proposals[result.j, 0])
    np.testing.assert_array_equal(result.candidates["ctrl"], ctrl[0])
    np.testing.assert_array_equal(result.candidates["pid"], pid)


@pytest.mark.parametrize("matching", ["trajectory", "release"])
def test_proposal_reproducing_traj_and_ctrl_is_matched(matching):
    rng = np.random.default_rng(11)
    speed = 12.0
    known = np.zeros((30, 3))
    known[:, 1] = np.linspace(0.2, 0.6, 30)
    known[:, 2] = 0.25 * np.sin(np.linspace(0, 3, 30))
    states = loop_rollout(known, speed)
    traj = states[5::5, :2]  # T: the known sequence's positions at 0.5 .. 3.0 s
    ctrl = np.array([[0, 0.5, 0.1], [0, 0.3, -0.1], [0, 0.5, 0.0], [0, 0.7, 0.2]])
    proposals = random_controls(rng, (10, 10))
    proposals[3] = known[:10]
    proposals[7] = np.repeat(ctrl, 5, axis=0)[:10]
    result = refine(
        traj,
        ctrl,
        proposals,
        None,
        speed,
        RefinementConfig(tau=1, matching=matching, candidates=("dp_traj", "dp_ctrl")),
    )
    assert result.i == 3 and result.j == 7
    assert result.distances_to_ctrl[7] == pytest.approx(0.0, abs=1e-12)
    if matching == "release":
        assert result.distances_to_T[3] == pytest.approx(0.0, abs=1e-12)
    else:  # only the linear interpolation between T's waypoints separates them
        assert result.distances_to_T[3] < 0.05


def test_release_and_trajectory_matching_can_disagree():
    speed = 10.0
    wiggle = np.zeros((10, 3))
    wiggle[:, 1] = 0.3
    wiggle[:, 2] = [1, 1, -1, -1, -1, 1, 1, 1, -1, -1]
    smooth = np.zeros((10, 3))
    smooth[:, 1] = 0.3
    smooth[:, 2] = 0.1
    states = loop_rollout(wiggle, speed)
    p05, p10 = states[5, :2], states[10, :2]
    traj = np.array([p05, p10, *(p10 + (p10 - p05) * np.arange(1, 5)[:, None])])
    proposals = np.stack([wiggle, smooth])
    picks = {}
    for matching in ("trajectory", "release"):
        cfg = RefinementConfig(tau=1, matching=matching, candidates=("dp_traj",))
        picks[matching] = refine(traj, None, proposals, None, speed, cfg).i
    # the wiggle passes exactly through T at 0.5 and 1.0 s, but strays between them
    assert picks == {"release": 0, "trajectory": 1}


def tuples(*rows):
    return {name: np.array(row, dtype=float) for name, row in zip(CANDIDATES, rows, strict=True)}


GO = [0, 0.5, 0.0]
STOP = [1, 0.0, 0.0]


@pytest.mark.parametrize("tau", [1, 2, 3, 4])
@pytest.mark.parametrize("braking", [0, 1, 2, 3, 4])
def test_brake_when_votes_reach_tau(tau, braking):
    rows = [STOP] * braking + [GO] * (4 - braking)
    control, votes = ensemble(tuples(*rows), 3.0, RefinementConfig(tau=tau))
    assert sum(votes.values()) == braking
    assert control.brake == int(braking >= tau)
    if control.brake:
        assert control.throttle == 0.0


def test_two_of_four_brake_and_one_does_not():
    cfg = RefinementConfig(tau=2)
    two, _ = ensemble(tuples(STOP, GO, STOP, GO), 3.0, cfg)
    one, _ = ensemble(tuples(GO, GO, STOP, GO), 3.0, cfg)
    assert two.brake == 1 and one.brake == 0
    # a braking candidate counts as zero throttle in the mean
    assert one.throttle == pytest.approx(0.75 * 0.5)


def test_throttle_and_steer_are_means_with_clips_and_turn_cap():
    cfg = RefinementConfig(tau=4)
    rows = ([0, 0.2, 0.02], [0, 0.4, -0.04], [0, 0.6, 0.06], [0, 0.8, 0.0])
    control, _ = ensemble(tuples(*rows), 10.0, cfg)
    assert control.throttle == pytest.approx(0.5) and control.steer == pytest.approx(0.01)
    fast = ([0, 1.0, 0.0],) * 4
    assert ensemble(tuples(*fast), 10.0, cfg)[0].throttle == pytest.approx(0.75)
    turning = ([0, 1.0, 0.3],) * 4
    assert ensemble(tuples(*turning), 10.0, cfg)[0].throttle == pytest.approx(0.5)
    assert ensemble(tuples(*turning), 4.0, cfg)[0].throttle == pytest.approx(0.75)
    no_cap = RefinementConfig(tau=4, throttle_clip=(0.0, 1.0), turn_throttle_cap=None)
    assert ensemble(tuples(*turning), 10.0, no_cap)[0].throttle == pytest.approx(1.0)
    full = ([0, 0.0, 1.0],) * 4
    assert ensemble(tuples(*full), 10.0, cfg)[0].steer == pytest.approx(1.0)


def test_pid_brake_rules():
    cfg = RefinementConfig(tau=1, candidates=("pid",))
    assert ensemble({"pid": np.array([0.03, 0.0, 0.0])}, 5.0, cfg)[1]["pid"] == 0
    assert ensemble({"pid": np.array([0.3, 0.5, 0.0])}, 5.0, cfg)[1]["pid"] == 0
    assert ensemble({"pid": np.array([0.3, 0.1, 0.0])}, 5.0, cfg)[1]["pid"] == 1
    control, votes = ensemble({"pid": np.array([1.0, 0.0, 0.0])}, 5.0, cfg)
    assert votes["pid"] == 1 and control == Control(1, 0.0, 0.0)


def test_refine_ensembles_the_matched_candidates(case):
    traj, ctrl, proposals, pid, speed = case
    cfg = RefinementConfig(tau=2)
    result = refine(traj, ctrl, proposals, pid, speed, cfg)
    expected, votes = ensemble(result.candidates, speed, cfg)
    assert result.control == expected and result.brake_votes == votes
    info = result.to_info()
    json.dumps(info)
    assert info["i"] == result.i and info["brake_votes"] == sum(votes.values())


def test_two_branch_ensemble_needs_no_proposals(case):
    traj, ctrl, _, pid, speed = case
    cfg = RefinementConfig(tau=1, candidates=("pid", "ctrl"))
    result = refine(traj, ctrl, None, pid, speed, cfg)
    assert result.i is None and result.j is None and set(result.candidates) == {"pid", "ctrl"}
    assert result.control.steer == pytest.approx((pid[2] + ctrl[0, 2]) / 2)


def test_restricted_scales_tau():
    cfg = RefinementConfig(tau=2)
    assert cfg.restricted(set(CANDIDATES)) is cfg
    assert cfg.restricted({"pid", "ctrl"}).tau == 1
    three = cfg.restricted({"pid", "ctrl", "dp_traj"})
    assert three.tau == 2 and three.candidates == ("pid", "ctrl", "dp_traj")
    assert cfg.restricted(set()) is None


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"tau": 5}, "tau"),
        ({"tau": 0}, "tau"),
        ({"tau": 2, "candidates": ("pid",)}, "tau"),
        ({"tau": 1.5}, "tau"),
        ({"matching": "dtw"}, "dtw"),
        ({"candidates": ("pid", "lidar")}, "lidar"),
        ({"candidates": ()}, "candidates"),
        ({"candidates": ("pid", "pid"), "tau": 1}, "repeat"),
        ({"throttle_clip": (0.8, 0.2)}, "throttle_clip"),
        ({"throttle_clip": (0.0, float("nan"))}, "throttle_clip"),
        ({"pid_brake_floor": 2.0}, "pid_brake_floor"),
        ({"turn_throttle_cap": (0.1, 0.5)}, "turn_throttle_cap"),
    ],
)
def test_config_errors_name_the_value(kwargs, word):
    with pytest.raises(ValueError, match=word):
        RefinementConfig(**kwargs)


def test_refine_errors_name_the_input(case):
    traj, ctrl, proposals, pid, speed = case
    bad = proposals.copy()
    bad[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match="proposals"):
        refine(traj, ctrl, bad, pid, speed)
    with pytest.raises(ValueError, match="trajectory"):
        refine(np.full((6, 2), np.inf), ctrl, proposals, pid, speed)
    with pytest.raises(ValueError, match="ctrl_seq"):
        refine(traj, ctrl[:, :2], proposals, pid, speed)
    with pytest.raises(ValueError, match="pid_control"):
        refine(traj, ctrl, proposals, [0, 2.0, 0], speed)
    with pytest.raises(ValueError, match="speed"):
        refine(traj, ctrl, proposals, pid, float("nan"))
    with pytest.raises(ValueError, match="proposals"):
        refine(traj, ctrl, None, pid, speed)
    half = proposals.copy()
    half[0, 0, 0] = 0.5
    with pytest.raises(ValueError, match="proposals: brake"):
        refine(traj, ctrl, half, pid, speed)
    with pytest.raises(ValueError, match="release matching"):
        refine(traj, ctrl, proposals[:, :3], pid, speed, RefinementConfig(matching="release"))
