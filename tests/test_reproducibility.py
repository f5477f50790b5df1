"""Same config and seed: bit-identical datasets, models and rollouts on the same machine."""

from __future__ import annotations

import numpy as np
import torch
from _helpers import small_cfg, train_small

from kcbf import load_controller, pipeline


def test_same_seed_bit_identical(tmp_path):
    p1, _ = train_small(tmp_path / "a", "seed=4")
    p2, _ = train_small(tmp_path / "b", "seed=4")
    d1, d2 = np.load(tmp_path / "a" / "dataset.npz"), np.load(tmp_path / "b" / "dataset.npz")
    np.testing.assert_array_equal(d1["x"], d2["x"])
    c1, c2 = load_controller(p1), load_controller(p2)
    assert torch.equal(c1.model.A, c2.model.A)
    assert np.array_equal(c1.bound.anchors, c2.bound.anchors)
    r = []
    for p in (p1, p2):
        ep = pipeline.episode(
            small_cfg("experiment=dubins_obstacle", "scenario.duration=4"), load_controller(p)
        )
        r.append(ep.rollout)
    np.testing.assert_array_equal(r[0].x_fine, r[1].x_fine)
    np.testing.assert_array_equal(r[0].u, r[1].u)


def test_different_seed_differs(tmp_path):
    train_small(tmp_path / "a", "seed=4")
    train_small(tmp_path / "b", "seed=5")
    assert not np.array_equal(
        np.load(tmp_path / "a" / "dataset.npz")["x"], np.load(tmp_path / "b" / "dataset.npz")["x"]
    )


def test_interrupted_collection_writes_nothing(tmp_path, monkeypatch):
    import kcbf.data.collect as collect

    calls = {"n": 0}
    real = collect.rollout

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(collect, "rollout", dying)
    cfg = small_cfg("data.n_trajectories=600")  # 3 batches of 256
    try:
        pipeline.train(cfg, tmp_path)
    except KeyboardInterrupt:
        pass
    assert not (tmp_path / "dataset.npz").exists() and not (tmp_path / "controller.pt").exists()
