"""Certified Lipschitz constants of the learned lifts: interval arithmetic against sampling, the bisection
certificate against a closed form, LipSDP against a closed form, the product bound and sampling (float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kcbf.dictionaries import NeuralDictionary
from kcbf.dictionaries import interval as iv
from kcbf.dictionaries.lipsdp import _matrix, lipsdp_bound, verify

F64 = torch.float64


# ---- interval arithmetic --------------------------------------------------------------------------------
@pytest.mark.parametrize("fn", ["cos", "sin", "tanh"])
def test_interval_functions_enclose_every_sampled_value_and_are_tight(fn):
    rng = np.random.default_rng(0)
    lo = torch.from_numpy(rng.uniform(-8, 8, 500))
    hi = lo + torch.from_numpy(rng.uniform(0, 4, 500) ** 2)
    x = iv.Interval.from_bounds(lo, hi)
    if fn == "tanh":
        out, slope = iv.tanh_with_slope(x)
    else:
        out = getattr(iv, fn)(x)
    s = torch.linspace(0, 1, 2001, dtype=F64)[:, None]
    pts = lo[None] + s * (hi - lo)[None]
    vals = getattr(torch, fn)(pts)
    assert (vals >= out.lo - 1e-12).all() and (vals <= out.hi + 1e-12).all()
    # tight: the sampled range reaches the enclosure's ends to within the sampling step
    assert torch.allclose(vals.min(0).values, out.lo, atol=1e-5)
    assert torch.allclose(vals.max(0).values, out.hi, atol=1e-5)
    if fn == "tanh":
        d = 1 - torch.tanh(pts) ** 2
        assert (d >= slope.lo - 1e-12).all() and (d <= slope.hi + 1e-12).all()
        assert torch.allclose(d.max(0).values, slope.hi, atol=1e-5)


def test_interval_products_and_linear_maps_enclose_samples():
    rng = np.random.default_rng(1)
    a = iv.Interval(torch.from_numpy(rng.normal(size=(50, 3))), torch.from_numpy(rng.uniform(0, 1, (50, 3))))
    b = iv.Interval(torch.from_numpy(rng.normal(size=(50, 3))), torch.from_numpy(rng.uniform(0, 1, (50, 3))))
    W = torch.from_numpy(rng.normal(size=(4, 3)))
    prod, lin = a * b, iv.linear(a, W)
    for _ in range(200):
        pa = a.mid + a.rad * torch.from_numpy(rng.uniform(-1, 1, (50, 3)))
        pb = b.mid + b.rad * torch.from_numpy(rng.uniform(-1, 1, (50, 3)))
        assert ((pa * pb - prod.mid).abs() <= prod.rad + 1e-12).all()
        assert ((pa @ W.T - lin.mid).abs() <= lin.rad + 1e-12).all()


def test_bisection_certifies_a_closed_form_sup_norm():
    """J(x) = diag(cos x1, 2 sin x2) on [0, 1] x [0, 1]: sup ||J||_2 = max(1, 2 sin 1) = 1.683 exactly."""

    def point(x):
        return torch.diag_embed(torch.stack((torch.cos(x[:, 0]), 2 * torch.sin(x[:, 1])), dim=1))

    def enclosure(a, b):
        c = iv.cos(iv.Interval.from_bounds(a[:, 0], b[:, 0]))
        s = iv.sin(iv.Interval.from_bounds(a[:, 1], b[:, 1]))
        mid = torch.diag_embed(torch.stack((c.mid, 2 * s.mid), dim=1))
        rad = torch.diag_embed(torch.stack((c.rad, 2 * s.rad), dim=1))
        return iv.Interval(mid, rad)

    exact = 2 * math.sin(1.0)
    res = iv.certify_sup_norm(point, enclosure, torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64), tol=1e-3)
    assert res["converged"]
    assert exact <= res["upper"] <= exact * (1 + 1.1e-3)
    assert res["lower"] <= exact + 1e-12


# ---- LipSDP ---------------------------------------------------------------------------------------------
def _mlp(rng, sizes):
    return [rng.normal(size=(sizes[i + 1], sizes[i])) / math.sqrt(sizes[i]) for i in range(len(sizes) - 1)]


def _sampled_lipschitz(Ws, rng, n=4000):
    """Largest Jacobian norm of W_L tanh(... tanh(W_0 u)) at random u (a lower bound of the constant)."""
    best = 0.0
    for u in rng.normal(size=(n, Ws[0].shape[1])) * 0.5:
        J, h = np.eye(Ws[0].shape[1]), u
        for W in Ws[:-1]:
            a = W @ h
            J = (1 - np.tanh(a) ** 2)[:, None] * (W @ J)
            h = np.tanh(a)
        best = max(best, np.linalg.norm(Ws[-1] @ J, 2))
    return best


def test_lipsdp_is_exact_for_a_single_neuron():
    """N(u) = w2 tanh(w1 . u): L = |w2| ||w1|| (slope 1 at 0), which LipSDP attains."""
    w1, w2 = np.array([[0.3, -1.2, 0.5]]), np.array([[2.0]])
    L = lipsdp_bound([w1, w2])
    exact = 2.0 * np.linalg.norm(w1)
    assert exact <= L <= exact * (1 + 1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lipsdp_lies_between_sampling_and_the_product_bound(seed):
    rng = np.random.default_rng(seed)
    Ws = _mlp(rng, [6, 16, 16, 5])
    L = lipsdp_bound(Ws)
    product = float(np.prod([np.linalg.norm(W, 2) for W in Ws]))
    assert L is not None
    assert _sampled_lipschitz(Ws, rng) <= L <= product * (1 + 1e-6)


def test_lipsdp_verification_is_independent_of_the_solver():
    """verify(t) is the smallest rho with M(rho, diag t) <= 0: M(rho) is negative semidefinite, M(rho - d)
    is not; multipliers t = 0 do not verify."""
    rng = np.random.default_rng(3)
    Ws = _mlp(rng, [4, 8, 3])
    t = rng.uniform(0.5, 2.0, 8)
    rho = verify(Ws, t)
    assert rho is not None
    P = np.zeros((12, 12))
    P[:4, :4] = np.eye(4)
    M = _matrix(Ws, t)
    assert np.linalg.eigvalsh(M - rho * P).max() <= 1e-9
    assert np.linalg.eigvalsh(M - 0.999 * rho * P).max() > 0
    assert verify(Ws, np.zeros(8)) is None


def test_neural_dictionary_certificate_uses_lipsdp_for_a_plain_lift_and_dominates_sampling():
    torch.manual_seed(0)
    lo, hi = -np.ones(5), np.ones(5)
    d = NeuralDictionary(5, 24, 2, 6, "tanh", lo=lo, hi=hi, seed=0)
    with torch.no_grad():
        for lin in d.net.layers:
            lin.weight.mul_(3.0)  # a network far from the identity, so the bounds differ
    cert = d.lipschitz_certificate(max_cells=200)
    assert cert["L_sdp"] < cert["L_product"] and cert["L"] == min(cert["L_sdp"], cert["L_product"], cert["L"])
    x = torch.from_numpy(np.random.default_rng(0).uniform(lo, hi, (5000, 5)))
    with torch.no_grad():
        J = d.jacobian(x)
    assert float(torch.linalg.matrix_norm(J, ord=2).max()) <= cert["L"]
