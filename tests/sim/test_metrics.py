"""Driving metrics against hand computations."""

import math

import numpy as np
import pytest

from sim.metrics import PENALTIES, EpisodeTrace, Infraction, aggregate, efficiency, score_episode


def _trace(
    route_s, termination="arrived", infractions=(), group="merging", speed=10.0, traffic=12.5
):
    n = len(route_s)
    states = np.column_stack([route_s, np.zeros(n), np.zeros(n), np.full(n, speed)])
    return EpisodeTrace(
        scenario_id="s",
        group=group,
        policy="p",
        seed=1,
        dt=0.1,
        states=states,
        controls=np.zeros((n - 1, 3)),
        route_s=np.asarray(route_s, float),
        goal_s=100.0,
        traffic_speed=np.full(n, traffic),
        planning_ms=np.ones(n - 1),
        infractions=list(infractions),
        termination=termination,
    )


def test_clean_arrival_scores_100_and_succeeds():
    m = score_episode(_trace(np.linspace(0, 100, 101)))
    assert m.route_completion == 100.0 and m.driving_score == 100.0 and m.success
    assert m.efficiency == pytest.approx(80.0)
    assert m.comfort == 100.0


def test_penalties_multiply_and_completion_counts():
    infr = [Infraction("collision_vehicle", 3.0), Infraction("speeding", 1.0)]
    m = score_episode(_trace(np.linspace(0, 40, 41), "crashed", infr))
    assert m.route_completion == pytest.approx(40.0)
    assert m.penalty == pytest.approx(PENALTIES["collision_vehicle"] * PENALTIES["speeding"])
    assert m.driving_score == pytest.approx(40.0 * 0.6 * 0.8)
    assert not m.success


def test_completion_counts_from_where_the_ego_started():
    # started 40 m along a route whose goal is at 100 m, crashed at 70 m: half of 60 m
    m = score_episode(_trace(np.linspace(40, 70, 31), "crashed"))
    assert m.route_completion == pytest.approx(50.0)
    with pytest.raises(ValueError, match="ahead of the start"):
        score_episode(_trace(np.linspace(100, 110, 11), "crashed"))


def test_infraction_free_timeout_is_not_a_success():
    m = score_episode(_trace(np.linspace(0, 60, 61), "timeout", [Infraction("timeout", 20.0)]))
    assert m.driving_score == pytest.approx(60.0 * 0.7) and not m.success


def test_unknown_infraction_is_rejected():
    with pytest.raises(ValueError, match="unknown infraction"):
        Infraction("jaywalking", 0.0)


def test_efficiency_skips_checkpoints_without_traffic():
    tr = _trace(np.linspace(0, 100, 101))
    tr.traffic_speed[:50] = np.nan
    assert efficiency(tr) == pytest.approx(80.0)
    tr.traffic_speed[:] = np.nan
    assert math.isnan(efficiency(tr))


def test_aggregate_per_group_and_latency():
    good = score_episode(_trace(np.linspace(0, 100, 101), group="merging"))
    bad = score_episode(
        _trace(
            np.linspace(0, 50, 51),
            "crashed",
            [Infraction("collision_vehicle", 1.0)],
            group="give_way",
        )
    )
    res = aggregate([good, bad, good], planning_ms=np.array([1.0, 2.0, 3.0, 4.0]))
    assert res["driving_score"] == pytest.approx((100 + 30 + 100) / 3)
    assert res["success_rate"] == pytest.approx(200 / 3)
    assert res["abilities"] == {"merging": 100.0, "give_way": 0.0, "mean": 50.0}
    assert res["latency_ms"]["median"] == pytest.approx(2.5)
    assert res["episodes"] == 3
