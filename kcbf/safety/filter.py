"""`RobustCBFFilter`: the robust Koopman CBF quadratic program (eq. 15, Theorem 1) as a supervisory filter.

At state x with nominal input u0 the filter solves

    min_{u in U, s >= 0}  ||u - u0||^2 + c_s s
    s.t.  grad h_rho(x_hat_k) Q_k g(x) (u - pi(x)) + alpha h_rho(x_hat_k) + s >= 0,   k = 0..K, every obstacle
          grad h^S(x_hat_K) Q_K g(x) (u - pi(x)) + alpha h^S(x_hat_K) + s >= 0

(f(x, u) - f_pi(x) = g(x)(u - pi(x)) for a control-affine system). h_rho is the barrier robustified over the
ball of radius rho_k = e_k(x) + margin around x_hat_k, with e_k the certified error bound and margin the
inter-sample margin of Assumption 1 (max speed * Ts / 2: between two samples the true path stays within
that distance of one of them). u = pi(x) satisfies every constraint whenever all h_rho >= 0, so the
problem is feasible exactly when the backup trajectory is certified safe.

The filter cannot certify safety when the QP fails, needs slack, or any bound is infinite (state outside
the certified region); it then applies the backup input pi(x) and says so in `FilterInfo`.

Certificate kind (`kcbf.bounds.kinds`). Every `FilterInfo` says which kind of certificate the step rests on
(`certificate`: the bound's kind, "certified", "pac" or "estimated"; "none" with robust=False). With
``require`` (``filter.require``) a user names the least kind acceptable (certified > pac > statistical >
estimated); a filter whose certificate does not meet it applies the backup at every step, a fallback whose
reason says what is required and what is available.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from kcbf import _jit
from kcbf._arrays import all_finite, as_index
from kcbf._validate import as_state_array
from kcbf.bounds.kinds import bound_kind, require_option, requirement, unmet_reason
from kcbf.safety import kernels
from kcbf.safety.barriers import CircleObstacle, obstacles_from_list
from kcbf.safety.certify import (
    OUTSIDE_REGION,
    barrier_violation,
    choice,
    deadline_option,
    flag,
    number,
    rows_met,
    slack_tolerance,
)
from kcbf.safety.qp import _BACKENDS as QP_BACKENDS
from kcbf.safety.qp import CBFQP

log = logging.getLogger(__name__)
_F64 = np.dtype(np.float64)


@dataclass
class FilterInfo:
    """What the filter did at one step.

    Attributes:
        status: the QP's status, or why no QP was solved.
        fallback: the backup input was applied (nothing certified the QP's answer).
        reason: why it fell back ("" otherwise).
        slack: the QP's slack.
        n_active: constraint rows active at the answer.
        active: (n_rows,) bool mask of the active rows, or None.
        solve_time: the QP's solve time (s).
        step_time: the whole step's time (s).
        mu: weighted distance to the bound's nearest anchor (`ErrorBound.evaluate`).
        in_region: the state is in the backup's certified region.
        far_from_data: mu beyond the bound's ood_distance.
        min_robust_h: the smallest robust barrier over the predicted backup.
        bound_K: the error bound at k = K.
        extra: filter-specific details (the multi-agent filter's neighbours, rows, slots).
    """

    status: str
    fallback: bool
    reason: str = ""
    slack: float = float("nan")
    n_active: int = 0
    active: np.ndarray | None = None
    solve_time: float = float("nan")
    step_time: float = float("nan")
    mu: float = float("nan")
    in_region: bool = True
    far_from_data: bool = False
    min_robust_h: float = float("nan")
    bound_K: float = float("nan")
    certificate: str = ""  # the kind of certificate the step rests on (kcbf.bounds.kinds), "" if unknown
    extra: dict = field(default_factory=dict)


# ---- constraint rows, shared with the multi-agent filter (kcbf.safety.multi_agent) ----------------------
def distance_barrier_rows(d: np.ndarray, B: np.ndarray, R: np.ndarray, u_b: np.ndarray, alpha: float,
                          out: tuple[np.ndarray, np.ndarray] | None = None):
    """Robust CBF rows of distance barriers h = ||d||^2 - R^2, batched over any leading dimensions.

    d = p_own,k - c is the agent's own predicted position minus a point held fixed (an obstacle centre, or
    another agent's predicted backup position), R the inflated radius (e.g. r + rho_k). Only the own
    position moves with the own input, so the row of (15) is

        a (u - pi(x)) + alpha h >= 0,   a = 2 d^T B,   written as   a u >= b = a . pi(x) - alpha h.

    Args:
        d: (..., p) offsets. B: (..., p, m) d p_own,k / d u = Q_k[pos] g(x). R: (...) radii.
        u_b: (..., m) backup input pi(x). All broadcast against each other.
        alpha: class-K gain.
        out: optional arrays (a, b) of the broadcast shapes (..., m) and (...) to write the rows into.

    Returns:
        a (..., m), b (...), h (...).
    """
    h = np.einsum("...i,...i->...", d, d)
    h -= R * R
    a = np.multiply(d[..., 0, None], B[..., 0, :], out=None if out is None else out[0])
    for i in range(1, d.shape[-1]):  # d^T B over the p coordinates (p is 2 or 3: a sum beats matmul)
        a += d[..., i, None] * B[..., i, :]
    a *= 2.0
    if u_b.ndim == 1:
        b = np.matmul(a, u_b, out=None if out is None else out[1])
    else:
        b = np.einsum("...m,...m->...", a, u_b, out=None if out is None else out[1])
    b -= alpha * h
    return a, b, h


def terminal_barrier_rows(backup, x_K: np.ndarray, Qg_K: np.ndarray, u_b: np.ndarray, alpha: float):
    """Rows of the terminal constraint on h^S(x_hat_K), batched: x_K (B, n), Qg_K = Q_K g(x) (B, n, m),
    u_b (B, m) -> a = grad h^S Q_K g (B, m), b = a . u_b - alpha h^S (B,)."""
    hS, gS = backup.terminal_barrier_np(x_K)
    a = np.einsum("bi,bim->bm", gS, Qg_K)
    b = np.einsum("bm,bm->b", a, u_b) - alpha * hS
    return a, b


def normalise_rows(G: np.ndarray, b: np.ndarray, floor: float, out: np.ndarray | None = None) -> None:
    """Divide each row of G u >= b (G (..., r, m), b (..., r)) by max(||G_row||, floor), in place (`out`: an
    optional (..., r) buffer for the row norms).

    Positive row scaling leaves the feasible set unchanged and keeps the interior-point solver well
    conditioned (unscaled rows made Clarabel need ~400 iterations on benign 2-input problems)."""
    if G.shape[-1] == 2:  # two inputs (the planar filters): one call
        scale = np.hypot(G[..., 0], G[..., 1], out=out)
    else:
        scale = np.sqrt(np.add.reduce(G * G, axis=-1), out=out)  # row norms, as np.linalg.norm(G, axis=-1)
    np.maximum(scale, floor, out=scale)
    G /= scale[..., None]
    b /= scale


def box_redundant(a: np.ndarray, b: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """Rows a u >= b (a (..., m), b (...)) that EVERY u of the box [u_min, u_max] meets: the minimum of a . u
    over the box (at a vertex, exactly) is >= b, with a small margin. Leaving them out of a QP changes neither
    its feasible set nor its solution."""
    lo = np.where(a > 0, a * u_min, a * u_max).sum(axis=-1)
    return lo >= b + 1e-9 * np.maximum(1.0, np.abs(b))


def margin_value(value, auto: float, key: str) -> float:
    """A margin option: "auto" gives `auto`, else a number >= 0 (ValueError naming `key`)."""
    out = auto if value == "auto" else value
    try:
        out = float(out)
    except (TypeError, ValueError):
        out = math.nan
    if not (math.isfinite(out) and out >= 0):
        raise ValueError(f"{key}: must be 'auto' or a number >= 0, got {value!r}")
    return out


def has_terminal_barrier(backup, n: int) -> bool:
    """Whether the backup policy defines h^S (its `terminal_barrier_np` is not None)."""
    return backup.terminal_barrier_np(np.zeros((1, n))) is not None


def check_filter_args(alpha, ood) -> tuple[float, str]:
    """Constructor checks shared by the filters (errors name the config key) -> (alpha, ood)."""
    alpha = number("filter.alpha", alpha, low=0.0, low_open=True)
    return alpha, choice("filter.ood", ood, ("warn", "refuse"))


def qp_options(slack_cost, slack_tol, backend, deadline_s) -> tuple[float, float, str, float | None]:
    """The QP options every filter takes, checked (errors name the config key) -> (slack_cost, slack_tol,
    backend, deadline)."""
    return (number("filter.slack_cost", slack_cost, low=0.0, low_open=True), slack_tolerance(slack_tol),
            choice("filter.backend", backend, QP_BACKENDS), deadline_option(deadline_s))


def check_planar_controller(controller, kind: str) -> None:
    """The planar filters (disc obstacles, planar pairs) need a system with two position coordinates and an
    error bound on exactly those (ValueError naming the filter kind otherwise, e.g. for a quadrotor)."""
    pos = tuple(int(c) for c in controller.system.position_coords)
    comps = tuple(int(c) for c in controller.bound_components)
    if len(pos) != 2:
        raise ValueError(f"{kind}: needs a planar system (2 position coordinates); "
                         f"{controller.system.name!r} has position coordinates {list(pos)}")
    if comps != pos:
        raise ValueError(f"{kind}: the checkpoint's error bound covers state components {list(comps)}, the "
                         f"filter needs a bound on the position coordinates {list(pos)}")


def as_obstacles(obstacles) -> list[CircleObstacle]:
    """`CircleObstacle`s, or [cx, cy, r] triples converted (ValueError naming scenario.obstacles)."""
    items = list(obstacles or [])
    if all(isinstance(o, CircleObstacle) for o in items):
        return items
    return [o if isinstance(o, CircleObstacle) else obstacles_from_list([o])[0] for o in items]


class RobustCBFFilter:
    """The robust Koopman CBF-QP filter of one robot with circular obstacles (paper eq. 15).

    Call: ``u, info = filt(x, u0)`` with x (n,) the measured state and u0 (m,) the legacy input; returns the
    applied input (m,) and a `FilterInfo`.

    Args:
        controller (Controller): a `kcbf.Controller` (model, bound, system, backup).
        obstacles: list of `CircleObstacle` or [cx, cy, r] (may be empty: then only the terminal constraint
            remains).
        alpha: class-K gain (linear, alpha(h) = alpha h), > 0.
        sample_margin: inter-sample margin in metres; "auto" = max speed * Ts / 2.
        slack_cost: cost on the shared slack (the authors' 1e6).
        slack_tol: relative row tolerance in [0, 1e-3]: the QP's input is a certificate only when every row
            a u >= b holds up to slack_tol (|a| . |u| + |b|) (`kcbf.safety.certify`).
        robust: use the error bound (False gives the non-robust paper QP, for comparison only).
        ood: "warn" (flag states far from data) or "refuse" (apply the backup there).
        backend: "daqp" (exact dual active set in C, default; Clarabel for problems that need the slack),
            "active_set" (the same exact path, hand-written), "clarabel" (direct, data updated in place) or
            "cvxpy" (DPP Parameters).
        terminal: enforce the backup's terminal barrier h^S at k = K (when it has one).
        deadline: seconds; passed to the solver as its time limit, and a solve that still took longer
            (e.g. a stalled process) is not used: the backup is applied instead.
        require: None or the least certificate kind acceptable ("certified", "pac", "statistical",
            "estimated"; `kcbf.bounds.kinds`): unmet at a step, the backup is applied at that step (at
            every step when the bound never gives it).

    Attributes:
        certificate: the bound's kind (`bound.kind`, the weakest it gives; "none" with robust=False). A
            bound with a PAC check (`bound.pac_box`) is pac inside its box: each step's
            `FilterInfo.certificate` then says the kind at that state (`ErrorBound.kinds_np`).
    """

    kind = "robust"  # what a scenario asks for (filter=...)

    def __init__(self, controller, obstacles: list[CircleObstacle], alpha: float = 1.0,
                 sample_margin: float | str = "auto", slack_cost: float = 1e6, slack_tol: float = 1e-6,
                 robust: bool = True, ood: str = "warn", backend: str = "daqp", terminal: bool = True,
                 deadline: float | None = None, require: str | None = None):
        self.alpha, self.ood = check_filter_args(alpha, ood)
        slack_cost, self.slack_tol, backend, deadline = qp_options(slack_cost, slack_tol, backend, deadline)
        check_planar_controller(controller, "filter=robust")
        self.ctrl = controller
        self.system = controller.system
        self.backup = controller.backup
        self.obstacles = as_obstacles(obstacles)
        self.sample_margin = margin_value(sample_margin, self.system.max_speed * controller.Ts / 2,
                                          "filter.sample_margin")
        self.robust = flag("filter.robust", robust)
        self.require = require_option(require)
        self.certificate = bound_kind(controller.bound) if self.robust else "none"
        # a bound with a PAC check (bound.pac_check) is pac inside its box only: the kind is then decided per
        # step (`ErrorBound.kinds_np`); a requirement met nowhere falls back at every step
        best = getattr(controller.bound, "best_kind", self.certificate) if self.robust else "none"
        self._unmet, self._per_state = requirement(self.certificate, best, self.require)
        self.terminal = flag("filter.terminal", terminal) and has_terminal_barrier(self.backup, self.system.n)
        self.pos = list(self.system.position_coords)
        self._pos = as_index(self.pos)  # a slice for consecutive coordinates: views, not copies, per step
        K = controller.K
        self.n_rows = len(self.obstacles) * (K + 1) + int(self.terminal)
        if self.n_rows == 0:
            raise ValueError("filter: nothing to enforce (no obstacles and no terminal barrier)")
        self._u_min, self._u_max = self.system.u_min.numpy(), self.system.u_max.numpy()
        self._u_lo, self._u_hi = self._u_min.tolist(), self._u_max.tolist()
        self._x_shape, self._u_shape = (self.system.n,), (self.system.m,)
        self.qp = CBFQP(self.system.m, self.n_rows, self._u_min, self._u_max,
                        slack_cost=slack_cost, backend=backend, time_limit=deadline)
        self.deadline = deadline
        self._centers = np.array([[o.cx, o.cy] for o in self.obstacles]).reshape(-1, 2)
        self._radii = np.array([o.r for o in self.obstacles])
        self._radii2 = self._radii**2
        self._centers3, self._radii3 = self._centers[:, None], self._radii[:, None]  # (M, 1, 2), (M, 1)
        self._obstacle_rows = len(self.obstacles) * (K + 1)
        self._obstacle_list = [(o.cx, o.cy, o.r**2) for o in self.obstacles]  # `_true_barrier`
        self._G = np.zeros((self.n_rows, self.system.m))
        self._b = np.zeros(self.n_rows)
        # per-step buffers and views of them, made once (the step allocates none of these)
        M, rows = len(self.obstacles), self._obstacle_rows
        self._rho = np.empty(K + 1)  # e + margin
        self._R = np.empty((M, K + 1))  # the inflated radii r_j + rho_k
        self._d = np.empty((M, K + 1, 2))  # predicted position minus each centre
        self._G_obs = self._G[:rows].reshape(M, K + 1, self.system.m)  # the obstacle rows, as views
        self._b_obs = self._b[:rows].reshape(M, K + 1)
        self._scale = np.empty(self.n_rows)  # the row norms of `normalise_rows`
        self._h = np.empty((M, K + 1))  # the robust barriers
        self._tmp = np.empty((M, K + 1, self.system.m))
        self._d0, self._d1 = self._d[..., 0, None], self._d[..., 1, None]  # (M, K+1, 1) views
        self._G_term = self._G[rows] if self.terminal else None  # the terminal row, a view
        # `normalise_rows` on our buffers: the column views of G (two inputs) and the norms as a column
        self._G_cols = (self._G[:, 0], self._G[:, 1]) if self.system.m == 2 else None
        self._scale_col = self._scale[:, None]
        self.row_floor = 1e-4
        self._hs = np.empty(3)  # what the compiled assembly returns: h_now, h_k0, min_h
        self._no_gradient = np.zeros(self.system.n)
        self._warned_ood = False
        self.last_prediction: np.ndarray | None = None
        self.last_bound: np.ndarray | None = None
        if _jit.enabled():
            self._warm_up()

    def _warm_up(self) -> None:
        """One step at a data state, its results discarded, so that the compiled kernels (`kcbf._jit`) are
        compiled or loaded from numba's cache now and not at the first control step (measured: 12 s the first
        time in a fresh environment on the 2-core CI-sized machine, 0.7 s from the cache)."""
        anchors = getattr(self.ctrl.bound, "anchors", None)
        x = np.array(anchors[0] if anchors is not None and len(anchors) else np.zeros(self.system.n))
        saved = (self._warned_ood, self.last_prediction, self.last_bound)
        self(x, np.zeros(self.system.m))
        self._warned_ood, self.last_prediction, self.last_bound = saved

    def __call__(self, x, u0) -> tuple[np.ndarray, FilterInfo]:
        """x: (n,) or (1, n) float64 state; u0: (m,) nominal input -> applied input (m,) and info."""
        t0 = time.perf_counter()
        xn, u0 = self._inputs(x, u0)
        gmat = self.system.g_np(xn)  # (1, n, m)
        # Qg = Q g(x): what the rows use; the compiled one-state path when it serves this controller
        one = self.ctrl.step_one(xn[0], np.ascontiguousarray(gmat[0])) if _jit.enabled() else None
        if one is not None:
            xs_np, Qg_np, e_b, mu, in_region, finite = one
            far = mu > self.ctrl.bound.ood_distance
        else:
            xs_b, Qg_b, e_bb, binfo = self.ctrl.step_quantities(xn, gmat)
            xs_np, Qg_np, e_b = xs_b[0], Qg_b[0], e_bb[0]
            mu, far = float(binfo["mu"][0]), bool(binfo["far_from_data"][0])
            in_region, finite = bool(binfo["in_region"][0]), None
        u_b = self.backup.pi_np(xn)[0]
        e_np = e_b if self.robust else np.zeros(e_b.shape[0])
        self.last_prediction = xs_np
        self.last_bound = e_b
        info = FilterInfo(status="", fallback=False, mu=mu, in_region=in_region, far_from_data=far,
                          bound_K=float(e_np[-1]), certificate=self.certificate)
        if self._unmet:  # filter.require is not met: the backup at every step
            return self._fallback(u_b, info, self._unmet, t0)
        if self._per_state:
            info.certificate = self.ctrl.bound.kinds_np(xn)[0]
            unmet = unmet_reason(info.certificate, self.require, per_step=True)
            if unmet:
                return self._fallback(u_b, info, unmet, t0)
        if far and not self._warned_ood:
            log.warning("state %s is far from the training data (mu = %.3g m of bound inflation)",
                        np.array2string(xn[0], precision=3), mu)
            self._warned_ood = True
        reason = ""
        if not in_region:
            reason = OUTSIDE_REGION
        elif self.ood == "refuse" and far:
            reason = "state far from the training data (filter.ood=refuse)"
        elif not (all_finite(xs_np, Qg_np, e_np) if finite is None else finite and _finite_sum(e_np)):
            reason = "non-finite prediction or bound"
        if reason:
            return self._fallback(u_b, info, reason, t0)

        G, b = self._G, self._b
        h_now, h_k0, min_h = self.assemble(xn[0], xs_np, Qg_np, e_np, u_b)
        info.min_robust_h = min_h
        reason = barrier_violation(h_now, h_k0, min_h)
        if reason:
            return self._fallback(u_b, info, reason, t0)
        res = self.qp.solve(G, b, u0)
        info.solve_time, info.status = res.solve_time, res.status
        if res.ok and self.deadline is not None and res.solve_time > self.deadline:
            return self._fallback(u_b, info, f"QP took {res.solve_time * 1e3:.2f} ms > deadline "
                                             f"{self.deadline * 1e3:.2f} ms", t0)
        if not res.ok:
            return self._fallback(u_b, info, f"QP failed ({res.status})", t0)
        if res.u is None:
            return self._fallback(u_b, info, "QP returned a non-finite input", t0)
        uv = res.u.tolist()
        if not math.isfinite(sum(uv)) and not all(map(math.isfinite, uv)):
            return self._fallback(u_b, info, "QP returned a non-finite input", t0)
        info.slack = res.slack
        info.active = res.active
        info.n_active = int(np.count_nonzero(res.active))
        u = res.u  # a new array of the QP's, clipped to the box (= np.clip for a finite u)
        for lo, v, hi in zip(self._u_lo, uv, self._u_hi, strict=True):
            if not lo <= v <= hi:
                u = np.minimum(np.maximum(u, self._u_min), self._u_max)
                break
        met = (kernels.rows_met if _jit.enabled() else rows_met)(G, b, u, self.slack_tol)  # our float64 rows
        if not met:
            return self._fallback(u_b, info, f"no certified input (a row is missed beyond the relative "
                                             f"tolerance {self.slack_tol:g}; QP slack {res.slack:.3g})", t0)
        info.step_time = time.perf_counter() - t0
        return u, info

    def _inputs(self, x, u0) -> tuple[np.ndarray, np.ndarray]:
        """The step's arguments checked: x -> (1, n) and u0 -> (m,) float64 (`_one_state`, `_nominal_input`;
        ValueError naming x or u0). The common call, finite float64 numpy arrays of the right shapes (x
        contiguous: the kernels are compiled for that layout), is tested in Python floats."""
        if (type(x) is np.ndarray and type(u0) is np.ndarray and x.dtype is _F64 and u0.dtype is _F64
                and x.shape == self._x_shape and u0.shape == self._u_shape and x.strides[0] == 8
                and math.isfinite(sum(x.tolist()) + sum(u0.tolist()))):  # an overflowing sum: checked below
            return x.reshape(1, -1), u0
        return np.ascontiguousarray(_one_state(x, self.system.n)), _nominal_input(u0, self.system.m)

    def assemble(self, x: np.ndarray, xs: np.ndarray, Qg: np.ndarray, e: np.ndarray,
                 u_b: np.ndarray) -> tuple[float, float, float]:
        """The QP's rows G u >= b (written into `self._G` (n_rows, m) and `self._b` (n_rows,), normalised) at
        the measured state x (n,) from its prediction xs (K+1, n), the sensitivity times g(x), Qg = Q_k g(x)
        (K+1, n, m), the error bound e (K+1,) (zeros for the non-robust QP) and pi(x) (m,).

        Rows are obstacle-major (obstacle j, step k at row j (K+1) + k), then the terminal row.

        Returns:
            (h_now, h_k0, min_h): the smallest true barrier at the measured position, the smallest robust
            barrier of the prediction of the present (k = 0) and over the whole horizon (+inf without
            obstacles), for `kcbf.safety.certify.barrier_violation`.
        """
        if _jit.enabled():  # the same formulas in one compiled call (kcbf.safety.kernels)
            hS, gS = 0.0, self._no_gradient
            if self.terminal:
                hS_b, gS_b = self.backup.terminal_barrier_np(xs[-1:])
                hS, gS = float(hS_b[0]), gS_b[0]
            out = self._hs
            kernels.planar_rows(x, xs, Qg, e, u_b, self.pos[0], self.pos[1], self._centers, self._radii,
                                self.sample_margin, self.alpha, self.terminal, hS, gS, self.row_floor,
                                self._G, self._b, out)
            return out[0], out[1], out[2]
        rho = np.add(e, self.sample_margin, out=self._rho)  # (K+1,)
        rho[0] = 0.0  # the present state is measured, not predicted
        pos = self._pos
        G, b = self._G, self._b
        rows = 0
        min_h = h_now = h_k0 = math.inf
        if self.obstacles:  # rows ordered obstacle-major: obstacle j, step k at row j (K+1) + k
            d = np.subtract(xs[:, pos], self._centers3, out=self._d)  # (M, K+1, 2)
            rows = self._obstacle_rows
            # `distance_barrier_rows` with p = 2, in the buffers: the same operations in the same order
            R, h, a = np.add(self._radii3, rho, out=self._R), self._h, self._G_obs
            np.einsum("...i,...i->...", d, d, out=h)
            h -= np.multiply(R, R, out=R)
            B = Qg[:, pos]  # (K+1, 2, m)
            np.multiply(self._d0, B[:, 0], out=a)
            a += np.multiply(self._d1, B[:, 1], out=self._tmp)
            a *= 2.0
            np.matmul(a, u_b, out=self._b_obs)
            self._b_obs -= np.multiply(h, self.alpha, out=R)
            min_h, h_k0 = float(np.minimum.reduce(h, axis=None)), float(np.minimum.reduce(h[:, 0]))
            h_now = self._true_barrier(x[pos])
        if self.terminal:
            hS, gS = self.backup.terminal_barrier_np(xs[-1:])
            a = np.matmul(gS[0], Qg[-1], out=self._G_term)
            b[rows] = a @ u_b - self.alpha * float(hS[0])
        if self._G_cols is None:
            normalise_rows(G, b, self.row_floor, self._scale)
        else:  # `normalise_rows` for two inputs, on the views made at construction: the same operations
            scale = np.hypot(*self._G_cols, out=self._scale)
            np.maximum(scale, self.row_floor, out=scale)
            G /= self._scale_col
            b /= scale
        return h_now, h_k0, min_h

    def _true_barrier(self, p: np.ndarray) -> float:
        """The smallest true obstacle barrier ||p - c||^2 - r^2 at the measured position p (2,) (Python
        floats for a few obstacles; NaN stays NaN)."""
        if len(self._obstacle_list) > 8:
            d = p - self._centers
            return float(np.minimum.reduce(np.einsum("ji,ji->j", d, d) - self._radii2))
        px, py = p.tolist()
        h = [(px - cx) * (px - cx) + (py - cy) * (py - cy) - r2 for cx, cy, r2 in self._obstacle_list]
        return h[0] if math.isnan(h[0]) else min(h)

    def _fallback(self, u_b: np.ndarray, info: FilterInfo, reason: str, t0: float):
        info.fallback = True
        info.reason = reason
        if not info.status:
            info.status = "not_solved"
        u = np.clip(u_b, self._u_min, self._u_max)
        if not np.all(np.isfinite(u)):  # pragma: no cover - pi(x) of a finite state is finite
            raise RuntimeError("backup policy returned a non-finite input")
        info.step_time = time.perf_counter() - t0
        return u, info


def _finite_sum(e: np.ndarray) -> bool:
    """Whether every entry of e (>= 0 or +inf, a bound) is finite: its sum in Python floats, and the exact
    test only when the sum overflows."""
    return math.isfinite(sum(e.tolist())) or bool(np.isfinite(e).all())


def _nominal_input(u0, m: int) -> np.ndarray:
    """The filter's nominal input, (m,) finite numbers -> float64 array (ValueError naming u0 otherwise)."""
    u0 = np.asarray(u0, dtype=np.float64)
    if u0.shape != (m,):
        raise ValueError(f"u0: expected shape ({m},), got {u0.shape}")
    if not all_finite(u0):
        raise ValueError("u0: nominal input contains NaN or inf")
    return u0


def _one_state(x, n: int) -> np.ndarray:
    """The filter's state argument, (n,) or (1, n) float64 (numpy, torch, or a list of numbers) -> checked
    (1, n) numpy array (ValueError naming x otherwise)."""
    if not isinstance(x, (np.ndarray, torch.Tensor)):
        x = np.asarray(x, dtype=np.float64)  # lists / tuples of numbers
    if x.ndim == 1:
        x = x[None]
    xn = as_state_array(x, n, name="x")
    if xn.shape[0] != 1:
        raise ValueError(f"x: the filter takes one state, (n,) or (1, n); got {tuple(xn.shape)}")
    return xn

