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
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from kcbf._arrays import all_finite
from kcbf._validate import as_state_array
from kcbf.bounds.kinds import bound_kind, rank, require_option, requirement, unmet_reason
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.certify import (
    OUTSIDE_REGION,
    barrier_violation,
    bounded_nominal,
    flag,
    nominal_reach,
    number,
    rows_met,
)
from kcbf.safety.filter import (
    FilterInfo,
    as_obstacles,
    check_filter_args,
    check_planar_controller,
    distance_barrier_rows,
    has_terminal_barrier,
    margin_value,
    normalise_rows,
    qp_options,
    terminal_barrier_rows,
)
from kcbf.safety.qp import _DAQP_CHECK_TOL, _EXACT, _MET_TOL, CBFQP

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
        require: as in `RobustCBFFilter`, per agent and step. An agent's `FilterInfo.certificate` is the
            shared bound's kind, or with a PAC-checked bound the weakest kind at its own and its kept
            neighbours' states (their predictions and radii enter its pair rows).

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
        backend: str = "daqp",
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
        # a bound with a PAC check is pac inside its box only: the kind is then decided per agent and step,
        # the weakest over the agent and its kept neighbours (`_step_kinds`)
        best = getattr(controller.bound, "best_kind", self.certificate) if self.robust else "none"
        self._unmet, self._per_state = requirement(self.certificate, best, self.require)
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
        self._box_mid, self._box_half = (u_min + u_max) / 2, (u_max - u_min) / 2
        self._qp_options = {"slack_cost": slack_cost, "backend": backend, "time_limit": deadline}
        # one QP per slot size, built on first use (the big ones are rarely needed)
        self.qps = _QPs(lambda S: CBFQP(self.system.m, self.n_fixed + S * (K + 1), u_min, u_max,
                                        **self._qp_options))
        for S in self.slots[:5]:  # the small ones now: no set-up inside the first steps
            if self.n_fixed + S * (K + 1) > 0:
                self.qps[S]
        self.n_rows = self.n_fixed + self.max_neighbours * (K + 1)
        self._centers = np.array([[o.cx, o.cy] for o in self.obstacles]).reshape(-1, 2)
        self._radii = np.array([o.r for o in self.obstacles])
        self._G = np.zeros((self.N, self.n_fixed, self.system.m))  # this step's rows (N, used, m)
        self._b = np.zeros((self.N, self.n_fixed))
        self.row_floor = 1e-4
        self._warned_ood = False
        self.last_prediction: np.ndarray | None = None
        self.last_bound: np.ndarray | None = None
        self._neighbours: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=np.int64), np.zeros(N, np.int64))
        self.last_timing: dict = {}

    @property
    def last_neighbours(self) -> list[np.ndarray]:
        """After a call: for each agent the neighbours kept in its QP (indices, most critical first)."""
        order, counts = self._neighbours
        return np.split(order, np.cumsum(counts)[:-1]) if counts.size else []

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
        N, K, pos, m = self.N, self.K, self.pos, self.system.m
        # 1. one batched prediction for every agent: xs, Q g(x) (what the rows use), e
        gmat = self.system.g_np(Xn)  # (N, n, m)
        xs, Qg, e_b, binfo = self.ctrl.step_quantities(Xn, gmat)
        U_b = self.backup.pi_np(Xn)  # (N, m)
        self.last_prediction, self.last_bound = xs, e_b
        t_pred = time.perf_counter()
        e = e_b if self.robust else np.zeros_like(e_b)
        in_region = np.asarray(binfo["in_region"], dtype=bool)
        far = np.asarray(binfo["far_from_data"], dtype=bool)
        ok = in_region & _finite_rows(xs) & _finite_rows(Qg) & _finite_rows(e)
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
        Bm = Qg[:, :, pos, :]  # (N, K+1, p, m): d p_k / d u
        P = xs[:, :, pos]  # (N, K+1, p)
        nf = self.n_fixed
        Gf, bf = np.empty((N, nf, m)), np.empty((N, nf))  # the obstacle and terminal rows
        min_h = np.full(N, np.inf)
        M = len(self.obstacles)
        if M:
            d = P[:, None] - self._centers[None, :, None]  # (N, M, K+1, p)
            a, bb, h = distance_barrier_rows(
                d, Bm[:, None], self._radii[None, :, None] + rho[:, None], U_b[:, None, None], self.alpha
            )
            Gf[:, : M * (K + 1)] = a.reshape(N, M * (K + 1), -1)
            bf[:, : M * (K + 1)] = bb.reshape(N, M * (K + 1))
            min_h = np.minimum(min_h, h.reshape(N, -1).min(axis=1))
        if self.terminal:
            a, bb = terminal_barrier_rows(self.backup, xs[:, -1], Qg[:, -1], U_b, self.alpha)
            Gf[:, M * (K + 1)] = a
            bf[:, M * (K + 1)] = bb
        normalise_rows(Gf, bf, self.row_floor)
        # neighbours: pairs within reach of a spatial index on the measured positions, pruned exactly
        p0 = Xn[:, pos]
        pairs = self._pairs(p0, P[:, 0], rho, ok)
        h_now, h_k0 = self._present_barriers(p0, P[:, 0], pairs)
        edges = self._pair_rows(pairs, p0, P, Bm, rho, U_b, ok)
        S_max = self.max_neighbours
        cap = S_max * (K + 1)  # pair rows one QP can hold
        n_keep = np.bincount(edges.i, minlength=N)
        self._neighbours = (edges.j, n_keep)
        rows_per_edge = edges.need[edges.order].sum(axis=1)
        n_pair = np.bincount(edges.i, weights=rows_per_edge, minlength=N).astype(np.int64)
        np.minimum.at(min_h, edges.i, edges.hmin)
        bad_nb = np.full(N, N)  # smallest kept neighbour whose own prediction is not certified
        np.minimum.at(bad_nb, edges.i, np.where(ok[edges.j], N, edges.j))
        # slot of each agent: the smallest prebuilt QP that holds its needed rows (those that fit)
        slot_rows = np.array([S * (K + 1) for S in self.slots])
        slot_of = np.searchsorted(slot_rows, np.minimum(n_pair, cap))
        width = int(slot_rows[slot_of].max()) if N else 0
        G, b = self._pack(Gf, bf, edges, n_pair, cap, width)
        n_c = nf + slot_rows[slot_of]  # (N,) rows of each agent's QP
        t_asm = time.perf_counter()
        # 3. one QP per agent over its own input; the nominal input where it meets every row (vectorised)
        reasons = self._reasons(ok, in_region, far, bad_nb, n_pair, cap, h_now, h_k0, min_h)
        kinds = self._step_kinds(Xn, edges) if self._per_state else None
        if kinds is not None:  # filter.require per agent: before every other reason
            reasons = [unmet_reason(k, self.require, per_step=True) or r
                       for k, r in zip(kinds, reasons, strict=True)]
        U, infos = self._solve_all(G, b, n_c, U0, U_b, reasons, slot_of, n_keep, n_pair, binfo, e, min_h)
        if kinds is not None:
            for info, k in zip(infos, kinds, strict=True):
                info.certificate = k
        t_end = time.perf_counter()
        shared = (t_asm - t0) / N  # each agent's share of the batched prediction and assembly
        for info in infos:
            info.step_time = shared + info.step_time
        self.last_timing = {
            "predict": t_pred - t0,
            "assemble": t_asm - t_pred,
            "qp": t_end - t_asm,
            "total": t_end - t0,
        }
        return U, infos

    # ---- neighbours -------------------------------------------------------------------------------------
    def _pairs(self, p0: np.ndarray, P0: np.ndarray, rho: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """The unordered pairs (i < j) (P, 2) that can matter: every pair the pruning rule keeps, every pair
        closer than d_min (measured) and every pair whose predictions of the present are closer than d_min.

        With pruning, a kd-tree (scipy cKDTree) on the measured positions p0 (N, p) returns the pairs within
        the largest distance the rule can keep, d_min + 2 L + 4 max rho_max (and at least d_min + 2 max |P0 -
        p0|, so that no pair whose present predictions P0 (N, p) overlap is missed), and the rule is then
        applied pair by pair: the same pairs as the N x N comparison, in O(N log N + pairs)."""
        N = self.N
        if N < 2:
            return np.zeros((0, 2), dtype=np.int64)
        if not self.prune:
            i, j = np.triu_indices(N, 1)
            return np.stack([i, j], axis=1)
        rho_max = self._rho_max(rho, ok)
        off = np.abs(P0 - p0).max(axis=1)
        off = float(off[np.isfinite(off)].max(initial=0.0))
        reach = max(self.d_min + 2 * self.travel_bound + 4 * float(rho_max.max()), self.d_min + 2 * off)
        pairs = cKDTree(p0).query_pairs(reach * (1 + 1e-9) + 1e-12, output_type="ndarray").astype(np.int64)
        return pairs

    def _rho_max(self, rho: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """(N,) largest rho over the horizon (k >= 1) per agent; 0 for an agent whose prediction is not
        certified (part (b) of the pruning rule needs the speed bound only)."""
        rho_max = rho[:, 1:].max(axis=1) if self.K > 0 else np.zeros(self.N)
        return np.where(ok, rho_max, 0.0)

    def _present_barriers(self, p0: np.ndarray, P0: np.ndarray, pairs: np.ndarray):
        """Each agent's smallest barrier now (obstacles and the other agents; `kcbf.safety.certify`,
        conditions 1-2): measured positions p0 (N, p) and the predictions of the present P0 (N, p) (error
        radius 0; a non-finite one counts as no constraint: that agent falls back by itself), over the
        candidate `pairs` (every pair closer than d_min is one) -> (h_now (N,), h_k0 (N,)). A negative value
        is exact; a positive one may come from the obstacles and the candidate pairs only."""
        N = self.N
        h_now, h_k0 = np.full(N, np.inf), np.full(N, np.inf)
        if self.obstacles:
            for h, p in ((h_now, p0), (h_k0, P0)):
                d = p[:, None] - self._centers[None]
                np.minimum(h, (np.einsum("ijp,ijp->ij", d, d) - self._radii**2).min(axis=1), out=h)
        if pairs.shape[0]:
            i, j = pairs[:, 0], pairs[:, 1]
            for h, p in ((h_now, p0), (h_k0, P0)):
                d = p[i] - p[j]
                hp = np.einsum("ep,ep->e", d, d) - self.d_min**2
                hp[np.isnan(hp)] = np.inf
                np.minimum.at(h, i, hp)
                np.minimum.at(h, j, hp)
        return h_now, h_k0

    def _pair_rows(self, pairs: np.ndarray, p0: np.ndarray, P: np.ndarray, Bm: np.ndarray, rho: np.ndarray,
                   U_b: np.ndarray, ok: np.ndarray) -> _Edges:
        """The kept pairs, both ways (agent i, neighbour j), with the robust pair rows of agent i.

        pairs (P, 2) candidates from `_pairs`; p0 (N, p) measured positions; P (N, K+1, p) and Bm
        (N, K+1, p, m) predicted positions and their sensitivity times g; rho (N, K+1); U_b (N, m); ok (N,).
        Pruning (module docstring) compares the measured distance with d_min + 2 L + 2 (rho_i,max +
        rho_j,max). The pair barrier h and d = p_i,k - p_j,k are computed once per pair (agent j's rows use
        -d); `need` marks the rows the QP holds (all, or those some input of the box misses when
        `drop_redundant`); `order` sorts the edges by agent, then most critical neighbour first (smallest
        robust barrier over the horizon), ties by neighbour index. The rows are not normalised yet."""
        K1, m = self.K + 1, self.system.m
        if pairs.shape[0] and self.prune:
            i, j = pairs[:, 0], pairs[:, 1]
            rho_max = self._rho_max(rho, ok)
            D = np.linalg.norm(p0[i] - p0[j], axis=1)
            keep = ~(D > self.d_min + 2 * self.travel_bound + 2 * (rho_max[i] + rho_max[j]))
            pairs = pairs[keep]
        i, j = pairs[:, 0], pairs[:, 1]
        n_p = i.size
        I, J = np.concatenate([i, j]), np.concatenate([j, i])
        if n_p == 0:
            z = np.zeros((0, K1))
            return _Edges(I, J, np.zeros(0), np.zeros((0, K1, m)), z, z.astype(bool), np.zeros(0, np.int64))
        Pc = np.where(np.isfinite(P), P, 0.0)
        Rc = np.where(np.isfinite(rho), rho, 0.0)
        d = Pc[i] - Pc[j]  # (pairs, K+1, p): p_i,k - p_j,k
        R = Rc[i] + Rc[j]
        R += self.d_min
        h = np.einsum("ekp,ekp->ek", d, d)
        h -= R * R
        hmin = h.min(axis=1)
        Bc = np.ascontiguousarray(Bm)
        a = np.empty((2 * n_p, K1, m))  # agent i's rows: 2 d^T B_i; agent j's: -2 d^T B_j
        for half, agents, sign in ((a[:n_p], i, 2.0), (a[n_p:], j, -2.0)):
            B = Bc[agents]  # (pairs, K+1, p, m)
            np.multiply(d[..., 0, None], B[..., 0, :], out=half)
            for c in range(1, d.shape[-1]):
                half += d[..., c, None] * B[..., c, :]
            half *= sign
        b = np.einsum("ekm,em->ek", a, U_b[I])
        b -= np.concatenate([h, h]) * self.pair_alpha
        if self.drop_redundant:  # min over the box of a . u = a . mid - |a| . half-width, vs b
            flat = a.reshape(-1, m)
            lowest = (flat @ self._box_mid - np.abs(flat) @ self._box_half).reshape(b.shape)
            need = lowest < b + 1e-9 * np.maximum(1.0, np.abs(b))
        else:
            need = np.ones(b.shape, dtype=bool)
        H = np.concatenate([hmin, hmin])
        order = np.lexsort((J, H, I))  # by agent, then most critical first, ties by neighbour index
        return _Edges(I[order], J[order], H[order], a, b, need, order)

    def _pack(self, Gf: np.ndarray, bf: np.ndarray, edges: _Edges, n_pair: np.ndarray, cap: int,
              width: int) -> tuple[np.ndarray, np.ndarray]:
        """Every agent's rows in one array: G (N, n_fixed + width, m), b (N, n_fixed + width): the fixed rows,
        then its needed pair rows in order (at most `cap`, normalised), then inactive rows 0 u >= -1."""
        N, nf, m, K1 = self.N, self.n_fixed, self.system.m, self.K + 1
        G = np.zeros((N, nf + width, m))
        b = np.full((N, nf + width), -1.0)
        G[:, :nf], b[:, :nf] = Gf, bf
        if width and edges.i.size:
            rows = np.flatnonzero(edges.need[edges.order].reshape(-1))  # needed rows, sorted edges, k
            e_sorted, k = np.divmod(rows, K1)
            agent = edges.i[e_sorted]
            start = np.concatenate([[0], np.cumsum(n_pair)[:-1]])
            slot = np.arange(rows.size) - start[agent]
            fits = slot < cap
            src = edges.order[e_sorted[fits]] * K1 + k[fits]  # the rows in the unsorted arrays
            a_sel, b_sel = edges.a.reshape(-1, m)[src], edges.b.reshape(-1)[src]
            normalise_rows(a_sel, b_sel, self.row_floor)
            agent, slot = agent[fits], slot[fits]
            G[agent, nf + slot] = a_sel
            b[agent, nf + slot] = b_sel
        self._G, self._b = G, b
        return G, b

    def _step_kinds(self, X: np.ndarray, edges) -> list[str]:
        """(N,) each agent's certificate kind this step: the weakest of its own state's (`ErrorBound.
        kinds_np`) and its kept neighbours' (their predictions and radii enter its pair rows)."""
        kinds = self.ctrl.bound.kinds_np(X)
        r = np.array([rank(k) for k in kinds])
        out = r.copy()
        np.minimum.at(out, edges.i, r[edges.j])
        name = {rank(k): k for k in set(kinds)}
        return [name[v] for v in out.tolist()]

    def _reasons(self, ok, in_region, far, bad_nb, n_pair, cap: int, h_now, h_k0, min_h) -> list[str]:
        """(N,) why each agent cannot be certified ("" where it can), in the order of the checks.

        The certificate kind (filter.require), the region, a finite prediction, the data distance
        (ood=refuse), a kept neighbour's prediction, the row capacity, then the barriers now and over the
        horizon (`kcbf.safety.certify.barrier_violation`).
        """
        N = self.N
        if self._unmet:  # filter.require is not met: the backup at every step
            return [self._unmet] * N
        out = [""] * N
        flagged = ~in_region | ~ok | (n_pair > cap) | (bad_nb < N) | ~(h_now >= 0) | ~(h_k0 >= 0)
        flagged |= ~(min_h >= 0)
        if self.ood == "refuse":
            flagged |= far
        for i in np.flatnonzero(flagged).tolist():
            if not in_region[i]:
                out[i] = OUTSIDE_REGION
            elif not ok[i]:
                out[i] = "non-finite prediction or bound"
            elif self.ood == "refuse" and far[i]:
                out[i] = "state far from the training data (filter.ood=refuse)"
            elif bad_nb[i] < N:
                out[i] = (f"neighbour {int(bad_nb[i])}: backup prediction not certified (outside the bound's "
                          f"region)")
            elif n_pair[i] > cap:
                out[i] = (f"{int(n_pair[i])} constraining neighbour rows > the {cap} that "
                          f"filter.max_neighbours = {self.max_neighbours} holds")
            else:
                out[i] = barrier_violation(h_now[i], h_k0[i], min_h[i])
        return out

    def _solve_all(self, G, b, n_c, U0, U_b, reasons, slot_of, n_keep, n_pair, binfo, e, min_h):
        """Every agent's input and `FilterInfo`. The backup where `reasons` says so. With an exact backend
        (`kcbf.safety.qp`), for all agents at once: the nominal input where it lies in the box and meets
        every row (the backends' own first test: then it is the QP's solution); DAQP's answers checked
        against the rows, their active rows and the certificate (`rows_met`). A QP through `CBFQP.solve`
        (with its hand-over to Clarabel) for the rest."""
        N = self.N
        lo, hi = self._u_min, self._u_max
        S_of = [self.slots[k] for k in slot_of.tolist()]
        n_c_l = n_c.tolist()
        fallback = np.array([bool(r) for r in reasons], dtype=bool)
        free = ~fallback & (n_c > 0)
        answered = np.zeros(N, dtype=bool)  # agents whose QP answer is settled here, for all at once
        solve_time = np.full(N, np.nan)
        backend = self._qp_options["backend"]
        if backend in _EXACT and free.any():
            t0 = time.perf_counter()
            U0b = bounded_nominal(U0, lo, hi, nominal_reach(lo, hi))
            inside = ((U0 >= lo - _MET_TOL) & (U0 <= hi + _MET_TOL)).all(axis=1)
            resid = np.einsum("nrm,nm->nr", G, U0b)
            resid -= b  # inactive rows (0 u >= -1) give 1
            nominal = free & inside & (resid.min(axis=1, initial=np.inf) >= -_MET_TOL)
            solve_time[nominal] = (time.perf_counter() - t0) / max(1, int(nominal.sum()))
            Usol = U0b.copy()
            answered = nominal.copy()
            if backend == "daqp":  # DAQP for the others, one call each; the answers checked below, together
                for i in np.flatnonzero(free & ~nominal).tolist():
                    k, ti = n_c_l[i], time.perf_counter()
                    try:
                        u, flag = self.qps[S_of[i]].daqp_raw(G[i, :k], b[i, :k], U0b[i])
                    except Exception:  # CBFQP.solve below decides
                        continue
                    if flag == 1:
                        Usol[i] = u
                        answered[i] = True
                    solve_time[i] = time.perf_counter() - ti
                resid = np.einsum("nrm,nm->nr", G, Usol)
                resid -= b
                scale = np.maximum(1.0, np.abs(b))
                answered &= nominal | (_finite_rows(Usol) & (resid >= -_DAQP_CHECK_TOL * scale).all(axis=1))
            else:
                scale = np.maximum(1.0, np.abs(b))
            u_clip = np.minimum(np.maximum(Usol, lo), hi)
            met = _rows_met_all(G, b, u_clip, self.slack_tol)
            active = resid <= 1e-6 * scale  # CBFQP's active_tol; inactive rows (resid 1) never are
            n_active = active.sum(axis=1)
        # every agent's input and info in one pass; the others (QP path, certificate misses) after it
        unconstrained = ~fallback & (n_c == 0)
        U = np.minimum(np.maximum(np.where(fallback[:, None], U_b, U0), lo), hi)
        status = np.where(fallback, "not_solved", np.where(unconstrained, "unconstrained", ""))
        if answered.any():
            U[answered] = u_clip[answered]
            status[answered] = "solved"
        slack = np.where(answered, 0.0, np.nan)
        step_time = np.where(answered, solve_time, 0.0)
        act = [active[i, :k] if a else None
               for i, (a, k) in enumerate(zip(answered.tolist(), n_c_l, strict=True))]
        n_act = n_active.tolist() if answered.any() else [0] * N
        infos = [FilterInfo(status=st, fallback=fb, reason=r, slack=sl, n_active=na if ac is not None else 0,
                            active=ac, solve_time=stm, step_time=stp, mu=mu, in_region=reg, far_from_data=fa,
                            min_robust_h=mh, bound_K=bK, certificate=self.certificate,
                            extra={"neighbours": k, "pruned": N - 1 - k, "rows": rw, "slots": 0 if fb else S})
                 for st, fb, r, sl, na, ac, stm, stp, mu, reg, fa, mh, bK, k, rw, S in zip(
                     status.tolist(), fallback.tolist(), reasons, slack.tolist(), n_act, act,
                     solve_time.tolist(), step_time.tolist(), binfo["mu"].tolist(),
                     binfo["in_region"].tolist(), binfo["far_from_data"].tolist(), min_h.tolist(),
                     e[:, -1].tolist(), n_keep.tolist(),
                     n_pair.tolist(), S_of, strict=True)]
        if not all_finite(U[fallback]):  # pragma: no cover - pi(x) of a finite state is finite
            raise RuntimeError("backup policy returned a non-finite input")
        for i in np.flatnonzero(answered).tolist():  # the certificate and the deadline, as `_solve` has them
            info = infos[i]
            if self.deadline is not None and solve_time[i] > self.deadline:
                U[i] = self._fallback(U_b[i], info, f"QP took {solve_time[i] * 1e3:.2f} ms > deadline "
                                                    f"{self.deadline * 1e3:.2f} ms")
            elif not met[i]:
                U[i] = self._fallback(U_b[i], info, f"no certified input (a row is missed beyond the "
                                                    f"relative tolerance {self.slack_tol:g}; QP slack 0)")
            else:
                continue
            info.step_time = solve_time[i]
        for i in np.flatnonzero(free & ~answered).tolist():
            k = n_c_l[i]
            U[i] = self._solve(self.qps[S_of[i]], G[i, :k], b[i, :k], U0[i], U_b[i], infos[i])
        return U, infos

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
            u = np.minimum(np.maximum(res.u, self._u_min), self._u_max)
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
        u = np.minimum(np.maximum(u_b, self._u_min), self._u_max)
        if not all_finite(u):  # pragma: no cover - pi(x) of a finite state is finite
            raise RuntimeError("backup policy returned a non-finite input")
        return u


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """(N, ...) -> (N,) whether every entry of each agent's block is finite (one reduction when all are)."""
    flat = a.reshape(a.shape[0], -1)
    total = np.add.reduce(flat, axis=1)
    out = np.isfinite(total)
    if not out.all():  # a non-finite block, or a sum of finite entries that overflowed: the exact test there
        bad = np.flatnonzero(~out)
        out[bad] = np.isfinite(flat[bad]).all(axis=1)
    return out


def _rows_met_all(G: np.ndarray, b: np.ndarray, U: np.ndarray, tol: float) -> np.ndarray:
    """`kcbf.safety.certify.rows_met` for every agent at once: G (N, r, m), b (N, r), U (N, m) -> (N,)."""
    lhs = np.einsum("nrm,nm->nr", G, U)
    lhs -= b
    met = lhs.min(axis=1, initial=np.inf) >= 0.0
    if not met.all():
        scale = np.einsum("nrm,nm->nr", np.abs(G), np.abs(U))
        scale += np.abs(b)
        met |= (lhs >= -tol * scale).all(axis=1)
    return met


@dataclass
class _Edges:
    """The kept pairs of one step, both ways (E directed edges). Sorted by agent, then most critical
    neighbour first: agent i (E,), neighbour j (E,), the smallest robust pair barrier over the horizon hmin
    (E,). In the unsorted edge order (`order` (E,) sorts them): agent i's rows a (E, K+1, m) and b (E, K+1)
    (not normalised) and need (E, K+1), the rows its QP holds."""

    i: np.ndarray
    j: np.ndarray
    hmin: np.ndarray
    a: np.ndarray
    b: np.ndarray
    need: np.ndarray
    order: np.ndarray


class _QPs(dict):
    """Slot size -> `CBFQP`, each built on first use by `make(S)`."""

    def __init__(self, make):
        super().__init__()
        self._make = make

    def __missing__(self, S: int) -> CBFQP:
        qp = self[S] = self._make(S)
        return qp
