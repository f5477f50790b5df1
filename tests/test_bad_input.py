"""Bad input into the public contract raises ValueError naming the problem; far states get large bounds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kcbf import load_controller


@pytest.fixture(scope="module")
def ctrl(small_dubins_checkpoint):
    return load_controller(small_dubins_checkpoint)


GOOD = torch.tensor([[0.0, 0.0, 0.1, 0.0]], dtype=torch.float64)


@pytest.mark.parametrize(
    "x,match",
    [
        (torch.tensor([[0.0, 0.0, float("nan"), 0.0]], dtype=torch.float64), "NaN or inf"),
        (torch.tensor([[0.0, float("inf"), 0.1, 0.0]], dtype=torch.float64), "NaN or inf"),
        (torch.zeros(4, dtype=torch.float64), r"shape \(B, 4\)"),
        (torch.zeros(2, 3, dtype=torch.float64), r"shape \(B, 4\)"),
        (torch.zeros(1, 4, dtype=torch.float32), "float64"),
        (np.zeros((1, 4), dtype=np.float32), "float64"),
        ([[0.0, 0.0, 0.1, 0.0]], "torch.Tensor"),
        (torch.zeros(0, 4, dtype=torch.float64), "empty"),
    ],
)
@pytest.mark.parametrize("fn", ["predict", "error_bound"])
def test_bad_states_raise(ctrl, x, match, fn):
    with pytest.raises(ValueError, match=match):
        getattr(ctrl, fn)(x)


def test_numpy_float64_accepted(ctrl):
    xs, _ = ctrl.predict(GOOD.numpy())
    torch.testing.assert_close(xs, ctrl.predict(GOOD)[0])


def test_far_states_get_large_or_infinite_bounds(ctrl):
    near = ctrl.predict_with_bound(GOOD)
    # outside the certified speed range: infinite, flagged
    _, _, e, info = ctrl.predict_with_bound(torch.tensor([[0.0, 0.0, 0.4, 0.0]], dtype=torch.float64))
    assert torch.isinf(e[0, 1:]).all() and not bool(info["in_region"][0])
    # far in X, Y, theta: the flow is SE(2)-equivariant, so the bound stays valid and small (that is sound)
    _, _, e_far, info_far = ctrl.predict_with_bound(
        torch.tensor([[40.0, -30.0, 0.1, 17.0]], dtype=torch.float64)
    )
    assert torch.isfinite(e_far).all() and bool(info_far["in_region"][0])
    assert float(e_far[0, -1]) < 10 * float(near[2][0, -1]) + 1e-3


def test_simulators_and_collection_validate_input():
    from kcbf.backup import BrakeAndTurn
    from kcbf.backup.base import rollout
    from kcbf.data import collect_backup_data
    from kcbf.sim.closed_loop import run_episode
    from kcbf.systems import DubinsCar

    s = DubinsCar()
    p = BrakeAndTurn(s)
    with pytest.raises(ValueError, match="x0"):
        rollout(s, p, torch.zeros(2, 3, dtype=torch.float64), 0.02, 0.1, 5)
    with pytest.raises(ValueError, match="x0: contains NaN"):
        rollout(s, p, torch.full((1, 4), float("nan"), dtype=torch.float64), 0.02, 0.1, 5)
    with pytest.raises(ValueError, match="integer multiple"):
        rollout(s, p, torch.zeros(1, 4, dtype=torch.float64), 0.03, 0.1, 5)
    with pytest.raises(ValueError, match="scenario.start: contains NaN"):
        run_episode(s, np.array([0.0, np.nan, 0.0, 0.0]), lambda x, t: np.zeros(2))
    with pytest.raises(ValueError, match="data.omega: hi < lo"):
        collect_backup_data(s, p, [0, 0, 0, 0], [1, -1, 0.1, 1], 4, 5, 0.1, 0.02, progress=False)
    with pytest.raises(ValueError, match="data.omega: expected 4 bounds"):
        collect_backup_data(s, p, [0, 0, 0], [1, 1, 0.1], 4, 5, 0.1, 0.02, progress=False)
    with pytest.raises(ValueError, match="system.v_max"):
        DubinsCar(v_max=-1.0)
