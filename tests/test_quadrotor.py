"""Quadrotor (paper V.C, SPEC §3): dynamics against an independent implementation and the authors' recorded
data, the hover backup, the 47/51-function dictionaries (exact Jacobians, certified Lipschitz bound), data
collection with ground contact, EDMD against the authors' learned model, and bad input."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from scipy.integrate import solve_ivp

from kcbf.backup import HoverPD
from kcbf.backup.base import rollout
from kcbf.data import collect_backup_data, load_mat_trajectories
from kcbf.dictionaries import QuadrotorDictionary, quadrotor_dictionary
from kcbf.koopman import fit_edmd
from kcbf.legacy import LandingPD
from kcbf.reference_data import data_path
from kcbf.systems import Quadrotor
from kcbf.systems.symmetry import TranslationSymmetry

F64 = torch.float64
TS, TS_INNER = 0.01, 1e-3
# an operating box around the data (angles up to 0.6 rad, rotor speeds 400..600 rad/s)
BOX_LO = [-1, -1, 0.05, -0.6, -0.6, -0.4, -2, -2, -2, -1, -1, -1, 400, 400, 400, 400]
BOX_HI = [1, 1, 2, 0.6, 0.6, 0.4, 2, 2, 2, 1, 1, 1, 600, 600, 600, 600]


def _ref(name: str) -> Path:
    """An authors' file, shipped in kcbf/reference_data/koopman-cbf/ (FileNotFoundError if it is absent)."""
    return data_path(f"koopman-cbf/{name}")


def _box(n: int, seed: int, lo=BOX_LO, hi=BOX_HI) -> torch.Tensor:
    lo, hi = torch.tensor(lo, dtype=F64), torch.tensor(hi, dtype=F64)
    gen = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 16, generator=gen, dtype=F64)


@pytest.fixture(scope="module")
def quad() -> Quadrotor:
    return Quadrotor()


@pytest.fixture(scope="module")
def quad_ge() -> Quadrotor:
    return Quadrotor(ground_effect=True)


# ------------------------------------------------------------------ independent numpy model (matrix form)
M, G0, JD, DIAG, KF, KT, KV, RM, JM = (
    2.424,
    9.80665,
    np.array([0.026644, 0.029230, 0.046516]),
    0.6,
    2.4e-5,
    4.5e-7,
    1 / 0.0136,
    0.1,
    7e-5,
)


def _rot(ph, th, ps):
    Rz = np.array([[math.cos(ps), -math.sin(ps), 0], [math.sin(ps), math.cos(ps), 0], [0, 0, 1]])
    Ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(ph), -math.sin(ph)], [0, math.sin(ph), math.cos(ph)]])
    return Rz @ Ry @ Rx


def _gamma(z, r=0.1, dd=0.424264, D=0.6):
    return 1 / (
        1
        - (r / (4 * z)) ** 2
        - r**2 * z / (dd**2 + 4 * z**2) ** 1.5
        - 0.5 * r**2 * z / (2 * dd**2 + 4 * z**2) ** 1.5
        - 2 * r**2 * z / (D**2 + 4 * z**2) ** 1.5
    )


def _np_xdot(x: np.ndarray, V: np.ndarray, ground_effect: bool = False) -> np.ndarray:
    ph, th, ps = x[3:6]
    v, w, Om = x[6:9], x[9:12], x[12:16]
    W = Om**2
    l = DIAG / (2 * math.sqrt(2))
    T = np.array(
        [
            [1, math.sin(ph) * math.tan(th), math.cos(ph) * math.tan(th)],
            [0, math.cos(ph), -math.sin(ph)],
            [0, math.sin(ph) / math.cos(th), math.cos(ph) / math.cos(th)],
        ]
    )
    b3 = _rot(ph, th, ps) @ np.array([0.0, 0.0, 1.0])
    F = KF * W.sum()
    d = b3 * F * (_gamma(x[2]) - 1) if ground_effect else np.zeros(3)
    vdot = F / M * b3 - np.array([0, 0, G0]) + d / M
    # rotor positions (l,-l), (-l,-l), (-l,l), (l,l); torque = sum r_i x F_i e3 + drag torques
    pos = np.array([[l, -l, 0], [-l, -l, 0], [-l, l, 0], [l, l, 0]])
    tau = sum(np.cross(pos[i], [0, 0, KF * W[i]]) for i in range(4))
    tau[2] = KT * (-W[0] + W[1] - W[2] + W[3])
    J = np.diag(JD)
    wdot = np.linalg.solve(J, tau - np.cross(w, J @ w))
    Omdot = ((V - Om / KV) / (KV * RM) - KT * W) / JM
    return np.concatenate([v, T @ w, vdot, wdot, Omdot])


def _np_backup(x: np.ndarray) -> np.ndarray:
    ph, th, ps = x[3:6]
    vb = _rot(0, 0, -ps) @ x[6:9]
    ex, ey, ez = -0.7 * vb[0], -0.7 * vb[1], -x[8]
    ur = 10 * (-ey - ph) - x[9]
    up = 10 * (ex - th) - x[10]
    uy = -2 * x[11]
    uz = ez + 7.58648 / (math.cos(ph) * math.cos(th))
    return np.clip([uz - ur - up - uy, uz - ur + up + uy, uz + ur + up - uy, uz + ur - up + uy], 0.5, 14.8)


# -------------------------------------------------------------------------------------- (a) the model
def test_f_g_match_independent_model(quad):
    x = _box(40, 0)
    u = 0.5 + 14.3 * torch.rand(40, 4, generator=torch.Generator().manual_seed(1), dtype=F64)
    f, g = quad.f(x), quad.g(x)
    assert f.shape == (40, 16) and g.shape == (40, 16, 4) and f.dtype == F64
    ref = np.stack([_np_xdot(xi, ui) for xi, ui in zip(x.numpy(), u.numpy(), strict=True)])
    got = (f + torch.einsum("bnm,bm->bn", g, u)).numpy()
    scale = np.abs(ref).max(axis=0) + 1.0
    assert (np.abs(got - ref) / scale).max() < 1e-12
    torch.testing.assert_close(quad.xdot(x, u), f + torch.einsum("bnm,bm->bn", g, u), rtol=0, atol=1e-9)
    G = np.zeros((16, 4))
    G[12:, :] = np.eye(4) / (KV * RM * JM)
    np.testing.assert_allclose(g.numpy(), np.broadcast_to(G, (40, 16, 4)), rtol=1e-14, atol=0)
    # ground effect is not part of f, g; the world vector field has it
    ref_ge = np.stack([_np_xdot(xi, ui, True) for xi, ui in zip(x.numpy(), u.numpy(), strict=True)])
    assert (
        np.abs(quad.__class__(ground_effect=True).world_xdot(x, u).numpy() - ref_ge) / scale
    ).max() < 1e-12


def test_constants_and_hover(quad):
    assert (quad.n, quad.m, quad.position_coords, quad.name) == (16, 4, (0, 1, 2), "quadrotor")
    assert quad.hover_speed == pytest.approx(497.61, abs=5e-3)
    assert quad.hover_voltage == pytest.approx(7.58648, abs=5e-4)
    np.testing.assert_array_equal(quad.u_min.numpy(), [0.5] * 4)
    np.testing.assert_array_equal(quad.u_max.numpy(), [14.8] * 4)
    x = torch.zeros(1, 16, dtype=F64)
    x[0, 2] = 1.0
    x[0, 12:] = quad.hover_speed
    xd = quad.xdot(x, torch.full((1, 4), quad.hover_voltage, dtype=F64))
    assert xd.abs().max() < 1e-10  # hover is an equilibrium of the nominal model
    assert quad.max_speed == 3.0
    cfg = quad.config()
    assert Quadrotor(**cfg).config() == cfg


def test_gamma_values(quad):
    g = quad.ground_effect_gain(torch.tensor([0.05, 0.2, 1.0], dtype=F64)).numpy()
    np.testing.assert_allclose(g, [1.354, 1.041, 1.005], rtol=0, atol=5e-4)
    np.testing.assert_allclose(g, _gamma(np.array([0.05, 0.2, 1.0])), rtol=1e-14)
    # below ground_effect_min_z (default 0.04) gamma is held at gamma(0.04): finite below the pole z = 0.025
    low = quad.ground_effect_gain(torch.tensor([0.04, 0.03, 0.0, -1.0], dtype=F64)).numpy()
    np.testing.assert_allclose(low, _gamma(0.04), rtol=1e-14)
    x = _box(5, 3)
    assert quad.disturbance(x).abs().max() == 0  # ground effect off
    d = Quadrotor(ground_effect=True).disturbance(x)
    expect = (
        quad.body_z(x)
        * (KF * (x[:, 12:] ** 2).sum(1) * (torch.from_numpy(_gamma(x[:, 2].numpy())) - 1))[:, None]
    )
    torch.testing.assert_close(d, expect, rtol=1e-12, atol=0)


@pytest.mark.parametrize("ground_effect", [False, True])
def test_step_matches_tight_ode_integration(ground_effect):
    sysm = Quadrotor(ground_effect=ground_effect)
    x = _box(6, 4)
    u = HoverPD(sysm)(x)
    got = sysm.step(x, u, TS_INNER).numpy()
    for i in range(6):
        sol = solve_ivp(
            lambda _t, y, i=i: _np_xdot(y, u[i].numpy(), ground_effect),
            (0, TS_INNER),
            x[i].numpy(),
            method="DOP853",
            rtol=1e-13,
            atol=1e-12,
        )
        err = np.abs(got[i] - sol.y[:, -1])
        assert err.max() < 1e-9, err  # rotor speeds ~500 rad/s: relative 2e-12
    # dt longer than integration_step: substeps; the same as stepping twice
    two = sysm.step(sysm.step(x, u, TS_INNER), u, TS_INNER)
    torch.testing.assert_close(sysm.step(x, u, 2 * TS_INNER), two, rtol=0, atol=1e-10)


def test_step_is_differentiable_and_vmappable(quad):
    pol = HoverPD(quad)
    x = _box(3, 5)

    def flow(x0):
        return rollout(quad, pol, x0[None], TS_INNER, TS, 3)[0]  # vmap: no data-dependent checks inside

    jac = torch.func.vmap(torch.func.jacfwd(lambda x0: quad.step(x0[None], pol(x0[None]), TS_INNER)[0]))(x)
    assert jac.shape == (3, 16, 16) and torch.isfinite(jac).all()
    with torch.no_grad():
        h, j = 1e-6, 7
        e = torch.zeros(16, dtype=F64)
        e[j] = h
        fd = (quad.step(x + e, pol(x + e), TS_INNER) - quad.step(x - e, pol(x - e), TS_INNER)) / (2 * h)
    torch.testing.assert_close(jac[:, :, j], fd, rtol=0, atol=1e-6)
    del flow


# ------------------------------------------------------------------------------------ (b) the backup
def test_backup_matches_independent_formula(quad):
    pol = HoverPD(quad)
    x = _box(50, 6)
    x[:3, 6:12] *= 20  # saturates some voltages
    ref = np.stack([_np_backup(xi) for xi in x.numpy()])
    np.testing.assert_allclose(pol(x).numpy(), ref, rtol=0, atol=1e-12)
    assert (ref == 14.8).any() and (ref == 0.5).any()
    h, grad = pol.terminal_barrier(x)
    sel = [3, 4, 6, 7, 8]
    np.testing.assert_allclose(h.numpy(), 0.1**2 - (x[:, sel] ** 2).sum(1).numpy(), rtol=1e-14)
    assert (grad[:, [0, 1, 2, 5, 9, 10, 11, 12, 13, 14, 15]] == 0).all()
    assert pol.flow_gain(torch.arange(3, dtype=F64), (0,), (0, 1)) is None
    y = x[:4].clone()
    y[1, 4], y[2, 3], y[3, 4] = math.pi / 2, -math.pi / 2 - 0.1, 1.5
    np.testing.assert_array_equal(pol.certified_region(y).numpy(), [True, False, False, True])
    assert HoverPD(quad, **pol.config()).config() == pol.config()
    with pytest.raises(ValueError, match="system=quadrotor"):
        from kcbf.systems import DubinsCar

        HoverPD(DubinsCar())


# -------------------------------------------------------------------------------- (c) reference data
def test_resimulates_authors_data_without_ground_effect(quad):
    """uav_train_data.mat and training_data_eul.mat from their first rows: the exact ZOH backup flow."""
    sets = [load_mat_trajectories(_ref(f)) for f in ("uav_train_data.mat", "training_data_eul.mat")]
    L = max(ds.x.shape[1] for ds in sets)
    x0 = torch.from_numpy(np.concatenate([ds.x[:, 0] for ds in sets]))
    with torch.no_grad():
        sim = rollout(quad, HoverPD(quad), x0, ts=TS_INNER, Ts=TS, n_samples=L).numpy()
    start = 0
    for name, ds in zip(("uav_train_data", "training_data_eul"), sets, strict=True):
        part = sim[start : start + ds.n_trajectories, : ds.x.shape[1]]
        start += ds.n_trajectories
        err = np.nanmax(np.abs(part - ds.x))
        print(f"\n{name}: max |re-simulated - stored| = {err:.2e}")  # measured 4.8e-9 and 4.5e-9
        assert err < 1e-8


def test_ground_effect_data_altitude(quad_ge):
    """uav_ge_train_data.mat (ground effect + thrust noise, force along the inconsistent Rx Ry Rz e3): with
    the noise off and b3 = R e3 the altitude still reproduces to ~1e-3 m; without ground effect it doesn't."""
    ds = load_mat_trajectories(_ref("uav_ge_train_data.mat"))
    x0 = torch.from_numpy(ds.x[:, 0].copy())
    errs = {}
    for sysm, L in ((quad_ge, ds.x.shape[1]), (Quadrotor(), 41)):  # without ground effect: the first 0.4 s
        with torch.no_grad():
            sim = rollout(sysm, HoverPD(sysm), x0, ts=TS_INNER, Ts=TS, n_samples=L).numpy()
        errs[sysm.ground_effect] = float(np.nanmax(np.abs(sim[..., 2] - ds.x[:, :L, 2])))
    print(
        f"\nuav_ge_train_data: max |z error| with ground effect {errs[True]:.2e} (1 s), "
        f"without {errs[False]:.2e} (0.4 s)"
    )
    assert errs[True] < 2e-3  # measured 1.07e-3
    assert errs[False] > 5 * errs[True]


def test_thrust_noise_is_seeded_and_vanishes_above_one_metre():
    a, b = Quadrotor(thrust_noise=0.05, noise_seed=3), Quadrotor(thrust_noise=0.05, noise_seed=3)
    x = _box(4, 7)
    x[:2, 2] = torch.tensor([0.1, 0.5], dtype=F64)
    x[2:, 2] = torch.tensor([1.0, 1.5], dtype=F64)
    u = HoverPD(a)(x)
    ya, yb = a.step(x, u, TS_INNER), b.step(x, u, TS_INNER)
    torch.testing.assert_close(ya, yb, rtol=0, atol=0)
    clean = Quadrotor().step(x, u, TS_INNER)
    assert (ya[:2] - clean[:2]).abs().max() > 0
    torch.testing.assert_close(ya[2:], clean[2:], rtol=0, atol=0)  # max(0, 1 - z) = 0
    # piecewise constant: redrawn every noise_hold = 0.01 s (10 inner steps), restartable
    a.reset_noise()
    xs = [x]
    for _ in range(20):
        xs.append(a.step(xs[-1], u, TS_INNER))
    a.reset_noise()
    torch.testing.assert_close(a.step(x, u, TS_INNER), xs[1], rtol=0, atol=0)
    assert a._noise_age == pytest.approx(TS_INNER)


# -------------------------------------------------------------------------------------- (d) dictionaries
@pytest.fixture(scope="module", params=[47, 51])
def dictionary(request) -> QuadrotorDictionary:
    return quadrotor_dictionary(request.param)


def test_dictionary_order_and_values(dictionary):
    d = dictionary
    assert d.D == d.variant and d.n == 16 and len(d.names) == d.D
    x = _box(30, 8)
    z = d(x)
    assert z.shape == (30, d.D) and z.dtype == F64
    torch.testing.assert_close(z[:, d.state_index], x, rtol=0, atol=0)
    torch.testing.assert_close(d.selector() @ z.T, x.T, rtol=0, atol=0)
    xn = x.numpy()
    ph, th, ps = xn[:, 3], xn[:, 4], xn[:, 5]
    w1, w2, w3 = xn[:, 9], xn[:, 10], xn[:, 11]
    W = xn[:, 12:] ** 2
    b3 = np.stack([_rot(*e) @ [0, 0, 1] for e in xn[:, 3:6]])
    cols = [
        np.ones(30),
        *xn.T,
        w3 * np.cos(ph) * np.tan(th),
        w2 * np.sin(ph) * np.tan(th),
        w2 * np.cos(ph),
        w3 * np.sin(ph),
        w3 * np.cos(ph) / np.cos(th),
        w2 * np.sin(ph) / np.cos(th),
    ]
    for i in range(4):
        cols += list((b3 * W[:, i : i + 1]).T)
    cols += list(W.T)
    cols += [
        w2 * w3,
        w1 * w3,
        w1 * w2,
        xn[:, 6] * np.cos(ps),
        xn[:, 7] * np.sin(ps),
        xn[:, 7] * np.cos(ps),
        xn[:, 6] * np.sin(ps),
        1 / (np.cos(ph) * np.cos(th)),
    ]
    if d.variant == 51:
        cols += list((W / (1 - (0.1 / (4 * xn[:, 2:3])) ** 2)).T)
    expect = np.stack(cols, axis=1)
    np.testing.assert_allclose(z.numpy(), expect, rtol=1e-14, atol=1e-12)
    assert d.constant_index == 0


def test_dictionary_jacobian_exact(dictionary):
    d = dictionary
    x = _box(100, 9)
    x[0, 3:6] = 0.0  # level
    x[1, 9:12] = 0.0
    J = d.jacobian(x)
    assert J.shape == (100, d.D, 16) and torch.isfinite(J).all()
    J_ad = torch.func.vmap(torch.func.jacrev(lambda xi: d(xi[None])[0]))(x)
    scale = J.abs().amax(dim=(1, 2), keepdim=True)
    assert ((J - J_ad).abs() / scale).max() < 1e-14
    h = 1e-6 * (torch.tensor(BOX_HI, dtype=F64) - torch.tensor(BOX_LO, dtype=F64))  # per-coordinate step
    eye = torch.eye(16, dtype=F64)
    fd = torch.stack([(d(x + h[j] * eye[j]) - d(x - h[j] * eye[j])) / (2 * h[j]) for j in range(16)], dim=-1)
    rel = (fd - J).abs() / scale
    assert rel.max() < 1e-7, f"relative central-difference mismatch {rel.max():.2e}"
    z_np, J_np = d.features_and_jacobian_np(x.numpy())
    np.testing.assert_allclose(z_np, d(x).numpy(), rtol=1e-15, atol=1e-10)
    np.testing.assert_allclose(J_np, J.numpy(), rtol=1e-15, atol=1e-10)


def test_dictionary_jacobian_timing(dictionary):
    d = dictionary
    for B in (1, 1000):
        x = _box(B, 10)
        d.jacobian(x)
        t0 = time.perf_counter()
        for _ in range(5):
            d.jacobian(x)
        dt = (time.perf_counter() - t0) / 5
        print(f"\nD={d.D}: jacobian B={B}: {dt * 1e3:.2f} ms")
        assert dt < (0.02 if B == 1 else 0.5)  # measured 0.4-0.7 ms and ~9 ms


def test_lipschitz_bound_is_sound(dictionary):
    d = dictionary
    L = d.lipschitz_bound(BOX_LO, BOX_HI)
    x = _box(2000, 11)
    corners = torch.tensor(BOX_HI, dtype=F64).repeat(8, 1)
    corners[1::2, 3:5] = torch.tensor(BOX_LO, dtype=F64)[3:5]
    corners[:, 2] = BOX_LO[2]  # ground-effect terms are steepest at the lowest z
    x = torch.cat([x, corners])
    emp = torch.linalg.matrix_norm(d.jacobian(x), ord=2).max().item()
    print(f"\nD={d.D}: certified L = {L:.4g}, max ||J||_2 on samples = {emp:.4g}")
    assert emp <= L * (1 + 1e-12) and L < 20 * emp  # the 51 functions' bound is attained at a box corner
    assert emp <= float(torch.linalg.matrix_norm(d.entry_bounds(BOX_LO, BOX_HI), ord=2)) + 1e-6
    pole = list(BOX_HI)
    pole[4] = math.pi / 2 + 0.1
    assert d.lipschitz_bound(BOX_LO, pole) == math.inf
    if d.variant == 51:
        low = list(BOX_LO)
        low[2] = 0.02  # below r/4 = 0.025
        assert d.lipschitz_bound(low, BOX_HI) == math.inf
    with pytest.raises(ValueError, match="lipschitz_bound"):
        d.lipschitz_bound(BOX_HI, BOX_LO)


def test_dictionary_spec_round_trip_and_class_path(dictionary):
    from kcbf._imports import class_path, import_class

    d = dictionary
    e = QuadrotorDictionary.from_spec(d.spec())
    x = _box(5, 12)
    torch.testing.assert_close(e(x), d(x), rtol=0, atol=0)
    e2 = import_class(class_path(QuadrotorDictionary)).from_spec(d.spec())  # what a checkpoint load does
    e2.load_state_dict(d.state_dict())
    assert e2.D == d.D
    m = Quadrotor().handcrafted_dictionary(variant=d.variant)  # dictionary=handcrafted, variant=...
    assert isinstance(m, QuadrotorDictionary) and m.D == d.D
    assert Quadrotor().handcrafted_dictionary().D == 47  # default variant


@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"variant": 48}, "dictionary.variant"),
        ({"variant": True}, "dictionary.variant"),
        ({"rotor_radius": -0.1}, "dictionary.rotor_radius"),
    ],
)
def test_dictionary_bad_input(kwargs, key):
    with pytest.raises(ValueError, match=key):
        QuadrotorDictionary(**kwargs)


# ------------------------------------------------------------------------------------- (e) symmetries
def test_symmetries(quad, quad_ge):
    s = quad.symmetry("translation_xy")
    assert isinstance(s, TranslationSymmetry) and s.components == (0, 1)
    assert s.distance_coords == tuple(range(2, 16))
    assert quad.symmetry("translation").distance_coords == tuple(range(3, 16))
    assert quad.symmetry("none").components == (0, 1, 2) and quad.symmetry("none").distance_coords == tuple(
        range(16)
    )
    assert quad.symmetry("altitude").components == (2,)
    with pytest.raises(ValueError, match="ground effect"):
        quad_ge.symmetry("translation")
    with pytest.raises(ValueError, match="bound.symmetry"):
        quad.symmetry("se2")
    # the flow really commutes with (x, y) translations, and with z ones only without the ground effect
    x = _box(4, 13)
    x[:, 2] = torch.tensor([0.08, 0.15, 0.3, 1.2], dtype=F64)
    sxy = torch.tensor([0.3, -0.7] + [0.0] * 14, dtype=F64)
    sz = torch.tensor([0.0, 0.0, 0.05] + [0.0] * 13, dtype=F64)
    for sysm in (quad, quad_ge):
        pol = HoverPD(sysm)
        with torch.no_grad():
            a, b, c = (rollout(sysm, pol, y, TS_INNER, TS, 6) for y in (x, x + sxy, x + sz))
        torch.testing.assert_close(b - a, sxy.expand(4, 6, 16), rtol=0, atol=1e-12)
        dz = (c - a - sz).abs().amax(dim=(1, 2))
        if sysm.ground_effect:
            assert (dz[:3] > 1e-6).all()  # the ground effect breaks z equivariance
        else:
            assert (dz < 1e-10).all()


# --------------------------------------------------------------------------------- (f) data collection
def test_collection_ends_at_ground_contact(quad_ge):
    pol = HoverPD(quad_ge)
    lo = list(BOX_LO)
    hi = list(BOX_HI)
    lo[2], hi[2] = 0.06, 0.3
    lo[3:6], hi[3:6] = [-0.1] * 3, [0.1] * 3
    lo[6:9], hi[6:9] = [-0.5, -0.5, -2.0], [0.5, 0.5, -0.5]
    lo[12:], hi[12:] = [480.0] * 4, [520.0] * 4
    ds = collect_backup_data(quad_ge, pol, lo, hi, 20, 21, TS, TS_INNER, seed=0, progress=False)
    last_z = ds.x[np.arange(20), ds.lengths - 1, 2]
    assert ds.meta["terminated"] == int((last_z <= 0.05).sum()) > 0 and (ds.lengths < 21).any()
    for i, L in enumerate(ds.lengths):
        z = ds.x[i, :L, 2]
        assert (z[1:-1] > 0.05).all()  # nothing recorded after the first contact, which is kept
        if L < 21:
            assert z[-1] <= 0.05 and np.isnan(ds.x[i, L:]).all()
    # a policy without `terminate` (the default None) keeps every trajectory whole
    from kcbf.backup import BrakeAndTurn
    from kcbf.systems import DubinsCar

    car = DubinsCar()
    dd = collect_backup_data(
        car, BrakeAndTurn(car), [0, 0, 0, 0], [1, 1, 0.15, 1], 5, 4, 0.1, 0.02, progress=False
    )
    assert (dd.lengths == 4).all() and "terminated" not in dd.meta


# ------------------------------------------------------------------------- (g) EDMD vs the authors' model
def _from_start_position_error(ds, d, CK: np.ndarray) -> float:
    """Mean ||p_k - C K^k phi(x_0)|| over trajectories and k = 1..min(L - 1, 100), pooled."""
    errs = []
    for i, L in enumerate(ds.lengths):
        tr = ds.x[i, :L]
        k = np.arange(1, min(L, CK.shape[0] + 1))
        pred = np.einsum("knd,d->kn", CK[k - 1], d.forward_np(tr[:1])[0])
        errs.append(np.linalg.norm(pred[:, :3] - tr[k, :3], axis=1))
    return float(np.concatenate(errs).mean())


def test_edmd_beats_authors_ground_effect_model():
    ds = load_mat_trajectories(_ref("uav_ge_train_data.mat"))
    raw = scipy.io.loadmat(_ref("uav_ge_learned_koopman.mat"))
    CK_theirs = np.stack(
        [np.asarray(c, dtype=np.float64) for c in raw["CK_pows"].ravel()]
    )  # C K^k, k = 1..100
    assert CK_theirs.shape == (100, 16, 51)
    np.testing.assert_array_equal(raw["C"].astype(np.float64), np.eye(16, 51, 1))
    d = quadrotor_dictionary(51)
    X, Xp = ds.pairs()
    Z, Zp = d.forward_np(X), d.forward_np(Xp)
    out = {}
    for ridge in (0.0, 1.0):
        A = fit_edmd(Z, Zp, ridge=ridge, increment=True, fixed_rows={0: np.eye(51)[0]})
        np.testing.assert_array_equal(A[0], np.eye(51)[0])
        CK, P = [], np.eye(51)
        C = d.selector().numpy()
        for _ in range(100):
            P = P @ A
            CK.append(C @ P)
        out[ridge] = (
            _from_start_position_error(ds, d, np.stack(CK)),
            float(np.abs(np.linalg.eigvals(A)).max()),
        )
    theirs = _from_start_position_error(ds, d, CK_theirs)
    print(
        f"\nmean position error over k = 1..100 on uav_ge_train_data: authors {theirs * 1e3:.2f} mm, "
        f"least squares {out[0.0][0] * 1e3:.2f} mm (rho(A) = {out[0.0][1]:.4f}), "
        f"ridge 1 {out[1.0][0] * 1e3:.2f} mm (rho(A) = {out[1.0][1]:.4f})"
    )
    # measured: authors 34.99 mm, least squares 20.42 mm (rho 1.0076), ridge 1 19.7 mm (rho 1.0010)
    assert out[0.0][0] < 0.7 * theirs and out[1.0][0] < 0.7 * theirs
    assert out[1.0][1] < 1.005


# --------------------------------------------------------------------------- (h) legacy landing controller
def test_landing_pd_lands_fast(quad_ge):
    ctrl = LandingPD(quad_ge)
    x = torch.zeros(1, 16, dtype=F64)
    x[0, :3] = torch.tensor([0.1299, -0.075, 1.0])
    x[0, 12:] = quad_ge.hover_speed
    np.testing.assert_allclose(ctrl(0.0, x[0].numpy()), ctrl.policy(x)[0].numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(ctrl(0.0, x.numpy()), ctrl.policy(x).numpy(), rtol=0, atol=0)  # (N, 16) too
    with torch.no_grad():
        for _ in range(400):  # control every 5 ms, inner step 1 ms
            u = ctrl.policy(x)
            for _ in range(5):
                x = quad_ge.step(x, u, TS_INNER)
            if x[0, 2] <= 0.05:
                break
    assert x[0, 2] <= 0.05, "the legacy controller should reach the ground within 2 s"
    assert x[0, 8] < -0.8  # it hits the ground fast (no filter), even with the ground effect's cushion
    assert x[0, :2].norm() < 0.1  # heading for the pad (starts 0.15 m off)
    with pytest.raises(ValueError, match="legacy.k_position_z"):
        LandingPD(quad_ge, k_position_z=-1.0)


# ------------------------------------------------------------------------------------------ (i) bad input
@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"mass": 0.0}, "system.mass"),
        ({"gravity": float("nan")}, "system.gravity"),
        ({"inertia": [1.0, 2.0]}, "system.inertia"),
        ({"inertia": [1.0, -2.0, 3.0]}, "system.inertia"),
        ({"k_f": -1.0}, "system.k_f"),
        ({"K_v": math.inf}, "system.K_v"),
        ({"J_rot": "x"}, "system.J_rot"),
        ({"voltage_min": 15.0}, "system.voltage_max"),
        ({"ground_effect": 1}, "system.ground_effect"),
        ({"ground_effect_min_z": 0.02}, "system.ground_effect_min_z"),
        ({"thrust_noise": -0.1}, "system.thrust_noise"),
        ({"noise_hold": 0.0}, "system.noise_hold"),
        ({"noise_seed": 1.5}, "system.noise_seed"),
        ({"max_speed": 0.0}, "system.max_speed"),
        ({"integration_step": -1e-3}, "system.integration_step"),
    ],
)
def test_bad_system_input_names_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        Quadrotor(**kwargs)


@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"k_attitude": 0.0}, "backup.k_attitude"),
        ({"s0_radius": -1.0}, "backup.s0_radius"),
        ({"land_altitude": "low"}, "backup.land_altitude"),
    ],
)
def test_bad_backup_input_names_the_key(quad, kwargs, key):
    with pytest.raises(ValueError, match=key):
        HoverPD(quad, **kwargs)


# ------------------------------------------------------------------------------ (j) checkpoint round trip
def test_checkpoint_rebuilds_the_quadrotor_dictionary_in_a_fresh_process(tmp_path, quad_ge):
    """The checkpoint names the quadrotor dictionary's class; a fresh interpreter imports and rebuilds it."""
    import subprocess
    import sys

    from kcbf.bounds.error_bound import ErrorBound
    from kcbf.export import Controller
    from kcbf.koopman import KoopmanModel

    pol = HoverPD(quad_ge)
    with torch.no_grad():
        win = rollout(quad_ge, pol, _box(6, 14), TS_INNER, TS, 4).numpy()
    sym = quad_ge.symmetry("translation_xy")
    bound = ErrorBound(sym.components, sym, win[:, 0], sym.relative(win), torch.ones(4, 14, dtype=F64),
                       torch.zeros(4, dtype=F64), False, pol.certified_region)
    A = torch.eye(51, dtype=F64)
    A[1:4, 7:10] = TS * torch.eye(3, dtype=F64)  # p+ = p + Ts v
    ctrl = Controller(quad_ge, pol, KoopmanModel(quadrotor_dictionary(51), A, 3), bound, Ts=TS, ts=TS_INNER)
    path = ctrl.save(tmp_path / "controller.pt")
    code = ("import numpy as np, torch; from kcbf import load_controller; "
            f"c = load_controller({str(path)!r}, system='quadrotor'); "
            "x = torch.from_numpy(np.load(" + repr(str(tmp_path / "x.npy")) + ")); "
            "print(c.model.dictionary.D, c.system.ground_effect, c.backup.name, "
            "float(c.predict(x)[0][0, 3, 0]))")
    np.save(tmp_path / "x.npy", win[:1, 0])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    D, ge, name, x3 = out.stdout.split()
    assert (D, ge, name) == ("51", "True", "hover_pd")
    assert float(x3) == pytest.approx(win[0, 0, 0] + 3 * TS * win[0, 0, 6], abs=1e-12)


def test_thrust_noise_matches_the_authors_ground_effect_data(quad_ge):
    """One-step residuals of uav_ge_train_data against the noise-free simulator: vertical-velocity jumps of
    std ~0.05 Ts (1 - z) m/s per sample, position jumps dz / dv_z = Ts / 2 (an acceleration held over a
    sample). The simulator's noise (thrust_noise 0.05, noise_hold Ts) has the same statistics."""
    ds = load_mat_trajectories(_ref("uav_ge_train_data.mat"))
    X, Xp = ds.pairs()
    low = X[:, 2] < 0.9  # where max(0, 1 - z) > 0.1
    x = torch.from_numpy(X[low])
    noisy = Quadrotor(ground_effect=True, thrust_noise=0.05, noise_hold=TS, noise_seed=1)
    with torch.no_grad():
        clean = rollout(quad_ge, HoverPD(quad_ge), x, TS_INNER, TS, 2)[:, 1].numpy()
        sim = rollout(noisy, HoverPD(noisy), x, TS_INNER, TS, 2)[:, 1].numpy()
    w = 1 - X[low, 2]
    theirs = Xp[low] - clean
    ours = sim - clean
    std = lambda r: float(np.sqrt(np.mean(r[:, 8] ** 2) / np.mean(w**2)))  # noqa: E731
    print(f"\nstd(dv_z) / (1 - z) per sample: authors' data {std(theirs):.3e}, simulator {std(ours):.3e} m/s")
    assert std(ours) == pytest.approx(0.05 * TS, rel=0.05)
    assert std(theirs) == pytest.approx(std(ours), rel=0.2)  # measured 4.6e-4 vs 5.0e-4
    for r in (theirs, ours):
        assert np.polyfit(r[:, 8], r[:, 2], 1)[0] == pytest.approx(TS / 2, rel=0.02)


# ---------------------------------------------------------------------------------- (k) the pipeline
@pytest.mark.slow
@pytest.mark.parametrize("system,data,dictionary",
                         [("quadrotor", "quadrotor_box", "quadrotor47"),
                          ("quadrotor_ground_effect", "quadrotor_ground", "quadrotor51")])
def test_pipeline_trains_quadrotor(tmp_path, system, data, dictionary):
    """train.py's path at a tiny size (the bound's flow-gain estimate, autograd through the 16-state
    simulator, costs ~8 s per predicted step on a 2-core CPU: horizon=100 takes ~25 min)."""
    from _helpers import small_cfg

    from kcbf import load_controller, pipeline

    cfg = small_cfg(f"system={system}", "backup=hover_pd", f"data={data}", f"dictionary={dictionary}",
                    "bound.symmetry=translation_xy", "horizon=4", "data.n_trajectories=60",
                    "data.n_samples=12", "edmd.ridge=1.0")
    metrics = pipeline.train(cfg, tmp_path)
    assert metrics["bound_coverage"] == 1.0 and metrics["dictionary_size"] == int(dictionary[-2:])
    assert metrics["val_err_K_mean_m"] < 0.01
    ctrl = load_controller(tmp_path / "controller.pt", system="quadrotor")
    assert ctrl.system.ground_effect == (system == "quadrotor_ground_effect")
