"""The normaliser's fitted ranges and the per-episode record of inputs outside them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learned.checkpoint import load_model, save_checkpoint
from learned.input_range import InputRangeMonitor
from learned.model import HydraModel, ModelConfig
from learned.normalizer import FeatureNormalizer
from sim.observation import AGENT_FEATURES, EGO_FEATURES
from tests.learned.test_models import make_batch


def _fitted(batch: dict[str, torch.Tensor]) -> FeatureNormalizer:
    return FeatureNormalizer().fit({k: v.numpy() for k, v in batch.items()})


def test_fit_keeps_the_range_of_valid_entries_only() -> None:
    batch = make_batch(40, seed=2)
    garbage = dict(batch)
    garbage["agents"] = torch.where(batch["agent_mask"][..., None], batch["agents"], 1e6)
    norm = _fitted(garbage)
    valid = batch["agents"][batch["agent_mask"]].numpy()
    np.testing.assert_allclose(norm.agents_min.numpy(), valid.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(norm.agents_max.numpy(), valid.max(axis=0), rtol=1e-6)
    assert bool(norm.range_fitted)


def test_monitor_records_the_features_out_of_range_and_by_how_much() -> None:
    train = make_batch(40, seed=3)
    norm = _fitted(train)
    monitor = InputRangeMonitor(norm)
    inside = {k: v[:1].clone() for k, v in train.items()}
    monitor.update(inside)
    assert monitor.summary()["features"] == {}

    limit = EGO_FEATURES.index("speed_limit")
    x = AGENT_FEATURES.index("x")
    step = {k: v[:1].clone() for k, v in train.items()}
    step["ego"][0, limit] = float(norm.ego_max[limit]) + 5.0
    step["agents"][0, 0, x] = float(norm.agents_min[x]) - 2.0  # agent 0 is always valid
    hidden = (~step["agent_mask"][0]).nonzero()
    if len(hidden):  # a masked agent far out of range is not an input
        step["agents"][0, int(hidden[0, 0]), 0:2] = 1e6
    monitor.update(step)
    monitor.update(step)
    out = monitor.summary()
    assert out["known"] and out["steps"] == 3
    assert set(out["features"]) == {"ego.speed_limit", "agents.x"}
    speed = out["features"]["ego.speed_limit"]
    assert speed["steps"] == 2
    assert speed["excess"] == pytest.approx(5.0, abs=1e-4)
    assert speed["excess_std"] == pytest.approx(5.0 / float(norm.ego_std[limit]), rel=1e-4)
    assert speed["fitted"][1] == pytest.approx(float(norm.ego_max[limit]))
    assert out["features"]["agents.x"]["excess"] == pytest.approx(2.0, abs=1e-4)
    monitor.reset()
    assert monitor.summary() == {"known": True, "steps": 0, "features": {}}


def test_checkpoint_saved_before_ranges_loads_with_none_known(tmp_path) -> None:
    model = HydraModel(ModelConfig())
    model.encoder.normalizer.fit({k: v.numpy() for k, v in make_batch(8).items()})
    record = {"model": model.config.to_json()}
    save_checkpoint(tmp_path / "new", model.state_dict(), record)
    fresh, _ = load_model(tmp_path / "new")
    assert bool(fresh.encoder.normalizer.range_fitted)
    torch.testing.assert_close(fresh.encoder.normalizer.ego_max, model.encoder.normalizer.ego_max)

    # the same weights as an older version wrote them: no range buffers
    ranges = FeatureNormalizer.range_buffer_names()
    legacy = {k: v for k, v in model.state_dict().items() if k.rsplit(".", 1)[-1] not in ranges}
    assert len(legacy) == len(model.state_dict()) - len(ranges)
    save_checkpoint(tmp_path / "legacy", legacy, record)
    loaded, _ = load_model(tmp_path / "legacy")
    assert not bool(loaded.encoder.normalizer.range_fitted)
    torch.testing.assert_close(loaded.encoder.normalizer.ego_std, model.encoder.normalizer.ego_std)
    monitor = InputRangeMonitor(loaded.encoder.normalizer)
    monitor.update({k: v[:1] * 1e3 for k, v in make_batch(2).items()})
    assert monitor.summary() == {"known": False, "steps": 1, "features": {}}
