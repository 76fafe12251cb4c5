"""The waypoint PID follower of TCP, reused by Hydra-MDP and Hydra-NeXt (``PID(T)``).

It reads a trajectory as waypoints 0.5 s apart in the ego frame, steers towards the waypoint
nearest ``aim_distance`` with a PID on the heading angle to it, and sets throttle with a PID on
the speed deficit, braking when the plan asks to stop or the car is too fast. It returns the
paper's control tuple directly; the actuation map gives the physical inputs.

TCP's steer was CARLA's, a fixed fraction of the largest wheel angle at every speed; our tuple's
steer is a fraction of a speed-dependent wheel-angle budget (see :class:`ActuationMap`). To keep
the published gains meaningful the steering PID's output is read the CARLA way, as a fraction of
``PIDConfig.full_steer_wheel_angle``, and then re-expressed as a tuple steer at the current speed
(clipped to [-1, 1]). Read through our map directly, the same gains steer about 16 times too
weakly at 25 m/s and the lane change overshoots by metres.

The gains are the published ones, which were tuned for CARLA at 20 Hz; the PID's integral is a
window mean and its derivative a per-call difference, exactly as in TCP, so at 10 Hz the window
spans twice the time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from controllers.base import ReferenceTrajectory, Tracker, TrackerOutput, TrackerStatus
from dynamics import ActuationMap, Control, VehicleParams
from dynamics.frames import world_to_ego


class WindowPID:
    """TCP's PID: integral = mean of the last ``window`` errors, derivative = last difference.

    Parameters
    ----------
    kp, ki, kd : float
        Gains.
    window : int
        Number of past errors averaged by the integral term.
    """

    def __init__(self, kp: float, ki: float, kd: float, window: int) -> None:
        if window < 2:
            raise ValueError(f"window must be at least 2, got {window}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.window = int(window)
        self.reset()

    def reset(self) -> None:
        """Fill the window with zeros."""
        self._errors: deque[float] = deque([0.0] * self.window, maxlen=self.window)

    def step(self, error: float) -> float:
        """Push ``error`` and return the PID output."""
        self._errors.append(float(error))
        integral = float(np.mean(self._errors))
        derivative = self._errors[-1] - self._errors[-2]
        return self.kp * error + self.ki * integral + self.kd * derivative


@dataclass(frozen=True)
class PIDConfig:
    """Gains and thresholds of the waypoint PID (TCP's published defaults).

    Parameters
    ----------
    turn_kp, turn_ki, turn_kd : float
        Steering PID gains on the heading angle to the aim point (in units of 90 degrees).
    turn_window : int
        Steering integral window.
    speed_kp, speed_ki, speed_kd : float
        Throttle PID gains on the clipped speed deficit [m/s].
    speed_window : int
        Throttle integral window.
    max_throttle : float
        Throttle cap.
    brake_speed : float
        Brake when the desired speed is below this [m/s].
    brake_ratio : float
        Brake when ``speed / desired_speed`` exceeds this.
    clip_delta : float
        Speed deficit clipped to ``[0, clip_delta]`` before the throttle PID [m/s].
    aim_distance : float
        Distance of the steering aim point [m].
    waypoint_spacing : float
        Time between the waypoints read from the reference [s].
    num_waypoints : int
        Number of waypoints read (6 = 3 s, as pi_traj predicts).
    full_steer_wheel_angle : float
        Wheel angle [rad] of a steering-PID output of 1 (CARLA-style steer); highway-env's
        largest wheel angle by default.
    """

    turn_kp: float = 0.75
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_window: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 40
    max_throttle: float = 0.75
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    clip_delta: float = 0.25
    aim_distance: float = 4.0
    waypoint_spacing: float = 0.5
    num_waypoints: int = 6
    full_steer_wheel_angle: float = math.pi / 4

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        for name in ("turn_kp", "turn_ki", "turn_kd", "speed_kp", "speed_ki", "speed_kd"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        for name in ("turn_window", "speed_window", "num_waypoints"):
            if not isinstance(getattr(self, name), int):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        for name in ("turn_window", "speed_window"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be at least 2, got {getattr(self, name)!r}")
        for name in (
            "aim_distance",
            "waypoint_spacing",
            "brake_ratio",
            "max_throttle",
            "full_steer_wheel_angle",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.num_waypoints < 2:
            raise ValueError(f"num_waypoints must be at least 2, got {self.num_waypoints}")


class PIDTracker(Tracker):
    """TCP / Hydra-NeXt waypoint PID behind the tracker interface.

    Parameters
    ----------
    config : PIDConfig, optional
        Gains and thresholds; the published defaults otherwise.
    params, dt, actuation
        See :class:`controllers.base.Tracker`.
    """

    name = "pid"

    def __init__(
        self,
        config: PIDConfig | None = None,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
    ) -> None:
        super().__init__(params, dt, actuation)
        self.config = config if config is not None else PIDConfig()
        c = self.config
        self.turn = WindowPID(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window)
        self.speed = WindowPID(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)

    def reset(self) -> None:
        """Clear both PID windows."""
        self.turn.reset()
        self.speed.reset()

    def desired_speed(self, waypoints: np.ndarray) -> float:
        """TCP's desired speed: the mean waypoint spacing over ``waypoint_spacing`` [m/s]."""
        spacing = np.linalg.norm(np.diff(np.asarray(waypoints, dtype=float), axis=0), axis=1)
        return float(spacing.mean() / self.config.waypoint_spacing)

    def brakes(self, desired_speed: float, speed: float) -> bool:
        """TCP's brake rule: the plan is nearly stopped, or much slower than the car."""
        c = self.config
        return desired_speed < c.brake_speed or speed / max(desired_speed, 1e-6) > c.brake_ratio

    def control_from_waypoints(self, waypoints: np.ndarray, speed: float) -> Control:
        """Return TCP's control tuple for ego-frame waypoints (x forward, y right), 0.5 s apart.

        Parameters
        ----------
        waypoints : ndarray, shape (K, 2)
            Future positions in the ego frame, the first one ``waypoint_spacing`` ahead.
        speed : float
            Current speed [m/s].
        """
        c = self.config
        waypoints = np.asarray(waypoints, dtype=float)
        if waypoints.ndim != 2 or waypoints.shape[1] != 2 or waypoints.shape[0] < 2:
            raise ValueError(f"waypoints must have shape (K>=2, 2), got {waypoints.shape}")
        if not np.isfinite(waypoints).all():
            raise ValueError("waypoints contain NaN or infinity")
        if isinstance(speed, bool) or not isinstance(speed, (int, float, np.integer, np.floating)):
            raise ValueError(f"speed must be a number, got {speed!r}")
        if not math.isfinite(speed):
            raise ValueError(f"speed must be finite, got {speed!r}")
        desired_speed = self.desired_speed(waypoints)
        midpoints = np.linalg.norm(0.5 * (waypoints[1:] + waypoints[:-1]), axis=1)
        aim = waypoints[int(np.argmin(np.abs(midpoints - c.aim_distance)))]
        angle = math.atan2(aim[1], aim[0]) / (math.pi / 2)
        if speed < 0.01:
            angle = 0.0
        pid_steer = float(np.clip(self.turn.step(angle), -1.0, 1.0))
        wheel = pid_steer * c.full_steer_wheel_angle
        steer = float(np.clip(wheel / self.actuation.wheel_angle_budget(speed), -1.0, 1.0))
        brake = self.brakes(desired_speed, speed)
        delta = float(np.clip(desired_speed - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0
        return Control(int(brake), throttle, steer)

    def _track(self, state: np.ndarray, reference: ReferenceTrajectory) -> TrackerOutput:
        c = self.config
        times = c.waypoint_spacing * np.arange(1, c.num_waypoints + 1)
        world = reference.sample(times)[:, :2]
        control = self.control_from_waypoints(world_to_ego(world, state[:3]), float(state[3]))
        accel, wheel = self.actuation.to_physical(control.as_array(), state[3])
        return TrackerOutput(float(accel), float(wheel), TrackerStatus(), control=control)
