"""Linear time-varying MPC on OSQP.

The quadratic program is the sparse ("simultaneous") form of the problem in
:mod:`controllers.mpc_common`: states, inputs and the path-frame position errors are all
decision variables, and the dynamics, linearised along the previous plan shifted by one step,
enter as equality constraints. The matrices are built once with their full sparsity pattern
(explicit zeros wherever a Jacobian or rotation entry can vanish), so that each call only updates
``q``, ``l``, ``u`` and the values of ``A`` and warm-starts from the shifted previous solution.

Decision vector ``z = [x_0 .. x_N, u_0 .. u_{N-1}, e_1 .. e_N]`` with ``e_k = (e_lon, e_lat)``.
Constraint rows, in order: ``x_0 = state`` (4); ``x_{k+1} - A_k x_k - B_k u_k = c_k`` (4N);
``e_k - R(psi^r_k) p_k = -R(psi^r_k) p^r_k`` (2N); input box, the first one intersected with the
rate window (2N); ``u_k - u_{k-1}`` within the rate limits (2N-2).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from controllers.mpc_common import MPCConfig, MPCTrackerBase, SolveResult
from dynamics import ActuationMap, VehicleParams

#: Solver settings tuned for a warm-started real-time loop.
DEFAULT_OSQP_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "polishing": False,
    "warm_starting": True,
    "check_termination": 5,
    "max_iter": 4000,
    "adaptive_rho": True,
}

_OK = int(osqp.SolverStatus.OSQP_SOLVED)
_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


class OSQPMPCTracker(MPCTrackerBase):
    """Linear time-varying MPC tracker solved with OSQP.

    Parameters
    ----------
    config : MPCConfig, optional
        Horizon, cost weights, bounds and rate limits (shared with the CasADi tracker).
    params : VehicleParams, optional
        Vehicle model parameters; highway-env's vehicle by default.
    dt : float
        Control period and discretisation step [s].
    actuation : ActuationMap, optional
        Map used to express outputs as control tuples.
    solver_settings : Mapping, optional
        OSQP settings that override :data:`DEFAULT_OSQP_SETTINGS`.
    accept_inaccurate : bool
        Treat OSQP's "solved inaccurate" as a success (its status text is still reported).
    cold_iterations : int
        Number of linearise-and-solve passes on a cold start (no previous plan to shift);
        warm calls always do one.

    Notes
    -----
    The linearisation is exact at the linearisation point: ``c_k = F(xbar_k, ubar_k) -
    A_k xbar_k - B_k ubar_k`` with ``F`` the discrete bicycle step. The first linearisation
    state is the measured state, so the first predicted step is exact to first order in the
    input change.
    """

    name = "mpc-osqp"

    def __init__(
        self,
        config: MPCConfig | None = None,
        params: VehicleParams | None = None,
        dt: float = 0.1,
        actuation: ActuationMap | None = None,
        solver_settings: Mapping[str, Any] | None = None,
        accept_inaccurate: bool = True,
        cold_iterations: int = 2,
    ) -> None:
        if isinstance(cold_iterations, bool) or not isinstance(cold_iterations, int):
            raise ValueError(f"cold_iterations must be an integer, got {cold_iterations!r}")
        if cold_iterations < 1:
            raise ValueError(f"cold_iterations must be at least 1, got {cold_iterations}")
        settings = dict(DEFAULT_OSQP_SETTINGS)
        settings.update(solver_settings or {})
        self.solver_settings = settings
        self.accept_inaccurate = bool(accept_inaccurate)
        self.cold_iterations = cold_iterations
        self._solver: osqp.OSQP | None = None
        super().__init__(config, params, dt, actuation)
        self._build()

    # ------------------------------------------------------------------ QP structure
    def _build(self) -> None:
        """Build the index maps, the constant ``P`` and the sparsity pattern of ``A``."""
        N = self.horizon
        cfg = self.config
        dt = self.dt
        nx = 4 * (N + 1)
        nu = 2 * N
        n = nx + nu + 2 * N
        ks = np.arange(N)
        ix = 4 * np.arange(N + 1)  # first column of x_k
        iu = nx + 2 * ks  # first column of u_k
        ie = nx + nu + 2 * ks  # first column of e_{k+1}
        r_dyn = 4 + 4 * ks
        r_path = 4 + 4 * N + 2 * ks
        r_box = 4 + 6 * N + 2 * ks
        r_rate = 4 + 8 * N + 2 * np.arange(N - 1)
        m = 4 + 8 * N + 2 * (N - 1)
        self._n, self._m, self._nx, self._nu = n, m, nx, nu
        self._rows = (r_dyn[0], r_path[0], r_box[0], r_rate[0] if N > 1 else m)

        # ---- cost: 0.5 z'Pz + q'z (constant P)
        factor = np.ones(N)
        factor[-1] = cfg.terminal_factor
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []

        def add(r: np.ndarray, c: np.ndarray, v: np.ndarray) -> None:
            rows.append(np.asarray(r).ravel())
            cols.append(np.asarray(c).ravel())
            vals.append(np.broadcast_to(v, np.shape(r)).ravel())

        x_next = ix[1:]
        add(x_next + 2, x_next + 2, 2.0 * cfg.w_heading * factor)
        add(x_next + 3, x_next + 3, 2.0 * cfg.w_speed * factor)
        add(ie, ie, 2.0 * cfg.w_longitudinal * factor)
        add(ie + 1, ie + 1, 2.0 * cfg.w_lateral * factor)
        add(iu, iu, 2.0 * cfg.w_accel)
        add(iu + 1, iu + 1, 2.0 * cfg.w_wheel)
        rate = 2.0 * np.array([cfg.w_jerk, cfg.w_wheel_rate]) / dt**2
        for j in range(2):
            add(iu + j, iu + j, rate[j])  # (u_k - u_{k-1})^2, k = 0..N-1: u_k^2 terms
            add(iu[:-1] + j, iu[:-1] + j, rate[j])  # ... and u_{k-1}^2 for k >= 1
            add(iu[:-1] + j, iu[1:] + j, -rate[j])  # cross terms (upper triangle)
        P = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        )
        self._P = sp.triu(P.tocsc(), format="csc")
        self._P.sort_indices()

        # index maps for q
        self._q_yaw_idx = x_next + 2
        self._q_v_idx = x_next + 3
        self._q_yaw_coef = -2.0 * cfg.w_heading * factor
        self._q_v_coef = -2.0 * cfg.w_speed * factor
        self._q_u0_idx = iu[0] + np.arange(2)
        self._q_u0_coef = -rate

        # ---- constraints: pattern with a slot per entry. Slots 0..n_const-1 hold constants;
        # then -A_k (N x 16, row-major), -B_k (N x 8), rotation (N x 4).
        a_rows: list[np.ndarray] = []
        a_cols: list[np.ndarray] = []
        const: list[np.ndarray] = []

        def put(r: np.ndarray, c: np.ndarray, v: float | np.ndarray | None) -> None:
            a_rows.append(np.asarray(r).ravel())
            a_cols.append(np.asarray(c).ravel())
            if v is not None:
                const.append(np.broadcast_to(v, np.shape(r)).ravel())

        i4 = np.arange(4)
        i2 = np.arange(2)
        put(i4, ix[0] + i4, 1.0)  # x_0 = state
        put(r_dyn[:, None] + i4, ix[1:, None] + i4, 1.0)  # x_{k+1}
        put(r_path[:, None] + i2, ie[:, None] + i2, 1.0)  # e_k
        put(r_box[:, None] + i2, iu[:, None] + i2, 1.0)  # u_k box
        if N > 1:
            put(r_rate[:, None] + i2, iu[1:, None] + i2, 1.0)  # u_k - u_{k-1}
            put(r_rate[:, None] + i2, iu[:-1, None] + i2, -1.0)
        n_const = sum(c.size for c in const)
        # -A_k at (r_dyn(k) + i, ix(k) + j), order (k, i, j)
        put(
            r_dyn[:, None, None] + i4[None, :, None] + 0 * i4[None, None, :],
            ix[:-1, None, None] + 0 * i4[None, :, None] + i4[None, None, :],
            None,
        )
        # -B_k at (r_dyn(k) + i, iu(k) + j), order (k, i, j)
        put(
            r_dyn[:, None, None] + i4[None, :, None] + 0 * i2[None, None, :],
            iu[:, None, None] + 0 * i4[None, :, None] + i2[None, None, :],
            None,
        )
        # rotation: e_lon row (-c, -s) on (x_k, y_k), e_lat row (s, -c); order (k, 4)
        r_rot = np.stack([r_path, r_path, r_path + 1, r_path + 1], axis=1)
        c_rot = np.stack([ix[1:], ix[1:] + 1, ix[1:], ix[1:] + 1], axis=1)
        put(r_rot, c_rot, None)
        all_rows = np.concatenate(a_rows)
        all_cols = np.concatenate(a_cols)
        nnz = all_rows.size
        tag = sp.coo_matrix((np.arange(1, nnz + 1, dtype=float), (all_rows, all_cols)), (m, n))
        A = tag.tocsc()
        A.sort_indices()
        if A.nnz != nnz:
            raise RuntimeError("internal error: duplicate entries in the constraint pattern")
        self._perm = A.data.astype(np.int64) - 1
        self._A = A
        self._values = np.zeros(nnz)
        self._values[:n_const] = np.concatenate(const)
        self._slot_A = slice(n_const, n_const + 16 * N)
        self._slot_B = slice(n_const + 16 * N, n_const + 24 * N)
        self._slot_rot = slice(n_const + 24 * N, n_const + 28 * N)

        # ---- constant parts of l and u
        lo = np.zeros(m)
        hi = np.zeros(m)
        lo[r_box[0] : r_box[0] + 2 * N] = np.tile(self._lower, N)
        hi[r_box[0] : r_box[0] + 2 * N] = np.tile(self._upper, N)
        if N > 1:
            step = self.bounds.max_step(dt)
            lo[r_rate[0] :] = np.tile(-step, N - 1)
            hi[r_rate[0] :] = np.tile(step, N - 1)
        self._l0, self._u0 = lo, hi

        # Set up once; every value that changes is overwritten before the first solve.
        self._values[self._slot_A] = -np.tile(np.eye(4).ravel(), N)
        self._values[self._slot_rot] = np.tile([-1.0, 0.0, 0.0, -1.0], N)
        A.data = self._values[self._perm]
        self._solver = osqp.OSQP()
        self._solver.setup(self._P, np.zeros(n), A, lo, hi, **self.solver_settings)
        self._rho0 = float(self._solver.settings.rho)
        self._last_qp: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def _reset_solver(self) -> None:
        self._last_y: np.ndarray | None = None
        if self._solver is not None and self._solver.settings is not None:
            # forget the adapted step size too, so that a reset tracker behaves like a new one
            self._solver.update_settings(rho=self._rho0)

    # ------------------------------------------------------------------ per call
    def _qp_vectors(
        self,
        state: np.ndarray,
        ref: np.ndarray,
        previous: np.ndarray,
        window: tuple[np.ndarray, np.ndarray],
        lin_states: np.ndarray,
        lin_inputs: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(q, l, u, Ax, A_k, B_k)`` for one linearisation."""
        accel = lin_inputs[:, 0]
        wheel = lin_inputs[:, 1]
        # the linearisation arrays are the tracker's own (validated state, bounded plan)
        A_k, B_k = self.model.jacobians(lin_states, accel, wheel, self.dt, validate=False)
        f = self.model.step(lin_states, accel, wheel, self.dt, validate=False)
        c_k = (
            f - np.einsum("kij,kj->ki", A_k, lin_states) - np.einsum("kij,kj->ki", B_k, lin_inputs)
        )
        cos = np.cos(ref[:, 2])
        sin = np.sin(ref[:, 2])
        values = self._values
        values[self._slot_A] = -A_k.ravel()
        values[self._slot_B] = -B_k.ravel()
        values[self._slot_rot] = np.column_stack([-cos, -sin, sin, -cos]).ravel()
        Ax = values[self._perm]

        q = np.zeros(self._n)
        q[self._q_yaw_idx] = self._q_yaw_coef * ref[:, 2]
        q[self._q_v_idx] = self._q_v_coef * ref[:, 3]
        q[self._q_u0_idx] = self._q_u0_coef * previous

        r_dyn, r_path, r_box, _ = self._rows
        lo = self._l0.copy()
        hi = self._u0.copy()
        lo[:4] = state
        hi[:4] = state
        lo[r_dyn:r_path] = c_k.ravel()
        hi[r_dyn:r_path] = lo[r_dyn:r_path]
        xr, yr = ref[:, 0], ref[:, 1]
        path = np.column_stack([-cos * xr - sin * yr, sin * xr - cos * yr]).ravel()
        lo[r_path:r_box] = path
        hi[r_path:r_box] = path
        lo[r_box : r_box + 2] = window[0]
        hi[r_box : r_box + 2] = window[1]
        return q, lo, hi, Ax, A_k, B_k

    def _primal_guess(self, states: np.ndarray, inputs: np.ndarray, ref: np.ndarray) -> np.ndarray:
        dx = states[1:, 0] - ref[:, 0]
        dy = states[1:, 1] - ref[:, 1]
        cos = np.cos(ref[:, 2])
        sin = np.sin(ref[:, 2])
        errors = np.column_stack([cos * dx + sin * dy, -sin * dx + cos * dy])
        return np.concatenate([states.ravel(), inputs.ravel(), errors.ravel()])

    def _shifted_dual(self, A_0: np.ndarray) -> np.ndarray | None:
        """Shift the previous dual by one step, block by block."""
        y = self._last_y
        if y is None:
            return None
        r_dyn, r_path, r_box, r_rate = self._rows
        new = np.empty_like(y)
        for start, stop, width in (
            (r_dyn, r_path, 4),
            (r_path, r_box, 2),
            (r_box, r_rate, 2),
            (r_rate, self._m, 2),
        ):
            if stop - start <= width:
                new[start:stop] = y[start:stop]
                continue
            new[start : stop - width] = y[start + width : stop]
            new[stop - width : stop] = y[stop - width : stop]
        # Stationarity in x_0: y_init = A_0' y_dyn_0.
        new[:4] = A_0.T @ new[r_dyn : r_dyn + 4]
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
        solver = self._solver
        N = self.horizon
        states, inputs = guess_states, guess_inputs
        passes = 1 if warm else self.cold_iterations
        y: np.ndarray | None = None
        iterations = 0
        status = "unsolved"
        try:
            for p in range(passes):
                q, lo, hi, Ax, A_k, _ = self._qp_vectors(
                    state, ref, previous, window, states[:N], inputs
                )
                solver.update(q=q, l=lo, u=hi, Ax=Ax)
                if p == 0 and warm:
                    y = self._shifted_dual(A_k[0])
                x0 = self._primal_guess(states, inputs, ref)
                solver.warm_start(x=x0, y=y if y is not None else np.zeros(self._m))
                res = solver.solve(raise_error=False)
                self._last_qp = (q, lo, hi, Ax)
                info = res.info
                iterations += int(info.iter)
                status = str(info.status)
                ok = info.status_val == _OK or (
                    self.accept_inaccurate and info.status_val == _INACCURATE
                )
                x = res.x
                if not ok or x is None or not np.all(np.isfinite(x)):
                    return SolveResult(False, status, iterations, None, None)
                states = x[: self._nx].reshape(N + 1, 4)
                inputs = x[self._nx : self._nx + self._nu].reshape(N, 2)
                # keep the wheel angle strictly inside the model's domain for relinearisation
                inputs = np.clip(inputs, self._lower, self._upper)
                y = res.y
        except (ValueError, RuntimeError, osqp.OSQPException) as exc:
            return SolveResult(False, f"error: {exc}", iterations, None, None)
        self._last_y = None if y is None else y.copy()
        return SolveResult(True, status, iterations, states.copy(), inputs.copy())

    # ------------------------------------------------------------------ introspection
    def qp_matrices(
        self,
    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """Return the last QP solved, ``(P, q, A, l, u)`` in OSQP's form.

        ``P`` is the upper triangle of the Hessian of ``0.5 z'Pz + q'z``; ``l <= Az <= u``.
        For tests and plots; raises ``RuntimeError`` before the first solve.
        """
        if self._last_qp is None:
            raise RuntimeError("no QP has been solved yet")
        q, lo, hi, Ax = self._last_qp
        A = self._A.copy()
        A.data = Ax.copy()
        return self._P.copy(), q.copy(), A, lo.copy(), hi.copy()

    @property
    def layout(self) -> dict[str, slice]:
        """Return where states, inputs and path-frame errors sit in the decision vector."""
        return {
            "states": slice(0, self._nx),
            "inputs": slice(self._nx, self._nx + self._nu),
            "errors": slice(self._nx + self._nu, self._n),
        }
