"""Eigenfunction dictionary after Folkestad, Pastor, Mezic, Murray, Burdick, "Extended dynamic mode
decomposition with learned Koopman eigenfunctions for prediction and control" (the paper's ref. [15]).

Construction. Let x_e be a hyperbolic equilibrium of the backup closed loop x_dot = f_pi(x) (f_pi C^1 at x_e),
and Phi the sampled backup map the data come from (one Koopman step Ts of zero-order-hold inner steps ts).

1. Linearise (autograd):  F = Df_pi(x_e)  (hyperbolicity: Re lambda(F) != 0)  and  M = DPhi(x_e).
   M is the linearisation of the *sampled-data* loop; for ts -> 0 it is e^{F Ts}. Using M rather than
   e^{F Ts} is the documented variant of [15] for zero-order-hold data: the fixed eigenvalues are then exact
   for the map that generated the data instead of O(ts) off.
2. Principal eigenfunctions of the linearisation: left eigenvectors w_i of M (w_i^T M = mu_i w_i^T), so
       psi_i^lin(x) = w_i^T (x - x_e),   psi_i^lin(M (x - x_e) + x_e) = mu_i psi_i^lin(x).
   M must be diagonalisable (no Jordan blocks) and |mu_i| != 1.
3. Compose with a learned near-identity diffeomorphism h (the learned part, as in [15]):
       h(x) = x + d(x),   d(x) = Delta(x) - Delta(x_e) - DDelta(x_e) (x - x_e),   Delta = diag(c) N(s(x)),
   N an MLP on the fixed normaliser s (kcbf.dictionaries.neural), c the box half-widths. By construction
   h(x_e) = x_e and Dh(x_e) = I, so  psi_i(x) = w_i^T (h(x) - x_e)  has the same linearisation as psi_i^lin:
   h moves the eigenfunctions of the linear loop onto those of the nonlinear one (the conjugacy of
   Hartman-Grobman / Lan-Mezic), and it is a diffeomorphism wherever Lip(d) < 1.
4. Products of eigenfunctions are eigenfunctions: for a multi-index alpha (1 <= |alpha| <= degree)
       psi^alpha(x) = prod_i psi_i(x)^alpha_i,   psi^alpha o Phi = mu^alpha psi^alpha,
       mu^alpha = prod_i mu_i^alpha_i.
   Complex conjugate pairs are kept in real form: for mu^alpha = a + i b the features (Re psi^alpha,
   Im psi^alpha) evolve by the rotation block [[a, -b], [b, a]]; self-conjugate alpha give one real feature.
5. The dictionary is phi(x) = [1, x, Re/Im psi^alpha(x)] (the state appended so C_x is exact), and the
   eigenvalues fix the structure of A:
       A = [[1, 0, 0], [a_x, B_x, C_x'], [0, 0, Lambda]],   Lambda = blockdiag(mu^alpha in real form),
   `fixed_rows(Ts)` returns the rows of the constant and of Lambda; only the state rows are fitted (EDMD
   head), and the trainer fits h so that psi o Phi = Lambda psi on the data (the eigenfunction residual
   is part of its loss).

Certified Lipschitz constant on a box B (Euclidean norm): with L_Delta = ||diag(c)|| prod_l ||W_l|| (first
factor ||W_1 G||, see neural.py), L_d = L_Delta + ||DDelta(x_e)||, R = max_{x in B} ||x - x_e||,
m_i = ||w_i|| (1 + L_d) R >= |psi_i| and g_i = ||w_i|| (1 + L_d) >= ||grad psi_i||:
    ||grad psi^alpha|| <= b_alpha = sum_i alpha_i g_i m_i^(alpha_i - 1) prod_{j != i} m_j^alpha_j,
and L = sqrt(1 + sum_alpha b_alpha^2) (Re and Im rows share b_alpha, since ||grad Re||^2 + ||grad Im||^2 =
||grad psi||^2).

It needs a smooth backup closed loop with a hyperbolic equilibrium: the Dubins braking flow
(-a_max sign(v)) is not differentiable at v = 0, and every stopped state is an equilibrium, so
`make_eigenfunction_dictionary` refuses it with a message saying so.
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import ArrayLike

from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.neural import _ROUNDING, MLP, InputNormaliser

if TYPE_CHECKING:
    from kcbf.backup.base import BackupPolicy
    from kcbf.systems.base import ControlAffineSystem


class EigenfunctionDictionary(Dictionary):
    """phi(x) = [1, x, Re/Im psi^alpha(x)].

    Args:
        n: state dimension.
        x_eq: (n,) equilibrium.
        mu: (n,) complex discrete-time eigenvalues of the sampled linearisation M (conjugate pairs adjacent
            or not; pairing is found from the values).
        W: (n, n) complex left eigenvectors as rows (w_i^T M = mu_i w_i^T).
        Ts: the Koopman step the eigenvalues belong to.
        degree: largest |alpha|.
        width: hidden units per layer of the diffeomorphism's MLP.
        depth: its hidden layers.
        activation: its activation.
        lo: (n,) lower corner of the box its input normaliser maps (None: no normalisation).
        hi: (n,) upper corner.
        seed: seed of its initial weights.

    Raises:
        ValueError: degree, width or depth not an integer >= 1, eigenvalues or eigenvectors of the wrong
            shape.
    """

    constant_index = 0

    def __init__(
        self,
        n: int,
        x_eq: ArrayLike,
        mu: ArrayLike,
        W: ArrayLike,
        Ts: float,
        degree: int = 1,
        width: int = 32,
        depth: int = 2,
        activation: str = "tanh",
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
        seed: int = 0,
    ):
        super().__init__()
        if int(degree) != degree or degree < 1:
            raise ValueError(f"dictionary.degree: must be an integer >= 1, got {degree}")
        for key, val in (("width", width), ("depth", depth)):
            if int(val) != val or int(val) < 1:
                raise ValueError(f"dictionary.{key}: must be an integer >= 1, got {val}")
        self.n, self.degree, self.width, self.depth = int(n), int(degree), int(width), int(depth)
        self.activation, self.Ts = activation, float(Ts)
        mu = np.asarray(mu, dtype=np.complex128)
        W = np.asarray(W, dtype=np.complex128)
        if mu.shape != (n,) or W.shape != (n, n):
            raise ValueError(
                f"eigenfunction dictionary: need {n} eigenvalues and an ({n}, {n}) eigenvector matrix"
            )
        self.conj = _conjugate_pairing(mu)
        self.register_buffer("x_eq", torch.as_tensor(np.asarray(x_eq, dtype=np.float64)))
        self.register_buffer("mu_re", torch.as_tensor(mu.real.copy()))
        self.register_buffer("mu_im", torch.as_tensor(mu.imag.copy()))
        self.register_buffer("W_re", torch.as_tensor(W.real.copy()))
        self.register_buffer("W_im", torch.as_tensor(W.imag.copy()))
        lo_ = None if lo is None else np.asarray(lo, dtype=np.float64)
        hi_ = None if hi is None else np.asarray(hi, dtype=np.float64)
        self.norm = InputNormaliser(n, lo_, hi_)
        self.net = MLP(self.norm.T, self.width, self.depth, self.n, activation, seed, out_gain=0.1)
        # multi-indices, canonical representative of each conjugate class
        funcs, real = [], []
        for total in range(1, self.degree + 1):
            for combo in itertools.combinations_with_replacement(range(n), total):
                a = [0] * n
                for i in combo:
                    a[i] += 1
                b = [0] * n
                for i, ai in enumerate(a):
                    b[self.conj[i]] += ai
                if tuple(a) > tuple(b):
                    continue
                funcs.append(a)
                real.append(a == b)
        self.register_buffer("alphas", torch.tensor(funcs, dtype=torch.long))
        self.is_real = list(real)
        rows = []  # (func index, 're' | 'im')
        for f, r in enumerate(real):
            rows.append((f, "re"))
            if not r:
                rows.append((f, "im"))
        self.rows = rows
        self.D = 1 + n + len(rows)
        self.register_buffer("_state_index", torch.arange(1, n + 1))
        names = ["1"] + [f"x{j}" for j in range(n)]
        names += [f"{part}(psi^{tuple(funcs[f])})" for f, part in rows]
        self.names = names

    # ---- structure ------------------------------------------------------------------------------------
    @property
    def state_index(self) -> torch.Tensor:
        return self._state_index

    def mu(self) -> np.ndarray:
        return self.mu_re.cpu().numpy() + 1j * self.mu_im.cpu().numpy()

    def eigenvalues(self) -> np.ndarray:
        """Discrete-time eigenvalue mu^alpha of every eigenfunction feature row (complex, (D - 1 - n,))."""
        mu = self.mu()
        al = self.alphas.cpu().numpy()
        out = []
        for f, part in self.rows:
            m = complex(np.prod(mu ** al[f]))
            out.append(m if part == "re" else m.conjugate())
        return np.asarray(out)

    def continuous_eigenvalues(self) -> np.ndarray:
        """lambda = log(mu) / Ts of the principal eigenfunctions."""
        return np.log(self.mu().astype(np.complex128)) / self.Ts

    def fixed_rows(self, Ts: float) -> dict[int, np.ndarray]:
        """Rows of A fixed by the eigenvalues: the constant's (e_0) and the eigenfunction block Lambda."""
        if abs(float(Ts) - self.Ts) > 1e-12 * max(1.0, self.Ts):
            raise ValueError(f"eigenfunction dictionary: built for Ts = {self.Ts}, asked for Ts = {Ts}")
        D = self.D
        eye = np.eye(D)
        out = {0: eye[0].copy()}
        mu = self.mu()
        al = self.alphas.cpu().numpy()
        base = 1 + self.n
        r = 0
        while r < len(self.rows):
            f, _ = self.rows[r]
            m = complex(np.prod(mu ** al[f]))
            if self.is_real[f]:
                row = np.zeros(D)
                row[base + r] = m.real
                out[base + r] = row
                r += 1
            else:
                a, b = m.real, m.imag
                re, im = np.zeros(D), np.zeros(D)
                re[base + r], re[base + r + 1] = a, -b
                im[base + r], im[base + r + 1] = b, a
                out[base + r], out[base + r + 1] = re, im
                r += 2
        return out

    # ---- the map ----------------------------------------------------------------------------------------
    def _delta(self, x: torch.Tensor, with_jacobian: bool):
        u, du = self.norm(x)
        N, dN = self.net.forward_with_jacobian(u, du if with_jacobian else None)
        c = self.norm.half_width
        return N * c, (None if dN is None else dN * c[:, None])

    def diffeomorphism(self, x: torch.Tensor) -> torch.Tensor:
        """h(x) = x + Delta(x) - Delta(x_e) - DDelta(x_e)(x - x_e), (B, n) -> (B, n)."""
        Dx, _ = self._delta(x, with_jacobian=False)
        De, dDe = self._delta(self.x_eq[None].to(x.dtype), with_jacobian=True)
        return x + Dx - De - (x - self.x_eq) @ dDe[0].T

    def principal(self, x: torch.Tensor) -> torch.Tensor:
        """psi_i(x) = w_i^T (h(x) - x_e), complex (B, n)."""
        y = (self.diffeomorphism(x) - self.x_eq).to(torch.complex128)
        W = torch.complex(self.W_re, self.W_im)
        return y @ W.T

    def _lift(self, x: torch.Tensor, with_jacobian: bool):
        """Features (B, D) and, if asked, their exact Jacobian (B, D, n) by the chain rule
        d psi^alpha / dx = sum_i alpha_i psi^(alpha - e_i) w_i^T Dh(x),  Dh = I + DDelta(x) - DDelta(x_e)."""
        Dx, dDx = self._delta(x, with_jacobian)
        De, dDe = self._delta(self.x_eq[None].to(x.dtype), with_jacobian=True)
        h = x + Dx - De - (x - self.x_eq) @ dDe[0].T
        W = torch.complex(self.W_re, self.W_im)
        psi = (h - self.x_eq).to(torch.complex128) @ W.T  # (B, n) complex
        powers = [torch.ones_like(psi)]
        for _ in range(self.degree):
            powers.append(powers[-1] * psi)
        P = torch.stack(powers)  # (degree+1, B, n)
        idx = torch.arange(self.n, device=x.device)
        vals = P[self.alphas, :, idx[None, :]]  # (F, n, B): psi_i^alpha_i
        prods = vals.prod(dim=1).T  # (B, F)
        re_rows = [f for f, part in self.rows]
        is_im = torch.tensor([part == "im" for _, part in self.rows], device=x.device)
        sel = prods[:, re_rows]
        feats = torch.where(is_im, sel.imag, sel.real).to(x.dtype)
        z = torch.cat((torch.ones_like(x[:, :1]), x, feats), dim=1)
        if not with_jacobian:
            return z, None
        lower = P[(self.alphas - 1).clamp(min=0), :, idx[None, :]]  # (F, n, B): psi_i^(alpha_i - 1)
        dprod = []
        for i in range(self.n):
            others = torch.cat((vals[:, :i], vals[:, i + 1 :]), dim=1).prod(dim=1)  # (F, B)
            dprod.append(self.alphas[:, i, None].to(psi.dtype) * lower[:, i] * others)
        dprod = torch.stack(dprod, dim=-1).permute(1, 0, 2)  # (B, F, n): d psi^alpha / d psi_i
        eye = torch.eye(self.n, dtype=x.dtype, device=x.device)
        Dh = eye + dDx - dDe[0]  # (B, n, n)
        G = W @ Dh.to(torch.complex128)  # (B, n, n): grad psi_i
        Jc = (dprod @ G)[:, re_rows]  # (B, rows, n)
        Jf = torch.where(is_im[None, :, None], Jc.imag, Jc.real).to(x.dtype)
        B = x.shape[0]
        J = torch.cat((x.new_zeros(B, 1, self.n), eye.expand(B, self.n, self.n), Jf), dim=1)
        return z, J

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._lift(x, with_jacobian=False)[0]

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Exact, analytic (chain rule; checked against autograd and finite differences in tests)."""
        return self._lift(x, with_jacobian=True)[1]

    # ---- certificate -----------------------------------------------------------------------------------
    def lipschitz_bound(self, lo, hi) -> float:
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        if lo.shape != (self.n,) or hi.shape != (self.n,) or np.any(hi < lo):
            raise ValueError(f"lipschitz_bound: expected a box lo <= hi of length {self.n}")
        c = self.norm.half_width.detach().cpu()
        factors = self.net.lipschitz_factors(self.norm.slot_gains())
        L_delta = float(c.max()) * float(np.prod(factors)) * _ROUNDING ** (len(factors) + 1)
        with torch.no_grad():
            _, dDe = self._delta(self.x_eq[None].cpu(), with_jacobian=True)
        L_d = L_delta + float(torch.linalg.matrix_norm(dDe[0], ord=2)) * _ROUNDING
        xe = self.x_eq.cpu().numpy()
        R = float(np.linalg.norm(np.maximum(np.abs(lo - xe), np.abs(hi - xe))))
        wn = np.linalg.norm(self.W_re.cpu().numpy() + 1j * self.W_im.cpu().numpy(), axis=1)
        g = wn * (1.0 + L_d)
        m = g * R
        total = 0.0
        for f in range(self.alphas.shape[0]):
            a = self.alphas[f].cpu().numpy()
            b = 0.0
            for i in range(self.n):
                if a[i] == 0:
                    continue
                others = np.prod([m[j] ** a[j] for j in range(self.n) if j != i])
                b += a[i] * g[i] * m[i] ** (a[i] - 1) * others
            total += b * b
        return math.sqrt(1.0 + total) * _ROUNDING

    # ---- persistence -----------------------------------------------------------------------------------
    def spec(self) -> dict:
        mu, W = self.mu(), self.W_re.cpu().numpy() + 1j * self.W_im.cpu().numpy()
        return {
            "type": "eigenfunction",
            "n": self.n,
            "degree": self.degree,
            "width": self.width,
            "depth": self.depth,
            "activation": self.activation,
            "Ts": self.Ts,
            "x_eq": self.x_eq.cpu().tolist(),
            "mu_re": mu.real.tolist(),
            "mu_im": mu.imag.tolist(),
            "W_re": W.real.tolist(),
            "W_im": W.imag.tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> EigenfunctionDictionary:
        mu = np.asarray(spec["mu_re"]) + 1j * np.asarray(spec["mu_im"])
        W = np.asarray(spec["W_re"]) + 1j * np.asarray(spec["W_im"])
        return cls(
            spec["n"],
            spec["x_eq"],
            mu,
            W,
            spec["Ts"],
            spec["degree"],
            spec["width"],
            spec["depth"],
            spec["activation"],
        )


def _conjugate_pairing(mu: np.ndarray, tol: float = 1e-9) -> list[int]:
    """sigma with mu[sigma[i]] == conj(mu[i])."""
    n = mu.shape[0]
    out = [-1] * n
    for i in range(n):
        if abs(mu[i].imag) <= tol * max(1.0, abs(mu[i])):
            out[i] = i
            continue
        if out[i] >= 0:
            continue
        cands = [
            j
            for j in range(n)
            if j != i and out[j] < 0 and abs(mu[j] - mu[i].conjugate()) <= 1e-7 * max(1.0, abs(mu[i]))
        ]
        if not cands:
            raise ValueError(f"eigenfunction dictionary: eigenvalue {mu[i]} has no conjugate partner")
        out[i], out[cands[0]] = cands[0], i
    return out


# ---- construction from a system and its backup -------------------------------------------------------
def find_equilibrium(closed_loop, n: int, x0=None, iters: int = 50) -> torch.Tensor:
    """Newton's method on f_pi(x) = 0 from x0 (default 0). Returns (n,) float64."""
    x = (
        torch.zeros(n, dtype=torch.float64)
        if x0 is None
        else torch.as_tensor(x0, dtype=torch.float64).clone()
    )
    for _ in range(iters):
        fx = closed_loop(x[None])[0]
        if float(fx.abs().max()) < 1e-12:
            return x
        J = torch.func.jacrev(lambda y: closed_loop(y[None])[0])(x)
        x = x - torch.linalg.lstsq(J, fx[:, None]).solution[:, 0]
    if float(closed_loop(x[None])[0].abs().max()) > 1e-9:
        raise ValueError(
            "dictionary=eigenfunction: Newton's method found no equilibrium of the backup closed loop "
            "(give the backup or system an `equilibrium`)"
        )
    return x


def check_smooth(closed_loop, x_e: torch.Tensor, F: torch.Tensor, names, step: float = 1e-6) -> None:
    """Refuse a closed loop whose one-sided derivatives at x_e disagree with its autograd Jacobian (a sign or
    abs switch, a saturation or a stop rule there): the linearisation would not describe the flow."""
    n = x_e.shape[0]
    f0 = closed_loop(x_e[None])[0]
    tol = 1e-3 * (1.0 + float(torch.linalg.matrix_norm(F, ord=2)))
    for j in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[j] = step
        fwd = (closed_loop((x_e + e)[None])[0] - f0) / step
        bwd = (f0 - closed_loop((x_e - e)[None])[0]) / step
        gap = max(float((fwd - F[:, j]).norm()), float((bwd - F[:, j]).norm()))
        if gap > tol:
            raise ValueError(
                f"not differentiable at its equilibrium x_e = {x_e.tolist()}: one-sided derivatives along "
                f"{names[j]} differ from the Jacobian by {gap:.3g} (a sign, abs or stop switch there)"
            )


def make_eigenfunction_dictionary(
    system: ControlAffineSystem,
    backup: BackupPolicy,
    Ts: float,
    ts: float,
    degree: int = 1,
    width: int = 32,
    depth: int = 2,
    activation: str = "tanh",
    lo: ArrayLike | None = None,
    hi: ArrayLike | None = None,
    seed: int = 0,
) -> EigenfunctionDictionary:
    """Linearise the backup loop of `system` at its equilibrium and build the dictionary (module docstring).

    Args:
        system: the system.
        backup: its backup policy; the closed loop f + g pi must be C^1 at a hyperbolic equilibrium (the
            policy's or the system's `equilibrium` attribute is the starting guess).
        Ts: the Koopman step (s): the eigenvalues are those of the sampled linearisation over Ts.
        ts: inner (hold) step of the sampled flow (s).
        degree: largest |alpha| of the eigenfunction products.
        width: hidden units per layer of the diffeomorphism's MLP.
        depth: its hidden layers.
        activation: its activation.
        lo: (n,) lower corner of the data box (the MLP's input normaliser), or None.
        hi: (n,) upper corner, or None.
        seed: seed of the MLP's initial weights.

    Returns:
        The dictionary, its eigenvalues fixed, its diffeomorphism untrained.

    Raises:
        ValueError: the closed loop is not C^1 at the equilibrium, the equilibrium is not hyperbolic, or the
            sampled linearisation is not diagonalisable; the message names the backup, system and reason.
    """
    from kcbf.backup.base import rollout

    n = system.n
    who = f"backup {backup.name!r} on system {system.name!r}"
    x0 = getattr(backup, "equilibrium", None)
    x0 = getattr(system, "equilibrium", None) if x0 is None else x0
    try:
        x_e = find_equilibrium(backup.closed_loop, n, x0)
        F = torch.func.jacrev(lambda y: backup.closed_loop(y[None])[0])(x_e)
        names = getattr(system, "state_names", [f"x{j}" for j in range(n)])
        check_smooth(backup.closed_loop, x_e, F, names)
    except ValueError as exc:
        msg = str(exc).removeprefix("dictionary=eigenfunction: ")
        raise ValueError(
            f"dictionary=eigenfunction: the closed loop of {who} is {msg}. The eigenfunction dictionary "
            f"needs a C^1 backup closed loop with a hyperbolic equilibrium"
            + (
                " (the Dubins brake-and-turn flow -a_max sign(v) is not smooth at v = 0, and every stopped "
                "state is an equilibrium)"
                if system.name == "dubins"
                else ""
            )
            + "; use dictionary=neural, monomial or handcrafted for this system"
        ) from exc
    lam = torch.linalg.eigvals(F)
    if bool((lam.real.abs() <= 1e-9 * (1.0 + float(lam.abs().max()))).any()):
        raise ValueError(
            f"dictionary=eigenfunction: the equilibrium {x_e.tolist()} of {who} is not hyperbolic: "
            f"eigenvalues of Df_pi(x_e) = {np.round(lam.numpy(), 6).tolist()} include Re = 0"
        )
    M = torch.func.jacrev(lambda y: rollout(system, backup, y[None], ts, Ts, 2)[0, -1])(x_e)
    mu, V = np.linalg.eig(M.numpy().T)  # columns: left eigenvectors of M
    if np.any(np.abs(np.abs(mu) - 1.0) < 1e-9):
        raise ValueError(
            f"dictionary=eigenfunction: the sampled loop of {who} has eigenvalues on the unit circle "
            f"({mu.tolist()}): not hyperbolic"
        )
    if np.linalg.cond(V) > 1e8:
        raise ValueError(
            f"dictionary=eigenfunction: the linearisation of {who} at {x_e.tolist()} is not "
            f"diagonalisable (repeated eigenvalues {mu.tolist()}); eigenfunctions of a Jordan block "
            "are not products of principal ones"
        )
    sigma = _conjugate_pairing(mu)
    W = V.T.copy()
    for i, j in enumerate(sigma):
        W[i] /= np.linalg.norm(W[i])
        if j == i:
            # real eigenvalue: make the eigenvector real
            k = int(np.argmax(np.abs(W[i])))
            W[i] = (W[i] * np.exp(-1j * np.angle(W[i, k]))).real
            mu[i] = mu[i].real
        elif j > i:
            W[j], mu[j] = W[i].conj(), mu[i].conjugate()
    return EigenfunctionDictionary(n, x_e.numpy(), mu, W, Ts, degree, width, depth, activation, lo, hi, seed)
