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


@pytest.mark.parametrize("method", ["blocks", "direct"])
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


def test_unwrapped_sum_is_no_looser_than_the_interval_product():
    x0 = np.array([[0.1, 0.05], [-0.3, 0.1]])
    kw = dict(coords=(0, 1), components=(0, 1))
    blocks = certify_along_anchor(_step, x0, 0.01, 5, 6, **kw)
    direct = certify_along_anchor(_step, x0, 0.01, 5, 6, method="direct", **kw)
    assert (blocks["slope"] <= direct["slope"] + 1e-12).all()
