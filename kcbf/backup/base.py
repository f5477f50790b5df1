"""Backup policy contract and the zero-order-hold rollout of its closed loop."""

from __future__ import annotations

import abc
from collections.abc import Callable

import numpy as np
import torch

from kcbf.systems.base import ControlAffineSystem


class BackupPolicy(abc.ABC):
    """A state feedback pi(x) that brings the system into a control invariant set S0.

    Subclasses implement `__call__`; they may override `snap` (the rule that keeps S0 invariant in discrete
    time), `terminal_barrier` (h^S, >= 0 on S0), `flow_gain` (a certified Lipschitz gain of the closed-loop
    flow, see `kcbf.bounds`), `certified_region` and `terminate` (early end of recorded trajectories).

    Constructed as ``MyBackup(system, **kwargs)``. Checkpoints record the class ("package.module.QualName"),
    `name`, `version` and `config()`; `kcbf.load_controller` rebuilds a policy as ``cls(system, **config)``,
    or checks a passed one (``backup=MyBackup(system, ...)``) against the record.

    Optional capabilities. The method side (`kcbf.bounds`, `kcbf.safety`) never asks which robot a policy
    serves; it asks whether the policy offers one of these, with ``callable(getattr(policy, name, None))``.
    Each is None here; a policy offers it by defining the method:

        flow_sensitivity_np(x0, ts, Ts, K, scheme="richardson") -> (xs, S): the sampled zero-order-hold
            backup flow on the policy's own system (the world as configured, what `rollout_unchecked`
            simulates: pi recomputed and held every ts, recorded every Ts) from x0 (B, n) float64, and its
            exact derivative: xs (B, K+1, n), S (B, K+1, n, n), S[:, k] = d x_k / d x0 (S[:, 0] = I).
            scheme "richardson": the system's own `step` (S equals torch.func.jacfwd of `rollout_unchecked`
            to rounding); "rk4": one plain RK4 step per ts (faster, off by the integrator's error). Used,
            when the policy's `snap` is the base one, by `kcbf.bounds.estimate_flow_gain` (instead of
            autograd) and by the first-order flow term (`bound.first_order`), which needs it.
        continuous_flow_sensitivity_np(system, x0, Ts, K, substeps=1) -> (xs, Q): the continuous-time closed
            loop x' = f(x) + g(x) pi(x) of the given (nominal) `system` (no hold, no unmodelled forces) from
            x0 (B, n), `substeps` integration steps per Ts, and its sensitivity: xs (B, K+1, n),
            Q (B, K+1, n, n). The model-based flow predictor of the landing filter needs it
            (`kcbf.safety.landing.NominalFlowPredictor`).
        input_patterns() -> (m, m) float64 with orthonormal columns, input directions u = P d: column 0 the
            one a filter should prefer to move (a quadrotor's collective thrust), the others weighted
            `filter.torque_weight` in the landing filter's cost (`kcbf.safety.landing.LandingCBFFilter`).
        clipped_affine_feedback() -> (L (m, n), l (m,), lo (m,), hi (m,)) float64: the policy IS
            pi(x) = clip(L x + l, lo, hi) (lo, hi may be infinite). On a system that declares
            `linear_dynamics` (`kcbf.systems.base.ControlAffineSystem`), with the base snap, kcbf certifies
            the bound's flow gains itself, no derivation needed (`kcbf.bounds.pwa`; `bound.gains=auto`
            or certified); the declaration is checked against `pi_np` at the anchors.

    Certified gains come from `flow_gain` (derived by hand for the policy, e.g. the Dubins brake-and-turn), or
    from `clipped_affine_feedback` with the system's `linear_dynamics`, or, with neither, from kcbf's interval
    certifier (`kcbf.bounds.smooth`: `__call__`, `snap` and the system's `step` evaluated on intervals as
    written, when they use the operations of `kcbf.bounds.intervals` and the symmetry has few distance
    coordinates); failing all, `bound.gains=auto` computes pac gains (`kcbf.bounds.pac`), which needs only
    that `rollout_unchecked` runs under torch.func.

    Args:
        system: the system whose closed loop this policy closes.
    """

    version: str = "0"  # bump whenever the policy changes, so old checkpoints are recognised
    # optional capabilities (class docstring): None = not offered
    flow_sensitivity_np: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None
    continuous_flow_sensitivity_np: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None
    input_patterns: Callable[[], np.ndarray] | None = None
    clipped_affine_feedback: Callable[[], tuple[np.ndarray, ...]] | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" not in cls.__dict__:  # each class its own default label (stored in checkpoints)
            cls.name = cls.__name__

    def __init__(self, system: ControlAffineSystem):
        self.system = system

    @abc.abstractmethod
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The backup input pi(x).

        Args:
            x: (B, n) states.

        Returns:
            (B, m) inputs inside the input bounds [u_min, u_max].
        """

    def snap(self, x: torch.Tensor, ts: float) -> torch.Tensor:
        """Post-step rule applied by the backup rollout (identity by default).

        Args:
            x: (B, n) states after one inner step.
            ts: the inner step's length (s).

        Returns:
            (B, n) states, e.g. a speed below a threshold snapped to 0 so that S0 stays invariant.
        """
        return x

    def closed_loop(self, x: torch.Tensor) -> torch.Tensor:
        """f_pi(x) = f(x) + g(x) pi(x): (B, n) -> (B, n)."""
        return self.system.xdot(x, self(x))

    def terminal_barrier(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The terminal barrier h^S (>= 0 on S0) and its gradient.

        Args:
            x: (B, n) states.

        Returns:
            h (B,) and dh/dx (B, n), or None when S0 needs no terminal constraint (the default).
        """
        return None

    def flow_gain(
        self,
        times: torch.Tensor,
        coords: tuple[int, ...],
        components: tuple[int, ...],
        ts: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Certified gains of the closed-loop flow Phi_t w.r.t. the distance coordinates.

        For x, y in `certified_region` differing only in `coords`,
        ||Phi_t(x)[components] - Phi_t(y)[components]|| <= sum_j G[k, j] |x_j - y_j| + jump[k].

        Args:
            times: (K+1,) the sample times t_k (s).
            coords: the distance coordinates j.
            components: the bounded output coordinates.
            ts: the zero-order-hold inner step of the sampled flow (s); None: the continuous flow.

        Returns:
            (G (K+1, len(coords)), jump (K+1,)), or None when no certificate is known (the default: the
            bound then estimates gains from data, `kcbf.bounds.estimate_flow_gain`).
        """
        return None

    def certified_region(self, x: torch.Tensor) -> torch.Tensor:
        """The states where `flow_gain` holds (every state by default).

        Args:
            x: (B, n) states.

        Returns:
            (B,) bool.
        """
        return torch.ones(x.shape[0], dtype=torch.bool)

    def terminate(self, x: torch.Tensor) -> torch.Tensor | None:
        """The states at which a recorded backup trajectory ends (e.g. ground contact).

        Applied by `kcbf.data.collect_backup_data`.

        Args:
            x: (B, n) states.

        Returns:
            (B,) bool, or None (the default) when trajectories never end early.
        """
        return None

    # ---- numpy versions for the per-control-step path (defaults wrap the torch methods) -------------------
    def pi_np(self, x: np.ndarray) -> np.ndarray:
        """pi(x) in numpy: (B, n) float64 -> (B, m)."""
        with torch.no_grad():
            return self(torch.from_numpy(x)).numpy()

    def terminal_barrier_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """`terminal_barrier` in numpy: (B,) and (B, n), or None."""
        out = self.terminal_barrier(torch.from_numpy(x))
        return None if out is None else (out[0].numpy(), out[1].numpy())

    def certified_region_np(self, x: np.ndarray) -> np.ndarray:
        """`certified_region` in numpy: (B, n) -> (B,) bool."""
        return self.certified_region(torch.from_numpy(x)).numpy()

    def config(self) -> dict:
        """Constructor keyword arguments after `system` (plain Python values: dict, list, tuple, str, int,
        float, bool, None), stored in checkpoints; a policy whose constructor takes arguments must return
        them."""
        return {}


def rollout(
    system: ControlAffineSystem, policy: BackupPolicy, x0: torch.Tensor, ts: float, Ts: float, n_samples: int
) -> torch.Tensor:
    """Simulate the backup closed loop with zero-order hold.

    The input pi(x) is recomputed and held every inner step `ts` (then `policy.snap`); the state is
    recorded every `Ts`.

    Args:
        system: the (world) system, stepped by its `step`.
        policy: the backup policy.
        x0: (B, n) initial states.
        ts: inner (hold) step (s).
        Ts: sample period (s), an integer multiple of ts.
        n_samples: number of recorded samples, including x0.

    Returns:
        (B, n_samples, n) trajectories.

    Raises:
        ValueError: bad x0 (shape, dtype, non-finite), ts or Ts not positive, Ts not a multiple of ts.
    """
    from kcbf._validate import as_state_batch

    x0 = as_state_batch(x0, system.n, name="x0")
    return rollout_unchecked(system, policy, x0, ts, Ts, n_samples)


def numpy_rollout_supported(system: ControlAffineSystem, policy: BackupPolicy) -> bool:
    """Whether `rollout_np` simulates this closed loop: the system offers `step_np` and the policy keeps the
    base (identity) `snap`."""
    return callable(getattr(system, "step_np", None)) and type(policy).snap is BackupPolicy.snap


def rollout_np(system: ControlAffineSystem, policy: BackupPolicy, x0: np.ndarray, ts: float, Ts: float,
               n_samples: int) -> np.ndarray:
    """`rollout_unchecked` in numpy, for closed loops `numpy_rollout_supported` accepts: `system.step_np`
    with `policy.pi_np(x)` recomputed and held every ts, states recorded every Ts. Without torch's per-op
    dispatch and intra-op threads (measured on the quadrotor, 512 states: 3.4x faster than torch with 1
    thread, 10x with 2 threads on a loaded CPU; equal to 3e-13).

    Args:
        system: the (world) system, with `step_np`.
        policy: the backup policy (identity `snap`).
        x0: (B, n) float64 initial states.
        ts: inner (hold) step (s).
        Ts: sample period (s), an integer multiple of ts.
        n_samples: recorded samples, including x0.

    Returns:
        (B, n_samples, n) float64 trajectories.

    Raises:
        ValueError: a closed loop it does not support, ts or Ts not positive, Ts not a multiple of ts.
    """
    if not numpy_rollout_supported(system, policy):
        raise ValueError(f"rollout_np: needs {type(system).__name__}.step_np and a policy without its own "
                         f"snap ({type(policy).__name__})")
    n_inner = _inner_steps(ts, Ts, n_samples)
    x = np.array(x0, dtype=np.float64)
    out = np.empty((x.shape[0], n_samples, x.shape[1]))
    out[:, 0] = x
    for k in range(1, n_samples):
        for _ in range(n_inner):
            x = system.step_np(x, policy.pi_np(x), ts)
        out[:, k] = x
    return out


def sampled_flow_np(system: ControlAffineSystem, policy: BackupPolicy, x0: np.ndarray, ts: float, Ts: float,
                    n_samples: int, chunk: int = 2048, bar=None,
                    components: tuple[int, ...] | None = None) -> np.ndarray:
    """The sampled backup closed loop from numpy states, on the fastest path the closed loop has: `rollout_np`
    where `numpy_rollout_supported`, else `rollout_unchecked` in torch (no grad), `chunk` states at a time.

    Args:
        system: the (world) system stepped.
        policy: the backup policy.
        x0: (B, n) float64 finite initial states.
        ts, Ts, n_samples: as in `rollout`.
        chunk: states per call.
        bar: None, or a progress bar updated by the states done.
        components: keep only these state coordinates (None: all), chunk by chunk (a PAC sample of 190k
            quadrotor states keeps 3 of 16 columns: 0.5 instead of 2.5 GB).

    Returns:
        (B, n_samples, p) float64 trajectories (p = len(components), or n).

    Raises:
        ValueError: bad x0 (as `rollout`), ts or Ts not positive, Ts not a multiple of ts.
    """
    from kcbf._validate import as_state_array

    x0 = as_state_array(np.asarray(x0, dtype=np.float64), system.n, name="x0")
    numpy_path = numpy_rollout_supported(system, policy)
    cols = slice(None) if components is None else list(components)
    out = np.empty((x0.shape[0], n_samples, x0.shape[1] if components is None else len(cols)))
    with torch.no_grad():
        for s0 in range(0, x0.shape[0], chunk):
            x = x0[s0:s0 + chunk]
            xs = (rollout_np(system, policy, x, ts, Ts, n_samples) if numpy_path
                  else rollout_unchecked(system, policy, torch.from_numpy(np.ascontiguousarray(x)), ts, Ts,
                                         n_samples).numpy())
            out[s0:s0 + x.shape[0]] = xs[..., cols]
            if bar is not None:
                bar.update(x.shape[0])
    return out


def _inner_steps(ts: float, Ts: float, n_samples: int) -> int:
    """The inner steps per sample period, checked."""
    if not (ts > 0 and Ts > 0):
        raise ValueError(f"rollout: ts and Ts must be positive, got ts={ts}, Ts={Ts}")
    ratio = Ts / ts
    n_inner = round(ratio)
    if n_inner < 1 or abs(ratio - n_inner) > 1e-9:
        raise ValueError(f"data.Ts ({Ts}) must be an integer multiple of data.ts ({ts})")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    return n_inner


def rollout_unchecked(
    system: ControlAffineSystem, policy: BackupPolicy, x0: torch.Tensor, ts: float, Ts: float, n_samples: int
) -> torch.Tensor:
    """`rollout` without the data-dependent input checks, so it can run under torch.func transforms
    (vmap/jacfwd), e.g. to compute true flow sensitivities."""
    n_inner = _inner_steps(ts, Ts, n_samples)
    out = [x0]
    x = x0
    for _ in range(n_samples - 1):
        for _ in range(n_inner):
            x = policy.snap(system.step(x, policy(x), ts), ts)
        out.append(x)
    return torch.stack(out, dim=1)
