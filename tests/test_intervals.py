"""The interval arithmetic of kcbf/bounds/intervals.py against sampled evaluation, and the interval
certifier's refusals (issue 15).

Every supported operation: on 40 random input boxes (float64), 64 points per box (its corners among them),
the exact torch value of each point must lie in the output enclosure, and its derivative (torch.func.jacrev)
in the derivative enclosure, to 1e-12 relative; for the discontinuous operations (sign, comparisons with
where) in one of the output rows `evaluate` gives for that box, the derivative only where no jump is flagged.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from _helpers import small_cfg

from kcbf import pipeline
from kcbf.backup import LinearFeedback
from kcbf.bounds.build import build_error_bound
from kcbf.bounds.intervals import Interval, UnsupportedOperation, evaluate, interval_matmul, seed_box
from kcbf.bounds.smooth import NotCertifiable, certify_smooth_loop
from kcbf.data import collect_backup_data
from kcbf.pipeline.checks import check_config
from kcbf.systems import LinearSystem

B, S, RTOL = 40, 64, 1e-12
M = torch.tensor([[0.5, -1.0, 2.0], [0.0, 1.5, -0.25]], dtype=torch.float64)  # a constant (2, 3)


def _boxes(n: int, seed: int, lo: float, hi: float, width: float):
    rng = np.random.default_rng(seed)
    a = rng.uniform(lo, hi, (B, n))
    w = rng.uniform(0, width, (B, n)) * (rng.random((B, n)) < 0.9)  # some degenerate sides
    return torch.from_numpy(a), torch.from_numpy(np.minimum(a + w, hi))


def _points(lo: torch.Tensor, hi: torch.Tensor, seed: int) -> torch.Tensor:
    """(B, S, n) points of each box, its two extreme corners first."""
    t = torch.from_numpy(np.random.default_rng(seed).random((B, S, lo.shape[1])))
    t[:, 0], t[:, 1] = 0.0, 1.0
    return lo[:, None] + (hi - lo)[:, None] * t


OPS = {  # name: (fn of (B, n) rows -> (B, m), n, (lo, hi, width) of the boxes)
    "add, sub, neg": (lambda x: torch.stack((x[:, 0] + x[:, 1], x[:, 0] - 2.5, -x[:, 1], 1.0 - x[:, 0]), 1),
                      2, (-2, 2, 1)),
    "add with alpha": (lambda x: torch.stack((torch.add(x[:, 0], x[:, 1], alpha=-1.5),
                                              torch.add(x[:, 0], x[:, 1]),
                                              torch.add(x[:, 1], 2.0, alpha=0.25)), 1),
                       2, (-2, 2, 1)),
    "mul, div": (lambda x: torch.stack((x[:, 0] * x[:, 1], x[:, 0] / x[:, 1], 3.0 / x[:, 1], x[:, 0] * -0.5,
                                        x[:, 0] / 4.0), 1), 2, (0.2, 3, 1)),
    "mul of signed": (lambda x: torch.stack((x[:, 0] * x[:, 1], x[:, 0] * x[:, 0]), 1), 2, (-2, 2, 2)),
    "sin, cos": (lambda x: torch.stack((torch.sin(x[:, 0]), torch.cos(x[:, 0]), x[:, 1].sin(),
                                        x[:, 1].cos()), 1), 2, (-7, 7, 4)),
    "exp, tanh": (lambda x: torch.stack((torch.exp(x[:, 0]), torch.tanh(x[:, 0])), 1), 1, (-3, 3, 2)),
    "sqrt, pow": (lambda x: torch.stack((torch.sqrt(x[:, 0]), x[:, 0] ** 0.5, x[:, 0] ** 3, x[:, 0] ** -2,
                                         torch.pow(x[:, 0], 2)), 1), 1, (0.1, 3, 1)),
    "even pow across 0": (lambda x: torch.stack((x[:, 0] ** 2, x[:, 0] ** 3, x[:, 0] ** 4), 1), 1,
                          (-2, 2, 2)),
    "abs": (lambda x: torch.stack((x[:, 0].abs(), torch.abs(x[:, 1])), 1), 2, (-1, 1, 1)),
    "clamp, clip": (lambda x: torch.stack((x[:, 0].clamp(-0.3, 0.4), torch.clamp(x[:, 1], min=0.0),
                                           torch.clip(x[:, 0], max=0.1)), 1), 2, (-1, 1, 1)),
    "maximum, minimum": (lambda x: torch.stack((torch.maximum(x[:, 0], x[:, 1]),
                                                torch.minimum(x[:, 0], 0.2 + 0 * x[:, 1])), 1),
                         2, (-1, 1, 1)),
    "stack, cat, index, unbind": (lambda x: torch.cat((x[:, 1:], x[:, :1], torch.stack(x.unbind(1)[::-1], 1),
                                                       x[:, None, 0]), 1), 3, (-1, 1, 1)),
    "einsum, matmul, sum": (lambda x: torch.cat((x @ M.T, torch.einsum("ij,bj->bi", M, x),
                                                 (x * x).sum(1, keepdim=True)), 1), 3, (-1, 1, 0.5)),
    "sign": (lambda x: torch.stack((torch.sign(x[:, 0]), x[:, 1].sign() * x[:, 0]), 1), 2, (-1, 1, 0.5)),
    "where with comparisons": (lambda x: torch.stack((
        torch.where(x[:, 0] < 0.1, x[:, 0] ** 2, 2 - x[:, 0]),
        torch.where(x[:, 1].abs() <= 0.3, torch.zeros_like(x[:, 1]), 1 / x[:, 1]),
        torch.where((x[:, 0] > 0) & (x[:, 1] >= -0.5), x[:, 1], x[:, 0])), 1), 2, (-1, 1, 0.6)),
}


@pytest.mark.parametrize("name, split", [(name, False) for name in OPS] +
                         [("clamp, clip", True), ("maximum, minimum", True)])
def test_enclosure_of_every_supported_operation(name, split):
    fn, n, (a, b, width) = OPS[name]
    lo, hi = _boxes(n, list(OPS).index(name), a, b, width)
    seed = torch.eye(n, dtype=torch.float64).expand(B, n, n)
    out, owner, jumps = evaluate(fn, Interval(lo, hi, seed, seed), split_kinks=split)
    pts = _points(lo, hi, 1)
    with torch.no_grad():
        val = fn(pts.reshape(-1, n)).reshape(B, S, -1)  # (B, S, m)
    jac = torch.func.vmap(torch.func.jacrev(lambda p: fn(p[None])[0]))(pts.reshape(-1, n))
    jac = jac.reshape(B, S, -1, n)

    def inside(v, lo_, hi_):  # v (S, ...), lo_ and hi_ (...) -> (S,)
        tol = RTOL * (1 + v.abs())
        return ((v >= lo_ - tol) & (v <= hi_ + tol)).reshape(v.shape[0], -1).all(-1)

    # at a tie of maximum / minimum torch's autograd gives the average of both sides, not a derivative; split
    # branches hold each side's (along any segment the derivative is a branch's almost everywhere)
    tie = (jac == 0.5).flatten(2).any(-1) if split else torch.zeros(B, S, dtype=torch.bool)
    covered = torch.zeros(B, S, dtype=torch.bool)
    for r in range(out.shape[0]):
        b_ = owner[r]
        ok = inside(val[b_], out.lo[r], out.hi[r])
        if not jumps[r]:
            ok &= inside(jac[b_], out.dlo[r], out.dhi[r]) | tie[b_]
        covered[b_] |= ok
    assert covered.all(), f"{name}: {(~covered).sum().item()} sampled points outside the enclosure"
    if name not in ("sign", "where with comparisons"):
        assert not jumps.any() and (out.shape[0] > B if split else out.shape[0] == B)  # kinks do not jump


def test_sign_and_where_split_into_the_branches_that_occur():
    """A box across a comparison's threshold gives one output row per branch, contracted to it: the row
    where x >= 0.5 is taken has x in [0.5, 1] (not the hull, which would hold both formulas' values)."""
    x = Interval(torch.tensor([[0.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64))
    out, owner, jumps = evaluate(lambda z: torch.where(z < 0.5, torch.zeros_like(z), z), x)
    rows = sorted((float(out.lo[r, 0]), float(out.hi[r, 0])) for r in range(out.shape[0]))
    assert rows == [(0.0, 0.0), (0.5, 1.0)] and jumps.all() and (owner == 0).all()


def test_split_kinks_keep_each_branch_derivative():
    """clamp(x, 0, 1) on [-0.5, 0.5]: hull, one row with derivative [0, 1]; split, two rows (x <= 0: value 0,
    derivative 0; x >= 0: value [0, 0.5], derivative 1), neither flagged as a jump."""
    one = torch.ones(1, 1, 1, dtype=torch.float64)
    x = Interval(torch.tensor([[-0.5]], dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64),
                 one, one)
    out, _, jumps = evaluate(lambda z: z.clamp(0.0, 1.0), x)
    assert out.shape[0] == 1 and (float(out.dlo), float(out.dhi)) == (0.0, 1.0)
    out, _, jumps = evaluate(lambda z: z.clamp(0.0, 1.0), x, split_kinks=True)
    rows = sorted((float(out.lo[r]), float(out.hi[r]), float(out.dlo[r]), float(out.dhi[r]))
                  for r in range(2))
    assert rows == [(0.0, 0.0, 0.0, 0.0), (0.0, 0.5, 1.0, 1.0)] and not jumps.any()


def test_split_kinks_tighten_a_saturating_loop_soundly():
    """The saturating linear loop of tests/test_certificates.py on 64 cells, K = 4: split gains cover the
    exact sensitivities (jacrev of the rollout at 2,000 states) and are below the hull ones."""
    from kcbf.backup.base import rollout_unchecked

    system = LinearSystem(F=((0.0, 1.0), (-1.0, -0.5)), G=((0.0,), (1.0,)), u_max=0.3)
    policy = LinearFeedback(system, gain=[[1.0, 1.0]])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    G = {k: certify_smooth_loop(policy, 0.02, 5, 4, (0, 1), (0, 1), lo, hi, cells=64, kinks=k)[0]
         for k in ("hull", "split")}
    x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (2000, 2)))
    flow = torch.func.jacrev(lambda z: rollout_unchecked(system, policy, z[None], 0.02, 0.1, 5)[0])
    sampled = torch.linalg.vector_norm(torch.func.vmap(flow)(x), dim=2).amax(0).numpy()
    assert (G["split"] >= sampled - 1e-12).all() and (G["split"] <= G["hull"] + 1e-12).all()


def test_seed_box_differentiates_along_the_given_coordinates():
    """`seed_box` (both certifiers' start): the identity in all coordinates or in `coords` only, so a linear
    map's enclosed Jacobian is its matrix, or those columns of it."""
    lo, hi = _boxes(3, 0, -1, 1, 0.5)
    full, part = seed_box(lo, hi), seed_box(lo, hi, (2, 0))
    assert torch.equal(full.lo, lo) and torch.equal(full.hi, hi)
    assert torch.equal(full.dlo, torch.eye(3, dtype=torch.float64).expand(B, 3, 3)) and full.dhi is full.dlo
    assert part.dlo.shape == (B, 3, 2) and torch.equal(part.dlo, part.dhi) and part.dhi is not part.dlo
    for x, cols in ((full, [0, 1, 2]), (part, [2, 0])):
        y = evaluate(lambda z: z @ M.T, x)[0]
        assert torch.equal(y.dlo, M[:, cols].expand(B, 2, len(cols))) and torch.equal(y.dhi, y.dlo)


def test_unsupported_operations_are_named():
    x = Interval(torch.zeros(3, 2, dtype=torch.float64), torch.ones(3, 2, dtype=torch.float64))
    with pytest.raises(UnsupportedOperation, match=r"torch\.erf is not supported"):
        torch.erf(x)
    with pytest.raises(UnsupportedOperation, match="Python control flow"):
        bool(x[0, 0])
    with pytest.raises(UnsupportedOperation, match="undetermined on the intervals, outside"):
        x[:, 0] > 0.5  # noqa: B015 - the comparison itself raises
    with pytest.raises(UnsupportedOperation, match="sqrt of an interval reaching below 0"):
        (x - 0.5).sqrt()
    with pytest.raises(UnsupportedOperation, match="non-number alpha"):
        torch.add(x, x, alpha=torch.tensor(2.0))


class _ErfFeedback(LinearFeedback):
    """A smooth saturation the interval arithmetic does not know (torch.erf), declaring nothing."""

    name = "erf_feedback"
    clipped_affine_feedback = None

    def __call__(self, x):
        return 0.5 * torch.erf(-(x[:, :1] + x[:, 1:2]))


def test_an_unsupported_operation_gives_pac_under_auto_and_an_error_under_certified(caplog):
    system = LinearSystem(u_max=1.0)
    policy = _ErfFeedback(system, gain=[[1.0, 1.0]])
    data = collect_backup_data(system, policy, [-1, -1], [1, 1], 20, 18, 0.1, 0.02, seed=0, progress=False)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", "horizon=8",
                    "bound.gains=certified", "bound.certifier=interval")
    refused = r"bound\.gains=certified: .*interval certifier does not apply .*erf"
    with pytest.raises(ValueError, match=refused):
        pipeline.fit_controller(cfg, system, policy, data)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", "horizon=8",
                    "bound.pac.pilot=20")
    with caplog.at_level(logging.WARNING, logger="kcbf.bounds.build"):
        assert pipeline.fit_controller(cfg, system, policy, data).bound.kind == "pac"
    assert "torch.erf is not supported" in caplog.text and "pac gains instead" in caplog.text


class _TanhFeedback(_ErfFeedback):
    """A smooth saturation, declaring nothing."""

    name = "tanh_feedback"

    def __call__(self, x):
        return 0.5 * torch.tanh(-(x[:, :1] + x[:, 1:2]))


def test_auto_certifies_a_smooth_loop_by_intervals():
    """tanh saturation: neither a flow_gain nor a clipped affine feedback, so auto reaches the interval
    certifier, and the checkpoint's assumptions say which step map it certified."""
    system = LinearSystem(u_max=1.0)
    policy = _TanhFeedback(system, gain=[[1.0, 1.0]])
    data = collect_backup_data(system, policy, [-1, -1], [1, 1], 20, 10, 0.1, 0.02, seed=0, progress=False)
    cfg = small_cfg("dictionary=monomial", "dictionary.angle_coords=[]", "bound.prop2=false", "horizon=8",
                    "bound.interval.cells=256")
    bound = pipeline.fit_controller(cfg, system, policy, data).bound
    a = bound.assumptions
    assert bound.kind == "certified" and a["source"].startswith("interval certifier")
    assert a["inner_step"].startswith("LinearSystem.step with dt = ts = 0.02 s") and a["cells"] == 256
    assert bound.region_box is not None and "rounding" in a


def test_a_smooth_nonlinear_loop_is_certified_without_declarations():
    """The tanh loop's interval gains cover its exact sensitivities (jacrev of the rollout) at 300 states,
    within 1.2 x."""
    system = LinearSystem(u_max=1.0)
    policy = _TanhFeedback(system, gain=[[1.0, 1.0]])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    G, jump, summary = certify_smooth_loop(policy, 0.02, 5, 8, (0, 1), (0, 1), lo, hi, cells=256)
    assert np.isfinite(G).all() and (jump == 0).all() and summary["broken_cells_at_K"] == 0
    x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (300, 2)))
    from kcbf.backup.base import rollout_unchecked

    flow = torch.func.jacrev(lambda z: rollout_unchecked(system, policy, z[None], 0.02, 0.1, 9)[0])
    J = torch.func.vmap(flow)(x)
    sampled = torch.linalg.vector_norm(J, dim=2).amax(0).numpy()  # (K+1, 2): columns d/dx_j
    assert (G >= sampled - 1e-12).all() and (G <= 1.2 * sampled + 1e-12).all()


def test_bad_keys_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"bound\.certifier: must be one of auto, policy, pwa, interval"):
        check_config(small_cfg("bound.certifier=proof"))
    with pytest.raises(ValueError, match=r"bound\.interval\.cellz: unknown option"):
        check_config(small_cfg("+bound.interval.cellz=3"))
    with pytest.raises(ValueError, match=r"bound\.interval\.cells: must be an integer >= 1"):
        check_config(small_cfg("bound.interval.cells=0"))
    with pytest.raises(ValueError, match=r"bound\.interval\.rho"):
        check_config(small_cfg("bound.interval.rho=-1"))
    with pytest.raises(ValueError, match=r"bound\.interval\.kinks: must be hull or split"):
        check_config(small_cfg("bound.interval.kinks=cut"))


def test_the_certifier_refuses_what_it_cannot_treat():
    system = LinearSystem(u_max=1.0)
    policy = LinearFeedback(system, gain=[[1.0, 1.0]])
    inf = np.full(2, math.inf)
    with pytest.raises(NotCertifiable, match="not finite on the distance coordinates"):
        certify_smooth_loop(policy, 0.02, 5, 4, (0, 1), (0, 1), -inf, inf)
    data = collect_backup_data(system, policy, [-1, -1], [1, 1], 10, 6, 0.1, 0.02, seed=0, progress=False)
    with pytest.raises(ValueError, match=r"bound\.certifier: must be one of"):
        build_error_bound(None, data, policy, system.symmetry(), 0.02, certifier="proof")


def test_interval_matmul_encloses_every_product_and_is_tight_for_points():
    """Random interval matrices: products of matrices drawn from the boxes lie inside; point boxes give the
    product itself; shrunk by 20% about its centre the enclosure misses some sampled product."""
    g = torch.Generator().manual_seed(0)
    alo = torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    ahi = alo + torch.rand(5, 3, 3, generator=g, dtype=torch.float64)
    blo = torch.randn(5, 3, 2, generator=g, dtype=torch.float64)
    bhi = blo + torch.rand(5, 3, 2, generator=g, dtype=torch.float64)
    lo, hi = interval_matmul(alo, ahi, blo, bhi)
    corners = []
    for _ in range(4000):
        ta = torch.randint(0, 2, alo.shape, generator=g).to(torch.float64)
        tb = torch.randint(0, 2, blo.shape, generator=g).to(torch.float64)
        corners.append((alo + ta * (ahi - alo)) @ (blo + tb * (bhi - blo)))
    P = torch.stack(corners)
    assert bool((P >= lo - 1e-12).all() and (P <= hi + 1e-12).all())
    mid, rad = (lo + hi) / 2, (hi - lo) / 2
    assert bool(((P < mid - 0.8 * rad) | (P > mid + 0.8 * rad)).any())
    plo, phi = interval_matmul(alo, alo, blo, blo)
    torch.testing.assert_close(plo, alo @ blo, rtol=0, atol=1e-14)
    torch.testing.assert_close(phi, alo @ blo, rtol=0, atol=1e-14)
