"""Dictionaries phi: exact Jacobians, numpy fast path, selector, the paper's order, certified Lipschitz
bound."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.io
import torch
from _helpers import F, lift

from kcbf.dictionaries import PolyTrigDictionary, dubins_dictionary, monomial_dictionary

F64 = torch.float64
# operating boxes: the Dubins data region (v of both signs) and a generic one with an angle in [-pi, pi]
DUBINS_BOX = ([-1.6, -1.0, -0.15, 0.0], [1.6, 1.0, 0.15, 2 * math.pi])
MONO_BOX = ([-1.6, -1.0, -0.15, -math.pi], [1.6, 1.0, 0.15, math.pi])

CASES = {
    "dubins": (dubins_dictionary, DUBINS_BOX, 21),
    "monomial": (lambda: monomial_dictionary(4, 3, angle_coords=(3,)), MONO_BOX, 41),
}


@pytest.fixture(params=sorted(CASES), scope="module")
def case(request):
    make, box, D = CASES[request.param]
    return make(), box, D


def _box_samples(box, n: int, seed: int) -> torch.Tensor:
    lo, hi = (torch.tensor(b, dtype=F64) for b in box)
    gen = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=F64)


def _with_special_points(x: torch.Tensor) -> torch.Tensor:
    """Add states with exact zeros (0**0 and d/dx x^1 at 0 are the classic traps)."""
    special = torch.tensor(
        [[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 2.0], [0.0, -1.0, 0.1, 0.0], [0.5, 0.5, -0.15, -math.pi / 2]],
        dtype=F64,
    )
    return torch.cat([special, x])


# ---------------------------------------------------------------------------------------- Jacobians
def test_shapes(case):
    d, box, D = case
    x = _box_samples(box, 5, 0)
    assert d.D == D and d.n == 4
    assert d(x).shape == (5, D) and d(x).dtype == F64
    assert d.jacobian(x).shape == (5, D, 4)


def test_jacobian_equals_autograd(case):
    d, box, _ = case
    x = _with_special_points(_box_samples(box, 200, 1))
    J_ad = torch.func.vmap(torch.func.jacrev(lambda xi: d(xi[None])[0]))(x)
    J = d.jacobian(x)
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J, J_ad, rtol=0, atol=1e-12)


def test_jacobian_equals_central_differences(case):
    d, box, _ = case
    x = _with_special_points(_box_samples(box, 200, 2))
    h = 1e-6
    eye = torch.eye(4, dtype=F64)
    fd = torch.stack([(d(x + h * eye[j]) - d(x - h * eye[j])) / (2 * h) for j in range(4)], dim=-1)
    J = d.jacobian(x)
    scale = J.abs().amax(dim=(1, 2), keepdim=True)  # relative to the largest entry of each Jacobian
    rel = ((fd - J).abs() / scale).max()
    assert rel < 1e-6, f"relative FD mismatch {rel:.3e}"


def test_numpy_fast_path_equals_torch(case):
    d, box, _ = case
    x = _with_special_points(_box_samples(box, 300, 3))
    xn = x.numpy()
    np.testing.assert_allclose(d.forward_np(xn), d(x).numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(d.jacobian_np(xn), d.jacobian(x).numpy(), rtol=0, atol=1e-13)


def test_selector_recovers_state_exactly(case):
    d, box, _ = case
    x = _box_samples(box, 100, 4) * 7.3  # also outside the box
    C = d.selector()
    assert C.shape == (4, d.D) and C.dtype == F64
    assert set(C.unique().tolist()) == {0.0, 1.0} and bool((C.sum(1) == 1).all())
    torch.testing.assert_close(d(x) @ C.T, x, rtol=0, atol=0)
    torch.testing.assert_close(
        torch.einsum("nd,bdm->bnm", C, d.jacobian(x)),
        torch.eye(4, dtype=F64).expand(100, 4, 4),
        rtol=0,
        atol=0,
    )


# ------------------------------------------------------------------------------------ SPEC §2 order
def test_dubins_dictionary_order_matches_spec():
    d = dubins_dictionary()
    x = _box_samples(DUBINS_BOX, 50, 5)
    X, Y, v, th = x.unbind(1)
    c, s = torch.cos(th), torch.sin(th)
    expect = [torch.ones_like(v), X, Y, v, th] + [v**p for p in range(2, 6)] + [c, s]
    for p in range(1, 6):
        expect += [v**p * c, v**p * s]
    z = d(x)
    torch.testing.assert_close(z, torch.stack(expect, dim=1), rtol=1e-14, atol=1e-16)
    # a few named entries, by index (0-based)
    torch.testing.assert_close(z[:, 13], v**2 * c, rtol=1e-14, atol=0)
    torch.testing.assert_close(z[:, 20], v**5 * s, rtol=1e-14, atol=0)
    torch.testing.assert_close(z[:, 9], c, rtol=0, atol=0)
    torch.testing.assert_close(z[:, 8], v**5, rtol=1e-14, atol=0)
    assert d.names[13] == "v^2 cos(theta)" and d.names[0] == "1" and d.names[4] == "theta"
    assert d.state_index.tolist() == [1, 2, 3, 4]
    C = d.selector().numpy()
    expect_C = np.hstack([np.zeros((4, 1)), np.eye(4), np.zeros((4, 16))])  # C_x = [0 I4 0]
    np.testing.assert_array_equal(C, expect_C)


def test_dubins_dictionary_matches_authors_selector(ref_dir):
    C_auth = np.asarray(scipy.io.loadmat(ref_dir / "dubin_learned_koopman.mat")["C"], dtype=np.float64)
    np.testing.assert_array_equal(dubins_dictionary().selector().numpy(), C_auth)


def test_monomial_dictionary_content():
    d = monomial_dictionary(4, 3, angle_coords=(3,))
    x = _box_samples(MONO_BOX, 20, 6)
    z = d(x)
    torch.testing.assert_close(z[:, 0], torch.ones(20, dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(z[:, 1:5], x, rtol=0, atol=0)
    # 1 + 4 + (6 + 10 monomials of degree 2, 3 in X, Y, v) + cos, sin + 2 * (3 + 6 of degree 1, 2) = 41
    X, Y, v, th = x.unbind(1)
    feats = {tuple(np.round(col, 12)) for col in z.T.numpy()}
    c, s = torch.cos(th), torch.sin(th)
    expected = (X * Y * v, v**3, X**2, c, s, X * v * c, Y**2 * s)
    for f in expected:
        assert tuple(np.round(f.numpy(), 12)) in feats


# -------------------------------------------------------------------------------- Lipschitz bound
def _spectral(d, x: torch.Tensor) -> torch.Tensor:
    """||J(x)||_2 = sqrt(lambda_max(J^T J)) (a batched 4 x 4 eigenproblem: faster and steadier than SVD)."""
    J = d.jacobian(x)
    return torch.linalg.eigvalsh(J.mT @ J)[:, -1].clamp(min=0).sqrt()


def _projected_gradient_ascent(d, box, starts: int = 20, steps: int = 300, seed: int = 7) -> float:
    lo, hi = (torch.tensor(b, dtype=F64) for b in box)
    x = _box_samples(box, starts, seed).requires_grad_(True)
    step0 = 0.05 * (hi - lo)
    for it in range(steps):
        (grad,) = torch.autograd.grad(_spectral(d, x).sum(), x)
        with torch.no_grad():
            x += step0 * (0.99**it) * torch.sign(grad)
            x.copy_(torch.maximum(torch.minimum(x, hi), lo))
    with torch.no_grad():
        return float(_spectral(d, x).max())


def test_lipschitz_bound_dominates_jacobian_norm(case):
    d, box, _ = case
    L = d.lipschitz_bound(*box)
    assert math.isfinite(L) and L > 0
    rand_max = float(_spectral(d, _box_samples(box, 10_000, 8)).max())
    pga_max = _projected_gradient_ascent(d, box)
    corners = torch.tensor(list(itertools.product(*zip(*box, strict=True))), dtype=F64)
    corner_max = float(_spectral(d, corners).max())
    worst = max(rand_max, pga_max, corner_max)
    assert pga_max >= rand_max - 1e-9  # the search did its job
    assert L >= worst, f"L = {L} < largest ||J||_2 found = {worst}"
    # and is not absurdly loose (a regression guard; measured L / worst = 1.26 and 1.10)
    assert L <= 2.0 * worst


def test_lipschitz_bound_covers_secants(case):
    """||phi(x) - phi(y)|| <= L ||x - y|| on random pairs in the box."""
    d, box, _ = case
    L = d.lipschitz_bound(*box)
    x, y = _box_samples(box, 5000, 9), _box_samples(box, 5000, 10)
    lhs = torch.linalg.vector_norm(d(x) - d(y), dim=1)
    rhs = L * torch.linalg.vector_norm(x - y, dim=1)
    assert bool((lhs <= rhs * (1 + 1e-12)).all())


def test_lipschitz_bound_grows_with_the_box():
    d = dubins_dictionary()
    small = d.lipschitz_bound([0, 0, 0, 0], [1, 1, 0.05, 1])
    big = d.lipschitz_bound([-1, -1, -0.15, 0], [1, 1, 0.15, 2 * math.pi])
    huge = d.lipschitz_bound([-1, -1, -2.0, 0], [1, 1, 2.0, 1])
    assert small <= big < huge
    assert huge >= 5 * 2.0**4  # d(v^5)/dv = 5 v^4 at |v| = 2


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "args",
    [
        ([[0, 0], [1, 0], [0, -1]], ["none"] * 3, [0] * 3),  # negative exponent
        ([[0, 0], [1, 0], [0, 1.5]], ["none"] * 3, [0] * 3),  # non-integer exponent
        ([0, 1], ["none"] * 2, [0] * 2),  # not a (D, n) array
        ([[0, 0], [1, 0], [0, 1]], ["none"] * 2, [0] * 3),  # trig list too short
        ([[0, 0], [1, 0], [0, 1]], ["none"] * 3, [0] * 2),  # trig_coord list too short
        ([[0, 0], [1, 0], [0, 1]], ["none", "none", "tan"], [0] * 3),  # unknown trig kind
        ([[0, 0], [1, 0], [0, 2]], ["none"] * 3, [0] * 3),  # x1 itself missing: C_x not exact
        ([[0, 0], [1, 0], [0, 1]], ["none", "none", "cos"], [0] * 3),  # x1 only inside cos: not the state
    ],
)
def test_polytrig_constructor_rejects_bad_input(args):
    with pytest.raises(ValueError):
        PolyTrigDictionary(*args)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n": 0},
        {"n": 4, "degree": 0},
        {"n": 4, "angle_coords": (4,)},
        {"n": 4, "angle_coords": (-1,)},
    ],
)
def test_monomial_constructor_rejects_bad_input(kwargs):
    with pytest.raises(ValueError):
        monomial_dictionary(**kwargs)


@pytest.mark.parametrize("box", [([0, 0, 1, 0], [1, 1, 0, 1]), ([0, 0, 0], [1, 1, 1]), ([0] * 4, [1] * 5)])
def test_lipschitz_bound_rejects_bad_box(box):
    with pytest.raises(ValueError):
        dubins_dictionary().lipschitz_bound(*box)


def test_factories_build_for_the_system_at_hand():
    from kcbf.systems import DubinsCar, LinearSystem

    car = DubinsCar()
    assert lift(car, {"_target_": F + "handcrafted"}).D == 21
    mono = lift(car, {"_target_": F + "monomial", "degree": 3, "trig_degree": 5})  # angles, polys: auto
    ref = monomial_dictionary(
        4, 3, angle_coords=(3,), poly_coords=(2,), trig_degree=5
    )  # theta; v (X, Y: shifts)
    torch.testing.assert_close(mono.E, ref.E, rtol=0, atol=0)
    full = lift(car, {"_target_": F + "monomial", "degree": 3, "poly_coords": [0, 1, 2], "trig_degree": 2})
    assert full.D == 41
    with pytest.raises(ValueError, match="has no hand-crafted dictionary"):
        lift(LinearSystem(), {"_target_": F + "handcrafted"})
    with pytest.raises(ValueError, match=r"dictionary\.angle_coords: \[1\] are not angle coordinates"):
        lift(LinearSystem(), {"_target_": F + "monomial", "angle_coords": [1]})  # the system declares none
    with pytest.raises(ValueError, match=r"dictionary\.colour: not an option"):
        lift(car, {"_target_": F + "monomial", "colour": "red"})
    with pytest.raises(ValueError, match=r"dictionary\._target_: cannot import"):
        lift(car, {"_target_": F + "wavelets"})


def test_spec_round_trip(case):
    d, box, _ = case
    d2 = PolyTrigDictionary.from_spec(d.spec())
    x = _box_samples(box, 10, 11)
    torch.testing.assert_close(d2(x), d(x), rtol=0, atol=0)
    torch.testing.assert_close(d2.jacobian(x), d.jacobian(x), rtol=0, atol=0)
