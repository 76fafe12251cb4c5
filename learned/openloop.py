"""Open-loop report of a checkpoint on held-out samples: how close each branch is to the expert.

- pi_traj: L2 between the selected anchor and the expert's waypoints at 1, 2 and 3 s.
- pi_ctrl: per-step accuracy of brake, throttle bin and steer bin against the expert's tuples
  (the bins of the expert's values, as the training targets define them).
- pi_dp: the N proposals rolled out through the validated bicycle (the same actuation map the
  simulator receives) from the sample's speed; min-over-N mean L2 to the expert's realised
  1 s future, and the spread (mean distance of the proposals' 1 s end points from their
  centroid).
"""

from __future__ import annotations

import numpy as np
import torch

from dynamics import ActuationMap, KinematicBicycle, VehicleParams
from learned.dataset import to_tensors
from learned.model import HydraModel
from learned.pi_dp import decode_actions
from learned.schema import DP_STEPS, MODEL_INPUTS, POLICY_DT


def rollout_controls(controls: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Roll control sequences from the ego-frame origin at ``speed``.

    Parameters
    ----------
    controls : ndarray, shape (B, N, T, 3)
    speed : ndarray, shape (B,)

    Returns
    -------
    ndarray, shape (B, N, T+1, 4)
        States ``[x, y, yaw, v]`` in the ego frame of the sample.
    """
    params = VehicleParams.highway_env()
    state0 = np.zeros((controls.shape[0], 1, 4))
    state0[:, 0, 3] = speed
    return ActuationMap(params).rollout(KinematicBicycle(params), state0, controls, POLICY_DT)


@torch.inference_mode()
def openloop_report(
    model: HydraModel, arrays: dict[str, np.ndarray], batch_size: int = 256, seed: int = 0
) -> dict:
    """Return the open-loop metrics of ``model`` on ``arrays`` (collection fields).

    Parameters
    ----------
    model : HydraModel
        A trained model (eval mode).
    arrays : dict of str to ndarray
        Held-out samples.
    batch_size : int
        Samples per forward pass.
    seed : int
        Seed of the diffusion noise.

    Returns
    -------
    dict
        ``samples``, ``traj_l2_1s/2s/3s`` [m], ``ctrl_acc_brake/throttle/steer`` (overall and
        ``..._step{k}``), ``dp_min_l2`` [m], ``dp_spread`` [m], ``dp_proposals``.
    """
    generator = torch.Generator().manual_seed(seed)
    n = arrays["step"].shape[0]
    l2 = []
    hits = {"brake": [], "throttle": [], "steer": []}
    dp_min, dp_spread = [], []
    proposals = model.pi_dp.cfg.num_proposals
    for start in range(0, n, batch_size):
        sl = slice(start, min(n, start + batch_size))
        batch = to_tensors({k: arrays[k][sl] for k in MODEL_INPUTS}, MODEL_INPUTS)
        scene = model.encoder(batch)
        _, traj = model.pi_traj.select(model.pi_traj(*scene))
        expert = arrays["traj"][sl, :, :2]
        l2.append(np.linalg.norm(traj.numpy() - expert, axis=-1))  # (b, 6)
        decoded = model.pi_ctrl.decode(model.pi_ctrl(*scene))
        target = model.pi_ctrl.targets(torch.from_numpy(arrays["ctrl"][sl].astype(np.float32)))
        pred = model.pi_ctrl.targets(decoded["controls"])
        hits["brake"].append((pred["brake"] == target["brake"]).numpy())
        hits["throttle"].append((pred["throttle_idx"] == target["throttle_idx"]).numpy())
        hits["steer"].append((pred["steer_idx"] == target["steer_idx"]).numpy())
        actions = model.pi_dp.sample(*scene, num_proposals=proposals, generator=generator)
        controls = decode_actions(actions).numpy().astype(float)
        states = rollout_controls(controls, arrays["ego"][sl, 0].astype(float))
        future = arrays["ego_future"][sl, :DP_STEPS, :2][:, None]
        dist = np.linalg.norm(states[:, :, 1:, :2] - future, axis=-1).mean(axis=-1)  # (b, N)
        dp_min.append(dist.min(axis=1))
        ends = states[:, :, -1, :2]
        dp_spread.append(np.linalg.norm(ends - ends.mean(axis=1, keepdims=True), axis=-1).mean(1))
    l2 = np.concatenate(l2)
    report = {"samples": int(n), "dp_proposals": int(proposals)}
    for seconds, idx in ((1, 1), (2, 3), (3, 5)):
        report[f"traj_l2_{seconds}s"] = float(l2[:, idx].mean())
    for key, parts in hits.items():
        acc = np.concatenate(parts)  # (n, 4)
        report[f"ctrl_acc_{key}"] = float(acc.mean())
        for k in range(acc.shape[1]):
            report[f"ctrl_acc_{key}_step{k}"] = float(acc[:, k].mean())
    report["dp_min_l2"] = float(np.concatenate(dp_min).mean())
    report["dp_spread"] = float(np.concatenate(dp_spread).mean())
    return report


def format_report(report: dict) -> str:
    """Return the report as a small markdown table."""
    rows = [
        ("pi_traj L2 @1s / 2s / 3s [m]", "{traj_l2_1s:.2f} / {traj_l2_2s:.2f} / {traj_l2_3s:.2f}"),
        ("pi_ctrl accuracy brake", "{ctrl_acc_brake:.3f}"),
        ("pi_ctrl accuracy throttle bin", "{ctrl_acc_throttle:.3f}"),
        ("pi_ctrl accuracy steer bin", "{ctrl_acc_steer:.3f}"),
        ("pi_dp min-over-N L2, 1 s [m]", "{dp_min_l2:.3f}"),
        ("pi_dp spread at 1 s [m]", "{dp_spread:.3f}"),
    ]
    lines = [f"open loop on {report['samples']} samples (N = {report['dp_proposals']})", ""]
    lines += ["| metric | value |", "|---|---|"]
    lines += [f"| {name} | {fmt.format(**report)} |" for name, fmt in rows]
    return "\n".join(lines)
