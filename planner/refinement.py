"""Trajectory refinement: the paper's nearest-neighbour matching and the brake-vote ensemble.

Algorithm 1 of the paper, batched and in numpy:

1. Roll every control sequence, the N diffusion proposals (10 Hz) and the control decoder's
   four 2 Hz tuples (each held for 0.5 s, so 20 steps at 10 Hz), through **one** batched call of
   :meth:`dynamics.ActuationMap.rollout` on :class:`dynamics.KinematicBicycle` with
   :meth:`VehicleParams.highway_env` (the map and the model the simulator receives), from the
   ego-frame origin ``[0, 0, 0, speed]``. Shorter sequences are padded by repeating their last
   tuple so that one call covers the longest; each rollout is cut back to its own length, and
   comparisons use only the times both sides cover. The rates are the branches' own
   (``ctrl_hz``, ``proposal_hz`` of :func:`refine`, which the planner reads from the loaded
   model's config): a 2 Hz sequence is held for 5 steps of 0.1 s (:func:`to_policy_rate`), a
   10 Hz one is used as it is, so that every rollout and every matching distance is at 10 Hz.
2. ``i = argmin_n L2(rollout_n, T)`` and ``j = argmin_n L2(rollout_n, rollout(C))``.
3. Candidates ``PID(T)``, ``C^1``, the first tuple of proposal ``i`` and that of proposal ``j``
   are ensembled into one control (:func:`ensemble`).

Distances (:data:`MATCHING`), both a mean Euclidean distance [m] over the compared times:

- ``"trajectory"`` (the paper): every 10 Hz time ``0.1 .. t_end`` that both trajectories cover.
  T's waypoints (0.5 .. 3.0 s) are interpolated linearly onto that grid with the origin at
  ``t = 0``; a 1 s proposal is compared with T over 0.1 .. 1.0 s and with the control decoder's
  2 s rollout over 0.1 .. 1.0 s.
- ``"release"`` (the public Bench2Drive code): the rolled-out positions at 0.5 s and 1.0 s only
  (those of the two times that both trajectories cover; T's own waypoints there).

Every array is in the ego frame of the current step (x forward, y to the ego's right).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from learned.schema import CTRL_DT, POLICY_DT, TRAJ_DT

CANDIDATES = ("pid", "ctrl", "dp_traj", "dp_ctrl")
"""Candidates: PID(T), C^1, first tuple of proposal i (nearest T) and of j (nearest C)."""
MATCHING = ("trajectory", "release")
RELEASE_TIMES = (0.5, 1.0)
"""Times [s] compared by the release's matching."""
HOLD_STEPS = round(CTRL_DT / POLICY_DT)
"""10 Hz steps each 2 Hz control-decoder tuple is held for (5)."""
POLICY_HZ = round(1.0 / POLICY_DT)
"""Rate of the closed loop and of the rollouts (10 Hz)."""


def _finite_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class RefinementConfig:
    """Matching and ensembling settings.

    Parameters
    ----------
    tau : int
        Brake votes needed for ``brake = 1``, in ``1 .. len(candidates)`` (the paper: 2 of 4).
    matching : {"trajectory", "release"}
        Distance used for the nearest-neighbour matching (see the module docstring).
    candidates : tuple of str
        Which candidates enter the ensemble, any non-empty subset of :data:`CANDIDATES`
        (``("pid", "ctrl")`` with ``tau = 1`` is the two-branch ensemble).
    throttle_clip : (float, float)
        Bounds of the ensembled throttle, ``0 <= low <= high <= 1`` (release: 0 .. 0.75).
    pid_brake_floor : float
        PID(T)'s brake counts as a vote only if it is at least this (release: 0.05).
    turn_throttle_cap : (float, float, float) or None
        ``(steer_threshold, max_throttle, speed_threshold)``: when ``|steer| >
        steer_threshold`` and the speed exceeds ``speed_threshold`` [m/s], the throttle is capped
        at ``max_throttle`` (TCP's cap, as in the release: 0.1, 0.5, 5 m/s). None disables it.
    """

    tau: int = 2
    matching: str = "trajectory"
    candidates: tuple[str, ...] = CANDIDATES
    throttle_clip: tuple[float, float] = (0.0, 0.75)
    pid_brake_floor: float = 0.05
    turn_throttle_cap: tuple[float, float, float] | None = (0.1, 0.5, 5.0)

    def __post_init__(self) -> None:
        if isinstance(self.candidates, str):
            raise ValueError(f"candidates must be a sequence of names, got {self.candidates!r}")
        candidates = tuple(self.candidates)
        object.__setattr__(self, "candidates", candidates)
        if not candidates:
            raise ValueError("candidates must not be empty")
        unknown = [c for c in candidates if c not in CANDIDATES]
        if unknown:
            raise ValueError(f"unknown candidates {unknown}; choose from {CANDIDATES}")
        if len(set(candidates)) != len(candidates):
            raise ValueError(f"candidates must not repeat, got {candidates}")
        if isinstance(self.tau, bool) or not isinstance(self.tau, int | np.integer):
            raise ValueError(f"tau must be an integer, got {self.tau!r}")
        if not 1 <= self.tau <= len(candidates):
            raise ValueError(
                f"tau must lie in [1, {len(candidates)}] (the number of candidates), "
                f"got {self.tau!r}"
            )
        object.__setattr__(self, "tau", int(self.tau))
        if self.matching not in MATCHING:
            raise ValueError(f"matching must be one of {MATCHING}, got {self.matching!r}")
        clip = tuple(self.throttle_clip)
        if len(clip) != 2:
            raise ValueError(f"throttle_clip must be (low, high), got {self.throttle_clip!r}")
        low, high = (_finite_number("throttle_clip", v) for v in clip)
        if not 0.0 <= low <= high <= 1.0:
            raise ValueError(f"throttle_clip must satisfy 0 <= low <= high <= 1, got {clip!r}")
        object.__setattr__(self, "throttle_clip", (low, high))
        floor = _finite_number("pid_brake_floor", self.pid_brake_floor)
        if not 0.0 <= floor <= 1.0:
            raise ValueError(f"pid_brake_floor must lie in [0, 1], got {self.pid_brake_floor!r}")
        object.__setattr__(self, "pid_brake_floor", floor)
        if self.turn_throttle_cap is not None:
            cap = tuple(self.turn_throttle_cap)
            if len(cap) != 3:
                raise ValueError(
                    "turn_throttle_cap must be (steer_threshold, max_throttle, speed_threshold), "
                    f"got {self.turn_throttle_cap!r}"
                )
            steer, throttle, speed = (_finite_number("turn_throttle_cap", v) for v in cap)
            if not (0.0 <= steer <= 1.0 and 0.0 <= throttle <= 1.0 and speed >= 0.0):
                raise ValueError(
                    "turn_throttle_cap needs steer_threshold and max_throttle in [0, 1] and "
                    f"speed_threshold >= 0, got {self.turn_throttle_cap!r}"
                )
            object.__setattr__(self, "turn_throttle_cap", (steer, throttle, speed))

    @property
    def needs_proposals(self) -> bool:
        """Whether a diffusion candidate is used."""
        return "dp_traj" in self.candidates or "dp_ctrl" in self.candidates

    @property
    def needs_ctrl(self) -> bool:
        """Whether the control decoder's output is used."""
        return "ctrl" in self.candidates or "dp_ctrl" in self.candidates

    def restricted(self, available: tuple[str, ...] | set[str]) -> RefinementConfig | None:
        """Return this configuration with only the ``available`` candidates (None if none).

        The threshold scales with the number of candidates, rounded up:
        ``tau' = ceil(tau * k / K)`` for ``k`` of ``K`` candidates left (2 of 4 -> 1 of 2), so
        that losing a branch never makes braking harder to trigger in proportion.
        """
        kept = tuple(c for c in self.candidates if c in set(available))
        if not kept:
            return None
        if kept == self.candidates:
            return self
        tau = -(-self.tau * len(kept) // len(self.candidates))
        return RefinementConfig(
            tau,
            self.matching,
            kept,
            self.throttle_clip,
            self.pid_brake_floor,
            self.turn_throttle_cap,
        )


@dataclass
class RefinementResult:
    """Everything one refinement step computed, for the policy's info and for plots.

    Attributes
    ----------
    control : Control
        The ensembled control.
    i, j : int or None
        Proposal nearest T and proposal nearest the control decoder's rollout (None when there
        are no proposals, or no control sequence for ``j``).
    candidates : dict of str to ndarray (3,)
        The candidate tuples that entered the ensemble, by name.
    brake_votes : dict of str to int
        Each candidate's brake vote (after the PID rule).
    proposal_rollouts : ndarray, shape (N, L+1, 4) or None
        Ego-frame states of the proposals, 10 Hz from t = 0.
    ctrl_rollout : ndarray, shape (M+1, 4) or None
        Ego-frame states of the control-decoder sequence at 10 Hz (held: 20+1 for four 2 Hz
        tuples, 10+1 for ten 10 Hz ones).
    distances_to_T, distances_to_ctrl : ndarray, shape (N,) or None
        Matching distances [m].
    config : RefinementConfig
        The settings used.
    """

    control: Control
    i: int | None
    j: int | None
    candidates: dict[str, np.ndarray]
    brake_votes: dict[str, int]
    proposal_rollouts: np.ndarray | None
    ctrl_rollout: np.ndarray | None
    distances_to_T: np.ndarray | None  # noqa: N815 - T is the paper's name
    distances_to_ctrl: np.ndarray | None
    config: RefinementConfig = field(default_factory=RefinementConfig)

    @property
    def total_votes(self) -> int:
        """Sum of the brake votes."""
        return int(sum(self.brake_votes.values()))

    def to_info(self) -> dict:
        """Return small JSON-friendly debug information (plain ints, floats, lists)."""
        info: dict = {
            "i": self.i,
            "j": self.j,
            "brake_votes": self.total_votes,
            "tau": self.config.tau,
            "votes": {k: int(v) for k, v in self.brake_votes.items()},
            "candidates": {k: [round(float(x), 4) for x in v] for k, v in self.candidates.items()},
        }
        if self.distances_to_T is not None and self.i is not None:
            info["d_traj"] = round(float(self.distances_to_T[self.i]), 4)
        if self.distances_to_ctrl is not None and self.j is not None:
            info["d_ctrl"] = round(float(self.distances_to_ctrl[self.j]), 4)
        return info


# ---------------------------------------------------------------------- validation
def _check_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a float array of ``shape`` (None: any size >= 1), finite."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array: {exc}") from exc
    if array.ndim != len(shape) or any(
        (want is None and got < 1) or (want is not None and got != want)
        for got, want in zip(array.shape, shape, strict=True)
    ):
        expected = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} has shape {array.shape}, expected {expected}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinity")
    return array


def _check_tuples(name: str, array: np.ndarray, binary_brake: bool = True) -> np.ndarray:
    brake, throttle, steer = array[..., 0], array[..., 1], array[..., 2]
    if binary_brake and not np.isin(brake, (0.0, 1.0)).all():
        raise ValueError(f"{name}: brake must be 0 or 1, got {np.unique(brake)[:5]}")
    if not binary_brake and ((brake < 0).any() or (brake > 1).any()):
        raise ValueError(f"{name}: brake must lie in [0, 1], got {brake}")
    if (throttle < 0).any() or (throttle > 1).any():
        raise ValueError(f"{name}: throttle must lie in [0, 1], got {throttle.min()}..")
    if (steer < -1).any() or (steer > 1).any():
        raise ValueError(f"{name}: steer must lie in [-1, 1], got {steer.min()}..{steer.max()}")
    return array


# ---------------------------------------------------------------------- rollouts
@functools.lru_cache(maxsize=1)
def default_models() -> tuple[ActuationMap, KinematicBicycle]:
    """Return the actuation map and bicycle of highway-env's vehicle (built once)."""
    params = VehicleParams.highway_env()
    return ActuationMap(params), KinematicBicycle(params)


def hold_controls(ctrl_seq: np.ndarray, hold_steps: int = HOLD_STEPS) -> np.ndarray:
    """Hold each tuple for ``hold_steps`` 10 Hz steps along the step axis (the second last).

    (K, 3) -> (K * hold_steps, 3); a batch (N, K, 3) -> (N, K * hold_steps, 3).
    """
    return np.repeat(np.asarray(ctrl_seq, dtype=float), hold_steps, axis=-2)


def hold_steps_for(frequency_hz: int, name: str = "frequency_hz") -> int:
    """Return the 10 Hz steps one tuple of a ``frequency_hz`` sequence lasts (2 Hz: 5, 10 Hz: 1).

    Raises
    ------
    ValueError
        Naming ``name`` and the value, unless it is a positive integer dividing 10.
    """
    if (
        isinstance(frequency_hz, bool)
        or not isinstance(frequency_hz, int | np.integer)
        or frequency_hz < 1
        or POLICY_HZ % int(frequency_hz)
    ):
        raise ValueError(
            f"{name} must be a whole divisor of the {POLICY_HZ} Hz policy rate (the learned "
            f"branches run at 2 or 10 Hz), got {frequency_hz!r}"
        )
    return POLICY_HZ // int(frequency_hz)


def to_policy_rate(sequences: np.ndarray, frequency_hz: int) -> np.ndarray:
    """Turn control sequences at ``frequency_hz`` into 10 Hz controls by holding each tuple.

    A 2 Hz sequence (..., K, 3) becomes (..., 5 K, 3), each tuple repeated for 5 steps (exactly
    ``np.repeat(sequences, 5, axis=-2)``); a 10 Hz one is returned as it is (a float array).

    Raises
    ------
    ValueError
        If ``frequency_hz`` does not divide 10 (see :func:`hold_steps_for`).
    """
    hold = hold_steps_for(frequency_hz)
    array = np.asarray(sequences, dtype=float)
    return array if hold == 1 else hold_controls(array, hold)


def _rollout(
    actuation: ActuationMap, model: KinematicBicycle, controls: np.ndarray, speed: float
) -> np.ndarray:
    """:meth:`ActuationMap.rollout` from ``[0, 0, 0, speed]`` without per-step validation.

    The tuples were validated once by the caller; each step maps them exactly as
    :meth:`ActuationMap.to_physical` does (tests check equality with it) and advances with
    :meth:`KinematicBicycle.step` (``validate=False``).
    """
    a = actuation
    batch, horizon = controls.shape[0], controls.shape[1]
    braking = controls[..., 0] > 0.5
    drive = controls[..., 1] * a.max_throttle_accel
    steer = controls[..., 2]
    limit = a.vehicle.max_accel
    out = np.empty((batch, horizon + 1, 4))
    state = np.zeros((batch, 4))
    state[:, 3] = speed
    out[:, 0] = state
    for k in range(horizon):
        v = state[:, 3]
        # np.minimum / np.maximum: same values as np.clip, a fraction of its call overhead
        fade = np.minimum(np.maximum(v / a.stop_speed, -1.0), 1.0)
        resist = a.rolling_decel * fade + a.drag_coeff * v * np.abs(v)
        accel = np.where(braking[:, k], -a.brake_decel * fade, drive[:, k] - resist)
        accel = np.minimum(np.maximum(accel, -limit), limit)
        budget = np.minimum(
            a.vehicle.max_wheel_angle, np.arctan2(a.lateral_accel_ref * a.vehicle.wheelbase, v * v)
        )
        state = model.step(state, accel, steer[:, k] * budget, POLICY_DT, validate=False)
        out[:, k + 1] = state
    return out


def rollout_batch(
    sequences: list[np.ndarray],
    speed: float,
    actuation: ActuationMap | None = None,
    model: KinematicBicycle | None = None,
) -> list[np.ndarray]:
    """Roll groups of 10 Hz control sequences from the ego-frame origin in one batched call.

    Parameters
    ----------
    sequences : list of ndarray, each (M_g, L_g, 3)
        Groups of control tuples; the groups may differ in length.
    speed : float
        Current speed [m/s].
    actuation, model : optional
        The map and bicycle (highway-env's vehicle by default).

    Returns
    -------
    list of ndarray, each (M_g, L_g + 1, 4)
        Ego-frame states ``[x, y, yaw, v]`` from t = 0, one array per group. Every group is
        padded to the longest by repeating its last tuple, rolled in one call, and cut back.
    """
    if actuation is None or model is None:
        default_map, default_model = default_models()
        actuation = actuation or default_map
        model = model or default_model
    length = max(s.shape[1] for s in sequences)
    padded = [
        np.concatenate([s, np.repeat(s[:, -1:], length - s.shape[1], axis=1)], axis=1)
        if s.shape[1] < length
        else s
        for s in sequences
    ]
    states = _rollout(actuation, model, np.concatenate(padded, axis=0), float(speed))
    out, start = [], 0
    for s in sequences:
        out.append(states[start : start + s.shape[0], : s.shape[1] + 1])
        start += s.shape[0]
    return out


# ---------------------------------------------------------------------- distances
def _compared_steps(steps: int, matching: str) -> np.ndarray:
    """10 Hz step indices (1-based: step k is time 0.1 k) compared over ``steps`` covered steps."""
    if matching == "trajectory":
        return np.arange(1, steps + 1)
    release = np.array([round(t / POLICY_DT) for t in RELEASE_TIMES])
    kept = release[release <= steps]
    if kept.size == 0:
        raise ValueError(
            f"release matching compares {RELEASE_TIMES} s, but only {steps * POLICY_DT:.1f} s "
            "are covered"
        )
    return kept


def distances_to_trajectory(
    rollouts: np.ndarray, trajectory: np.ndarray, matching: str = "trajectory"
) -> np.ndarray:
    """Mean L2 [m] between rollouts (N, L+1, 4) and waypoints (K, 2) 0.5 s apart, at shared times.

    ``"trajectory"``: at every 10 Hz time both cover, T interpolated linearly from the origin at
    t = 0; ``"release"``: at 0.5 s and 1.0 s (T's own waypoints there).
    """
    horizon = trajectory.shape[0] * TRAJ_DT
    steps = min(rollouts.shape[1] - 1, int(round(horizon / POLICY_DT)))
    k = _compared_steps(steps, matching)
    times = k * POLICY_DT
    knots = np.arange(trajectory.shape[0] + 1) * TRAJ_DT
    path = np.vstack([np.zeros(2), trajectory])
    target = np.column_stack(
        [np.interp(times, knots, path[:, 0]), np.interp(times, knots, path[:, 1])]
    )
    return np.linalg.norm(rollouts[:, k, :2] - target, axis=-1).mean(axis=-1)


def distances_to_rollout(
    rollouts: np.ndarray, reference: np.ndarray, matching: str = "trajectory"
) -> np.ndarray:
    """Mean L2 [m] between rollouts (N, L+1, 4) and one rollout (M+1, 4) at the times both cover."""
    steps = min(rollouts.shape[1], reference.shape[0]) - 1
    k = _compared_steps(steps, matching)
    return np.linalg.norm(rollouts[:, k, :2] - reference[k, :2], axis=-1).mean(axis=-1)


# ---------------------------------------------------------------------- ensemble
def brake_vote(name: str, control: np.ndarray, config: RefinementConfig) -> int:
    """Return a candidate's brake vote.

    PID(T): 1 only if its brake is at least ``pid_brake_floor`` and not below its throttle (the
    release zeroes a PID brake under 0.05 or under the throttle). Others: ``brake > 0.5``.
    """
    brake, throttle = float(control[0]), float(control[1])
    if name == "pid":
        return int(brake >= config.pid_brake_floor and brake >= throttle and brake > 0.0)
    return int(brake > 0.5)


def ensemble(
    candidates: dict[str, np.ndarray], speed: float, config: RefinementConfig
) -> tuple[Control, dict[str, int]]:
    """Combine candidate tuples into one control.

    Rules, in order:

    1. Votes: :func:`brake_vote` per candidate; ``brake = 1`` iff the votes sum to at least
       ``tau``.
    2. Throttle: the mean over all candidates, a voting (braking) candidate counting 0; clipped to
       ``throttle_clip``; TCP's turn cap (``min(throttle, max_throttle)`` when ``|steer| >
       steer_threshold`` and ``speed > speed_threshold``, on the ensembled steer); 0 when the
       ensemble brakes.
    3. Steer: the mean over all candidates (braking ones included), clipped to [-1, 1].

    Returns
    -------
    control : Control
    votes : dict of str to int
    """
    votes = {name: brake_vote(name, c, config) for name, c in candidates.items()}
    brake = int(sum(votes.values()) >= config.tau)
    throttles = [0.0 if votes[n] else float(c[1]) for n, c in candidates.items()]
    steer = float(np.clip(np.mean([float(c[2]) for c in candidates.values()]), -1.0, 1.0))
    low, high = config.throttle_clip
    throttle = float(np.clip(np.mean(throttles), low, high))
    if config.turn_throttle_cap is not None:
        steer_threshold, max_throttle, speed_threshold = config.turn_throttle_cap
        if abs(steer) > steer_threshold and speed > speed_threshold:
            throttle = min(throttle, max_throttle)
    if brake:
        throttle = 0.0
    return Control(brake, throttle, steer), votes


# ---------------------------------------------------------------------- Algorithm 1
def refine(
    trajectory: np.ndarray | None,
    ctrl_seq: np.ndarray | None,
    proposals: np.ndarray | None,
    pid_control: np.ndarray | Control | None,
    speed: float,
    config: RefinementConfig | None = None,
    *,
    ctrl_hz: int = 2,
    proposal_hz: int = 10,
) -> RefinementResult:
    """Nearest-neighbour matching (Algorithm 1) and the brake-vote ensemble.

    Parameters
    ----------
    trajectory : ndarray, shape (6, 2)
        pi_traj's T: ego-frame waypoints at 0.5 .. 3.0 s.
    ctrl_seq : ndarray, shape (K, 3)
        pi_ctrl's tuples ``C^1 .. C^K`` at ``ctrl_hz`` (brake in {0, 1}): by default four at
        2 Hz.
    proposals : ndarray, shape (N, L, 3)
        pi_dp's control tuples at ``proposal_hz`` (brake in {0, 1}): by default ten at 10 Hz.
    pid_control : ndarray (3,) or Control
        PID(T) (its brake may be fractional, see :func:`brake_vote`).
    speed : float
        Current speed [m/s].
    config : RefinementConfig, optional
    ctrl_hz, proposal_hz : int
        Rates of ``ctrl_seq`` and ``proposals`` [Hz] (2 or 10; any divisor of 10): before the
        rollouts and the matching, each tuple is held for ``10 / rate`` steps of 0.1 s
        (:func:`to_policy_rate`). The candidates are the sequences' first tuples either way.

    Inputs that the configured candidates do not use may be None (proposals without
    ``dp_*``; ``ctrl_seq`` without ``ctrl``/``dp_ctrl``; ``pid_control`` without ``pid``; the
    trajectory without ``dp_traj``); when given they are still validated and matched.

    Returns
    -------
    RefinementResult
        Its rollouts are those of the 10 Hz (held) sequences.

    Raises
    ------
    ValueError
        Naming the input that is missing, mis-shaped, non-finite or out of range, or a rate
        that does not divide 10.
    """
    cfg = config if config is not None else RefinementConfig()
    ctrl_hold = hold_steps_for(ctrl_hz, "ctrl_hz")
    proposal_hold = hold_steps_for(proposal_hz, "proposal_hz")
    used = set(cfg.candidates)
    speed = _finite_number("speed", speed)
    required = {
        "trajectory": ("dp_traj",),
        "ctrl_seq": ("ctrl", "dp_ctrl"),
        "proposals": ("dp_traj", "dp_ctrl"),
        "pid_control": ("pid",),
    }
    given = {
        "trajectory": trajectory,
        "ctrl_seq": ctrl_seq,
        "proposals": proposals,
        "pid_control": pid_control,
    }
    for name, needs in required.items():
        if given[name] is None and used.intersection(needs):
            raise ValueError(f"{name} is required by candidates {sorted(used.intersection(needs))}")
    traj = _check_array("trajectory", trajectory, (None, 2)) if trajectory is not None else None
    ctrl = None
    if ctrl_seq is not None:
        ctrl = _check_tuples("ctrl_seq", _check_array("ctrl_seq", ctrl_seq, (None, 3)))
    props = None
    if proposals is not None:
        props = _check_tuples("proposals", _check_array("proposals", proposals, (None, None, 3)))
    pid = None
    if pid_control is not None:
        raw = pid_control.as_array() if isinstance(pid_control, Control) else pid_control
        pid = _check_tuples("pid_control", _check_array("pid_control", raw, (3,)), False)

    groups = (
        [props if proposal_hold == 1 else hold_controls(props, proposal_hold)]
        if props is not None
        else []
    ) + ([hold_controls(ctrl, ctrl_hold)[None]] if ctrl is not None else [])
    rolled = rollout_batch(groups, speed) if groups else []
    prop_roll = rolled[0] if props is not None else None
    ctrl_roll = rolled[-1][0] if ctrl is not None else None

    i = j = None
    d_traj = d_ctrl = None
    if prop_roll is not None:
        if traj is not None:
            d_traj = distances_to_trajectory(prop_roll, traj, cfg.matching)
            i = int(np.argmin(d_traj))
        if ctrl_roll is not None:
            d_ctrl = distances_to_rollout(prop_roll, ctrl_roll, cfg.matching)
            j = int(np.argmin(d_ctrl))

    pool = {
        "pid": pid,
        "ctrl": ctrl[0] if ctrl is not None else None,
        "dp_traj": props[i, 0] if props is not None and i is not None else None,
        "dp_ctrl": props[j, 0] if props is not None and j is not None else None,
    }
    candidates = {name: pool[name].copy() for name in cfg.candidates}
    control, votes = ensemble(candidates, speed, cfg)
    return RefinementResult(
        control, i, j, candidates, votes, prop_roll, ctrl_roll, d_traj, d_ctrl, cfg
    )
