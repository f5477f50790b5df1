"""Certified flow gains without hand derivation, for sampled closed loops that are piecewise affine.

What is certified. A linear system x' = F x + G u (the system's capability `linear_dynamics()`) under a
clipped affine feedback u = clip(L x + l, lo, hi) (the policy's capability `clipped_affine_feedback()`),
recomputed and held every inner step ts, the system's `step` the base RK4 step and no `snap` / `project`
rule. RK4 is exactly affine on an LTI system with u held:

    x+ = Ad x + Bd u,   Ad = T4(ts F),  Bd = ts S4(ts F) G,
    T4(Z) = I + Z + Z^2/2 + Z^3/6 + Z^4/24,   S4(Z) = I + Z/2 + Z^2/6 + Z^3/24,

so the one-step map F1(x) = Ad x + Bd clip(L x + l, lo, hi) is continuous and affine on each of its 3^m
closed pieces (every input channel below, inside or above its clip), with Jacobian J_s = Ad + Bd D_s L,
D_s = diag(channel inside). The model of the certificate is this map, the simulator's own (not the
continuous ZOH flow, from which RK4 differs by O(ts^5)); floating-point rounding is not included (~1e-15
relative).

Theorem used. Let X0 be a box, x, y in X0 differing in one coordinate j. The segment z(s) = x + s (y - x)
lies in X0, and the i-step map Phi_i is Lipschitz and piecewise affine along it, so for almost every s its
derivative is a product of piece Jacobians: on a sub-interval where Phi_{i-1}(z(s)) stays in one closed
piece (or on a boundary, where the adjacent affine maps agree) the chain rule applies piece by piece. Hence

    Phi_k(y) - Phi_k(x) = int_0^1 J_{s_k(s)} ... J_{s_1(s)} e_j ds (y_j - x_j),

with s_i(s) a piece that the reachable set R_{i-1} of X0 meets (R_0 = X0). Every such product applied to e_j
lies in V_k, where V_0 = {e_j} and V_i contains conv(union of J_s V_{i-1} over the pieces s R_{i-1} meets).
So ||C (Phi_k(y) - Phi_k(x))|| <= G_kj |y_j - x_j| with G_kj = max over v in V_k of ||C v||, and for x, y
differing in several coordinates the staircase path through corners of the box (every corner in X0) gives
sum_j G_kj |x_j - y_j|: exactly the flow term of `ErrorBound`, with jump 0.

Computation. Only the coordinates that decide the pieces matter for R_i: those L reads and, by Ad, everything
they depend on (`mode_coordinates`); the others may be unbounded. R_i is a zonotope, exact through a step on
which one piece is possible; where several are, each piece's part is bounded by the interval hull of the
zonotope contracted to the piece (interval constraint propagation), mapped by the piece's affine map (the
image of the zonotope under the same map bounds it too: the smaller of the two is kept), and R_i is the
interval hull of the union. V_i is a zonotope: the convex hull of two images by Girard's formula (it holds
for independent parameters), the generators reduced by boxing the smallest once there are more than
`max_generators`, and max ||C v|| bounded by the smaller of the norm of its interval hull's largest
magnitudes and ||C c|| + sum_i ||C g_i||. If a piece-deciding coordinate is unbounded in X0, every piece
counts as possible at every step (sound, looser).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch

from kcbf.backup.base import BackupPolicy
from kcbf.systems.base import ControlAffineSystem

__all__ = ["AffineLoop", "affine_loop", "certify_affine_loop", "mode_coordinates", "rk4_matrices"]

LOW, INSIDE, HIGH = 0, 1, 2  # the pieces of one input channel: below, inside and above its clip


@dataclass(frozen=True)
class AffineLoop:
    """The sampled closed loop x+ = Ad x + Bd clip(L x + l, lo, hi) (module docstring).

    Ad (n, n), Bd (n, m): the system's step; L (m, n), l (m,), lo, hi (m,): the feedback; F, G: the
    declared continuous dynamics x' = F x + G u, ts the inner step."""

    Ad: np.ndarray
    Bd: np.ndarray
    L: np.ndarray
    l: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    F: np.ndarray
    G: np.ndarray
    ts: float

    def step(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> (B, n), the map itself."""
        u = np.clip(x @ self.L.T + self.l, self.lo, self.hi)
        return x @ self.Ad.T + u @ self.Bd.T


def rk4_matrices(F: np.ndarray, G: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """One classical RK4 step of length h of x' = F x + G u, u held: x+ = Ad x + Bd u -> (Ad, Bd)."""
    n = F.shape[0]
    Z = h * F
    Z2 = Z @ Z
    Z3 = Z2 @ Z
    I = np.eye(n)  # noqa: E741 - the identity
    Ad = I + Z + Z2 / 2 + Z3 / 6 + (Z3 @ Z) / 24
    Bd = h * (I + Z / 2 + Z2 / 6 + Z3 / 24) @ G
    return Ad, Bd


def affine_loop(policy: BackupPolicy, ts: float) -> AffineLoop | str:
    """The policy's sampled closed loop as an `AffineLoop`, or the reason (a string) why kcbf cannot treat it
    as one: a capability not offered, or a step / snap / project rule the map does not contain."""
    system = policy.system
    pname = getattr(policy, "name", type(policy).__name__)
    sname = getattr(system, "name", type(system).__name__)
    feedback = getattr(policy, "clipped_affine_feedback", None)
    dynamics = getattr(system, "linear_dynamics", None)
    if not callable(feedback):
        return f"backup policy {pname!r} declares no clipped_affine_feedback()"
    if not callable(dynamics):
        return f"system {sname!r} declares no linear_dynamics()"
    if getattr(type(policy), "snap", None) is not BackupPolicy.snap:
        return f"backup policy {pname!r} has a snap rule (the piecewise-affine map does not contain it)"
    if getattr(type(system), "step", None) is not ControlAffineSystem.step:
        return f"system {sname!r} overrides step (the certifier knows the base RK4 step only)"
    if getattr(type(system), "project", None) is not ControlAffineSystem.project:
        return f"system {sname!r} overrides project (a state constraint the affine map does not contain)"
    F, G = (np.asarray(a, dtype=np.float64) for a in dynamics())
    L, l, lo, hi = (np.asarray(a, dtype=np.float64) for a in feedback())
    n, m = system.n, system.m
    shapes = {"F": (F.shape, (n, n)), "G": (G.shape, (n, m)), "L": (L.shape, (m, n)), "l": (l.shape, (m,)),
              "lo": (lo.shape, (m,)), "hi": (hi.shape, (m,))}
    for key, (got, want) in shapes.items():
        if got != want:
            who = "linear_dynamics" if key in ("F", "G") else "clipped_affine_feedback"
            raise ValueError(f"{who}: {key} must have shape {want}, got {got}")
    if not (np.isfinite(F).all() and np.isfinite(G).all() and np.isfinite(L).all() and np.isfinite(l).all()):
        raise ValueError("linear_dynamics / clipped_affine_feedback: must be finite")
    if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
        raise ValueError("clipped_affine_feedback: needs lo <= hi (infinite sides allowed)")
    Ad, Bd = rk4_matrices(F, G, float(ts))
    return AffineLoop(Ad, Bd, L, l, lo, hi, F, G, float(ts))


def verify_loop(loop: AffineLoop, policy: BackupPolicy, states: np.ndarray, rtol: float = 1e-9) -> None:
    """Check the declarations against the code at `states` (B, n): pi_np(x) = clip(L x + l, lo, hi), f(x) =
    F x, g(x) = G and step(x, u, ts) = Ad x + Bd u, each to rtol (1 + |value|). A wrong declaration would
    certify another system; this refuses it (ValueError naming the capability). Samples cannot prove the
    declarations: they are the assumption the certificate states."""
    system = policy.system
    x = np.asarray(states, dtype=np.float64)
    u = policy.pi_np(x)

    def close(a, b) -> bool:
        return bool(np.all(np.abs(a - b) <= rtol * (1 + np.abs(b))))

    if not close(u, np.clip(x @ loop.L.T + loop.l, loop.lo, loop.hi)):
        raise ValueError("clipped_affine_feedback: pi(x) differs from clip(L x + l, lo, hi) at sampled "
                         "states")
    with torch.no_grad():
        xt, ut = torch.from_numpy(x), torch.from_numpy(u)
        fx, gx = system.f(xt).numpy(), system.g(xt).numpy()
        nxt = system.step(xt, ut, loop.ts).numpy()
    if not (close(fx, x @ loop.F.T) and close(gx, np.broadcast_to(loop.G, gx.shape))):
        raise ValueError("linear_dynamics: f(x) = F x and g(x) = G do not hold at sampled states")
    if not close(nxt, x @ loop.Ad.T + u @ loop.Bd.T):
        raise ValueError("linear_dynamics: the system's step is not the RK4 map of x' = F x + G u")


def mode_coordinates(loop: AffineLoop) -> np.ndarray:
    """The coordinates that decide the pieces: those L reads, closed under 'Ad makes it depend on'
    (sorted)."""
    S = set(np.flatnonzero(np.any(loop.L != 0, axis=0)).tolist())
    while True:
        rows = sorted(S)
        more = set(np.flatnonzero(np.any(loop.Ad[rows] != 0, axis=0)).tolist()) - S if rows else set()
        if not more:
            return np.array(sorted(S), dtype=np.int64)
        S |= more


def certify_affine_loop(loop: AffineLoop, box_lo: np.ndarray, box_hi: np.ndarray, n_inner: int, K: int,
                        coords: tuple[int, ...], components: tuple[int, ...],
                        max_generators: int | None = None) -> tuple[np.ndarray, dict]:
    """Certified flow gains of the loop on the box X0 = [box_lo, box_hi] (module docstring).

    Args:
        loop: the sampled closed loop; box_lo, box_hi: (n,) X0 (infinite sides allowed; only the
            piece-deciding coordinates need bounds).
        n_inner: inner steps per recorded step; K: recorded steps.
        coords: the coordinates x and y may differ in; components: the output bounded.
        max_generators: zonotope order cap (default 10 n).

    Returns:
        gains (K+1, len(coords)) with ||Phi_k(x)[components] - Phi_k(y)[components]|| <=
        sum_j gains[k, j] |x_j - y_j| for x, y in X0 differing in `coords`, and a summary dict (plain values).
    """
    n, m = loop.Ad.shape[0], loop.L.shape[0]
    cap = int(max_generators or 10 * n)
    lo0, hi0 = np.asarray(box_lo, dtype=np.float64), np.asarray(box_hi, dtype=np.float64)
    S = mode_coordinates(loop)
    bounded = bool(np.isfinite(lo0[S]).all() and np.isfinite(hi0[S]).all())
    steps = K * int(n_inner)
    masks = _possible_masks(loop, S, lo0, hi0, steps) if bounded else [_all_masks(m)] * steps
    C = np.eye(n)[list(components)]
    J = {mask: loop.Ad + loop.Bd @ (np.diag(np.array(mask, dtype=np.float64)) @ loop.L)
         for mask in set().union(*masks)} if steps else {}
    gains = np.zeros((K + 1, len(coords)))
    for col, j in enumerate(coords):
        c, Gz = np.eye(n)[j], np.zeros((n, 0))
        gains[0, col] = _max_norm(C, c, Gz)
        for i in range(steps):
            images = []
            for mask in sorted(masks[i]):
                ci, Gi = J[mask] @ c, J[mask] @ Gz
                if not any(np.array_equal(ci, a) and np.array_equal(Gi, b) for a, b in images):
                    images.append((ci, Gi))
            c, Gz = images[0]
            for ci, Gi in images[1:]:
                c, Gz = _hull(c, Gz, ci, Gi)
            Gz = _reduce(Gz, cap)
            if (i + 1) % n_inner == 0:
                gains[(i + 1) // n_inner, col] = _max_norm(C, c, Gz)
    several = int(sum(len(s) > 1 for s in masks))
    summary = {"mode_coordinates": S.tolist(), "reachable_set_bounded": bounded,
               "inner_steps": steps, "inner_steps_with_several_pieces": several}
    return gains, summary


# ---- the reachable set and the pieces it meets ---------------------------------------------------------
def _all_masks(m: int) -> set[tuple[int, ...]]:
    return set(itertools.product((0, 1), repeat=m))


def _possible_masks(loop: AffineLoop, S: np.ndarray, lo0: np.ndarray, hi0: np.ndarray,
                    steps: int) -> list[set[tuple[int, ...]]]:
    """For each inner step, the Jacobian patterns (channel inside: 1) of the pieces the reachable set
    meets."""
    A, B, L = loop.Ad[np.ix_(S, S)], loop.Bd[S], loop.L[:, S]
    m = L.shape[0]
    c = (lo0[S] + hi0[S]) / 2
    Gz = np.diag((hi0[S] - lo0[S]) / 2)
    out = []
    for _ in range(steps):
        zc, zr = L @ c + loop.l, np.abs(L @ Gz).sum(axis=1)
        zl, zh = zc - zr, zc + zr
        per = []
        for ch in range(m):
            opts = []
            if zl[ch] <= loop.lo[ch]:
                opts.append(LOW)
            if zh[ch] >= loop.lo[ch] and zl[ch] <= loop.hi[ch]:
                opts.append(INSIDE)
            if zh[ch] >= loop.hi[ch]:
                opts.append(HIGH)
            per.append(opts)
        combos = list(itertools.product(*per))
        if len(combos) == 1:
            Ap, bp = _piece_map(loop, A, B, L, combos[0])
            c, Gz = Ap @ c + bp, _reduce(Ap @ Gz, 10 * len(S))
            out.append({tuple(int(s == INSIDE) for s in combos[0])})
            continue
        r = np.abs(Gz).sum(axis=1)
        bl, bh = c - r, c + r
        new_lo, new_hi = np.full(len(S), np.inf), np.full(len(S), -np.inf)
        seen = set()
        for combo in combos:
            box = _contract(L, loop.l, loop.lo, loop.hi, bl, bh, combo)
            if box is None:
                continue
            Ap, bp = _piece_map(loop, A, B, L, combo)
            mid, half = (box[0] + box[1]) / 2, (box[1] - box[0]) / 2
            im_c, im_r = Ap @ mid + bp, np.abs(Ap) @ half
            z_c, z_r = Ap @ c + bp, np.abs(Ap @ Gz).sum(axis=1)
            lo_i = np.maximum(im_c - im_r, z_c - z_r)
            hi_i = np.minimum(im_c + im_r, z_c + z_r)
            new_lo, new_hi = np.minimum(new_lo, lo_i), np.maximum(new_hi, hi_i)
            seen.add(tuple(int(s == INSIDE) for s in combo))
        c, Gz = (new_lo + new_hi) / 2, np.diag((new_hi - new_lo) / 2)
        out.append(seen)
    return out


def _piece_map(loop: AffineLoop, A, B, L, combo) -> tuple[np.ndarray, np.ndarray]:
    """The affine map x -> Ap x + bp of one piece on the piece-deciding coordinates."""
    inside = np.array([s == INSIDE for s in combo], dtype=np.float64)
    sat = np.array([loop.lo[i] if s == LOW else loop.hi[i] if s == HIGH else 0.0
                    for i, s in enumerate(combo)])
    return A + B @ (inside[:, None] * L), B @ (inside * loop.l + sat)


def _contract(L, l, lo, hi, bl, bh, combo):
    """The box [bl, bh] contracted to the piece `combo` (one pass of interval constraint propagation on
    z = L x + l), or None when the piece misses the box."""
    bl, bh = bl.copy(), bh.copy()
    for ch, s in enumerate(combo):
        zmin, zmax = {LOW: (-np.inf, lo[ch]), INSIDE: (lo[ch], hi[ch]), HIGH: (hi[ch], np.inf)}[s]
        row = L[ch]
        terms_lo = np.where(row > 0, row * bl, row * bh)
        terms_hi = np.where(row > 0, row * bh, row * bl)
        terms_lo[row == 0] = terms_hi[row == 0] = 0.0
        if terms_lo.sum() + l[ch] > zmax or terms_hi.sum() + l[ch] < zmin:
            return None
        for j in np.flatnonzero(row):
            rest_lo = terms_lo.sum() - terms_lo[j] + l[ch]
            rest_hi = terms_hi.sum() - terms_hi[j] + l[ch]
            a, b = (zmin - rest_hi) / row[j], (zmax - rest_lo) / row[j]
            if row[j] < 0:
                a, b = b, a
            bl[j], bh[j] = max(bl[j], a), min(bh[j], b)
            if bl[j] > bh[j]:
                return None
            terms_lo[j] = row[j] * (bl[j] if row[j] > 0 else bh[j])
            terms_hi[j] = row[j] * (bh[j] if row[j] > 0 else bl[j])
    return bl, bh


# ---- zonotopes -------------------------------------------------------------------------------------------
def _hull(c1, G1, c2, G2):
    """A zonotope containing the convex hull of Z(c1, G1) and Z(c2, G2) (Girard 2005; generator counts are
    padded to agree)."""
    g = max(G1.shape[1], G2.shape[1])
    G1 = np.pad(G1, ((0, 0), (0, g - G1.shape[1])))
    G2 = np.pad(G2, ((0, 0), (0, g - G2.shape[1])))
    return (c1 + c2) / 2, np.hstack(((G1 + G2) / 2, ((c1 - c2) / 2)[:, None], (G1 - G2) / 2))


def _reduce(G: np.ndarray, cap: int) -> np.ndarray:
    """At most `cap` generators (cap >= d + 1): the zero ones dropped, then the least elongated ones
    (||g||_1 - ||g||_inf smallest) replaced by their interval hull, d axis-aligned generators."""
    G = G[:, np.any(G != 0, axis=0)]
    d = G.shape[0]
    cap = max(int(cap), d + 1)
    if G.shape[1] <= cap:
        return G
    score = np.abs(G).sum(axis=0) - np.abs(G).max(axis=0)
    order = np.argsort(score, kind="stable")
    k = G.shape[1] - cap + d  # boxed: leaves cap - d kept plus d box generators
    boxed, kept = G[:, order[:k]], G[:, order[k:]]
    return np.hstack((kept, np.diag(np.abs(boxed).sum(axis=1))))


def _max_norm(C: np.ndarray, c: np.ndarray, G: np.ndarray) -> float:
    """An upper bound of max ||C v|| over the zonotope Z(c, G)."""
    Cc, CG = C @ c, C @ G
    hull = np.abs(Cc) + np.abs(CG).sum(axis=1)
    tri = np.linalg.norm(Cc) + np.linalg.norm(CG, axis=0).sum()
    return float(min(np.linalg.norm(hull), tri))
