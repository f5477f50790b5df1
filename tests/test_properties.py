"""Property-based bad-input tests (hypothesis): every generated input ends in a clear ValueError or a finite
result; a filter never returns a non-finite input and flags every fallback."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _helpers import train_small
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from kcbf import load_controller
from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter

SETTINGS = settings(
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def ctrl(tmp_path_factory):
    path, _ = train_small(tmp_path_factory.mktemp("prop"))
    return load_controller(path)


@pytest.fixture(scope="module")
def filt(ctrl):
    return RobustCBFFilter(ctrl, [CircleObstacle(0.5, 0.0, 0.05)], alpha=2.0)


special = st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e-320, 0.0])
value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    special,
    st.floats(-1e6, 1e6),
    st.floats(-0.2, 0.2),
)
state = st.lists(value, min_size=4, max_size=4)
shapes = st.sampled_from([(4,), (1, 3), (1, 5), (2, 2, 4), (0, 4), (3, 4), (1, 4)])


def _check_result(out_ok: bool, e=None):
    assert out_ok


@SETTINGS
@given(vals=state, fn=st.sampled_from(["predict", "error_bound"]))
def test_predict_and_bound_on_arbitrary_states(ctrl, vals, fn):
    x = torch.tensor([vals], dtype=torch.float64)
    finite = bool(torch.isfinite(x).all())
    try:
        out = getattr(ctrl, fn)(x)
    except ValueError as exc:
        assert not finite and "NaN or inf" in str(exc)
        return
    assert finite, "a non-finite state must be rejected"
    if fn == "error_bound":
        e = out
        assert e.shape == (1, ctrl.K + 1)
        assert not torch.isnan(e).any()  # finite, or +inf outside the certified region: never NaN
        if abs(vals[2]) > ctrl.system.v_max:
            assert torch.isinf(e[0, 1:]).all()
    else:
        xs, Q = out
        assert xs.shape == (1, ctrl.K + 1, 4) and Q.shape == (1, ctrl.K + 1, 4, 4)


@SETTINGS
@given(shape=shapes, dtype=st.sampled_from([torch.float64, torch.float32, torch.int64]))
def test_wrong_shapes_and_dtypes(ctrl, shape, dtype):
    x = torch.zeros(shape, dtype=dtype)
    good = dtype == torch.float64 and len(shape) == 2 and shape[1] == 4 and shape[0] > 0
    if good:
        assert ctrl.error_bound(x).shape == (shape[0], ctrl.K + 1)
    else:
        with pytest.raises(ValueError, match="x:"):
            ctrl.predict(x)


@SETTINGS
@given(vals=state, u=st.lists(value, min_size=2, max_size=2))
# found by hypothesis (2026-12-21): a finite state near the float limit predicts a speed of 1e302, whose
# square overflowed with OverflowError in the one-state barrier's Python floats instead of giving inf
@example(vals=[8.988465674311579e+307, 8.98846567431158e+307, 0.0, 0.0], u=[0.0, 0.0])
def test_filter_never_returns_nonfinite(filt, ctrl, vals, u):
    x = np.array(vals, dtype=np.float64)
    u0 = np.array(u, dtype=np.float64)
    try:
        out, info = filt(x, u0)
    except ValueError as exc:
        assert not (np.isfinite(x).all() and np.isfinite(u0).all())
        assert "NaN or inf" in str(exc)
        return
    assert np.isfinite(x).all() and np.isfinite(u0).all()
    assert out.shape == (2,) and np.all(np.isfinite(out))
    lo, hi = ctrl.system.u_min.numpy(), ctrl.system.u_max.numpy()
    assert np.all(out >= lo - 1e-9) and np.all(out <= hi + 1e-9)
    if info.fallback:
        ub = ctrl.backup(torch.tensor(x)[None])[0].numpy()
        np.testing.assert_allclose(out, np.clip(ub, lo, hi))
        assert info.reason
    if abs(x[2]) > ctrl.system.v_max:
        assert info.fallback and not info.in_region
