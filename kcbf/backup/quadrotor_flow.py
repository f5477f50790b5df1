"""Exact flow sensitivities of the quadrotor's backup closed loop, in numpy (forward-mode tangents).

- `backup_flow_sensitivity`: the sampled zero-order-hold flow that `kcbf.backup.base.rollout_unchecked`
  simulates (input pi(x_j) recomputed and held every inner step ts, world model: ground effect as
  configured) and its exact derivative d x_k / d x0, the variational equation discretised by the same
  integrator (every RK stage carries its tangent). With scheme="richardson" it is what torch.func.jacfwd of
  `rollout_unchecked` computes, in a small fraction of the time (docs/benchmarks.md).
- `continuous_flow_sensitivity`: the continuous-time closed loop x' = f(x) + g(x) pi(x) of the NOMINAL model
  (no hold, no ground effect) and its sensitivity, by plain RK4 (the "model-based flow" predictor).

Both need a `Quadrotor` and a policy with `pi_and_jacobian_np(x) -> (u (B, 4), du/dx (B, 4, 16))` (e.g.
`kcbf.backup.quadrotor.HoverPD`). Thrust noise (`Quadrotor.thrust_noise`) is not modelled: the sensitivities
are those of the noise-free flow. Task-side code: the method side reaches it through the backup's
capabilities `flow_sensitivity_np` and `continuous_flow_sensitivity_np` (`kcbf.backup.base.BackupPolicy`),
which `HoverPD` implements with these two functions.

How: state and tangent are stacked, Z = [x | S] (B, 16, 17), so every RK combination is one array
operation on preallocated buffers; at each stage the Jacobian is formed (block-written for many states, the
polynomial kernel of `kcbf.systems.quadrotor_np` for a few, with HoverPD's voltages fused in) and the
tangent is one batched matmul (faster than row-by-row propagation, see `kcbf.systems.quadrotor_np`).
Timings: docs/benchmarks.md.
"""

from __future__ import annotations

import math

import numpy as np

from kcbf.backup.base import BackupPolicy
from kcbf.systems.quadrotor import Quadrotor
from kcbf.systems.quadrotor_np import (
    _consts,
    _field_and_jacobian,
    _field_polys,
    _jacobian_polys,
    _padd,
    _pmul,
    _PolyKernel,
    _pscale,
    _pv,
    new_jacobian_buffer,
)

__all__ = ["backup_flow_sensitivity", "continuous_flow_sensitivity"]

_R = np.arange(12, 16)


def _check_common(system, policy, x0, K) -> np.ndarray:
    if not isinstance(system, Quadrotor):
        raise ValueError(f"flow sensitivity: system must be a kcbf Quadrotor, got {type(system).__name__}")
    if not callable(getattr(policy, "pi_and_jacobian_np", None)):
        raise ValueError(f"flow sensitivity: policy {type(policy).__name__} has no pi_and_jacobian_np(x) -> "
                         f"(u (B, 4), du/dx (B, 4, 16)); use the autograd path (kcbf.bounds.flow_gain)")
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 0:
        raise ValueError(f"flow sensitivity: K must be an integer >= 0, got {K!r}")
    if not isinstance(x0, np.ndarray):
        raise ValueError(f"x0: expected a float64 numpy array of shape (B, 16), got {type(x0).__name__}")
    if x0.dtype != np.float64:
        raise ValueError(f"x0: expected dtype float64, got {x0.dtype}")
    if x0.ndim != 2 or x0.shape[1] != 16 or x0.shape[0] == 0:
        raise ValueError(f"x0: expected shape (B, 16) with B >= 1, got {tuple(x0.shape)}")
    if not np.isfinite(x0).all():
        raise ValueError("x0: contains NaN or inf")
    return x0


def _positive(name: str, val) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float, np.floating)) or not (
            math.isfinite(val) and val > 0):
        raise ValueError(f"flow sensitivity: {name} must be a positive finite number, got {val!r}")
    return float(val)


def _policy_eval(policy, x: np.ndarray, checked: list) -> tuple[np.ndarray, np.ndarray]:
    u, du = policy.pi_and_jacobian_np(x)
    if not checked:
        B = x.shape[0]
        if not (isinstance(u, np.ndarray) and u.shape == (B, 4) and u.dtype == np.float64
                and isinstance(du, np.ndarray) and du.shape == (B, 4, 16) and du.dtype == np.float64):
            raise ValueError(f"flow sensitivity: {type(policy).__name__}.pi_and_jacobian_np must return "
                             f"float64 arrays of shapes ({B}, 4) and ({B}, 4, 16), got "
                             f"{getattr(u, 'shape', u)!r}, {getattr(du, 'shape', du)!r}")
        checked.append(True)
    return u, du


class _ZOHStage:
    """The held-input world field and its tangent on stacked arrays: Y (B, 16, 17) = [y | dy] ->
    out = [k | dk], k = F(y) + g u, dk = J(y) dy + g du, with g u and g du = g (du/dx) S (B, 4, 16) set per
    inner step (the input is held)."""

    def __init__(self, system: Quadrotor, B: int):
        self.c = _consts(system)
        self.ge = system.ground_effect
        self.A = new_jacobian_buffer(B)
        self.gu = None
        self.gdu = None

    def __call__(self, Y: np.ndarray, out: np.ndarray) -> None:
        A = self.A
        F, diag = _field_and_jacobian(self.c, Y[:, :, 0], self.ge, None, A)
        A[:, _R, _R] = diag
        F[:, 12:16] += self.gu
        out[:, :, 0] = F
        np.matmul(A, Y[:, :, 1:], out=out[:, :, 1:])
        out[:, 12:16, 1:] += self.gdu


class _RK4Stacked:
    """Classical RK4 on stacked [state | tangent] arrays (B, 16, 17) with preallocated buffers and the
    operation order of the torch `_rk4` (so the state matches `Quadrotor.step` to rounding)."""

    def __init__(self, stage, shape: tuple[int, ...]):
        self.stage = stage
        self.Y, self.k2, self.k3, self.k4 = (np.empty(shape) for _ in range(4))

    def __call__(self, Z: np.ndarray, h: float, k1: np.ndarray, res: np.ndarray) -> np.ndarray:
        """res = RK4 step of length h from Z with first stage k1 (neither modified; res may be Z)."""
        Y, k2, k3, k4, stage = self.Y, self.k2, self.k3, self.k4, self.stage
        a = 0.5 * h
        np.multiply(k1, a, out=Y)
        Y += Z
        stage(Y, k2)
        np.multiply(k2, a, out=Y)
        Y += Z
        stage(Y, k3)
        np.multiply(k3, h, out=Y)
        Y += Z
        stage(Y, k4)
        np.add(k2, k3, out=Y)  # Z + (h / 6) (k1 + 2 (k2 + k3) + k4)
        Y *= 2.0
        Y += k1
        Y += k4
        Y *= h / 6.0
        np.add(Z, Y, out=res)
        return res


def backup_flow_sensitivity(system: Quadrotor, policy, x0: np.ndarray, ts: float, Ts: float, K: int,
                            scheme: str = "richardson", chunk: int | None = None,
                            progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Sampled backup flow and its exact sensitivity, the numpy twin of `rollout_unchecked` + jacfwd.

    The input u_j = pi(x_j) is recomputed and held every inner step ts, so one inner step is
    x_{j+1} = Step(x_j, pi(x_j)) and d x_{j+1} / d x_j = dStep/dx + dStep/du dpi/dx (x_j); the tangents are
    carried through every RK stage (the variational equation discretised by the same integrator), so the
    result is the derivative of the discrete map itself. World model: ground effect as
    `system.ground_effect`; thrust noise is not modelled (noise-free flow). The policy's `snap` must be the
    identity (the default of `BackupPolicy`).

    Schemes:
        "richardson": `Quadrotor.step` exactly (Richardson-extrapolated RK4 substeps no longer than
            `system.integration_step`, 11 field evaluations each): X equals `rollout_unchecked` and S equals
            torch.func.jacfwd of it to rounding.
        "rk4": one plain RK4 step per ts (4 evaluations instead of 11). The state is then off by ~4e-6
            (rotor speeds, 1 s; see `Quadrotor.step`) and S by ~1.5e-8 relative (0.1 s and 1 s), while z stays
            above `ground_effect_min_z` (with ground effect): across the kink of gamma(max(z, zmin)) both
            schemes are only first order and differ by up to ~1e-2.

    Args:
        system: a `Quadrotor`.
        policy: a backup policy with `pi_and_jacobian_np` (e.g. `HoverPD`) and the identity `snap`.
        x0: (B, 16) float64 initial states.
        ts: inner (hold) step (s).
        Ts: sample period (s), an integer multiple of ts.
        K: number of predicted samples (the output has K + 1, x0 first).
        scheme: "richardson" or "rk4".
        chunk: states processed together (work arrays ~25 KiB per state of a chunk, beside the outputs'
            (K + 1) * 2.2 KiB per state); None: 256.
        progress: show a tqdm progress bar over samples and chunks.

    Returns:
        X (B, K + 1, 16): the sampled states; S (B, K + 1, 16, 16): S[:, k] = d x_k / d x0 (S[:, 0] = I).

    Raises:
        ValueError: a system that is not a Quadrotor, a policy without `pi_and_jacobian_np` or with a snap
            rule, bad x0 (type, dtype, shape, non-finite), ts/Ts/K/scheme/chunk out of range.
    """
    x0 = _check_common(system, policy, x0, K)
    ts, Ts = _positive("ts", ts), _positive("Ts", Ts)
    ratio = Ts / ts
    n_inner = round(ratio)
    if n_inner < 1 or abs(ratio - n_inner) > 1e-9:
        raise ValueError(f"flow sensitivity: Ts ({Ts}) must be an integer multiple of ts ({ts})")
    if scheme not in ("richardson", "rk4"):
        raise ValueError(f"flow sensitivity: scheme must be 'richardson' or 'rk4', got {scheme!r}")
    if chunk is None:
        chunk = 256
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"flow sensitivity: chunk must be a positive integer or None, got {chunk!r}")
    snap = getattr(type(policy), "snap", None)
    if snap is not None and snap is not BackupPolicy.snap:
        raise ValueError(f"flow sensitivity: {type(policy).__name__} overrides snap (a post-step rule), "
                         f"which this forward-mode computation cannot differentiate; use the autograd path")
    c = _consts(system)
    if scheme == "richardson":
        n_sub = max(1, math.ceil(ts / c.integration_step - 1e-9))
        h = ts / n_sub
    B = x0.shape[0]
    X = np.empty((B, K + 1, 16))
    S = np.empty((B, K + 1, 16, 16))
    starts = range(0, B, chunk)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(starts) * K, desc="backup flow sensitivity", unit="step")
    checked: list = []
    ig = c.input_gain
    try:
        for s0 in starts:
            Bc = min(chunk, B - s0)
            Z = np.empty((Bc, 16, 17))  # [x | S]
            Z[:, :, 0] = x0[s0:s0 + Bc]
            Z[:, :, 1:] = np.eye(16)
            X[s0:s0 + Bc, 0] = Z[:, :, 0]
            S[s0:s0 + Bc, 0] = Z[:, :, 1:]
            stage = _ZOHStage(system, Bc)
            rk4 = _RK4Stacked(stage, Z.shape)
            k1, kh, coarse, half = (np.empty_like(Z) for _ in range(4))
            for k in range(K):
                for _ in range(n_inner):
                    u, Du = _policy_eval(policy, np.ascontiguousarray(Z[:, :, 0]), checked)
                    stage.gu = ig * u
                    stage.gdu = Du @ Z[:, :, 1:]
                    stage.gdu *= ig
                    if scheme == "rk4":
                        stage(Z, k1)
                        rk4(Z, ts, k1, Z)
                        continue
                    for _ in range(n_sub):
                        stage(Z, k1)
                        rk4(Z, h, k1, coarse)
                        rk4(Z, 0.5 * h, k1, half)
                        stage(half, kh)
                        rk4(half, 0.5 * h, kh, Z)  # fine
                        np.subtract(Z, coarse, out=coarse)  # fine + (fine - coarse) / 15
                        coarse /= 15.0
                        Z += coarse
                X[s0:s0 + Bc, k + 1] = Z[:, :, 0]
                S[s0:s0 + Bc, k + 1] = Z[:, :, 1:]
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return X, S


def _hover_voltage_polys(policy) -> list[dict]:
    """The unclamped voltages of `HoverPD` (kcbf/backup/quadrotor.py), polynomials in the base quantities."""
    x = [_pv(f"x{i}") for i in range(16)]
    c5, s5 = _pv("c5"), _pv("s5")
    kxy, kz = policy.k_velocity_xy, policy.k_velocity_z
    ka, kr, ky = policy.k_attitude, policy.k_rate, policy.k_yaw_rate
    vbx = _padd(_pmul(c5, x[6]), _pmul(s5, x[7]))
    vby = _padd(_pmul(c5, x[7]), _pmul(s5, x[6]), signs=(1, -1))
    roll = _padd(_pscale(vby, kxy), x[3], signs=(1, -1))       # -e_vy - phi
    pitch = _padd(_pscale(vbx, -kxy), x[4], signs=(1, -1))     # e_vx - theta
    uz = _padd(_pscale(x[8], -kz), _pmul(_pv("sec3", policy.hover_voltage), _pv("sec4")))
    ur = _padd(_pscale(roll, ka), _pscale(x[9], -kr))
    up = _padd(_pscale(pitch, ka), _pscale(x[10], -kr))
    uy = _pscale(x[11], -ky)
    mix = ((1, -1, -1, -1), (1, -1, 1, 1), (1, 1, 1, -1), (1, 1, -1, 1))
    return [_padd(uz, ur, up, uy, signs=sg) for sg in mix]


_KERNELS: dict = {}


class _ContinuousStage:
    """(k, dk) = (f(y) + g pi(y), (df/dx + g dpi/dx)(y) dy) of the nominal continuous closed loop.

    For `HoverPD` itself (not subclasses) the voltages and their Jacobian are fused into the field's
    polynomial kernel (about 35 numpy calls per evaluation for a few states); any other policy goes through
    its `pi_and_jacobian_np`."""

    def __init__(self, system: Quadrotor, policy, B: int):
        from kcbf.backup.quadrotor import HoverPD

        c = _consts(system)
        self.c, self.policy, self.B = c, policy, B
        self.fused = type(policy) is HoverPD
        gains = ((policy.hover_voltage, policy.k_velocity_xy, policy.k_velocity_z, policy.k_attitude,
                  policy.k_rate, policy.k_yaw_rate) if self.fused else None)
        key = (c.key, gains)
        entry = _KERNELS.get(key)
        if entry is None:
            F = _field_polys(c, False)
            J, jidx = _jacobian_polys(F)
            outputs, idx = F + J, list(jidx)
            if self.fused:
                V = _hover_voltage_polys(policy)
                DV, dvidx = _jacobian_polys(V, row_offset=12)
                if set(dvidx) & set(jidx):
                    raise AssertionError("internal: voltage Jacobian overlaps the field's")
                # g dpi/dx and g V (the clamp is applied to g V with the bounds scaled by g)
                outputs += [_pscale(p, c.input_gain) for p in DV + V]
                idx += dvidx
            entry = (_PolyKernel(c, outputs, False), np.array(idx, dtype=np.intp), len(J))
            if len(_KERNELS) > 32:
                _KERNELS.clear()
            _KERNELS[key] = entry
        self.kernel, self.idx, nJ = entry
        self.ws = self.kernel.workspace(B)
        self.nJ = nJ
        self.nA = len(self.idx)
        self.lo, self.hi = system.voltage_min, system.voltage_max
        self.glo, self.ghi = c.input_gain * self.lo, c.input_gain * self.hi
        if self.fused:
            self.A = np.zeros((B, 16, 16))
            self.Af = self.A.ravel()
            # kernel value (entry e, state b) -> A[b] flat entry idx[e]
            self.fi_A = (self.idx[:, None] + 256 * np.arange(B)).ravel()
            # voltage index of each voltage-Jacobian entry, as flat indices into the (4, B) mask
            self.fi_dv = _PolyKernel.flat_index(self.idx[nJ:] // 16 - 12, B)
            self.vals = np.empty((len(self.kernel.C), B)) if B <= _PolyKernel.DENSE_MAX_B else None
            if self.vals is not None:  # views made once (a noticeable cost per evaluation for a few states)
                v, nA = self.vals, 16 + self.nA
                self._views = (v[:16].T, v[12:16], v[nA:], v[16 + nJ:nA].ravel(), v[16:nA].ravel())
        else:
            self.A = np.zeros((B, 16, 16))
            ndiag = int((self.idx >= 192).sum())
            self.n_set = nJ - ndiag
        self.checked: list = []

    def __call__(self, Y: np.ndarray, out: np.ndarray) -> None:
        """Y (B, 16, 17) = [y | dy] -> out (B, 16, 17) = [k | dk]."""
        y = Y[:, :, 0]
        if self.fused and self.vals is not None:
            self.kernel.eval(y, self.ws, self.vals)
            FT, F_om, gV, dv, Avals = self._views
            gVc = np.minimum(np.maximum(gV, self.glo), self.ghi)  # g V clamped
            ok = gVc == gV  # not saturated (the bounds included, as torch.clamp's gradient)
            F_om += gVc
            dv *= ok.ravel()[self.fi_dv]
            self.Af[self.fi_A] = Avals
            out[:, :, 0] = FT
            np.matmul(self.A, Y[:, :, 1:], out=out[:, :, 1:])
            return
        vals = self.kernel.eval(y, self.ws)
        ig = self.c.input_gain
        F = vals[:16]
        if self.fused:
            nA = 16 + self.nA
            gV = vals[nA:]
            gVc = np.minimum(np.maximum(gV, self.glo), self.ghi)
            F[12:16] += gVc
            dv = vals[16 + self.nJ:nA]
            dv *= (gVc == gV)[self.idx[self.nJ:] // 16 - 12]
            self.Af[self.fi_A] = vals[16:nA].ravel()
            out[:, :, 0] = F.T
            np.matmul(self.A, Y[:, :, 1:], out=out[:, :, 1:])
            return
        u, Du = _policy_eval(self.policy, np.ascontiguousarray(y), self.checked)
        A = self.A
        np.multiply(Du, ig, out=A[:, 12:16])
        Af = A.reshape(self.B, 256)
        ns = self.n_set
        Af[:, self.idx[:ns]] = vals[16:16 + ns].T
        Af[:, self.idx[ns:]] += vals[16 + ns:16 + self.nJ].T
        F[12:16] += ig * u.T
        out[:, :, 0] = F.T
        np.matmul(A, Y[:, :, 1:], out=out[:, :, 1:])


def continuous_flow_sensitivity(system: Quadrotor, policy, x0: np.ndarray, Ts: float, K: int,
                                substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time closed loop x' = f(x) + g(x) pi(x) and its sensitivity, by plain RK4.

    The NOMINAL model only: no ground effect (whatever `system.ground_effect` says) and no noise, and no
    zero-order hold (pi is evaluated at every RK stage): the authors' CasADi forward integration, used as
    the "model-based flow" predictor. `substeps` RK4 steps of Ts / substeps per sample; the tangent
    S = d x / d x0 is carried through every stage, so S is the exact derivative of the discrete RK4 map (the
    variational equation S' = (df/dx + g dpi/dx) S by the same RK4).

    Accuracy: RK4 converges at fourth order here; with substeps = 1 (h = 10 ms) the body rates are off by
    ~2e-4 relative after 0.1 s (6e-7 with 4 substeps, 2e-9 with 16), against DOP853 at rtol 1e-12. `HoverPD`'s
    voltages are fused into the field's polynomial kernel, which makes its calls cheaper than those of other
    policies (docs/benchmarks.md).

    Args:
        system: a `Quadrotor` (its ground effect is ignored).
        policy: a policy with `pi_and_jacobian_np` (e.g. `HoverPD`).
        x0: (B, 16) float64 initial states.
        Ts: sample period (s).
        K: number of predicted samples (the output has K + 1, x0 first).
        substeps: RK4 steps per Ts, >= 1.

    Returns:
        X (B, K + 1, 16) and S (B, K + 1, 16, 16), S[:, k] = d x_k / d x0.

    Raises:
        ValueError: a system that is not a Quadrotor, a policy without `pi_and_jacobian_np`, bad x0,
            Ts/K/substeps out of range.
    """
    x0 = _check_common(system, policy, x0, K)
    Ts = _positive("Ts", Ts)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"flow sensitivity: substeps must be an integer >= 1, got {substeps!r}")
    B = x0.shape[0]
    stage = _ContinuousStage(system, policy, B)
    h = Ts / substeps
    # state and tangent side by side, Z = [x | S] (B, 16, 17): one array operation updates both
    Z = np.empty((B, 16, 17))
    Z[:, :, 0] = x0
    Z[:, :, 1:] = np.eye(16)
    rk4 = _RK4Stacked(stage, Z.shape)
    k1 = np.empty_like(Z)
    out = np.empty((B, K + 1, 16, 17))
    out[:, 0] = Z
    for k in range(K):
        for _ in range(substeps):
            stage(Z, k1)
            rk4(Z, h, k1, Z)
        out[:, k + 1] = Z
    return np.ascontiguousarray(out[..., 0]), np.ascontiguousarray(out[..., 1:])
