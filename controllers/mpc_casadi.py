"""Nonlinear MPC with CasADi: the problem of :mod:`controllers.mpc_common` on the exact bicycle.

The problem is written once with :class:`casadi.Opti` (multiple shooting: states, inputs and the
input changes ``u_k - u_{k-1}`` are decision variables, the bicycle's CasADi step is the equality
constraint) and compiled with ``Opti.to_function`` into a single function of the current state,
the reference samples, the previous input, the first-input window and the warm-start guesses
(primal and constraint multipliers). Each call evaluates that function; solver failures are read
from its statistics (``return_status`` / ``success``, which ``Function.stats()`` of the compiled
function reports for its last call), never raised.

Robustness notes for ``sqpmethod`` + ``qrqp`` (measured on this project's scenarios): with the
input boxes and rate limits as general constraint rows, qrqp cycles between active sets
(hundreds of milliseconds, then a failure) whenever bounds and rate limits are active together;
making every inequality a simple variable bound (the input-change variables plus
``detect_simple_bounds``) removes that. Far from the reference the exact Lagrangian Hessian is
indefinite; ``convexify_strategy="eigen-clip"`` keeps the QPs convex.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

import casadi as ca
import numpy as np

from controllers.mpc_common import MPCConfig, MPCTrackerBase, SolveResult
from dynamics import ActuationMap, VehicleParams

Solver = Literal["sqpmethod", "ipopt"]
_SOLVERS = ("sqpmethod", "ipopt")


def default_solver_options(solver: Solver, horizon: int = 20) -> dict[str, Any]:
    """Return quiet solver options tuned for a warm-started real-time loop.

    Parameters
    ----------
    solver : {"sqpmethod", "ipopt"}
        CasADi NLP solver plugin.
    horizon : int
        Number of MPC steps; sizes the QP solver's iteration limit.

    Returns
    -------
    dict
        Options for ``Opti.solver``; sqpmethod uses the ``qrqp`` active-set QP solver.
    """
    if solver == "sqpmethod":
        return {
            "expand": True,
            # input boxes as variable bounds: with them as constraint rows qrqp can cycle
            "detect_simple_bounds": True,
            "qpsol": "qrqp",
            "qpsol_options": {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
                # an active-set QP on an indefinite Hessian can cycle: fail fast instead
                # (a cold start activates at most a few bounds per step)
                "max_iter": 10 * horizon,
            },
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            # The exact Lagrangian Hessian turns indefinite when the reference is far off (large
            # multipliers on the dynamics); clipping its eigenvalues keeps every QP convex.
            "convexify_strategy": "eigen-clip",
            "max_iter": 30,
            "tol_pr": 1e-6,
            "tol_du": 1e-6,
            "error_on_fail": False,
        }
    if solver == "ipopt":
        return {
            "expand": True,
            "detect_simple_bounds": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": 200,
                "tol": 1e-6,
                "acceptable_tol": 1e-4,
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "mu_init": 1e-3,
            },
        }
    raise ValueError(f"solver must be one of {_SOLVERS}, got {solver!r}")


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


class CasadiNMPCTracker(MPCTrackerBase):
    """Nonlinear MPC tracker on CasADi (``sqpmethod`` + ``qrqp`` by default, or IPOPT).

    Parameters
    ----------
    config : MPCConfig, optional
        Horizon, cost weights, bounds and rate limits (shared with the OSQP tracker).
    params : VehicleParams, optional
        Vehicle model parameters; highway-env's vehicle by default.
    dt : float
        Control period and discretisation step [s].
    actuation : ActuationMap, optional
        Map used to express outputs as control tuples.
    solver : {"sqpmethod", "ipopt"}
        CasADi NLP solver.
    solver_options : Mapping, optional
        Options merged (recursively) over :func:`default_solver_options`.

    Notes
    -----
    The dynamics are the bicycle's own CasADi expression
    (:meth:`KinematicBicycle.casadi_step_function`), so the NMPC predicts with exactly the model
    that the LTV tracker linearises.
    """

    name = "mpc-casadi"

    def __init__(
        self,
        config: MPCConfig | None = None,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
        solver: Solver = "sqpmethod",
        solver_options: Mapping[str, Any] | None = None,
    ) -> None:
        if solver not in _SOLVERS:
            raise ValueError(f"solver must be one of {_SOLVERS}, got {solver!r}")
        self.solver = solver
        horizon = config.horizon if isinstance(config, MPCConfig) else MPCConfig().horizon
        base = default_solver_options(solver, horizon)
        extra = dict(solver_options or {})
        if "qpsol" in extra and extra["qpsol"] != base.get("qpsol"):
            base.pop("qpsol_options", None)  # those options belong to the default QP solver
        self.solver_options = _merge(base, extra)
        super().__init__(config, params, dt, actuation)
        self._build()

    def _build(self) -> None:
        """Write the NLP with ``casadi.Opti`` and compile it into one function."""
        N = self.horizon
        cfg = self.config
        dt = self.dt
        opti = ca.Opti()
        X = opti.variable(4, N + 1)
        U = opti.variable(2, N)
        D = opti.variable(2, N)  # input changes u_k - u_{k-1}
        x0 = opti.parameter(4)
        ref = opti.parameter(4, N)
        previous = opti.parameter(2)
        window_lo = opti.parameter(2)
        window_hi = opti.parameter(2)

        # Constraint groups in the order they are added, so that the multipliers can be shifted.
        groups: dict[str, slice] = {}

        def constrain(name: str, expr: Any) -> None:
            start = int(opti.ng)
            opti.subject_to(expr)
            groups[name] = slice(start, int(opti.ng))

        step = self.model.casadi_step_function(dt).map(N)
        constrain("initial", X[:, 0] == x0)
        constrain("dynamics", X[:, 1:] == step(X[:, :N], U))

        factor = np.ones(N)
        factor[-1] = cfg.terminal_factor
        factor_dm = ca.DM(factor).T
        dx = X[0, 1:] - ref[0, :]
        dy = X[1, 1:] - ref[1, :]
        cos = ca.cos(ref[2, :])
        sin = ca.sin(ref[2, :])
        e_lon = cos * dx + sin * dy
        e_lat = -sin * dx + cos * dy
        tracking = (
            cfg.w_longitudinal * e_lon**2
            + cfg.w_lateral * e_lat**2
            + cfg.w_heading * (X[2, 1:] - ref[2, :]) ** 2
            + cfg.w_speed * (X[3, 1:] - ref[3, :]) ** 2
        )
        cost = ca.sum2(factor_dm * tracking)
        cost += cfg.w_accel * ca.sumsqr(U[0, :]) + cfg.w_wheel * ca.sumsqr(U[1, :])
        rates = D / dt
        cost += cfg.w_jerk * ca.sumsqr(rates[0, :]) + cfg.w_wheel_rate * ca.sumsqr(rates[1, :])
        opti.minimize(cost)

        # The input changes are variables of their own, so that every inequality is a simple
        # bound on one variable (an active-set QP solver cycles less on those).
        constrain("changes", ca.horzcat(U[:, 0] - previous, U[:, 1:] - U[:, :-1]) == D)
        lower, upper = self.bounds.lower, self.bounds.upper
        constrain("window", opti.bounded(window_lo, U[:, 0], window_hi))
        constrain("box_0", opti.bounded(lower[0], U[0, 1:], upper[0]))
        constrain("box_1", opti.bounded(lower[1], U[1, 1:], upper[1]))
        max_step = self.bounds.max_step(dt)
        for j in range(2):
            if math.isfinite(max_step[j]):
                constrain(f"rate_{j}", opti.bounded(-max_step[j], D[j, 1:], max_step[j]))
        self._groups = groups

        opti.solver(self.solver, self.solver_options)
        self._n_g = int(opti.ng)
        self._function = opti.to_function(
            "nmpc_tracker",
            [x0, ref, previous, window_lo, window_hi, X, U, D, opti.lam_g],
            [U, X, opti.lam_g],
            ["x0", "ref", "u_prev", "u0_lo", "u0_hi", "X_guess", "U_guess", "D_guess", "lam_guess"],
            ["U", "X", "lam"],
        )

    def _reset_solver(self) -> None:
        self._last_lam: np.ndarray | None = None

    @property
    def function(self) -> ca.Function:
        """Return the compiled CasADi function (inputs and outputs named as in ``_build``)."""
        return self._function

    def _shifted_multipliers(self) -> np.ndarray | None:
        """Shift the previous constraint multipliers by one step, group by group."""
        lam = self._last_lam
        if lam is None:
            return None
        g = self._groups
        new = lam.copy()
        for name, width in (("dynamics", 4), ("changes", 2)):
            seg = lam[g[name]]
            new[g[name]] = np.concatenate([seg[width:], seg[-width:]])
        window = np.zeros(2)
        for j in range(2):
            for name in (f"box_{j}", f"rate_{j}"):
                if name in g:
                    seg = lam[g[name]]
                    window[j] += seg[0]  # the constraint on u_1 becomes one on u_0
                    new[g[name]] = np.concatenate([seg[1:], seg[-1:]])
        new[g["window"]] = window
        return new

    def _solve(
        self,
        state: np.ndarray,
        ref: np.ndarray,
        previous: np.ndarray,
        window: tuple[np.ndarray, np.ndarray],
        guess_states: np.ndarray,
        guess_inputs: np.ndarray,
        warm: bool,
    ) -> SolveResult:
        lam = self._shifted_multipliers() if warm else None
        if lam is None:
            lam = np.zeros(self._n_g)
        try:
            U, X, lam_out = self._function(
                state,
                ref.T,
                previous,
                window[0],
                window[1],
                guess_states.T,
                guess_inputs.T,
                np.diff(np.vstack([previous, guess_inputs]), axis=0).T,
                lam,
            )
            stats = self._function.stats()
        except RuntimeError as exc:
            return SolveResult(False, f"error: {exc}", 0, None, None)
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", 0))
        inputs = np.asarray(U.full()).T
        states = np.asarray(X.full()).T
        success = bool(stats.get("success", False))
        if success:
            success = self._feasible(state, states, inputs, window)
            if not success:
                status = f"{status} (constraint violation)"
        if not success:
            return SolveResult(False, status, iterations, None, None)
        self._last_lam = np.asarray(lam_out.full()).ravel()
        return SolveResult(True, status, iterations, states, inputs)

    def _feasible(
        self,
        state: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        window: tuple[np.ndarray, np.ndarray],
        tol: float = 1e-4,
    ) -> bool:
        """Check a returned solution: finite, within the bounds, starting at the state."""
        if not (np.isfinite(states).all() and np.isfinite(inputs).all()):
            return False
        if np.abs(states[0] - state).max() > tol:
            return False
        if (inputs < self._lower - tol).any() or (inputs > self._upper + tol).any():
            return False
        return bool((inputs[0] >= window[0] - tol).all() and (inputs[0] <= window[1] + tol).all())
