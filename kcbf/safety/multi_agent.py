"""`DecentralisedCBFFilter`: one robust Koopman CBF quadratic program per agent (SPEC §1.6, paper V.B, [7]).

Every agent knows every agent's backup policy and measures every agent's state. At each control step

1. **one** batched `Controller.step_quantities` call lifts and propagates all N agents: predicted backup
   trajectories xs (N, K+1, n), sensitivities Q (N, K+1, n, n) and certified error bounds e (N, K+1);
2. the constraint rows of all agents are assembled with tensor operations (no loop over pairs);
3. agent i solves its own QP over its own input u_i only (decentralised: no agent uses another's input):

       min_{u_i in U, s >= 0}  ||u_i - u0_i||^2 + c_s s
       s.t.  a_ij,k (u_i - pi(x_i)) + alpha h_ij,k + s >= 0      neighbours j, k = 0..K
             obstacle rows and the terminal row exactly as in `RobustCBFFilter`

   with the robust pairwise barrier, the other agent's predicted backup trajectory held fixed,

       h_ij,k = ||p_i,k - p_j,k||^2 - (d_min + rho_i,k + rho_j,k)^2,
       a_ij,k = 2 (p_i,k - p_j,k)^T Q_i,k[pos] g(x_i)

   (gradient w.r.t. agent i's OWN predicted position only), rho_k = e_k + inter-sample margin for k >= 1 and
   rho_0 = 0 (the present is measured). The worst case over both error balls is the barrier with the radius
   inflated by rho_i + rho_j (`kcbf.safety.barriers`).

Why this is safe. u_i = pi(x_i) satisfies every row of agent i whenever all its robust barriers are >= 0, so
the QP is feasible exactly when the joint backup (every agent braking and turning) is certified. Agents i
and j each enforce their half of the pair's CBF condition: adding the two rows gives
dh/dt >= -2 alpha h for the joint motion, still a CBF condition (class-K gain 2 alpha). An agent whose QP is
infeasible, needs slack, fails, or cannot certify a neighbour's prediction applies its backup and says so in
its `FilterInfo`, as the single-agent filter does.

Pruning (`prune=True`). Neighbour j is left out of agent i's QP when

    ||p_i,0 - p_j,0|| > d_min + 2 L + 2 (rho_i,max + rho_j,max),   L = max_speed (K + 1) Ts (`travel_bound`)

with rho_max the largest rho over the horizon. Then (a) the robust pair barrier is positive at every k now
(each true backup stays within max_speed K Ts of its start, each prediction within e_k of the truth); (b)
whatever BOTH agents do during the next control period, followed by their backups, their TRUE positions stay
more than d_min + 2 (rho_i,max + rho_j,max) apart over the whole horizon: the speed bound certifies the
pair without the model, so dropping its rows cannot let the pair's backup become unsafe before the next
step; (c) at the next step the pair's robust barrier is still >= 0 unless an error bound grew by more than
the inter-sample margin in one period (the next QP then holds the pair's rows anyway and decides). The rule
uses true speeds only, never predictions of inputs, so it stays decentralised. A neighbour whose prediction
cannot be certified (bound +inf, e.g. outside the bound's region) is pruned by (b) alone (its rho_max taken
as 0); within that distance it makes the agent apply its backup. A tighter system-specific
travel bound may be passed as `travel_bound` (it must bound the distance covered in one period under any
input followed by K periods of the backup).

Exactly redundant rows (`drop_redundant=True`). A kept pair row that EVERY input of the box U satisfies
(min over the box of a . u, attained at a vertex, >= b) is left out too: this changes neither the feasible
set nor the solution of the QP. At k = 0 the row is of this kind whenever the present robust barrier is
>= 0 (a = 0: the present position does not depend on the input); in crowded swaps about 70% of the kept
rows are.

Fixed QP sizes. The rows of agent i are laid out as [obstacles (M (K+1)), terminal (0 or 1), pair rows],
the pair rows packed most critical neighbour first (smallest robust barrier over the horizon), unused rows
inactive (0 u >= -1). QPs of fixed size are built once, for S (K+1) pair rows with S in {0, 1, 2, 4, ...,
max_neighbours}, and each agent is solved by the smallest that holds its rows (the QP data are overwritten
in full on every solve, so agents share them; inactive rows do not change the solution). With N = 1 the
rows are exactly those of `RobustCBFFilter`. More pair rows than max_neighbours (K+1) is not certified:
that agent applies its backup.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from kcbf._validate import as_state_array
from kcbf.bounds.kinds import bound_kind, require_option, unmet_reason
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.certify import OUTSIDE_REGION, barrier_violation, flag, number, rows_met
from kcbf.safety.filter import (
    FilterInfo,
    as_obstacles,
    box_redundant,
    check_filter_args,
    check_planar_controller,
    distance_barrier_rows,
    has_terminal_barrier,
    margin_value,
    normalise_rows,
    qp_options,
    terminal_barrier_rows,
)
from kcbf.safety.qp import CBFQP

log = logging.getLogger(__name__)

__all__ = ["DecentralisedCBFFilter", "slot_sizes"]


def slot_sizes(max_neighbours: int) -> list[int]:
    """Neighbour-slot counts of the prebuilt QPs: 0, 1, 2, 4, 8, ... capped at (and ending with)
    max_neighbours."""
    sizes, s = [0], 1
    while s < max_neighbours:
        sizes.append(s)
        s *= 2
    if max_neighbours > 0:
        sizes.append(max_neighbours)
    return sizes


class DecentralisedCBFFilter:
    """Robust Koopman CBF filter for N agents that share one backup model.

    Args:
        controller (Controller): a `kcbf.Controller` (model, bound, system, backup), shared by all agents.
        n_agents: N (>= 1), fixed at construction.
        obstacles: list of `CircleObstacle` for every agent (may be empty).
        alpha: class-K gain (linear) of the obstacle and terminal rows.
        pair_alpha: class-K gain of the robot-robot rows (None: alpha).
        d_min: robot-to-robot distance that must be kept (centre to centre; 0.16 m = 0.08 m per robot).
        max_neighbours: the largest QP holds max_neighbours (K+1) pair rows; None = N - 1 (never exceeded).
        prune: leave out neighbours that provably cannot matter (module docstring); False keeps all.
        drop_redundant: leave out pair rows that every input in U satisfies (exact; module docstring).
        travel_bound: "auto" (max_speed (K+1) Ts) or metres; see the module docstring.
        sample_margin: as in `RobustCBFFilter`.
        slack_cost: as in `RobustCBFFilter`.
        slack_tol: as in `RobustCBFFilter`.
        robust: as in `RobustCBFFilter`.
        ood: as in `RobustCBFFilter`.
        backend: as in `RobustCBFFilter`.
        terminal: as in `RobustCBFFilter`.
        deadline: as in `RobustCBFFilter`.
        require: as in `RobustCBFFilter` (every agent's `FilterInfo.certificate` is the shared bound's kind).

    Call: ``U, infos = filt(X, U0)`` with X (N, n) float64 states and U0 (N, m) legacy inputs; returns the
    applied inputs (N, m) and one `FilterInfo` per agent (``info.extra``: neighbours kept, pruned, rows = pair
    rows in its QP, slots = size of the QP used).
    After a call: `last_prediction` (N, K+1, n), `last_bound` (N, K+1), `last_neighbours` (list of index
    arrays), `last_timing` (seconds: predict, assemble, qp, total, all agents together).
    """

    kind = "swarm"

    def __init__(
        self,
        controller,
        n_agents: int,
        obstacles: list[CircleObstacle] = (),
        alpha: float = 1.0,
        pair_alpha: float | None = None,
        d_min: float = 0.16,
        max_neighbours: int | None = None,
        prune: bool = True,
        travel_bound: float | str = "auto",
        sample_margin: float | str = "auto",
        slack_cost: float = 1e6,
        slack_tol: float = 1e-6,
        robust: bool = True,
        ood: str = "warn",
        backend: str = "active_set",
        terminal: bool = True,
        deadline: float | None = None,
        drop_redundant: bool = True,
        require: str | None = None,
    ):
        N = number("scenario.n_agents", n_agents, low=1, integer=True)
        self.alpha, self.ood = check_filter_args(alpha, ood)
        self.pair_alpha = (
            self.alpha
            if pair_alpha is None
            else number("filter.pair_alpha", pair_alpha, low=0.0, low_open=True)
        )
        slack_cost, self.slack_tol, backend, deadline = qp_options(slack_cost, slack_tol, backend, deadline)
        self.d_min = number("scenario.d_min", d_min, low=0.0, low_open=True)
        check_planar_controller(controller, "filter=swarm")
        self.ctrl = controller
        self.system = controller.system
        self.backup = controller.backup
        self.N = N
        self.obstacles = as_obstacles(obstacles)
        if max_neighbours is None:
            max_neighbours = self.N - 1
        max_neighbours = number("filter.max_neighbours", max_neighbours, low=0, integer=True)
        self.max_neighbours = min(max_neighbours, self.N - 1)
        self.prune = flag("filter.prune", prune)
        self.drop_redundant = flag("filter.drop_redundant", drop_redundant)
        K, Ts = controller.K, controller.Ts
        if travel_bound == "auto":
            travel_bound = self.system.max_speed * (K + 1) * Ts
        self.travel_bound = number("filter.travel_bound", travel_bound, low=0.0)
        self.sample_margin = margin_value(
            sample_margin, self.system.max_speed * Ts / 2, "filter.sample_margin"
        )
        self.robust = flag("filter.robust", robust)
        self.require = require_option(require)
        self.certificate = bound_kind(controller.bound) if self.robust else "none"
        self._unmet = unmet_reason(self.certificate, self.require)
        self.deadline = deadline
        self.terminal = flag("filter.terminal", terminal) and has_terminal_barrier(self.backup, self.system.n)
        self.pos = list(self.system.position_coords)
        self.K = K
        self.n_fixed = len(self.obstacles) * (K + 1) + int(self.terminal)  # obstacle + terminal rows
        self.slots = slot_sizes(self.max_neighbours)
        if self.n_fixed == 0 and self.slots == [0]:
            raise ValueError("filter: nothing to enforce (one agent, no obstacles, no terminal barrier)")
        u_min, u_max = self.system.u_min.numpy(), self.system.u_max.numpy()
        self._u_min, self._u_max = u_min, u_max
        self.qps = {
            S: CBFQP(
                self.system.m,
                self.n_fixed + S * (K + 1),
                u_min,
                u_max,
                slack_cost=slack_cost,
                backend=backend,
                time_limit=deadline,
            )
            for S in self.slots
            if self.n_fixed + S * (K + 1) > 0
        }
        self.n_rows = self.n_fixed + self.max_neighbours * (K + 1)
        self._centers = np.array([[o.cx, o.cy] for o in self.obstacles]).reshape(-1, 2)
        self._radii = np.array([o.r for o in self.obstacles])
        self._G = np.zeros((self.N, self.n_rows, self.system.m))
        self._b = np.zeros((self.N, self.n_rows))
        self._eye = np.eye(self.N, dtype=bool)
        self.row_floor = 1e-4
        self._warned_ood = False
        self.last_prediction: np.ndarray | None = None
        self.last_bound: np.ndarray | None = None
        self.last_neighbours: list[np.ndarray] = []
        self.last_timing: dict = {}

    @property
    def row_layout(self) -> dict:
        """Row offsets of agent i's constraints: obstacles, terminal, neighbour slots."""
        M = len(self.obstacles) * (self.K + 1)
        return {
            "obstacles": slice(0, M),
            "terminal": slice(M, self.n_fixed),
            "neighbours": slice(self.n_fixed, self.n_rows),
        }

    def prune_distance(self, rho_max: np.ndarray) -> np.ndarray:
        """(N,) largest rho per agent -> (N, N) distance beyond which a pair is left out (module
        docstring)."""
        return self.d_min + 2 * self.travel_bound + 2 * (rho_max[:, None] + rho_max[None, :])

    # ---- the step ---------------------------------------------------------------------------------------
    def _check(self, X, U0) -> tuple[np.ndarray, np.ndarray]:
        N, n, m = self.N, self.system.n, self.system.m
        if not isinstance(X, (np.ndarray, torch.Tensor)):
            X = np.asarray(X, dtype=np.float64)
        Xn = as_state_array(X, n, name="X")
        if Xn.shape[0] != N:
            raise ValueError(f"X: expected shape ({N}, {n}) (one state per agent), got {tuple(Xn.shape)}")
        U0 = np.asarray(U0, dtype=np.float64)
        if U0.shape != (N, m):
            raise ValueError(f"U0: expected shape ({N}, {m}) (one legacy input per agent), got {U0.shape}")
        if not np.all(np.isfinite(U0)):
            raise ValueError("U0: legacy inputs contain NaN or inf")
        return np.ascontiguousarray(Xn), U0

    def __call__(self, X, U0) -> tuple[np.ndarray, list[FilterInfo]]:
        """X: (N, n) float64 states; U0: (N, m) legacy inputs -> applied inputs (N, m), infos (N,)."""
        t0 = time.perf_counter()
        Xn, U0 = self._check(X, U0)
        N, K, pos = self.N, self.K, self.pos
        # 1. one batched prediction for every agent
        xs, Q, e_b, binfo = self.ctrl.step_quantities(Xn)
        U_b = self.backup.pi_np(Xn)  # (N, m)
        gmat = self.system.g_np(Xn)  # (N, n, m)
        self.last_prediction, self.last_bound = xs, e_b
        t_pred = time.perf_counter()
        e = e_b if self.robust else np.zeros_like(e_b)
        in_region = np.asarray(binfo["in_region"], dtype=bool)
        far = np.asarray(binfo["far_from_data"], dtype=bool)
        ok = (
            in_region
            & np.isfinite(xs).all(axis=(1, 2))
            & np.isfinite(Q).all(axis=(1, 2, 3))
            & np.isfinite(e).all(axis=1)
        )
        if far.any() and not self._warned_ood:
            log.warning(
                "agents %s are far from the training data (mu up to %.3g m of bound inflation)",
                np.flatnonzero(far).tolist(),
                float(np.max(binfo["mu"][far])),
            )
            self._warned_ood = True
        # 2. rows of all agents with tensor operations
        rho = e + self.sample_margin  # (N, K+1)
        rho[:, 0] = 0.0  # the present state is measured, not predicted
        rho = np.where(ok[:, None], rho, np.inf)
        Bm = np.einsum("bkij,bjm->bkim", Q[:, :, pos, :], gmat)  # (N, K+1, p, m): d p_k / d u
        P = xs[:, :, pos]  # (N, K+1, p)
        G, b = self._G, self._b
        min_h = np.full(N, np.inf)
        M = len(self.obstacles)
        if M:
            d = P[:, None] - self._centers[None, :, None]  # (N, M, K+1, p)
            a, bb, h = distance_barrier_rows(
                d, Bm[:, None], self._radii[None, :, None] + rho[:, None], U_b[:, None, None], self.alpha
            )
            G[:, : M * (K + 1)] = a.reshape(N, M * (K + 1), -1)
            b[:, : M * (K + 1)] = bb.reshape(N, M * (K + 1))
            min_h = np.minimum(min_h, h.reshape(N, -1).min(axis=1))
        if self.terminal:
            a, bb = terminal_barrier_rows(self.backup, xs[:, -1], Q[:, -1], gmat, U_b, self.alpha)
            G[:, M * (K + 1)] = a
            b[:, M * (K + 1)] = bb
        # neighbours: current distances (measured), pruning, most critical first
        p0 = Xn[:, pos]
        D = np.linalg.norm(p0[:, None] - p0[None], axis=-1)  # (N, N)
        h_now, h_k0 = self._present_barriers(p0, D, P[:, 0])
        keep = ~self._eye
        if self.prune:
            rho_max = rho[:, 1:].max(axis=1) if K > 0 else np.zeros(N)
            rho_max = np.where(ok, rho_max, 0.0)  # part (b) of the rule needs the speed bound only
            keep = keep & ~(D > self.prune_distance(rho_max))
        n_keep = keep.sum(axis=1)
        S_max = self.max_neighbours
        cap = S_max * (K + 1)  # pair rows one QP can hold
        n_pair = np.zeros(N, dtype=np.int64)  # pair rows agent i's QP needs
        order = np.zeros((N, 0), dtype=np.int64)
        nb_valid = np.zeros((N, 0), dtype=bool)
        c = int(n_keep.max()) if S_max > 0 else 0
        if c > 0:
            Pc = np.where(np.isfinite(P), P, 0.0)
            Rc = np.where(np.isfinite(rho), rho, 0.0)
            d_all = Pc[:, None] - Pc[None]  # (N, N, K+1, p): p_i,k - p_j,k
            R_all = self.d_min + Rc[:, None] + Rc[None]  # (N, N, K+1)
            hmin = np.where(keep, (np.einsum("ijkp,ijkp->ijk", d_all, d_all) - R_all**2).min(axis=2), np.inf)
            order = np.argsort(hmin, axis=1, kind="stable")[:, :c]  # kept neighbours, most critical first
            nb_valid = np.take_along_axis(keep, order, axis=1)  # (N, c)
            d = np.take_along_axis(d_all, order[:, :, None, None], axis=1)  # (N, c, K+1, p)
            Rs = np.take_along_axis(R_all, order[:, :, None], axis=1)
            a, bb, h = distance_barrier_rows(d, Bm[:, None], Rs, U_b[:, None, None], self.pair_alpha)
            need = np.broadcast_to(nb_valid[:, :, None], bb.shape)
            if self.drop_redundant:
                need = need & ~box_redundant(a, bb, self._u_min, self._u_max)
            need = need.reshape(N, c * (K + 1))
            n_pair = need.sum(axis=1)
            take = min(cap, c * (K + 1))
            idx = np.argsort(~need, axis=1, kind="stable")[:, :take]  # the needed rows first, in order
            G[:, self.n_fixed : self.n_fixed + take] = np.take_along_axis(
                a.reshape(N, -1, a.shape[-1]), idx[:, :, None], axis=1
            )
            b[:, self.n_fixed : self.n_fixed + take] = np.take_along_axis(bb.reshape(N, -1), idx, axis=1)
            hs = np.take_along_axis(hmin, order, axis=1)
            min_h = np.minimum(min_h, np.where(nb_valid, hs, np.inf).min(axis=1))
        used = self.n_fixed + (min(cap, c * (K + 1)) if c > 0 else 0)  # rows written this step
        normalise_rows(G[:, :used], b[:, :used], self.row_floor)
        if cap > 0:  # unused rows: 0 u >= -1
            G[:, used:] = 0.0
            b[:, used:] = -1.0
            inactive = np.arange(used - self.n_fixed)[None, :] >= n_pair[:, None]
            Gs, bs = G[:, self.n_fixed : used], b[:, self.n_fixed : used]
            Gs[inactive] = 0.0
            bs[inactive] = -1.0
        t_asm = time.perf_counter()
        # 3. one QP per agent over its own input
        U = np.empty_like(U0)
        infos: list[FilterInfo] = []
        self.last_neighbours = []
        qp_time = 0.0
        for i in range(N):
            ti = time.perf_counter()
            self.last_neighbours.append(order[i][nb_valid[i]])
            info = FilterInfo(
                status="",
                fallback=False,
                mu=float(binfo["mu"][i]),
                in_region=bool(in_region[i]),
                far_from_data=bool(far[i]),
                bound_K=float(e[i, -1]),
                min_robust_h=float(min_h[i]),
                certificate=self.certificate,
                extra={
                    "neighbours": int(n_keep[i]),
                    "pruned": int(N - 1 - n_keep[i]),
                    "rows": int(n_pair[i]),
                    "slots": 0,
                },
            )
            reason = self._reason(i, ok, in_region, far, keep, n_pair[i], cap) or barrier_violation(
                h_now[i], h_k0[i], min_h[i]
            )
            if reason:
                U[i] = self._fallback(U_b[i], info, reason)
            else:
                S = next(s for s in self.slots if s * (K + 1) >= n_pair[i])
                info.extra["slots"] = S
                n_c = self.n_fixed + S * (K + 1)
                if (
                    n_c == 0
                ):  # nothing to enforce for this agent now (no obstacles, no terminal, no neighbour)
                    info.status = "unconstrained"
                    U[i] = np.clip(U0[i], self._u_min, self._u_max)
                else:
                    U[i] = self._solve(self.qps[S], G[i, :n_c], b[i, :n_c], U0[i], U_b[i], info)
            infos.append(info)
            qp_time += time.perf_counter() - ti
        t_end = time.perf_counter()
        shared = (t_asm - t0) / N  # each agent's share of the batched prediction and assembly
        for info in infos:
            info.step_time = shared + info.step_time
        self.last_timing = {
            "predict": t_pred - t0,
            "assemble": t_asm - t_pred,
            "qp": qp_time,
            "total": t_end - t0,
        }
        return U, infos

    def _present_barriers(self, p0: np.ndarray, D: np.ndarray, P0: np.ndarray):
        """Each agent's smallest barrier now (obstacles and every other agent; `kcbf.safety.certify`,
        conditions 1-2): measured positions p0 (N, p) with their distances D (N, N), and the predictions of
        the present P0 (N, p) (error radius 0; a non-finite one counts as no constraint: that agent falls
        back by itself) -> (h_now (N,), h_k0 (N,))."""
        N = self.N
        h_now, h_k0 = np.full(N, np.inf), np.full(N, np.inf)
        if self.obstacles:
            for h, p in ((h_now, p0), (h_k0, P0)):
                d = p[:, None] - self._centers[None]
                np.minimum(h, (np.einsum("ijp,ijp->ij", d, d) - self._radii**2).min(axis=1), out=h)
        if N > 1:
            off = ~self._eye
            np.minimum(h_now, np.where(off, D**2 - self.d_min**2, np.inf).min(axis=1), out=h_now)
            d = P0[:, None] - P0[None]
            hp = np.einsum("ijp,ijp->ij", d, d) - self.d_min**2
            np.minimum(h_k0, np.where(off & ~np.isnan(hp), hp, np.inf).min(axis=1), out=h_k0)
        return h_now, h_k0

    def _reason(self, i: int, ok, in_region, far, keep, n_pair: int, cap: int) -> str:
        if self._unmet:  # filter.require is not met: the backup at every step
            return self._unmet
        if not in_region[i]:
            return OUTSIDE_REGION
        if not ok[i]:
            return "non-finite prediction or bound"
        if self.ood == "refuse" and far[i]:
            return "state far from the training data (filter.ood=refuse)"
        bad = np.flatnonzero(keep[i] & ~ok)
        if bad.size:
            return f"neighbour {int(bad[0])}: backup prediction not certified (outside the bound's region)"
        if n_pair > cap:
            return (
                f"{int(n_pair)} constraining neighbour rows > the {cap} that filter.max_neighbours = "
                f"{self.max_neighbours} holds"
            )
        return ""

    def _solve(
        self, qp: CBFQP, G: np.ndarray, b: np.ndarray, u0: np.ndarray, u_b: np.ndarray, info: FilterInfo
    ) -> np.ndarray:
        t0 = time.perf_counter()
        res = qp.solve(G, b, u0)
        info.solve_time, info.status = res.solve_time, res.status
        reason = ""
        if res.ok and self.deadline is not None and res.solve_time > self.deadline:
            reason = f"QP took {res.solve_time * 1e3:.2f} ms > deadline {self.deadline * 1e3:.2f} ms"
        elif not res.ok:
            reason = f"QP failed ({res.status})"
        elif res.u is None or not np.all(np.isfinite(res.u)):
            reason = "QP returned a non-finite input"
        else:
            info.slack = res.slack
            info.active = res.active
            info.n_active = int(res.active.sum())
            u = np.clip(res.u, self._u_min, self._u_max)
            if not rows_met(G, b, u, self.slack_tol):
                reason = (
                    f"no certified input (a row is missed beyond the relative tolerance "
                    f"{self.slack_tol:g}; QP slack {res.slack:.3g})"
                )
        if reason:
            u = self._fallback(u_b, info, reason)
        info.step_time = time.perf_counter() - t0
        return u

    def _fallback(self, u_b: np.ndarray, info: FilterInfo, reason: str) -> np.ndarray:
        info.fallback = True
        info.reason = reason
        if not info.status:
            info.status = "not_solved"
        info.step_time = 0.0
        u = np.clip(u_b, self._u_min, self._u_max)
        if not np.all(np.isfinite(u)):  # pragma: no cover - pi(x) of a finite state is finite
            raise RuntimeError("backup policy returned a non-finite input")
        return u
