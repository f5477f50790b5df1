"""Quadratic program at the heart of a CBF safety filter.

The filter solves, at every control step,

.. code-block:: text

    min_{u, s}  ||u - u0||^2 + slack_cost * s
    s.t.        G u + s * 1 >= b        (one row per CBF constraint, one shared slack s)
                s >= 0
                u_min <= u <= u_max     (elementwise)

with ``m`` inputs and ``n_c`` constraint rows. The number of rows is fixed at
construction so that the solver can be set up once and only its data updated
per call.

Four backends are provided:

* ``"daqp"`` (default): DAQP (Arnstrom, Bemporad and Axehill, IEEE TAC 2022; the ``daqp`` package), an exact
  dual active-set solver in C, on the hard-constrained problem (slack at zero), its workspace set up once and
  only the data updated per call: ~10-20 us for the filters' few inputs and tens of rows. A problem it finds
  infeasible (it then needs the slack), cannot finish (iteration limit, cycling) or answers with a row
  missed goes to the Clarabel path below, so results and statuses are those of the slack-relaxed problem.
  One difference, on purpose: a feasible problem whose multipliers sum beyond ``slack_cost`` gets its exact
  hard-constrained solution (slack 0), where the penalty formulation would trade a small slack for cost.
* ``"active_set"``: the same hard-constrained problem through the hand-written dual active-set method of
  :mod:`kcbf.safety.active_set` (plain Python and numpy, no compiled code), with the same hand-over to
  Clarabel. An independent implementation of the exact path, slower than DAQP once a row is active.
* ``"clarabel"``: calls Clarabel directly. The solver is built once
  with a fixed sparsity pattern (the ``G`` block is stored densely, explicit
  zeros included) and each :meth:`CBFQP.solve` only pushes new ``q``, ``A``
  values and ``b`` into it via ``DefaultSolver.update``.
* ``"cvxpy"``: a DPP-compliant cvxpy problem built once with parameters for
  ``G``, ``b`` and ``u0``, solved with Clarabel through cvxpy. Slower; the reference statement of the QP.

Both exact paths first try the nominal input itself: when u0 meets every row and the box (to 1e-11
absolute, the active-set method's first test), it is the solution and no solver is called (the common case
of a filter: nothing is active).

Neither backend raises from the solver path: failures are reported through
:class:`QPResult` (``ok=False`` and a ``status`` string), so that the caller
can fall back to a safe backup action.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from kcbf import _jit
from kcbf._arrays import all_finite
from kcbf.safety import active_set, kernels
from kcbf.safety.certify import bounded_nominal, nominal_reach

__all__ = ["QPResult", "CBFQP", "project_halfspace"]

_BACKENDS = ("daqp", "active_set", "clarabel", "cvxpy")
_EXACT = ("daqp", "active_set")  # hard-constrained first, Clarabel for the problems that need the slack

# Interior-point tolerances (Clarabel's duality-gap / feasibility tolerances). Tighter than
# Clarabel's 1e-8 default: the slack penalty (~1e6) makes the KKT system badly scaled, and at 1e-8
# near-degenerate feasible problems were only accurate to a few 1e-6 in u; 1e-10 costs ~1 iteration.
# With a positive slack the objective is ~slack_cost * s, so the relative gap still only pins u
# to roughly 1e-6 .. 1e-4 in that (already unsafe) regime; the slack itself stays accurate.
_TOL_GAP_ABS = 1e-10
_TOL_GAP_REL = 1e-10
_TOL_FEAS = 1e-10
# The exact paths take u0 itself when it lies in the box and G u0 - b >= -_MET_TOL (absolute: the first test
# of the active-set method); DAQP runs at primal tolerance _DAQP_PRIMAL_TOL and its answer must meet every row
# to _DAQP_CHECK_TOL max(1, |b_i|), else Clarabel answers.
_F64 = np.dtype(np.float64)
_MET_TOL = 1e-11
_DAQP_PRIMAL_TOL = 1e-12
_DAQP_CHECK_TOL = 1e-9
# Interior-point answers with slack below _POLISH_SLACK are polished to the exact KKT point of the rows within
# _POLISH_BAND (relative) of equality (CBFQP._polish); the polished point must lie within 10 bands of u.
_POLISH_SLACK = 1e-9
_POLISH_BAND = 1e-4


@dataclass
class QPResult:
    """Outcome of one :meth:`CBFQP.solve` call.

    Attributes:
        u: ``(m,)`` float64 optimal input, or ``None`` when ``ok`` is False.
        slack: Optimal shared slack ``s`` (``nan`` when ``ok`` is False).
        status: ``"solved"``, ``"nonfinite_data"``, ``"solver_error: <msg>"``,
            ``"not_solved: <solver status>"`` or ``"nonfinite_solution"``.
        ok: True iff ``u`` is a finite solution that may be applied.
        solve_time: Wall time in seconds of the whole :meth:`CBFQP.solve`
            call (``time.perf_counter``), including input checks.
        active: ``(n_c,)`` bool mask of rows with
            ``G u + s - b <= active_tol * max(1, |b|)``; all False when not ok.
    """

    u: np.ndarray | None
    slack: float
    status: str
    ok: bool
    solve_time: float
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


def project_halfspace(g: np.ndarray, b: float, u0: np.ndarray) -> np.ndarray:
    """Euclidean projection of ``u0`` onto the half-space ``{u : g . u >= b}``.

    Closed form: ``u0 + max(0, b - g . u0) / ||g||^2 * g``.

    Args:
        g: ``(m,)`` constraint normal.
        b: Scalar right-hand side.
        u0: ``(m,)`` point to project.

    Returns:
        ``(m,)`` float64 projected point.

    Raises:
        ValueError: If shapes disagree, or ``g == 0`` while ``b > 0`` (empty set).
    """
    g = np.asarray(g, dtype=np.float64)
    u0 = np.asarray(u0, dtype=np.float64)
    b = float(b)
    if g.ndim != 1:
        raise ValueError(f"g must be 1-D, got shape {g.shape}")
    if u0.shape != g.shape:
        raise ValueError(f"u0 must have shape {g.shape}, got {u0.shape}")
    gg = float(g @ g)
    viol = b - float(g @ u0)
    if gg == 0.0:
        if b > 0.0:
            raise ValueError("g is zero and b > 0: the half-space is empty")
        return u0.copy()
    return u0 + (max(0.0, viol) / gg) * g


def _as_bound(value, m: int, name: str) -> np.ndarray:
    """Converts a box bound to a finite float64 ``(m,)`` array or raises ValueError."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a float array of shape ({m},): {exc}") from exc
    if arr.shape != (m,):
        raise ValueError(f"{name} must have shape ({m},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    return arr


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


class CBFQP:
    """Slack-relaxed, box-constrained CBF quadratic program with a fixed size.

    Args:
        m: Number of inputs (>= 1).
        n_constraints: Number of CBF constraint rows ``n_c`` (>= 1), fixed.
        u_min (numpy.ndarray): ``(m,)`` finite lower input bounds.
        u_max (numpy.ndarray): ``(m,)`` finite upper input bounds, ``u_min <= u_max``.
        slack_cost: Linear cost on the shared slack (> 0). Large values make
            the slack an exact penalty: it is zero whenever the constraints are
            feasible within the box (for slack_cost above the optimal
            multiplier sum).
        backend: ``"daqp"`` (exact, default), ``"active_set"`` (exact, hand-written), ``"clarabel"``
            (direct) or ``"cvxpy"``.
        active_tol: Relative tolerance for the ``active`` mask (>= 0).
        max_iter: Interior-point iteration limit (>= 1).
        time_limit: Optional solver time limit in seconds (> 0).

    Attributes:
        m: Number of inputs.
        n_constraints: Number of constraint rows.
        u_min: ``(m,)`` lower bounds (copy).
        u_max: ``(m,)`` upper bounds (copy).
        solver: The ``clarabel.DefaultSolver`` (every backend but cvxpy: the exact paths hand it the
            problems that need the slack; ``None`` for cvxpy).
        problem: The ``cvxpy.Problem`` (cvxpy backend; ``None`` for clarabel).
        data_updates: True when the clarabel backend updates data in place;
            False when it has to rebuild the solver per call.
        last_path: the path of the last solve: ``"nominal"`` (u0 itself), ``"daqp"``, ``"active_set"``,
            ``"clarabel"`` or ``"cvxpy"``.

    Raises:
        ValueError: On invalid arguments; the message names the argument.
    """

    def __init__(
        self,
        m: int,
        n_constraints: int,
        u_min,
        u_max,
        slack_cost: float = 1e6,
        backend: str = "daqp",
        active_tol: float = 1e-6,
        max_iter: int = 200,
        time_limit: float | None = None,
    ) -> None:
        if not _is_int(m) or m < 1:
            raise ValueError(f"m must be an integer >= 1, got {m!r}")
        if not _is_int(n_constraints) or n_constraints < 1:
            raise ValueError(f"n_constraints must be an integer >= 1, got {n_constraints!r}")
        m = int(m)
        n_c = int(n_constraints)
        u_min = _as_bound(u_min, m, "u_min")
        u_max = _as_bound(u_max, m, "u_max")
        if np.any(u_min > u_max):
            raise ValueError("u_min must be <= u_max elementwise")
        try:
            slack_cost = float(slack_cost)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"slack_cost must be a positive float, got {slack_cost!r}") from exc
        if not (np.isfinite(slack_cost) and slack_cost > 0.0):
            raise ValueError(f"slack_cost must be finite and > 0, got {slack_cost!r}")
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        try:
            active_tol = float(active_tol)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"active_tol must be a float >= 0, got {active_tol!r}") from exc
        if not (np.isfinite(active_tol) and active_tol >= 0.0):
            raise ValueError(f"active_tol must be finite and >= 0, got {active_tol!r}")
        if not _is_int(max_iter) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        if time_limit is not None:
            try:
                time_limit = float(time_limit)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"time_limit must be None or a float > 0, got {time_limit!r}") from exc
            if not time_limit > 0.0:  # also rejects nan
                raise ValueError(f"time_limit must be None or > 0, got {time_limit!r}")

        self.m = m
        self.n_constraints = n_c
        self.u_min = u_min
        self.u_max = u_max
        self.slack_cost = slack_cost
        self.backend = backend
        self.active_tol = active_tol
        self.max_iter = int(max_iter)
        self.time_limit = time_limit
        self.solver = None
        self.problem = None
        self.data_updates = False
        self.nominal_reach = nominal_reach(u_min, u_max)  # kcbf.safety.certify.bounded_nominal

        self.last_path = ""
        if backend == "clarabel":
            self._init_clarabel()
        elif backend == "active_set":
            self._init_active_set()
        elif backend == "daqp":
            self._init_daqp()
        else:
            self._init_cvxpy()
        # the box to _MET_TOL, as Python floats (`_nominal`)
        self._box = ([a - _MET_TOL for a in u_min.tolist()], [c + _MET_TOL for c in u_max.tolist()])
        self._box_np = tuple(np.array(v, dtype=np.float64) for v in self._box)  # the compiled nominal test
        self._shapes = ((self.n_constraints, self.m), (self.n_constraints,), (self.m,))
        # the polish's rows [G; I; -I] >= [b; u_min; -u_max], G and b per call (interior-point answers)
        self._polish_rows = np.concatenate([np.zeros((n_c, m)), np.eye(m), -np.eye(m)])
        self._polish_rhs = np.concatenate([np.zeros(n_c), self.u_min, -self.u_max])
        if backend in _EXACT and _jit.enabled():
            self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernels `solve` calls, on zeros, so that the first
        control step whose nominal input misses a row does not pay for it (a second or more the first time
        in a fresh environment)."""
        G, b, u = np.zeros(self._shapes[0]), np.zeros(self._shapes[1]), np.zeros(self.m)
        scale, active = np.ones(self.n_constraints), np.empty(self.n_constraints, dtype=np.bool_)
        lo, hi = self._box_np
        try:
            kernels.nominal_rows(G, b, u, _MET_TOL, self.active_tol, lo, hi, scale, active)
            kernels.solution_rows(G, b, u, 0.0, _DAQP_CHECK_TOL, self.active_tol, scale, active)
            kernels.rows_met(G, b, u, 0.0)
        except Exception as exc:  # noqa: BLE001 - a numba compile error: the numpy paths answer instead
            if not isinstance(exc, _jit.numba.core.errors.NumbaError):  # pragma: no cover
                raise
            _jit.disable(f"CBFQP kernels: {exc}")

    # ------------------------------------------------------------------ clarabel
    def _init_clarabel(self) -> None:
        """Builds the fixed-pattern Clarabel problem and solver.

        Variables ``w = [u; s]`` (size ``m + 1``). Constraint rows of ``A w <= b_c``
        (one NonnegativeCone of size ``n_c + 1 + 2 m``):

        * rows ``0..n_c-1``:       ``[-G, -1] w <= -b``
        * row ``n_c``:             ``[0, -1] w <= 0``
        * rows ``n_c+1..n_c+m``:   ``[I, 0] w <= u_max``
        * rows ``n_c+m+1..``:      ``[-I, 0] w <= -u_min``

        ``A`` is CSC; column ``j < m`` holds ``n_c`` dense ``-G[:, j]`` entries
        followed by ``+1`` (upper bound row) and ``-1`` (lower bound row); column
        ``m`` holds ``n_c + 1`` entries ``-1``. Hence the ``G`` block of the
        value array is the strided view ``data[:m*(n_c+2)].reshape(m, n_c+2)[:, :n_c]``
        which equals ``-G.T``.
        """
        import clarabel
        import scipy.sparse as sp

        m, n_c = self.m, self.n_constraints
        n_var = m + 1
        n_row = n_c + 1 + 2 * m
        col_len = n_c + 2

        # --- P = 2 * diag(1, ..., 1, 0), upper triangular CSC; store only the u diagonal.
        p_indptr = np.empty(n_var + 1, dtype=np.int64)
        p_indptr[: m + 1] = np.arange(m + 1)
        p_indptr[m + 1] = m
        p_data = np.full(m, 2.0, dtype=np.float64)
        p_indices = np.arange(m, dtype=np.int64)
        self._P = sp.csc_matrix((p_data, p_indices, p_indptr), shape=(n_var, n_var))

        # --- A with explicit, fixed pattern.
        nnz = m * col_len + (n_c + 1)
        a_data = np.empty(nnz, dtype=np.float64)
        a_indices = np.empty(nnz, dtype=np.int64)
        a_indptr = np.empty(n_var + 1, dtype=np.int64)
        for j in range(m):
            start = j * col_len
            a_indptr[j] = start
            a_indices[start : start + n_c] = np.arange(n_c)
            a_indices[start + n_c] = n_c + 1 + j
            a_indices[start + n_c + 1] = n_c + 1 + m + j
            a_data[start : start + n_c] = 0.0  # G block, filled per solve (explicit zeros kept)
            a_data[start + n_c] = 1.0
            a_data[start + n_c + 1] = -1.0
        a_indptr[m] = m * col_len
        a_indices[m * col_len :] = np.arange(n_c + 1)
        a_data[m * col_len :] = -1.0
        a_indptr[m + 1] = nnz
        self._A_data = a_data
        self._A_G = a_data[: m * col_len].reshape(m, col_len)[:, :n_c]  # view == -G.T
        self._A_pattern = (a_indices, a_indptr, (n_row, n_var))
        self._sp = sp

        # --- q and b_c.
        self._q = np.zeros(n_var, dtype=np.float64)
        self._q[m] = self.slack_cost
        self._bc = np.zeros(n_row, dtype=np.float64)
        self._bc[n_c + 1 : n_c + 1 + m] = self.u_max
        self._bc[n_c + 1 + m :] = -self.u_min
        self._bc_b = self._bc[:n_c]  # view == -b
        self._x = np.empty(n_var, dtype=np.float64)
        self._cones = [clarabel.NonnegativeConeT(n_row)]

        st = clarabel.DefaultSettings()
        st.verbose = False
        st.max_iter = self.max_iter
        if self.time_limit is not None:
            st.time_limit = self.time_limit
        st.tol_gap_abs = _TOL_GAP_ABS
        st.tol_gap_rel = _TOL_GAP_REL
        st.tol_feas = _TOL_FEAS
        # Presolve may drop rows and would forbid data updates; keep explicit zeros.
        st.presolve_enable = False
        st.input_sparse_dropzeros = False
        self._settings = st
        self._clarabel = clarabel
        self._status_solved = clarabel.SolverStatus.Solved
        self._status_almost = clarabel.SolverStatus.AlmostSolved

        self.solver = self._new_clarabel_solver()
        allowed = getattr(self.solver, "is_data_update_allowed", None)
        self.data_updates = bool(allowed()) if callable(allowed) else False

    def _new_clarabel_solver(self):
        """Builds a ``clarabel.DefaultSolver`` from the current ``q``, ``A`` values and ``b_c``."""
        indices, indptr, shape = self._A_pattern
        # Constructed from raw CSC arrays: scipy keeps the explicit zeros of the G block.
        A = self._sp.csc_matrix((self._A_data.copy(), indices, indptr), shape=shape)
        return self._clarabel.DefaultSolver(self._P, self._q, A, self._bc, self._cones, self._settings)

    def _solve_clarabel(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray) -> tuple[str, bool]:
        """Pushes data into Clarabel and solves; fills ``self._x``. Returns (status, ok)."""
        m = self.m
        np.negative(G.T, out=self._A_G)
        np.negative(b, out=self._bc_b)
        np.multiply(u0, -2.0, out=self._q[:m])
        try:
            if self.data_updates:
                self.solver.update(q=self._q, A=self._A_data, b=self._bc)
            else:
                self.solver = self._new_clarabel_solver()
            sol = self.solver.solve()
            status = sol.status
            if status != self._status_solved and status != self._status_almost:
                return f"not_solved: {status}", False
            x = sol.x
            if len(x) != m + 1:
                return f"solver_error: solution has length {len(x)}, expected {m + 1}", False
            self._x[:] = x
        except Exception as exc:  # never raise from the solver path
            return f"solver_error: {type(exc).__name__}: {exc}", False
        return "solved", True

    # ---------------------------------------------------------------- active set
    def _init_active_set(self) -> None:
        """The rows of the exact dual active-set path (kcbf.safety.active_set): with v = u - u0,

            [G; I; -I] v >= [b; u_min; -u_max] - [G; I; -I] u0,

        the slack at zero. Clarabel (the slack-relaxed problem) is built too and solves the problems that the
        active-set path finds infeasible, or cannot finish: those need the slack, and its value."""
        m, n_c = self.m, self.n_constraints
        self._rows = np.zeros((n_c + 2 * m, m))
        self._rows[n_c : n_c + m] = np.eye(m)
        self._rows[n_c + m :] = -np.eye(m)
        self._rhs = np.empty(n_c + 2 * m)
        self._rhs[n_c : n_c + m] = self.u_min
        self._rhs[n_c + m :] = -self.u_max
        self._init_clarabel()

    def _solve_active_set(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray) -> tuple[str, bool]:
        """Exact nearest point of the rows and the box to u0; Clarabel when that needs the slack."""
        m, n_c = self.m, self.n_constraints
        rows, rhs = self._rows, self._rhs
        rows[:n_c] = G
        rhs[:n_c] = b
        try:
            v, _, _, status = active_set.nearest_point(rows, rhs - rows @ u0, max_iter=4 * (n_c + 3 * m))
        except Exception:  # never raise from the solver path: Clarabel decides
            status = "error"
        if status == "solved" and np.isfinite(v).all():
            self._x[:m] = u0 + v
            self._x[m] = 0.0
            self.last_path = "active_set"
            return "solved", True
        self.last_path = "clarabel"
        return self._solve_clarabel(G, b, u0)

    # ---------------------------------------------------------------------- daqp
    def _init_daqp(self) -> None:
        """DAQP's workspace for min 1/2 u^T u - u0^T u (= 1/2 ||u - u0||^2 + const) over the box (DAQP's
        simple bounds: the first m entries of its bounds) and b <= G u (its general rows, no upper side),
        set up once; per call only f = -u0, G and b change. Clarabel (the slack-relaxed problem) is built
        too and solves the problems DAQP finds infeasible or cannot finish: those need the slack, and its
        value."""
        import daqp

        m, n_c = self.m, self.n_constraints
        self._f = np.zeros(m)
        self._upper = np.full(m + n_c, 1e30)  # DAQP's infinity (its fval_bound): no upper side on the rows
        self._lower = np.empty(m + n_c)
        self._upper[:m] = self.u_max
        self._lower[:m] = self.u_min
        self._lower[m:] = -1e30
        self._daqp = daqp.Model()
        self._daqp.setup(np.eye(m), self._f, np.zeros((n_c, m)), self._upper, self._lower,
                         np.zeros(m + n_c, dtype=np.int32))
        settings = self._daqp.settings
        settings["primal_tol"] = _DAQP_PRIMAL_TOL
        settings["iter_limit"] = max(100, 4 * (n_c + 3 * m))
        if self.time_limit is not None:
            settings["time_limit"] = self.time_limit
        self._daqp.settings = settings
        self._init_clarabel()

    def daqp_raw(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, int]:
        """DAQP alone on the hard-constrained problem: G (n_c, m) C-contiguous, b (n_c,), u0 (m,) (finite, in
        reach of the box) -> DAQP's u (m,) and exit flag (1: solved). No checks and no hand-over: for a
        caller that checks the answers itself (`_solve_daqp`; the swarm filter, all agents at once)."""
        np.negative(u0, out=self._f)
        self._lower[self.m :] = b
        self._daqp.update(f=self._f, A=G, blower=self._lower)
        u, _, flag, _ = self._daqp.solve()
        return u, flag

    def _solve_daqp(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray,
                    scale: np.ndarray) -> tuple[str, bool]:
        """Exact nearest point of the rows and the box to u0 (DAQP); Clarabel when that needs the slack,
        when DAQP does not finish, or when its answer misses a row by more than _DAQP_CHECK_TOL scale
        (scale = max(1, |b|))."""
        m = self.m
        try:
            u, flag = self.daqp_raw(G if G.flags.c_contiguous else np.ascontiguousarray(G), b, u0)
            good = flag == 1 and all_finite(u)
            if good:
                r = G @ u
                r -= b
                good = bool(np.minimum.reduce(r) >= -_DAQP_CHECK_TOL or (r >= -_DAQP_CHECK_TOL * scale).all())
        except Exception:  # never raise from the solver path: Clarabel decides
            good = False
        if good:
            self._x[:m] = u
            self._x[m] = 0.0
            self.last_path = "daqp"
            return "solved", True
        self.last_path = "clarabel"
        return self._solve_clarabel(G, b, u0)

    # --------------------------------------------------------------------- cvxpy
    def _init_cvxpy(self) -> None:
        import cvxpy as cp

        m, n_c = self.m, self.n_constraints
        self._cp = cp
        self._G_par = cp.Parameter((n_c, m), name="G")
        self._b_par = cp.Parameter(n_c, name="b")
        self._u0_par = cp.Parameter(m, name="u0")
        self._u_var = cp.Variable(m, name="u")
        self._s_var = cp.Variable(name="s")
        u, s = self._u_var, self._s_var
        objective = cp.Minimize(cp.sum_squares(u - self._u0_par) + self.slack_cost * s)
        constraints = [
            self._G_par @ u + s >= self._b_par,
            s >= 0,
            u >= self.u_min,
            u <= self.u_max,
        ]
        self.problem = cp.Problem(objective, constraints)
        assert self.problem.is_dpp(), "CBF-QP cvxpy problem must be DPP"
        self._cvx_opts = {
            "max_iter": self.max_iter,
            "tol_gap_abs": _TOL_GAP_ABS,
            "tol_gap_rel": _TOL_GAP_REL,
            "tol_feas": _TOL_FEAS,
        }
        if self.time_limit is not None:
            self._cvx_opts["time_limit"] = self.time_limit
        self._x = np.empty(m + 1, dtype=np.float64)

    def _solve_cvxpy(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray) -> tuple[str, bool]:
        """Sets parameter values and solves through cvxpy; fills ``self._x``."""
        cp = self._cp
        try:
            self._G_par.value = G
            self._b_par.value = b
            self._u0_par.value = u0
            with warnings.catch_warnings():
                # cvxpy warns on inaccurate/limit statuses; the status is reported in QPResult instead.
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=cp.CLARABEL, verbose=False, **self._cvx_opts)
            status = self.problem.status
            if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                return f"not_solved: {status}", False
            u_val, s_val = self._u_var.value, self._s_var.value
            if u_val is None or s_val is None:
                return "nonfinite_solution", False
            self._x[: self.m] = u_val
            self._x[self.m] = s_val
        except Exception as exc:  # never raise from the solver path
            return f"solver_error: {type(exc).__name__}: {exc}", False
        return "solved", True

    def _polish(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The exact KKT point on the rows the interior-point answer ``u`` (slack ~0) holds nearly active.

        Interior-point solvers stop a little inside the constraints; at a weakly active row (u0 itself on
        the box edge: zero multiplier) the distance is ~sqrt(gap), 1e-5 in u at Clarabel's 1e-10 gap. The
        rows within ``_POLISH_BAND`` of equality at ``u`` are taken as the active set S; u0 projected onto
        {A_S u = c_S} (least squares, multipliers lam) replaces ``u`` when lam >= 0 and every row holds: the
        KKT conditions of the hard-constrained problem, so that point is its exact solution. Rows with
        lam < 0 leave S one at a time; otherwise ``u`` is kept as it is."""
        m, n_c = self.m, self.n_constraints
        A, c = self._polish_rows, self._polish_rhs
        A[:n_c], c[:n_c] = G, b
        scale = np.maximum(1.0, np.abs(c))
        S = np.flatnonzero(A @ u - c <= _POLISH_BAND * scale)
        for _ in range(m + 2):
            if S.size == 0:
                cand = u0
                break
            N = A[S]
            lam = np.linalg.lstsq(N @ N.T, c[S] - N @ u0, rcond=None)[0]
            if (lam >= -1e-12).all():
                cand = u0 + N.T @ lam
                break
            S = np.delete(S, int(np.argmin(lam)))
        else:
            return u
        feasible = bool((A @ cand - c >= -1e-11 * scale).all())
        close = float(np.abs(cand - u).max()) <= 10 * _POLISH_BAND
        return cand if feasible and close and np.isfinite(cand).all() else u

    # --------------------------------------------------------------------- public
    def _fail(self, status: str, t0: float) -> QPResult:
        return QPResult(
            u=None,
            slack=float("nan"),
            status=status,
            ok=False,
            solve_time=time.perf_counter() - t0,
            active=np.zeros(self.n_constraints, dtype=bool),
        )

    def solve(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray) -> QPResult:
        """Solves the CBF-QP for one set of data.

        Args:
            G: ``(n_c, m)`` constraint matrix (rows ``G_i u + s >= b_i``).
            b: ``(n_c,)`` constraint right-hand sides.
            u0: ``(m,)`` nominal (desired) input. One farther outside the box than
                ``NOMINAL_REACH`` box widths is first moved along its direction to that distance
                (:func:`kcbf.safety.certify.bounded_nominal`: the solution is unchanged, the solver's
                data stay well scaled).

        Returns:
            A :class:`QPResult`. Non-finite data, solver exceptions, non-optimal
            solver statuses and non-finite solutions give ``ok=False`` instead
            of raising.

        Raises:
            ValueError: If ``G``, ``b`` or ``u0`` has the wrong shape (message
                names the argument).
        """
        t0 = time.perf_counter()
        if (type(G) is np.ndarray and type(b) is np.ndarray and type(u0) is np.ndarray and G.dtype is _F64
                and b.dtype is _F64 and u0.dtype is _F64 and G.shape == self._shapes[0]
                and b.shape == self._shapes[1] and u0.shape == self._shapes[2]):  # the common call
            return self._solve(G, b, u0, t0)
        m, n_c = self.m, self.n_constraints
        G = np.asarray(G, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        u0 = np.asarray(u0, dtype=np.float64)
        if G.shape != (n_c, m):
            raise ValueError(f"G must have shape ({n_c}, {m}), got {G.shape}")
        if b.shape != (n_c,):
            raise ValueError(f"b must have shape ({n_c},), got {b.shape}")
        if u0.shape != (m,):
            raise ValueError(f"u0 must have shape ({m},), got {u0.shape}")
        return self._solve(G, b, u0, t0)

    def _solve(self, G: np.ndarray, b: np.ndarray, u0: np.ndarray, t0: float) -> QPResult:
        """`solve` after its checks; t0 the time the call started."""
        m, n_c = self.m, self.n_constraints
        backend = self.backend
        if backend in _EXACT and _jit.enabled() and G.flags.c_contiguous:  # the same tests, compiled
            scale, active = np.empty(n_c), np.empty(n_c, dtype=np.bool_)
            code = kernels.nominal_rows(G, b, u0, _MET_TOL, self.active_tol, self._box_np[0], self._box_np[1],
                                        scale, active)
            if code == 0:
                return self._fail("nonfinite_data", t0)
            if code == 1:
                self.last_path = "nominal"
                return QPResult(u=u0.copy(), slack=0.0, status="solved", ok=True,
                                solve_time=time.perf_counter() - t0, active=active)
            if code == 3:  # outside the box: a huge u0 moved back (same answer)
                u0 = bounded_nominal(u0, self.u_min, self.u_max, self.nominal_reach)
            inside = False  # tested: a solver answers
            if backend == "daqp":  # `_solve_daqp` with its checks and the active rows in one compiled call
                try:
                    u, flag = self.daqp_raw(G, b, u0)
                    code = 2
                    if flag == 1:
                        code = kernels.solution_rows(G, b, u, 0.0, _DAQP_CHECK_TOL, self.active_tol, scale,
                                                     active)
                except Exception:  # never raise from the solver path: Clarabel decides
                    code = 2
                if code == 1:
                    self.last_path = "daqp"
                    return QPResult(u=np.array(u, dtype=np.float64), slack=0.0, status="solved", ok=True,
                                    solve_time=time.perf_counter() - t0, active=active)
                backend = "clarabel"  # DAQP needs the slack, did not finish or missed a row: Clarabel
        else:
            if not all_finite(G, b, u0):
                return self._fail("nonfinite_data", t0)
            u0, inside = self._nominal(u0)  # a huge u0 moved back (same answer); whether it lies in the box
            scale = np.maximum(1.0, np.abs(b))
        if self.backend in _EXACT and inside:
            resid = G @ u0
            resid -= b
            if np.minimum.reduce(resid) >= -_MET_TOL:  # u0 meets every row: it is the solution
                self.last_path = "nominal"
                return QPResult(u=u0.copy(), slack=0.0, status="solved", ok=True,
                                solve_time=time.perf_counter() - t0, active=resid <= self.active_tol * scale)

        if backend == "daqp":
            status, ok = self._solve_daqp(G, b, u0, scale)
        elif backend == "active_set":
            status, ok = self._solve_active_set(G, b, u0)
        elif backend == "clarabel":
            self.last_path = "clarabel"
            status, ok = self._solve_clarabel(G, b, u0)
        else:
            self.last_path = "cvxpy"
            status, ok = self._solve_cvxpy(G, b, u0)
        if not ok:
            return self._fail(status, t0)
        x = self._x
        if not np.isfinite(x).all():
            return self._fail("nonfinite_solution", t0)

        u = x[:m].copy()
        s = float(x[m])
        if self.last_path in ("clarabel", "cvxpy") and s <= _POLISH_SLACK:
            u = self._polish(G, b, u0, u)
        resid = G @ u
        if s != 0.0:
            resid += s
        resid -= b
        active = resid <= self.active_tol * scale
        return QPResult(
            u=u, slack=s, status="solved", ok=True, solve_time=time.perf_counter() - t0, active=active
        )

    def _nominal(self, u0: np.ndarray) -> tuple[np.ndarray, bool]:
        """`bounded_nominal` of u0 (m,) (finite), and whether u0 lies in the box to _MET_TOL (tested with
        Python floats; then u0 is returned as it is)."""
        lo, hi = self._box
        for a, x, c in zip(lo, u0.tolist(), hi, strict=True):
            if not a <= x <= c:
                return bounded_nominal(u0, self.u_min, self.u_max, self.nominal_reach), False
        return u0, True
