"""Shared builders for the pipeline-level tests (imported by test modules; fixtures stay module-scoped)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "kcbf" / "reference_data" / "koopman-cbf"  # the authors' data, shipped in the package
SMALL = ["progress=false", "logger=none", "data.n_trajectories=200"]


def small_cfg(*overrides: str):
    from kcbf.config import load_config

    return load_config([*SMALL, *overrides])


def train_small(run_dir: Path, *overrides: str):
    from kcbf import pipeline

    cfg = small_cfg(*overrides)
    metrics = pipeline.train(cfg, run_dir)
    return run_dir / "controller.pt", metrics


def quad_starts(
    rng,
    B: int,
    z=(0.5, 1.5),
    psi: float | None = 0.05,
    tilt: float = 0.15,
    rates: float = 0.3,
    rotors=(477.0, 517.0),
):
    """(B, 16) quadrotor backup starts: x, y in +-0.5 m, altitude uniform in z, roll and pitch in +-tilt,
    yaw in +-psi (psi None: yaw drawn with roll and pitch, in +-tilt), velocities +-0.5 m/s, rates +-rates
    rad/s, rotor speeds uniform in `rotors` rad/s (hover ~496)."""
    import numpy as np

    x = np.zeros((B, 16))
    x[:, 0:2] = rng.uniform(-0.5, 0.5, (B, 2))
    x[:, 2] = rng.uniform(*z, B)
    if psi is None:
        x[:, 3:6] = rng.uniform(-tilt, tilt, (B, 3))
    else:
        x[:, 3:5] = rng.uniform(-tilt, tilt, (B, 2))
        x[:, 5] = rng.uniform(-psi, psi, B)
    x[:, 6:9] = rng.uniform(-0.5, 0.5, (B, 3))
    x[:, 9:12] = rng.uniform(-rates, rates, (B, 3))
    x[:, 12:16] = rng.uniform(*rotors, (B, 4))
    return x


def lift(
    system,
    node: dict,
    backup=None,
    data=None,
    symmetry: str = "auto",
    Ts: float = 0.1,
    ts: float = 0.02,
    seed: int = 0,
):
    """The dictionary a config node ({"_target_": factory, **options}) builds for `system`, as the pipeline
    builds it (`kcbf.dictionaries.factories`)."""
    from kcbf.dictionaries.factories import LiftContext
    from kcbf.pipeline.plugins import build

    ctx = LiftContext(
        system=system, backup=backup, data=data, symmetry=system.symmetry(symmetry), Ts=Ts, ts=ts, seed=seed
    )
    return build(node, "dictionary", ctx)


F = "kcbf.dictionaries.factories."  # the factories' import path, for `lift` nodes


def dop853_backup(world, backup, X, K: int, Ts: float, ts: float):
    """The quadrotor's true backup flow by scipy's DOP853 (rtol 1e-9, atol 1e-10), independent of kcbf's
    simulator: pi(x) held over every inner step ts, the ground effect d = k_f sum(W) (gamma(z) - 1) along b3
    written out here; the batch is one ODE. X (B, 16) -> (B, K+1, 16), sampled every Ts."""
    import numpy as np
    from scipy.integrate import solve_ivp

    from kcbf.systems.quadrotor_np import ground_effect_gain_np, rates_np

    B = X.shape[0]
    out = np.empty((B, K + 1, 16))
    out[:, 0] = x = np.array(X, dtype=np.float64)
    n_inner = round(Ts / ts)
    for k in range(1, K + 1):
        for _ in range(n_inner):
            u = backup.pi_np(x)

            def rhs(_t, y, u=u):
                s = y.reshape(B, 16)
                gam = ground_effect_gain_np(world, s[:, 2].copy())[0]
                extra = world.k_f * (s[:, 12:16] ** 2).sum(1) * (gam - 1.0)
                return rates_np(world, s, u, extra).ravel()

            sol = solve_ivp(rhs, (0.0, ts), x.ravel(), method="DOP853", rtol=1e-9, atol=1e-10)
            x = sol.y[:, -1].reshape(B, 16)
        out[:, k] = x
    return out
