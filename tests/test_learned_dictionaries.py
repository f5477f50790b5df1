"""Learned lifts (issue 3): neural and eigenfunction dictionaries, the differentiable EDMD head, the trainer,
checkpoints, the filter with a neural checkpoint, sweeps and bad input. float64, tiny settings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from _helpers import small_cfg, train_small

from kcbf import load_controller, pipeline
from kcbf.bounds.lipschitz import empirical_lipschitz
from kcbf.dictionaries import EigenfunctionDictionary, NeuralDictionary, make_eigenfunction_dictionary
from kcbf.export import read_checkpoint
from kcbf.koopman.edmd import fit_edmd
from kcbf.koopman.head import ridge_head, spectral_radius_estimate
from kcbf.koopman.trainer import TrainingDivergedError, train_dictionary

DUBINS_LO = np.array([-1.6, -1.0, 0.0, -1.0])
DUBINS_HI = np.array([1.6, 1.0, 0.15, 7.3])
# tiny but real training runs (seconds on a 2-core CPU)
TINY_DUBINS = [
    "dictionary=neural",
    "data.n_trajectories=80",
    "trainer.epochs=30",
    "dictionary.features=12",
    "dictionary.width=16",
]
TINY_SLOW = [
    "experiment=slow_manifold",
    "data.n_trajectories=60",
    "trainer.epochs=40",
    "trainer.batch_size=8",
    "horizon=8",
    "data.n_samples=17",
]
NEURAL_SLOW = [*TINY_SLOW, "dictionary=neural", "dictionary.input_coords=null", "dictionary.angle_coords=[]"]


def _world_and_data(*overrides):
    cfg = small_cfg(*overrides)
    system, backup = pipeline.make_world(cfg)
    data = pipeline.get_data(cfg, system, backup)
    train, val = data.split(0.8, seed=0)
    return cfg, system, backup, train, val


@pytest.fixture(scope="module")
def dubins_neural(tmp_path_factory):
    run = tmp_path_factory.mktemp("neural")
    metrics = pipeline.train(small_cfg(*TINY_DUBINS), run)
    return run / "controller.pt", metrics


@pytest.fixture(scope="module")
def slow_eigen(tmp_path_factory):
    run = tmp_path_factory.mktemp("eigen")
    metrics = pipeline.train(small_cfg(*TINY_SLOW), run)
    return run / "controller.pt", metrics


# ---- certified Lipschitz constants ----------------------------------------------------------------------
def _random_neural(seed=0, scale=1.5):
    d = NeuralDictionary(
        4,
        width=16,
        depth=2,
        features=8,
        lo=DUBINS_LO,
        hi=DUBINS_HI,
        input_coords=[2, 3],
        angle_coords=[3],
        seed=seed,
    )
    with torch.no_grad():
        for p in d.net.parameters():
            p.mul_(scale)  # larger weights: a less trivial landscape for the ascent
    return d


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])  # seed 1: 36 s of SDP
def test_neural_certified_lipschitz_dominates_sampling_and_ascent(seed):
    d = _random_neural(seed)
    emp = empirical_lipschitz(d, DUBINS_LO, DUBINS_HI, n_samples=10_000, ascent_steps=100, seed=seed)
    L = d.lipschitz_bound(DUBINS_LO, DUBINS_HI)
    assert emp["ascent"] >= emp["sampled"] > 1.0
    assert L >= emp["max"]
    assert L < 20 * emp["max"]  # a certificate, and not a vacuous one


def test_trained_and_eigenfunction_certificates_dominate(dubins_neural, slow_eigen):
    for path, lo, hi in ((dubins_neural[0], DUBINS_LO, DUBINS_HI), (slow_eigen[0], [-1.0, -1.0], [1.0, 1.0])):
        d = load_controller(path).model.dictionary
        emp = empirical_lipschitz(d, lo, hi, n_samples=10_000, ascent_steps=60)
        assert d.lipschitz_bound(np.asarray(lo), np.asarray(hi)) >= emp["max"] > 1.0


def test_neural_jacobian_exact_and_numpy_path_agrees():
    d = _random_neural()
    g = torch.Generator().manual_seed(3)
    x = torch.as_tensor(DUBINS_LO) + torch.as_tensor(DUBINS_HI - DUBINS_LO) * torch.rand(
        64, 4, generator=g, dtype=torch.float64
    )
    with torch.no_grad():
        J = d.jacobian(x)
        J_auto = torch.func.vmap(torch.func.jacrev(lambda xi: d(xi[None])[0]))(x)
        z = d(x)
    torch.testing.assert_close(J, J_auto, atol=1e-13, rtol=0)
    z_np, J_np = d.features_and_jacobian_np(x.numpy())
    np.testing.assert_allclose(z_np, z.numpy(), atol=1e-13, rtol=0)
    np.testing.assert_allclose(J_np, J.numpy(), atol=1e-13, rtol=0)
    assert torch.equal(z[:, d.state_index], x) and torch.equal(d.selector() @ z.T, x.T)


def test_eigenfunction_jacobian_matches_finite_differences(slow_eigen):
    d = load_controller(slow_eigen[0]).model.dictionary
    x = torch.tensor([[0.3, -0.7], [-0.9, 0.2], [0.0, 0.0]], dtype=torch.float64)
    J = d.jacobian(x).detach()
    h = 1e-6
    for j in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[j] = h
        fd = (d(x + e) - d(x - e)).detach() / (2 * h)
        torch.testing.assert_close(J[..., j], fd, atol=1e-7, rtol=1e-7)


# ---- differentiable EDMD head ---------------------------------------------------------------------------
def _snapshots(N=40, D=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    Z = torch.randn(N, D, generator=g, dtype=torch.float64)
    Z[:, 0] = 1.0
    A = 0.3 * torch.randn(D, D, generator=g, dtype=torch.float64)
    A[0] = 0.0
    A[0, 0] = 1.0
    Zp = Z @ A.T + 1e-3 * torch.randn(N, D, generator=g, dtype=torch.float64)
    return Z, Zp


@pytest.mark.parametrize("increment", [True, False])
@pytest.mark.parametrize("ridge", [0.0, 1e-3])
def test_head_equals_closed_form_edmd(increment, ridge):
    Z, Zp = _snapshots()
    fixed = {0: np.eye(5)[0], 3: np.array([0.0, 0.1, 0.0, 0.5, 0.0])}
    A = ridge_head(Z, Zp, ridge, increment, {k: torch.as_tensor(v) for k, v in fixed.items()})
    A_ref = fit_edmd(Z.numpy(), Zp.numpy(), ridge=ridge, increment=increment, fixed_rows=fixed)
    np.testing.assert_allclose(A.numpy(), A_ref, atol=1e-10, rtol=0)


def test_head_gradient_check():
    Z, Zp = _snapshots(N=12, D=4, seed=1)
    Z, Zp = Z.requires_grad_(True), Zp.requires_grad_(True)
    fixed = {0: torch.eye(4, dtype=torch.float64)[0]}
    assert torch.autograd.gradcheck(
        lambda a, b: ridge_head(a, b, 1e-3, True, fixed), (Z, Zp), eps=1e-6, atol=1e-6
    )
    assert torch.autograd.gradcheck(lambda a, b: ridge_head(a, b, 0.0, False), (Z, Zp), eps=1e-6, atol=1e-6)
    A0 = ridge_head(Z, Zp, 1e-3, True, fixed).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: spectral_radius_estimate(a, 4), (A0,), eps=1e-6, atol=1e-6)


def test_spectral_radius_estimate_is_an_upper_bound_that_converges():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        A = torch.randn(8, 8, generator=g, dtype=torch.float64) / 3
        rho = float(torch.linalg.eigvals(A).abs().max())
        est6, est12 = float(spectral_radius_estimate(A, 6)), float(spectral_radius_estimate(A, 12))
        assert est6 >= est12 >= rho * (1 - 1e-12)
        assert est12 <= rho * 1.003


# ---- training ------------------------------------------------------------------------------------------
def test_stability_penalty_brings_rho_below_target():
    """Dubins: plain least squares on a plain learned lift [1, x, N(s(x))] (no rest gate, no heading
    modulation: with them the lift maps stopped states to themselves and rho(A') = 1 comes by construction)
    has a spurious rho(A') > 1; the penalty fixes it."""
    plain_lift = ("dictionary.rest_coords=null", "dictionary.modulate_coords=null")
    cfg0, system, backup, train, _ = _world_and_data(*TINY_DUBINS, *plain_lift, "trainer.stability.weight=0")
    target = 1.001
    plain = pipeline.fit_model(cfg0, system, train, backup=backup)
    cfg1 = small_cfg(
        *TINY_DUBINS, *plain_lift, "trainer.stability.weight=1", f"trainer.stability.target={target}"
    )
    stab = pipeline.fit_model(cfg1, system, train, backup=backup)
    assert plain.info["spectral_radius_dynamic"] > target
    assert stab.info["spectral_radius_dynamic"] <= target
    assert stab.info["spectral_radius"] == pytest.approx(
        max(1.0, stab.info["spectral_radius_dynamic"]), abs=1e-9
    )


def test_neural_training_recovers_the_eigenvalues_of_a_finite_lift():
    """Slow manifold under feedback: exact lift [x1, x2, x1^2], eigenvalues mu1, mu2, mu1^2 (sampled loop)."""
    cfg, system, backup, train, _ = _world_and_data(*NEURAL_SLOW)
    lin = make_eigenfunction_dictionary(system, backup, Ts=0.1, ts=0.02, degree=1)
    mu1, mu2 = sorted(lin.mu().real, reverse=True)
    true = np.array([mu1, mu2, mu1**2])
    model = pipeline.fit_model(cfg, system, train, backup=backup)
    ev = np.linalg.eigvals(model.A.numpy())
    miss = np.array([np.abs(ev - t).min() for t in true])
    assert (miss < 5e-3).all(), miss
    # the linear lift [1, x] cannot: it has no eigenvalue near mu1^2
    X, Xp = train.pairs()
    Z, Zp = (np.hstack([np.ones((len(a), 1)), a]) for a in (X, Xp))
    ev_lin = np.linalg.eigvals(fit_edmd(Z, Zp, ridge=1e-9, fixed_rows={0: np.eye(3)[0]}))
    assert np.abs(ev_lin - mu1**2).min() > 2e-2


def test_eigenfunction_dictionary_fixes_A_and_learns_eigenfunctions(slow_eigen):
    ctrl = load_controller(slow_eigen[0])
    d = ctrl.model.dictionary
    assert isinstance(d, EigenfunctionDictionary)
    A = ctrl.model.A.numpy()
    for r, row in d.fixed_rows(ctrl.Ts).items():
        np.testing.assert_array_equal(A[r], row)  # the eigenvalues fix the structure of A
    # x1 under the zero-order-hold feedback u1 = -1.5 x1 held over ts = 0.02:
    # factor e^(m ts) - k (e^(m ts) - 1) / m per inner step
    m, k, ts = 0.5, 1.5, 0.02
    lam1 = math.log(math.exp(m * ts) - k * (math.exp(m * ts) - 1) / m) / ts
    np.testing.assert_allclose(np.sort(d.continuous_eigenvalues().real), [-3.0, lam1], atol=1e-6)
    # learned psi are eigenfunctions of the sampled loop: psi(x+) = Lambda psi(x) on fresh trajectories
    cfg, system, backup, _, val = _world_and_data(*TINY_SLOW, "seed=5")
    X, Xp = (torch.from_numpy(a) for a in val.pairs())
    rows = [r for r in d.fixed_rows(ctrl.Ts) if r != 0]

    def residual(dic):
        with torch.no_grad():
            Z0, Z1 = dic(X).numpy(), dic(Xp).numpy()
        Lam = np.stack([d.fixed_rows(ctrl.Ts)[r] for r in rows])
        return np.linalg.norm(Z1[:, rows] - Z0 @ Lam.T) / np.linalg.norm(Z1[:, rows])

    untrained = make_eigenfunction_dictionary(system, backup, Ts=0.1, ts=0.02, degree=2)
    assert residual(d) < 0.2 * residual(untrained)
    assert slow_eigen[1]["val_err_K_max_m"] < 0.05 and slow_eigen[1]["bound_coverage"] == 1.0


class _PowerCut:
    """A SummaryWriter stand-in that kills the run while epoch `at` is logged (before its checkpoint)."""

    def __init__(self, at: int):
        self.at = at

    def add_scalar(self, tag, value, step=None):
        if step == self.at:
            raise KeyboardInterrupt("power cut")

    def add_figure(self, *a, **k):
        pass


def test_resume_from_last_continues_exactly(tmp_path):
    cfg, system, backup, train, val = _world_and_data(
        *NEURAL_SLOW, "trainer.epochs=6", "trainer.patience=100"
    )

    def fresh():
        return pipeline.build_dictionary(cfg, system, backup, train)

    d_all, A_all, h_all = train_dictionary(fresh(), train, val, cfg, run_dir=tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):
        train_dictionary(fresh(), train, val, cfg, writer=_PowerCut(3), run_dir=tmp_path / "b")
    assert torch.load(tmp_path / "b" / "trainer" / "last.pt", weights_only=True)["epoch"] == 2
    d_res, A_res, h_res = train_dictionary(fresh(), train, val, cfg, run_dir=tmp_path / "b", resume=True)
    assert h_res["epoch"] == list(range(6))
    assert h_res["val_err"] == h_all["val_err"]
    for k, v in d_all.state_dict().items():
        assert torch.equal(v, d_res.state_dict()[k]), k
    assert torch.equal(A_all, A_res)
    assert (tmp_path / "b" / "trainer" / "best.pt").exists()


def test_nan_loss_stops_with_clear_error_and_keeps_last_checkpoint(tmp_path, monkeypatch):
    cfg, system, backup, train, val = _world_and_data(*TINY_SLOW, "trainer.epochs=2")
    d = pipeline.build_dictionary(cfg, system, backup, train)
    train_dictionary(d, train, val, cfg, run_dir=tmp_path)
    last = tmp_path / "trainer" / "last.pt"
    before = last.read_bytes()
    real = EigenfunctionDictionary.forward
    monkeypatch.setattr(EigenfunctionDictionary, "forward", lambda self, x: real(self, x) * float("nan"))
    cfg4 = small_cfg(*TINY_SLOW, "trainer.epochs=4")
    with pytest.raises(
        TrainingDivergedError,
        match=r"non-finite training loss.*last good checkpoint .*last\.pt"
        r" \(epoch 1\) is kept",
    ):
        train_dictionary(d, train, val, cfg4, run_dir=tmp_path, resume=True)
    assert last.read_bytes() == before


def test_trainer_logs_to_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    cfg, system, backup, train, val = _world_and_data(*NEURAL_SLOW, "trainer.epochs=3", "trainer.log_every=1")
    writer = SummaryWriter(log_dir=str(tmp_path / "tb"))
    train_dictionary(
        pipeline.build_dictionary(cfg, system, backup, train),
        train,
        val,
        cfg,
        writer=writer,
        run_dir=tmp_path,
    )
    writer.close()
    ea = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in (
        "losses/loss",
        "losses/prediction",
        "losses/stability",
        "val/k_step_err",
        "val/k_step_err_K",
        "charts/rho_A",
        "charts/norm_A",
        "charts/L_certified",
        "charts/L_empirical",
        "charts/eps_max",
    ):
        assert tag in tags, tag
    assert [e.step for e in ea.Scalars("val/k_step_err")] == [0, 1, 2]
    assert "charts/backup_predictions" in ea.Tags()["images"]
    assert (tmp_path / "trainer" / "predictions.png").stat().st_size > 5_000


# ---- checkpoints and the filter ------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["dubins_neural", "slow_eigen"])
def test_learned_checkpoints_reload_to_identical_outputs(which, request, tmp_path):
    path, metrics = request.getfixturevalue(which)
    a = load_controller(path)
    a.save(tmp_path / "copy.pt")
    b = load_controller(tmp_path / "copy.pt")
    lo, hi = (DUBINS_LO, DUBINS_HI) if a.n == 4 else (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    x = torch.as_tensor(lo + (hi - lo) * np.random.default_rng(0).random((32, a.n)))
    for c in (a, b):
        assert type(c.model.dictionary) is type(a.model.dictionary)
    xa, Qa = a.predict(x)
    xb, Qb = b.predict(x)
    assert torch.equal(xa, xb) and torch.equal(Qa, Qb)
    assert torch.equal(a.error_bound(x), b.error_bound(x))
    xs_np, Q_np = b.model.predict_np(x.numpy())
    np.testing.assert_allclose(xs_np, xa.numpy(), atol=1e-12, rtol=0)
    np.testing.assert_allclose(Q_np, Qa.numpy(), atol=1e-10, rtol=0)
    p = read_checkpoint(path)["koopman"]
    K = p["K"]
    assert p["norm_CA"].shape == (K + 1,) and float(p["norm_CA"][0]) == pytest.approx(1.0)
    assert p["spectral_radius_dynamic"] == pytest.approx(metrics["spectral_radius_dynamic"])
    assert metrics["bound_coverage"] == 1.0
    assert metrics["lipschitz_L"] >= metrics["lipschitz_L_empirical"] > 0


def test_robust_filter_is_safe_with_a_neural_checkpoint(dubins_neural, tmp_path):
    path, _ = dubins_neural
    m = pipeline.evaluate(small_cfg("experiment=dubins_obstacle", f"checkpoint={path}"), tmp_path)
    assert m["violation_samples"] == 0 and m["collisions"] == 0 and m["min_true_barrier"] >= 0.0
    assert m["goal_reached"]
    assert math.isfinite(m["filter_step_ms_median"])
    json.loads((tmp_path / "metrics.json").read_text())


# ---- refusals and bad input ----------------------------------------------------------------------------
def test_eigenfunction_refuses_the_dubins_braking_flow_at_start(tmp_path):
    with pytest.raises(
        ValueError,
        match=r"dictionary=eigenfunction: .*brake_and_turn.*not differentiable at its "
        r"equilibrium.*along v.*not smooth at v = 0",
    ):
        pipeline.train(small_cfg("dictionary=eigenfunction"), tmp_path)
    assert not (tmp_path / "dataset.npz").exists()  # refused before collecting data


def test_refuse_unstable_fit(tmp_path):
    with pytest.raises(ValueError, match=r"edmd\.max_spectral_radius: the fitted A has rho\(A'\) = 1"):
        pipeline.train(small_cfg("edmd.max_spectral_radius=0.99", "data.n_trajectories=40"), tmp_path)


@pytest.mark.parametrize(
    "override,key",
    [
        ("edmd.ridge=-1", "edmd.ridge"),
        ("dictionary=neural dictionary.width=0", "dictionary.width"),
        ("dictionary=neural dictionary.features=0", "dictionary.features"),
        ("horizon=0", "horizon"),
        ("dictionary._target_=wavelets", "dictionary._target_"),
        ("dictionary=neural trainer.lr=0", "trainer.lr"),
        ("dictionary=neural trainer.epochs=0", "trainer.epochs"),
        ("dictionary=neural trainer.ridge=-1", "trainer.ridge"),
        ("dictionary=eigenfunction dictionary.degree=0", "dictionary.degree"),
        ("dictionary=neural trainer.stability.kind=trace", "trainer.stability.kind"),
        ("edmd.max_spectral_radius=-1", "edmd.max_spectral_radius"),
        ("device=tpu", "device"),
        ("dictionary=neural trainer.window_starts=0", "trainer.window_starts"),
    ],
)
def test_impossible_learning_config_fails_naming_the_key(tmp_path, override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        pipeline.train(small_cfg(*override.split()), tmp_path)
    assert not (tmp_path / "dataset.npz").exists()


def test_device_auto_is_cuda_when_torch_sees_a_gpu_else_cpu():
    from kcbf.koopman.trainer import resolve_device

    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu").type == "cpu"


def test_window_starts_pick_columns_of_the_all_starts_batch():
    """A batch of windows at starts S (trainer.window_starts) has exactly the all-starts batch's targets and
    validity at those starts, and the same snapshot pairs for the head (padded, unequal lengths)."""
    from kcbf.koopman.trainer import _Batch

    rng = np.random.default_rng(0)
    B, L, n, K = 3, 9, 2, 4
    x = torch.from_numpy(rng.normal(size=(B, L, n)))
    mask = torch.arange(L)[None] < torch.tensor([9, 6, 3])[:, None]
    x = torch.where(mask[..., None], x, torch.zeros(()))

    def lift(z):
        return torch.cat((torch.ones(z.shape[0], 1, dtype=z.dtype), z, z**2), dim=1)

    full = _Batch(x, mask, lift, K)
    starts = torch.tensor([0, 2, 5, 7])
    part = _Batch(x, mask, lift, K, starts)
    torch.testing.assert_close(part.target, full.target[:, :, starts], rtol=0, atol=0)
    torch.testing.assert_close(part.valid, full.valid[:, :, starts], rtol=0, atol=0)
    torch.testing.assert_close(part.Zs, full.Z[:, starts], rtol=0, atol=0)
    torch.testing.assert_close(part.Z0, full.Z0, rtol=0, atol=0)
    # validity by hand: start j, step k counts where j + k < length
    lengths = [9, 6, 3]
    for b in range(B):
        for k in range(1, K + 1):
            for c, j in enumerate(starts.tolist()):
                assert bool(part.valid[b, k - 1, c]) == (j < lengths[b] and j + k < lengths[b])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_a_gpu_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"device: 'cuda' asked for but CUDA is not available"):
        pipeline.train(small_cfg("dictionary=neural", "device=cuda"), tmp_path)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_check_script():
    import subprocess
    import sys

    from _helpers import REPO

    out = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "check_gpu.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout + out.stderr


# ---- sweep table ---------------------------------------------------------------------------------------
def test_sweep_table_aggregates_runs(tmp_path):
    from kcbf.sweep import aggregate

    for num, (dic, seed, err) in enumerate([("neural", 0, 1e-3), ("neural", 1, 3e-3), ("monomial", 0, 2e-4)]):
        job = tmp_path / str(num)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(f"- dictionary={dic}\n- seed={seed}\n")
        (job / "train_metrics.json").write_text(
            json.dumps(
                {
                    "val_err_K_mean_m": err,
                    "val_err_K_max_m": 5 * err,
                    "bound_coverage": 1.0,
                    "bound_tightness_median": 1.5,
                    "bound_K_median_m": 2 * err,
                    "spectral_radius_dynamic": 1.0,
                    "spectral_radius_A": 1.0,
                    "train_time_s": 10.0 + num,
                }
            )
        )
    (tmp_path / "3" / ".hydra").mkdir(parents=True)  # a job that died
    md = aggregate(tmp_path)
    assert "| 0 | dictionary=neural seed=0 | 1.000 |" in md
    assert "| dictionary=neural | 2 | 2.000 ± 1.000 |" in md
    assert "| 3 | (defaults) | failed |" in md
    rows = (tmp_path / "sweep_table.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("job,overrides,ok,val_err_K_mean_m")


@pytest.mark.parametrize("launcher,target", [(None, "JoblibLauncher"), ("slurm", "SlurmLauncher")])
def test_sweep_launchers_compose(launcher, target):
    from hydra import compose, initialize_config_dir

    from kcbf.config import CONF_DIR

    overrides = [] if launcher is None else [f"hydra/launcher={launcher}"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides, return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith(target)
    if launcher == "slurm":
        assert cfg.hydra.launcher.cpus_per_task == 2 and cfg.hydra.launcher.timeout_min == 60
    else:
        assert cfg.hydra.launcher.n_jobs == -1


@pytest.mark.slow
def test_neural_lift_within_twice_the_handcrafted_error_on_dubins(tmp_path):
    """Issue 18: the default Dubins set-up (400 trajectories, K = 16, held-out trajectories), neural k = 16
    mean error <= 2x the paper's 21 functions on the same data and windows; certified L within 2x of the
    empirical one."""
    hand = train_small(tmp_path / "hand", "data.n_trajectories=400")[1]
    neural = train_small(tmp_path / "neural", "data.n_trajectories=400", "dictionary=neural")[1]
    assert neural["val_windows"] == hand["val_windows"]
    assert neural["val_err_K_mean_m"] <= 2 * hand["val_err_K_mean_m"]
    assert neural["lipschitz_L_certified"] >= neural["lipschitz_L_empirical"]
    assert neural["lipschitz_L_certified"] <= 2 * neural["lipschitz_L_empirical"]
