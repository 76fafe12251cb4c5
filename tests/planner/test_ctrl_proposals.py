"""The control decoder's top-N tuples as refinement proposals (the pi_dp ablation)."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from planner.hydranext import control_decoder_proposals


def test_top_n_follow_the_joint_probability():
    decoded = {
        "brake_prob": torch.tensor([[0.3]]),
        "throttle_prob": torch.tensor([[[0.1, 0.6, 0.3]]]),
        "steer_prob": torch.tensor([[[0.2, 0.5, 0.3]]]),
        "throttle_bins": (0.0, 0.5, 1.0),
        "steer_bins": (-0.2, 0.0, 0.2),
    }
    out = control_decoder_proposals(decoded, 4, 10)
    assert out.shape == (4, 10, 3)
    assert np.all(out == out[:, :1])  # held constant
    scores = {}
    for (ti, th), (si, st) in itertools.product(
        enumerate((0.0, 0.5, 1.0)), enumerate((-0.2, 0.0, 0.2))
    ):
        scores[(0.0, th, st)] = 0.7 * [0.1, 0.6, 0.3][ti] * [0.2, 0.5, 0.3][si]
    for si, st in enumerate((-0.2, 0.0, 0.2)):
        scores[(1.0, 0.0, st)] = 0.3 * [0.2, 0.5, 0.3][si]
    expected = sorted(scores, key=lambda k: -scores[k])[:4]
    got = [tuple(float(v) for v in row) for row in out[:, 0]]
    assert got == [tuple(float(v) for v in e) for e in expected]
