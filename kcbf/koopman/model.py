"""`KoopmanModel`: A, C_x and the precomputed C_x A^k, k = 0..K; prediction and sensitivity (eq. 11)."""

from __future__ import annotations

import numpy as np
import torch

from kcbf import _jit
from kcbf.dictionaries.base import Dictionary
from kcbf.koopman import kernels


class KoopmanModel:
    """x_hat_k = C_x A^k phi(x),  Q_k = C_x A^k dphi/dx(x).

    Args:
        dictionary: the lift phi (D features).
        A: (D, D) float64.
        K: horizon (>= 1); C_x A^k is stored for k = 0..K as `CA` (K+1, n, D).

    Raises:
        ValueError: K < 1, or A not (D, D).
    """

    def __init__(self, dictionary: Dictionary, A: torch.Tensor, K: int):
        if K < 1:
            raise ValueError(f"model.K: horizon must be >= 1, got {K}")
        A = torch.as_tensor(A, dtype=torch.float64)
        if A.shape != (dictionary.D, dictionary.D):
            raise ValueError(f"A: expected shape ({dictionary.D}, {dictionary.D}), got {tuple(A.shape)}")
        self.dictionary = dictionary
        self.A = A
        self.K = int(K)
        self.C = dictionary.selector()
        powers = [self.C]
        for _ in range(K):
            powers.append(powers[-1] @ A)
        self.CA = torch.stack(powers)  # (K+1, n, D)
        self._CA_np = self.CA.numpy()
        self._CA_flat = self._CA_np.reshape(-1, self.CA.shape[-1])
        self._CA_T = np.ascontiguousarray(self._CA_flat.T)  # (D, (K+1) n): the compiled kernels' layout
        self._n = int(self.C.shape[0])

    @property
    def n(self) -> int:
        """State dimension."""
        return self.C.shape[0]

    def lift(self, x: torch.Tensor) -> torch.Tensor:
        """z = phi(x): (B, n) -> (B, D)."""
        return self.dictionary(x)

    def predict(
        self, x: torch.Tensor, with_sensitivity: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Predicted backup trajectory and its sensitivity (eq. 11).

        Args:
            x: (B, n) initial states.
            with_sensitivity: also compute Q.

        Returns:
            xs (B, K+1, n) with xs[:, k] = C_x A^k phi(x), and Q (B, K+1, n, n) = C_x A^k dphi/dx(x), or None
            when not asked.
        """
        z = self.dictionary(x)
        xs = torch.einsum("knd,bd->bkn", self.CA, z)
        if not with_sensitivity:
            return xs, None
        J = self.dictionary.jacobian(x)
        Q = torch.einsum("knd,bdm->bknm", self.CA, J)
        return xs, Q

    def predict_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The numpy fast path of `predict` for small batches.

        Uses the dictionary's `stack_np` (values and Jacobians in one array) or `features_and_jacobian_np`
        when it has one, else its torch path; batches of SPARSE_MIN_BATCH states or more go through
        `sparse_stack_np` and `jacobian_sparsity` when it has those (`_predict_sparse`: C-contiguous outputs).
        Non-finite results (extreme states) are returned as they are.

        Args:
            x: (B, n) float64 states.

        Returns:
            xs (B, K+1, n) and Q (B, K+1, n, n); C-contiguous up to 63 states with the kernels on, else Q
            may be a transposed view.
        """
        d = self.dictionary
        if x.shape[0] == 1 and _jit.enabled():  # one state: the compiled product (kcbf.koopman.kernels)
            one = self.predict_one_np(x)
            if one is not None:
                return one[0], one[1]
        if 1 < x.shape[0] < SPARSE_MIN_BATCH and _jit.enabled() and hasattr(d, "stack_np"):
            # a few states: the compiled product state by state, C-contiguous (25-35% faster than the GEMM
            # at 2-63 Dubins states, and the public API need not copy its views: docs/benchmarks.md)
            with np.errstate(over="ignore", invalid="ignore"):
                S = d.stack_np(x)
            B, K1, n = x.shape[0], self.K + 1, self._n
            xs, Q = np.empty((B, K1, n)), np.empty((B, K1, n, S.shape[1] - 1))
            kernels.predict_many(np.ascontiguousarray(S), self._CA_T, xs, Q)
            return xs, Q
        # extreme states may overflow to inf/NaN here; callers (the bound, the filter) treat non-finite
        # predictions as "cannot certify", so the floating-point warnings are silenced, not the results
        with np.errstate(over="ignore", invalid="ignore"):
            if x.shape[0] >= SPARSE_MIN_BATCH and hasattr(d, "sparse_stack_np"):
                return self._predict_sparse(x)
            if hasattr(d, "stack_np"):
                return self._predict_stacked(d.stack_np(x))
            if hasattr(d, "features_and_jacobian_np"):
                z, J = d.features_and_jacobian_np(x)
            else:
                with torch.no_grad():
                    xt = torch.from_numpy(x)
                    z, J = d(xt).cpu().numpy(), d.jacobian(xt).cpu().numpy()
            B, D = z.shape
            xs = single_thread_matmul(self._CA_flat, np.ascontiguousarray(z.T)).T
            xs = xs.reshape(B, self.K + 1, self.n)
            # Q[b, k] = CA[k] @ J[b], as one GEMM: (K+1) n x D times D x (B n)
            m = J.shape[2]
            Q = single_thread_matmul(self._CA_flat, J.transpose(1, 0, 2).reshape(D, B * m))
            Q = Q.reshape(self.K + 1, self.n, B, m)
            Q = Q.transpose(2, 0, 1, 3)
        return xs, Q

    def predict_one_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """`predict_np` of one state by the compiled kernels (the caller checked `kcbf._jit.enabled()`).

        Args:
            x: (1, n) float64 state (any strides).

        Returns:
            xs (1, K+1, n), Q (1, K+1, n, n) (C-contiguous, new arrays) and whether every entry of both is
            finite, or None for a dictionary without a numpy path.
        """
        S = self._stack_one(x)
        if S is None:
            return None
        K1, n = self.K + 1, self._n
        xs, Q = np.empty((1, K1, n)), np.empty((1, K1, n, n))
        return xs, Q, kernels.predict_one(S, self._CA_T, xs[0], Q[0])

    def predict_directions_np(self, x: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What a filter needs of `predict_np`, for less.

        Batches: the dictionary's Jacobian is multiplied by `right` first (D x n times n x c per state),
        then C_x A^k times [phi | d phi/dx right] of every state side by side, one GEMM ((K+1) n x D) (D x
        B (1 + c)). One state: C_x A^k [phi | d phi/dx] (the prediction and Q, one GEMM), then Q right.
        Equal to ``predict_np(x)[1] @ right[:, None]`` up to rounding (batches associate the products the
        other way).

        Args:
            x: (B, n) float64 states.
            right: (B, n, c) directions the sensitivity is multiplied by (e.g. g(x)).

        Returns:
            xs (B, K+1, n) and Q @ right (B, K+1, n, c) (k-major).
        """
        d = self.dictionary
        B, c = x.shape[0], right.shape[2]
        K1, n, D = self.K + 1, self._n, self.CA.shape[-1]
        if B == 1 and _jit.enabled():  # one state: the compiled product (kcbf.koopman.kernels)
            one = self.predict_directions_one(x, np.ascontiguousarray(right[0]))
            if one is not None:
                return one[0][None], one[1][None]
        with np.errstate(over="ignore", invalid="ignore"):  # as predict_np: non-finite results, no warnings
            if hasattr(d, "stack_np"):
                s = d.stack_np(x)  # (D, 1 + n, B)
                if B == 1:  # C_x A^k [phi | d phi/dx], then its Jacobian part times right: two small GEMMs
                    O = self._CA_flat @ s[:, :, 0]  # ((K+1) n, 1 + n)
                    return O[:, 0].reshape(1, K1, n), (O[:, 1:] @ right[0]).reshape(1, K1, n, c)
                z, J = s[:, 0].T, s[:, 1:].transpose(2, 0, 1)  # (B, D), (B, D, n)
            elif hasattr(d, "features_and_jacobian_np"):
                z, J = d.features_and_jacobian_np(x)
            else:
                with torch.no_grad():
                    xt = torch.from_numpy(x)
                    z, J = d(xt).cpu().numpy(), d.jacobian(xt).cpu().numpy()
            W = np.empty((D, B, 1 + c))
            W[:, :, 0] = z.T
            W[:, :, 1:] = np.matmul(J, right).transpose(1, 0, 2)
            O = single_thread_matmul(self._CA_flat, W.reshape(D, -1)).reshape(K1, n, B, 1 + c)
        return O[..., 0].transpose(2, 0, 1), O[..., 1:].transpose(2, 0, 1, 3)

    def predict_directions_one(self, x: np.ndarray,
                               right: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """`predict_directions_np` of one state by the compiled kernel (`kcbf.koopman.kernels`).

        Args:
            x: (1, n) float64 state.
            right: (n, c) C-contiguous float64 directions.

        Returns:
            (xs (K+1, n), Q @ right (K+1, n, c), whether both are finite), new arrays; or None when the
            kernels are off or the dictionary has no numpy path.
        """
        if not _jit.enabled():
            return None
        S = self._stack_one(x)
        if S is None:
            return None
        xs, Qr = np.empty((self.K + 1, self._n)), np.empty((self.K + 1, self._n, right.shape[1]))
        finite = kernels.predict_directions_one(S, self._CA_T, right, xs, Qr)
        return xs, Qr, finite

    def _stack_one(self, x: np.ndarray) -> np.ndarray | None:
        """[phi | d phi/dx] (D, 1 + n) of one state (1, n) from the dictionary's numpy path (`stack_one_np`,
        `stack_np`, or `features_and_jacobian_np` side by side), or None for a dictionary with none."""
        d = self.dictionary
        one = getattr(d, "stack_one_np", None)
        if one is not None:
            S = one(x)
            if S is not None:
                return S
        if hasattr(d, "stack_np"):
            return d.stack_np(x)[:, :, 0]
        if not hasattr(d, "features_and_jacobian_np"):
            return None
        with np.errstate(over="ignore", invalid="ignore"):  # as predict_np: non-finite results, no warnings
            z, J = d.features_and_jacobian_np(x)
        S = np.empty((z.shape[1], 1 + J.shape[2]))
        S[:, 0], S[:, 1:] = z[0], J[0]
        return S

    def _predict_sparse(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`predict_np` of a batch (B, n) through the Jacobian's structure (`sparse_stack_np`): xs by one GEMM
        C_x A^k phi (written in xs's own layout), each Jacobian column that varies by a GEMM over its rows
        that may be nonzero only, a constant column (a coordinate that enters as itself alone, like X and Y of
        the Dubins lift) once for all states; xs (B, K+1, n) and Q (B, K+1, n, n) C-contiguous, no copy.
        Dubins (21 functions, K = 16): 49 of the 105 products per state (docs/benchmarks.md)."""
        d = self.dictionary
        rows, constant = d.jacobian_sparsity()  # the same objects until the dictionary's buffers change
        plan = self.__dict__.get("_sparse_plan")
        if plan is None or plan[0] is not rows:
            fixed = self._CA_flat @ constant  # ((K+1) n, n): the constant columns, zeros elsewhere
            cols, at = [], d.D
            for j in range(self._n):
                if rows[j] is not None:
                    r = rows[j]
                    cols.append((j, slice(at, at + r.size), np.ascontiguousarray(self._CA_flat[:, r])))
                    at += r.size
            plan = self._sparse_plan = (rows, fixed, cols)
        _, fixed, cols = plan
        B, K1, n, D = x.shape[0], self.K + 1, self._n, d.D
        R = K1 * n
        xs, Q = np.empty((B, K1, n)), np.empty((B, K1, n, n))
        xs2, Qr = xs.reshape(B, R), Q.reshape(B, R, n)
        step = SPARSE_CHUNK if B > SPARSE_CHUNK else B
        col = np.empty((step, R)) if cols else None
        for s in range(0, B, step):  # chunks: the temporaries stay in cache, only xs and Q stream out
            e = min(B, s + step)
            P = d.sparse_stack_np(x[s:e])  # (W, e - s): phi, then the varying Jacobian columns at their rows
            single_thread_matmul(self._CA_flat, P[:D], out=xs2[s:e].T)
            Qc = Qr[s:e]
            Qc[:] = fixed  # one contiguous broadcast; the varying columns are overwritten below
            for j, part, CAj in cols:  # part: the slice of P holding column j's rows
                c = col[: e - s]
                single_thread_matmul(CAj, P[part], out=c.T)
                Qc[:, :, j] = c
        return xs, Q

    def _predict_stacked(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """s (D, 1 + m, B) = [phi | d phi/dx] per state -> xs (B, K+1, n), Q (B, K+1, n, m), views.

        One GEMM, C_x A^k times [phi | d phi/dx] of every state side by side: ((K+1) n x D) (D x (1 + m)
        B). It rounds differently from the `features_and_jacobian_np` path (another BLAS kernel), equal
        to it up to rounding."""
        D, c, B = s.shape
        K1, n = self.K + 1, self._n
        rhs = s[:, :, 0] if B == 1 else s.reshape(D, c * B)  # one state: a strided view BLAS takes as it is
        O = single_thread_matmul(self._CA_flat, rhs).reshape(K1, n, c, B)
        return O[:, :, 0].transpose(2, 0, 1), O[:, :, 1:].transpose(3, 0, 1, 2)

    def spectral_radius(self) -> float:
        """rho(A), the largest eigenvalue modulus."""
        return float(torch.linalg.eigvals(self.A.cpu()).abs().max())

    def constant_index(self) -> int | None:
        """Index of the constant feature when its row of A is fixed at e_i (then spec(A) = {1} U spec(A'))."""
        i = getattr(self.dictionary, "constant_index", None)
        if i is None and hasattr(self.dictionary, "E") and hasattr(self.dictionary, "kind"):
            hits = [r for r in range(self.dictionary.D)
                    if bool((self.dictionary.E[r] == 0).all()) and int(self.dictionary.kind[r]) == 0]
            i = hits[0] if hits else None
        if i is None:
            return None
        e = torch.zeros(self.A.shape[0], dtype=torch.float64)
        e[i] = 1.0
        return int(i) if torch.equal(self.A[i].cpu(), e) else None

    def spectral_summary(self) -> dict:
        """rho(A), rho(A') (A without the fixed constant's eigenvalue 1), ||A||_2, ||C_x A^k|| (k = 0..K)."""
        from kcbf.koopman.head import spectral_summary

        out = spectral_summary(self.A.cpu().numpy(), self.constant_index())
        out["norm_CA"] = torch.linalg.matrix_norm(self.CA.cpu(), ord=2).tolist()
        return out

    def to(self, device: torch.device | str) -> KoopmanModel:
        """A copy whose dictionary, A and C_x A^k live on `device`.

        Args:
            device: e.g. "cuda".

        Returns:
            The copy; its `predict` takes (B, n) tensors on `device` (`predict_np` stays on the CPU).
        """
        import copy

        m = copy.copy(self)
        m.dictionary = copy.deepcopy(self.dictionary).to(device)
        m.A, m.C, m.CA = self.A.to(device), self.C.to(device), self.CA.to(device)
        return m

    def norms(self, components: tuple[int, ...] | None = None) -> torch.Tensor:
        """Spectral norms ||C_h A^k||_2 for k = 0..K.

        Args:
            components: the rows of C_x that make C_h (None: all).

        Returns:
            (K+1,) norms.
        """
        CA = self.CA if components is None else self.CA[:, list(components)]
        return torch.linalg.matrix_norm(CA, ord=2)


# OpenBLAS (numpy's BLAS) multiplies on one thread up to about this many multiply-adds (its default
# GEMM_MULTITHREAD_THRESHOLD 4 x 65,536) and on all its threads above. Threads help an idle machine and
# collapse on a busy one (1,000 Dubins states: 0.75 us per state idle, 18-24 us with the other core busy,
# docs/benchmarks.md), so the numpy paths multiply in column blocks below it: one thread, whatever the load.
SINGLE_THREAD_MACS = 250_000
# `predict_np`: batches of at least this many states go through the Jacobian's structure
# (`KoopmanModel._predict_sparse`) when the dictionary offers it; smaller ones through the compiled lift
SPARSE_MIN_BATCH = 64
SPARSE_CHUNK = 256  # states per pass of `_predict_sparse` (its temporaries: ~0.5 MB for the Dubins lift)


def single_thread_matmul(A: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """A @ B (A (r, k), B (k, c)) in column blocks of at most SINGLE_THREAD_MACS multiply-adds each, so that
    BLAS never starts its threads (the same products, column block by column block); into `out` (r, c)
    when given (any strides BLAS takes, e.g. the transpose of a C-contiguous (c, r) array)."""
    r, k = A.shape
    c = B.shape[1]
    width = max(1, SINGLE_THREAD_MACS // max(1, r * k))
    if c <= width:
        return A @ B if out is None else np.matmul(A, B, out=out)
    if out is None:
        out = np.empty((r, c), dtype=np.result_type(A, B))
    for s in range(0, c, width):
        np.matmul(A, B[:, s : s + width], out=out[:, s : s + width])
    return out
