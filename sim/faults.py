"""Closed-loop fault injection: sensor noise, dropped observations, actuation delay, an EKF.

A :class:`FaultConfig` names what goes wrong; a :class:`FaultInjector` does it inside
:func:`sim.runner.run_episode` (``faults=``), between the simulator and the policy:

- **noise**: the ego state the policy sees is a measurement ``[x, y, yaw, v] + N(0, diag(
  position_std^2, position_std^2, heading_std^2, speed_std^2))`` (0.5 m, 0.5 m, 0.02 rad,
  0.5 m/s by default), and the observation is built as if the ego stood there: every ego-frame
  token (agents, lanes, route), the route progress and the speed features (speed, and the
  acceleration differenced from the seen speeds) use it. With ``noise_agents`` every other
  agent's world ``[x, y, yaw, v]`` (vehicles and static objects) gets the same independent
  noise, drawn afresh at every step. Not noised: the lane polylines (a map), the ego's lane
  speed limit, its applied steering (the vehicle knows its own command) and privileged state
  that the expert and the IDM reference read from the environment directly (the expert's own
  ego state does come from the noisy observation; the IDM reference reads none of it).
- **drop**: each observation is lost with probability ``drop_rate`` (10 %) and the policy
  receives the last delivered observation again, unchanged (its ``time`` too). The first
  observation of an episode is always delivered. With the EKF on, a dropped step is
  predict-only: the filter propagates with the applied control and skips the update.
- **delay**: the control the policy returns at step ``k`` is applied at step ``k + delay_steps``
  (``delay_s`` = 0.1 s = one policy step by default); the first ``delay_steps`` steps apply a
  safe control, zero acceleration with the wheels straight (hold speed and lane).
- **ekf**: the ego state the policy sees is the estimate of
  :class:`controllers.estimation.EgoStateEstimator` (kinematic bicycle predicted with the
  control actually applied to the simulator, updated with the noisy measurement; measurement
  noise = the configured sigmas) instead of the raw measurement. It is initialised from the
  first measurement. With ``ekf_agents`` (the default) and noised agents, every other agent is
  tracked too: one constant-turn-rate EKF per agent (:class:`controllers.estimation.AgentTracks`,
  association by identity, as a tracker with IDs would give), and the policy sees the estimates.

Every random draw comes from generators seeded from the episode seed (one stream for the noise,
one for the drops), so the same seed gives the same faults whatever the worker or the machine.
What was injected is recorded in the trace events: one ``{"step", "fault"}`` event per dropped
observation and per safe delayed control, and a final ``{"step", "faults"}`` summary (counts and
the RMS error of the ego state the policy saw).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from controllers.estimation import AgentTracks, EgoStateEstimator
from dynamics import VehicleParams
from sim.observation import Observation, ObservationBuilder
from sim.policy import PolicyOutput

FAULT_NAMES: tuple[str, ...] = ("none", "noise", "drop", "delay", "all")
"""Names of the fault presets; ``"all"`` is noise, drop and delay together."""

EKF_MODES: tuple[str, ...] = ("on", "off", "both")
"""Values of ``hydranext eval --ekf``."""

POLICY_DT = 0.1
"""The policy period [s]; the delay is a whole number of these."""

SAFE_DELAY_CONTROL = (0.0, 0.0)
"""``(acceleration, wheel_angle)`` applied while the first delayed control is in flight."""

EGO_PROCESS_STD = (0.005, 0.005, 0.001, 0.02)
"""Per-step process noise of the ego EKF on ``[x, y, yaw, v]``. The bicycle is the simulator's
own model, so the error falls as this shrinks (``hydranext bench estimation``: validation seed
5000, every scenario, the IDM reference driving): RMS position / heading / speed error 0.19 m /
0.0094 rad / 0.16 m/s with the estimator's generic default (0.05, 0.05, 0.01, 0.1), 0.16 /
0.0039 / 0.077 with this, 0.15 / 0.0035 / 0.067 with (0.002, 0.002, 0.0005, 0.01); this keeps a
margin for model error."""

AGENT_ACCEL_STD = 2.0
"""Unknown acceleration of the agent tracks [m/s^2]: of 0.5, 1, 2, 3 and 5 it gives the
smallest agent speed error (0.29 m/s against 0.51 raw) and position error (0.30 m against 0.70)
in ``hydranext bench estimation``."""

_NOISE_STREAM, _DROP_STREAM = 1, 2
_MIN_MEASUREMENT_STD = 1e-3  # the EKF needs a positive-definite measurement noise


def _flag(name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {value!r}")


def _real(name: str, value: object) -> float:
    real = isinstance(value, (int, float, np.integer, np.floating))
    if isinstance(value, bool) or not real:
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong in an episode (see the module docstring).

    Parameters
    ----------
    noise, drop, delay : bool
        Switch observation noise, dropped observations, actuation delay on.
    ekf : bool
        Show the policy the EKF estimate instead of the raw measurement.
    position_std : float
        Noise on each position axis [m].
    speed_std : float
        Noise on the speed [m/s].
    heading_std : float
        Noise on the heading [rad].
    noise_agents : bool
        Noise the other agents' measured states too.
    ekf_agents : bool
        With ``ekf`` and noised agents, track every other agent with its own EKF and show the
        policy the estimates (otherwise the EKF filters the ego state only).
    ego_process_std : tuple of 4 floats
        Per-step process noise of the ego EKF on ``[x, y, yaw, v]`` (:data:`EGO_PROCESS_STD`).
    agent_accel_std : float
        Unknown acceleration of the agent tracks [m/s^2] (:data:`AGENT_ACCEL_STD`).
    drop_rate : float
        Probability that an observation is lost, in [0, 1).
    delay_s : float
        Actuation delay [s], a whole non-negative multiple of the 0.1 s policy period.

    Raises
    ------
    TypeError
        For a switch that is not a bool or a magnitude that is not a real number.
    ValueError
        For a negative or non-finite sigma, a drop rate outside [0, 1), or a delay that is
        negative or not a multiple of 0.1 s; the message names the field and the value.
    """

    noise: bool = False
    drop: bool = False
    delay: bool = False
    ekf: bool = False
    position_std: float = 0.5
    speed_std: float = 0.5
    heading_std: float = 0.02
    noise_agents: bool = True
    ekf_agents: bool = True
    ego_process_std: tuple[float, float, float, float] = EGO_PROCESS_STD
    agent_accel_std: float = AGENT_ACCEL_STD
    drop_rate: float = 0.1
    delay_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("noise", "drop", "delay", "ekf", "noise_agents", "ekf_agents"):
            _flag(name, getattr(self, name))
        for name in ("position_std", "speed_std", "heading_std"):
            if _real(name, getattr(self, name)) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        std = self.ego_process_std
        if not isinstance(std, (tuple, list)) or len(std) != 4:
            raise ValueError(f"ego_process_std must be 4 numbers, got {std!r}")
        if any(_real("ego_process_std", v) < 0 for v in std):
            raise ValueError(f"ego_process_std must be non-negative, got {std!r}")
        object.__setattr__(self, "ego_process_std", tuple(float(v) for v in std))
        if _real("agent_accel_std", self.agent_accel_std) <= 0:
            raise ValueError(f"agent_accel_std must be positive, got {self.agent_accel_std!r}")
        rate = _real("drop_rate", self.drop_rate)
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"drop_rate must lie in [0, 1), got {self.drop_rate!r}")
        delay = _real("delay_s", self.delay_s)
        steps = round(delay / POLICY_DT)
        if delay < 0 or abs(steps * POLICY_DT - delay) > 1e-9:
            raise ValueError(
                f"delay_s must be a non-negative multiple of the {POLICY_DT} s policy period, "
                f"got {self.delay_s!r}"
            )

    # ------------------------------------------------------------------ names
    @classmethod
    def from_name(cls, name: str, ekf: bool = False, **overrides) -> FaultConfig:
        """Return the preset ``name``: one of :data:`FAULT_NAMES` or several joined by ``+``.

        Parameters
        ----------
        name : str
            ``"noise"``, ``"drop"``, ``"delay"``, ``"all"``, ``"none"``, or e.g.
            ``"noise+delay"``; a trailing ``"+ekf"`` turns the EKF on as well.
        ekf : bool
            Turn the EKF on.
        **overrides
            Other :class:`FaultConfig` fields (magnitudes).

        Raises
        ------
        ValueError
            For an unknown or empty name; the message names it.
        """
        if not isinstance(name, str):
            raise TypeError(f"fault name must be a string, got {name!r}")
        switches = {"noise": False, "drop": False, "delay": False, "ekf": bool(ekf)}
        parts = [part.strip() for part in name.split("+")]
        if not name.strip() or any(not part for part in parts):
            raise ValueError(f"empty fault name in {name!r}; choose from {', '.join(FAULT_NAMES)}")
        for part in parts:
            if part == "all":
                switches.update(noise=True, drop=True, delay=True)
            elif part in ("noise", "drop", "delay", "ekf"):
                switches[part] = True
            elif part != "none":
                raise ValueError(
                    f"unknown fault {part!r} in {name!r}; choose from {', '.join(FAULT_NAMES)}"
                )
        return cls(**switches, **overrides)

    @property
    def active(self) -> bool:
        """Whether anything is injected or estimated."""
        return self.noise or self.drop or self.delay or self.ekf

    @property
    def delay_steps(self) -> int:
        """Policy steps between a decision and its application (0 without delay)."""
        return round(self.delay_s / POLICY_DT) if self.delay else 0

    @property
    def label(self) -> str:
        """Short name: ``"none"``, ``"noise"``, ``"all+ekf"``, ``"noise+delay"``, ..."""
        names = [n for n in ("noise", "drop", "delay") if getattr(self, n)]
        if len(names) == 3:
            names = ["all"]
        if self.ekf:
            names.append("ekf")
        return "+".join(names) if names else "none"

    def to_dict(self) -> dict:
        """Return the fields and the label (for ``results.json`` and episode records)."""
        record = {"label": self.label, **asdict(self)}
        record["ego_process_std"] = list(self.ego_process_std)  # as JSON reads it back
        return record


def fault_label(config: FaultConfig | None) -> str:
    """Return ``config.label``, ``"none"`` for ``None``."""
    return "none" if config is None else config.label


def parse_fault_settings(faults: str, ekf: str = "off") -> list[FaultConfig | None]:
    """Return the fault settings of ``hydranext eval --faults FAULTS --ekf EKF``.

    Parameters
    ----------
    faults : str
        Comma-separated settings, each a name of :data:`FAULT_NAMES` or several joined by
        ``+`` (``"none,noise,all"``).
    ekf : {"on", "off", "both"}
        Whether settings with noise see the EKF estimate, the raw measurement, or are run
        both ways. Settings without noise are run once without the EKF (with exact
        measurements the filter passes them through, so it would change nothing).

    Returns
    -------
    list of FaultConfig or None
        In order, ``None`` for ``"none"``.

    Raises
    ------
    ValueError
        For an empty selection, an unknown name, an unknown EKF mode or a duplicated setting;
        the message names it.
    """
    if ekf not in EKF_MODES:
        raise ValueError(f"unknown EKF mode {ekf!r}; choose from {', '.join(EKF_MODES)}")
    names = [name.strip() for name in str(faults).split(",") if name.strip()]
    if not names:
        raise ValueError(f"empty fault selection {faults!r}; choose from {', '.join(FAULT_NAMES)}")
    settings: list[FaultConfig | None] = []
    for name in names:
        base = FaultConfig.from_name(name)
        if not base.noise or base.ekf:
            variants = [base]
        else:
            flags = {"on": [True], "off": [False], "both": [False, True]}[ekf]
            variants = [FaultConfig.from_name(name, ekf=flag) for flag in flags]
        settings.extend(None if not v.active else v for v in variants)
    labels = [fault_label(s) for s in settings]
    duplicated = sorted({label for label in labels if labels.count(label) > 1})
    if duplicated:
        raise ValueError(f"duplicated fault setting {duplicated[0]!r} in {faults!r}")
    return settings


class FaultInjector:
    """Apply a :class:`FaultConfig` to one episode (used by :func:`sim.runner.run_episode`).

    Per step the runner calls :meth:`observe` (instead of the builder), passes the policy's
    output through :meth:`command`, and reports the physical input it applied with
    :meth:`applied`.

    Parameters
    ----------
    config : FaultConfig
        What to inject.
    seed : int
        The episode seed; the noise and drop generators are derived from it.
    dt : float
        Policy period [s].
    params : dynamics.VehicleParams, optional
        Vehicle of the EKF's bicycle (highway-env's by default).
    """

    def __init__(
        self,
        config: FaultConfig,
        seed: int,
        dt: float = POLICY_DT,
        params: VehicleParams | None = None,
    ) -> None:
        if not isinstance(config, FaultConfig):
            raise TypeError(f"faults must be a FaultConfig, got {config!r}")
        self.config = config
        self.dt = float(dt)
        noise_seq, drop_seq = (
            np.random.SeedSequence([abs(int(seed)), stream])
            for stream in (_NOISE_STREAM, _DROP_STREAM)
        )
        self._noise_rng = np.random.default_rng(noise_seq)
        self._drop_rng = np.random.default_rng(drop_seq)
        self.sigma = np.array(
            [config.position_std, config.position_std, config.heading_std, config.speed_std]
        )
        self.estimator = None
        self.agent_tracks = None
        if config.ekf:
            std = tuple(np.maximum(self.sigma, _MIN_MEASUREMENT_STD))
            self.estimator = EgoStateEstimator(
                params, self.dt, process_std=config.ego_process_std, measurement_std=std
            )
            if config.ekf_agents and config.noise and config.noise_agents:
                self.agent_tracks = AgentTracks(
                    self.dt, accel_std=config.agent_accel_std, measurement_std=std
                )
        self._estimating = False
        self._pending: deque = deque()
        self._last = None
        self._last_time: float | None = None
        self.events: list[dict] = []
        self.steps = 0
        self.dropped = 0
        self.safe_controls = 0
        self._sq_err = np.zeros(4)
        self._delivered = 0
        self._agent_sq_err = np.zeros(2)  # position, speed of what the policy saw
        self._agent_count = 0

    # ------------------------------------------------------------------ sensing
    def measure(self, truth: np.ndarray) -> np.ndarray:
        """Return a measurement of the world ``[x, y, yaw, v]`` ``truth`` (noisy if configured)."""
        truth = np.asarray(truth, dtype=float)
        if not self.config.noise:
            return truth.copy()
        return truth + self._noise_rng.normal(0.0, self.sigma)

    def measure_agents(self, states: np.ndarray) -> np.ndarray:
        """Return noisy measurements of agent states ``(n, 4)`` (world ``[x, y, yaw, v]``)."""
        return states + self._noise_rng.normal(0.0, self.sigma, size=states.shape)

    def _agent_sensor(self, time: float):
        """Return the builder's ``agent_sensor``: noisy measurements, tracked if configured."""

        def sense(states: np.ndarray, agents) -> np.ndarray:
            seen = self.measure_agents(states)
            if self.agent_tracks is not None:
                # keyed by the objects (identity): the tracks keep them alive, so a new agent
                # never inherits a vanished one's track
                seen = self.agent_tracks.update(list(agents), seen, time)
            err = seen - states
            self._agent_sq_err += ((err[:, :2] ** 2).sum(), (err[:, 3] ** 2).sum())
            self._agent_count += len(states)
            return seen

        return sense

    def observe(
        self, builder: ObservationBuilder, road, ego, route, time: float, step: int
    ) -> Observation:
        """Return the observation the policy gets this step (noisy, estimated or stale).

        Parameters
        ----------
        builder : sim.observation.ObservationBuilder
            The episode's builder.
        road, ego, route
            As for :meth:`ObservationBuilder.build`.
        time : float
            Simulation time [s].
        step : int
            Policy step, for the events.

        Returns
        -------
        sim.observation.Observation
        """
        cfg = self.config
        self.steps += 1
        truth = np.array([ego.position[0], ego.position[1], ego.heading, ego.speed], dtype=float)
        lost = cfg.drop and bool(self._drop_rng.random() < cfg.drop_rate)
        if lost and self._last is not None:
            self.dropped += 1
            self.events.append({"step": step, "fault": "observation dropped"})
            return self._last
        z = self.measure(truth)
        state = z
        if self.estimator is not None:
            if not self._estimating:
                self.estimator.reset(z)
                self._estimating = True
            else:
                self.estimator.update(z)
            state = self.estimator.state
            # the filter keeps yaw in [-pi, pi); stay on the measurement's branch
            state[2] = z[2] + (state[2] - z[2] + math.pi) % (2.0 * math.pi) - math.pi
        sensor = self._agent_sensor(time) if cfg.noise and cfg.noise_agents else None
        since = self.dt if self._last_time is None else time - self._last_time
        observation = builder.build(
            road, ego, route, time=time, dt=since, ego_state=state, agent_sensor=sensor
        )
        err = state - truth
        err[2] = (err[2] + math.pi) % (2.0 * math.pi) - math.pi
        self._sq_err += err * err
        self._delivered += 1
        self._last, self._last_time = observation, time
        return observation

    # ------------------------------------------------------------------ acting
    def command(self, output: PolicyOutput, step: int) -> PolicyOutput:
        """Return the policy output to apply now: ``output`` itself, or a delayed one.

        Parameters
        ----------
        output : sim.policy.PolicyOutput
            What the policy returned this step.
        step : int
            Policy step, for the events.
        """
        k = self.config.delay_steps
        if k == 0:
            return output
        self._pending.append(output)
        if len(self._pending) > k:
            return self._pending.popleft()
        self.safe_controls += 1
        self.events.append({"step": step, "fault": "delay: safe control (zero accel, straight)"})
        accel, wheel = SAFE_DELAY_CONTROL
        return PolicyOutput(accel=accel, wheel_angle=wheel, info={"delay": "safe control"})

    def applied(self, accel: float, wheel_angle: float) -> None:
        """Predict the EKF over the step with the physical input the simulator applies."""
        if self.estimator is not None and self._estimating:
            self.estimator.predict(float(accel), float(wheel_angle))

    # ------------------------------------------------------------------ report
    def pop_events(self) -> list[dict]:
        """Return the fault events since the last call and forget them."""
        events, self.events = self.events, []
        return events

    def summary(self) -> dict:
        """Return the counts and the RMS error of the delivered ego states."""
        rms = np.sqrt(self._sq_err / max(self._delivered, 1))
        agent_rms = np.sqrt(self._agent_sq_err / max(self._agent_count, 1))
        return {
            "setting": self.config.label,
            "steps": self.steps,
            "dropped_observations": self.dropped,
            "delayed_safe_controls": self.safe_controls,
            "ego_position_error_rms": round(float(math.hypot(rms[0], rms[1])), 4),
            "ego_heading_error_rms": round(float(rms[2]), 5),
            "ego_speed_error_rms": round(float(rms[3]), 4),
            "agent_position_error_rms": round(float(agent_rms[0]), 4),
            "agent_speed_error_rms": round(float(agent_rms[1]), 4),
        }
