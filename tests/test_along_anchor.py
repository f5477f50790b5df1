"""The certified remainder slopes of kcbf/bounds/along_anchor.py against sampled points (issue 15).

A two-state loop with a saturation (clamp) and a sine, anchors just inside the saturation's kink: the
remainder ||Phi_k(x)[C] - Phi_k(x_a)[C] - S_k delta|| of 2,000 hidden points in the boxes must stay below
sum_j slope[k, j] |delta_j| at every k, and the slopes shrunk by 20% must fail somewhere (the kink makes the
mean-value bound nearly attained: the test can fail).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kcbf.bounds.along_anchor import certify_along_anchor

H, GAIN = 0.05, 4.0


def _step(x):
    a, b = x[:, 0], x[:, 1]
    return torch.stack((a + H * torch.clamp(GAIN * a, -1.0, 1.0) + H * b, b - H * torch.sin(a)), dim=1)


def _flow(x, n_inner, K):
    out = [x]
    for _ in range(K):
        for _ in range(n_inner):
            x = _step(x)
        out.append(x)
    return torch.stack(out, dim=1)


def _remainders(res, x0, radius, n_inner, K, seed=0):
    rng = np.random.default_rng(seed)
    B = x0.shape[0]
    ratio = []
    for _ in range(20):
        delta = rng.uniform(-1, 1, (B, 2)) * radius
        delta[: B // 2] = (radius, 0.0)  # straight across the kink
        x = torch.from_numpy(x0 + delta)
        true = _flow(x, n_inner, K).numpy()
        rem = np.linalg.norm(true - res["states"] - np.einsum("bkpc,bc->bkp", res["S"], delta), axis=-1)
        bound = np.einsum("bkc,bc->bk", res["slope"], np.abs(delta))
        ratio.append(rem[:, 1:] / bound[:, 1:])
    return np.concatenate(ratio)


@pytest.mark.parametrize("method", ["blocks", "deferred", "direct"])
def test_slopes_hold_and_are_nearly_attained_at_a_saturation(method):
    rng = np.random.default_rng(1)
    B, n_inner, K, radius = 100, 2, 3, 0.05
    x0 = np.stack((0.25 - rng.uniform(0.0, 0.005, B), rng.uniform(-0.2, 0.2, B)), axis=1)  # kink at a = 0.25
    res = certify_along_anchor(_step, x0, radius, n_inner, K, coords=(0, 1), components=(0, 1), method=method)
    assert np.isfinite(res["slope"]).all() and not res["broken"].any()
    np.testing.assert_allclose(res["states"], _flow(torch.from_numpy(x0), n_inner, K).numpy(), atol=1e-14)
    ratio = _remainders(res, x0, radius, n_inner, K)
    assert 0.8 < ratio.max() <= 1.0 + 1e-9, ratio.max()  # shrunk by 20% (x 0.8), the slopes would be violated
    # the value enclosure holds the hidden points' flow as well
    x = torch.from_numpy(x0 + rng.uniform(-1, 1, (B, 2)) * radius)
    dev = np.abs(_flow(x, n_inner, K).numpy() - res["states"])
    assert (dev <= res["box_radius"] + 1e-12).all()


def test_a_given_linear_part_is_measured_against():
    x0 = np.array([[0.1, 0.0]])
    base = certify_along_anchor(_step, x0, 0.01, 1, 2, coords=(0, 1), components=(0,))
    off = certify_along_anchor(_step, x0, 0.01, 1, 2, coords=(0, 1), components=(0,), S=base["S"] + 0.1)
    b, o = base["slope"][:, 1:], off["slope"][:, 1:]
    assert (o <= b + 0.1 + 1e-12).all() and (o >= 0.1 - b - 1e-12).all() and (o > b).any()


def test_deferred_products_are_the_sum_form_with_one_step_blocks_and_no_tighter_with_longer_ones():
    """method="deferred" multiplies the generators once per block: with blocks of one inner step it is the
    sum form ("blocks") to rounding; with longer blocks its enclosures can only be wider (each block's errors
    wrapped once), here by a few percent to k = 6 and within the direct product's."""
    x0 = np.array([[0.1, 0.05], [-0.3, 0.1], [0.24, -0.1]])
    kw = dict(coords=(0, 1), components=(0, 1))
    exact = certify_along_anchor(_step, x0, 0.02, 4, 6, **kw)
    one = certify_along_anchor(_step, x0, 0.02, 4, 6, method="deferred", block=1, **kw)
    np.testing.assert_allclose(one["slope"], exact["slope"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(one["box_radius"], exact["box_radius"], rtol=1e-12, atol=1e-15)
    direct = certify_along_anchor(_step, x0, 0.02, 4, 6, method="direct", **kw)
    for block in (None, 2, 3):
        d = certify_along_anchor(_step, x0, 0.02, 4, 6, method="deferred", block=block, **kw)
        assert (d["slope"] >= exact["slope"] * (1 - 1e-12)).all()
        assert (d["slope"] <= direct["slope"] * (1 + 1e-12)).all()
        assert d["slope"][:, -1].max() / exact["slope"][:, -1].max() < 1.2
    with pytest.raises(ValueError, match="block"):
        certify_along_anchor(_step, x0, 0.02, 4, 6, method="deferred", block=0, **kw)


def test_unwrapped_sum_is_no_looser_than_the_interval_product():
    x0 = np.array([[0.1, 0.05], [-0.3, 0.1]])
    kw = dict(coords=(0, 1), components=(0, 1))
    blocks = certify_along_anchor(_step, x0, 0.01, 5, 6, **kw)
    direct = certify_along_anchor(_step, x0, 0.01, 5, 6, method="direct", **kw)
    assert (blocks["slope"] <= direct["slope"] + 1e-12).all()


# ---------------------------------------------------------------------------------------- the quadrotor
QUAD_K, QUAD_INNER, QUAD_R = 3, 10, 1e-3  # 3 recorded steps of 10 ms, boxes of +-1 mm (rad, m/s, rad/s) wide


@pytest.fixture(scope="module")
def quad_certified():
    """Two anchors of the landing's closed loop (HoverPD on the ground-effect world's step, Richardson RK4,
    voltage clamps) near the ground, boxes of QUAD_R in all 14 distance coordinates, k = 0..QUAD_K."""
    from kcbf.backup.quadrotor import HoverPD
    from kcbf.systems.quadrotor import Quadrotor

    torch.set_num_threads(1)
    world = Quadrotor(ground_effect=True)
    pol = HoverPD(world, land_altitude=None)
    x0 = np.zeros((2, 16))
    x0[:, 2], x0[:, 8], x0[:, 3:6] = [0.07, 0.3], [-0.2, -0.5], 0.02
    x0[:, 12:16] = world.hover_speed * np.array([[0.95, 0.97, 0.96, 0.94], [1.0, 0.98, 1.01, 0.99]])
    dc, comps = list(range(2, 16)), [0, 1, 2]

    def step(x):
        return world.step(x, pol(x), 1e-3, noise=False)

    res = certify_along_anchor(step, x0, QUAD_R, QUAD_INNER, QUAD_K, dc, comps)
    return world, pol, step, x0, dc, comps, res


def test_quadrotor_slopes_enclose_the_exact_derivative_and_nearly_attain_it(quad_certified):
    """The slopes bound sup over the box of |dPhi_k - S_k| column by column: against the exact derivative of
    the same map at the anchors and at 63 corners of each box (`HoverPD.flow_sensitivity_np`, a numpy
    implementation of the derivative of `Quadrotor.step` apart from the interval one) they hold, and the
    largest ratio exceeds 0.8: shrunk by 20% they would be wrong."""
    _, pol, _, x0, dc, comps, res = quad_certified
    assert np.isfinite(res["slope"]).all() and not res["broken"].any()
    rng = np.random.default_rng(0)
    worst = 0.0
    for b in range(x0.shape[0]):
        X = np.repeat(x0[b : b + 1], 64, axis=0)
        X[1:, dc] += QUAD_R * rng.choice([-1.0, 1.0], (63, len(dc)))
        xs, D = pol.flow_sensitivity_np(X, 1e-3, QUAD_INNER * 1e-3, QUAD_K, scheme="richardson")
        np.testing.assert_allclose(xs[0], res["states"][b], rtol=0, atol=1e-12)  # the same map
        dev = np.linalg.norm(D[:, :, comps][..., dc] - res["S"][b], axis=2)  # (64, K+1, c) column norms
        assert (dev <= res["slope"][b] * (1 + 1e-9) + 1e-15).all()
        worst = max(worst, float((dev[:, 1:] / res["slope"][b, 1:]).max()))
    assert worst > 0.8, worst


def test_quadrotor_remainder_holds_against_an_independent_integrator(quad_certified):
    """Hidden states in the boxes (corners and uniform), their flows and the anchors' by scipy's DOP853 with
    the input held every 1 ms (independent of kcbf's simulator): the first-order remainder stays within
    sum_j slope_kj |delta_j| at every k; the enclosure of Phi_k(B_0) holds them too."""
    from _helpers import dop853_backup

    world, pol, _, x0, dc, comps, res = quad_certified
    rng = np.random.default_rng(3)
    for b in range(x0.shape[0]):
        delta = QUAD_R * rng.uniform(-1, 1, (24, len(dc)))
        delta[:12] = QUAD_R * rng.choice([-1.0, 1.0], (12, len(dc)))  # corners
        X = np.repeat(x0[b : b + 1], 25, axis=0)
        X[1:, dc] += delta
        true = dop853_backup(world, pol, X, QUAD_K, QUAD_INNER * 1e-3, 1e-3)
        lin = np.einsum("kpc,bc->bkp", res["S"][b], delta)
        rem = np.linalg.norm(true[1:, :, comps] - true[:1, :, comps] - lin, axis=-1)  # (24, K+1)
        bound = np.abs(delta) @ res["slope"][b].T
        assert (rem <= bound + 1e-10).all(), float((rem - bound).max())
        assert (np.abs(true[1:] - res["states"][b]) <= res["box_radius"][b] + 1e-9).all()
