"""nuPlan's comfort bounds and Bench2Drive-style windowed comfort of a driven trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's comfort limits (SI units).

    Parameters
    ----------
    min_lon_accel, max_lon_accel : float
        Longitudinal acceleration range [m/s^2].
    max_abs_lat_accel : float
        Lateral acceleration magnitude [m/s^2].
    max_abs_jerk : float
        Magnitude of the jerk vector [m/s^3].
    max_abs_lon_jerk : float
        Longitudinal jerk magnitude [m/s^3].
    max_abs_yaw_rate : float
        [rad/s].
    max_abs_yaw_accel : float
        [rad/s^2].
    """

    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93


def _derivative(values: np.ndarray, dt: float, window: int) -> np.ndarray:
    if values.size < 3:
        return np.zeros_like(values)
    window = min(window, values.size if values.size % 2 == 1 else values.size - 1)
    return savgol_filter(
        values, window_length=window, polyorder=2, deriv=1, delta=dt, mode="interp"
    )


def comfort_signals(states: np.ndarray, dt: float, window: int = 5) -> dict[str, np.ndarray]:
    """Return the six comfort signals of a state trace ``[x, y, yaw, v]`` sampled every ``dt``.

    Derivatives use Savitzky-Golay filters (polynomial order 2, ``window`` samples) as nuPlan
    does. Longitudinal acceleration is the speed derivative, lateral acceleration is
    ``v * yaw_rate``, jerk is the magnitude of the derivative of that acceleration vector.
    """
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 4:
        raise ValueError(f"states must have shape (T, 4), got {states.shape}")
    if not np.isfinite(states).all():
        raise ValueError("states contain NaN or infinity")
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be odd and at least 3, got {window}")
    yaw = np.unwrap(states[:, 2])
    speed = states[:, 3]
    lon_accel = _derivative(speed, dt, window)
    yaw_rate = _derivative(yaw, dt, window)
    lat_accel = speed * yaw_rate
    lon_jerk = _derivative(lon_accel, dt, window)
    lat_jerk = _derivative(lat_accel, dt, window)
    return {
        "lon_accel": lon_accel,
        "lat_accel": lat_accel,
        "jerk": np.hypot(lon_jerk, lat_jerk),
        "lon_jerk": lon_jerk,
        "yaw_rate": yaw_rate,
        "yaw_accel": _derivative(yaw_rate, dt, window),
    }


def comfort_violations(
    signals: dict[str, np.ndarray], bounds: ComfortBounds | None = None
) -> np.ndarray:
    """Return a boolean per sample: does any of the six signals break its bound."""
    b = bounds if bounds is not None else ComfortBounds()
    return (
        (signals["lon_accel"] < b.min_lon_accel)
        | (signals["lon_accel"] > b.max_lon_accel)
        | (np.abs(signals["lat_accel"]) > b.max_abs_lat_accel)
        | (np.abs(signals["jerk"]) > b.max_abs_jerk)
        | (np.abs(signals["lon_jerk"]) > b.max_abs_lon_jerk)
        | (np.abs(signals["yaw_rate"]) > b.max_abs_yaw_rate)
        | (np.abs(signals["yaw_accel"]) > b.max_abs_yaw_accel)
    )


def windowed_comfort(violations: np.ndarray, window: int = 20) -> float:
    """Return the fraction of sliding ``window``-frame windows free of any violation.

    A trace shorter than one window counts as one window.
    """
    violations = np.asarray(violations, dtype=bool)
    if violations.size == 0:
        return 1.0
    if violations.size <= window:
        return float(not violations.any())
    counts = np.convolve(violations.astype(int), np.ones(window, dtype=int), mode="valid")
    return float(np.mean(counts == 0))
