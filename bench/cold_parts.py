"""What a cold one-state call pays for: the parts of `ctrl.predict` (Dubins) timed alone, each right after a
memory sweep that evicts the data caches, and back to back (docs/benchmarks.md, "Cold calls").

    python bench/cold_parts.py [--checkpoint PATH] [--sweep-mb 64] [--calls 400]

Parts: a Python call of a no-op, `np.empty` of the prediction's shape, `torch.from_numpy`, `Tensor.numpy()`,
one call of the compiled lift kernel through numba's dispatcher and through its compiled entry point (no
type dispatch), the dictionary's one-state lift (`stack_one_np`), `model.predict_np` and `ctrl.predict`.
Every part runs in turn after one sweep each, so the machine's drift spreads over all of them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from common import controller


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--sweep-mb", type=float, default=64.0)
    ap.add_argument("--calls", type=int, default=400)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ctrl = controller(args.checkpoint)
    model, d = ctrl.model, ctrl.model.dictionary
    from kcbf.dictionaries import polytrig

    x = np.array([[0.1, -0.05, 0.09, 0.4]])
    t = torch.from_numpy(x.copy())
    d.stack_one_np(x)
    kernel = polytrig._stack_kernel
    entry = kernel.overloads[kernel.signatures[0]].entry_point
    kargs = d._plan()._kernel_args
    out = np.empty((kargs[0].shape[0], ctrl.n + 1, 1))
    K1, n = model.K + 1, ctrl.n
    parts = {
        "a no-op Python call": lambda: None,
        "np.empty((1, K+1, n))": lambda: np.empty((1, K1, n)),
        "torch.from_numpy": lambda: torch.from_numpy(out),
        "Tensor.numpy()": lambda: t.numpy(),
        "lift kernel, numba dispatcher": lambda: kernel(x, *kargs, out),
        "lift kernel, compiled entry point": lambda: entry(x, *kargs, out),
        "stack_one_np (the one-state lift)": lambda: d.stack_one_np(x),
        "model.predict_np": lambda: model.predict_np(x),
        "ctrl.predict (tensor in, tensors out)": lambda: ctrl.predict(t),
    }
    sweep = np.ones(int(args.sweep_mb * 2**20 / 8))
    cold = {k: [] for k in parts}
    warm = {k: [] for k in parts}
    pc = time.perf_counter
    for _ in range(args.calls):
        for k, f in parts.items():
            sweep.sum()
            t0 = pc()
            f()
            cold[k].append(pc() - t0)
            f()
            t0 = pc()
            f()
            warm[k].append(pc() - t0)
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(f"One Dubins state, {args.calls} calls per part, {when}, one thread; cold = right after a "
          f"{args.sweep_mb:g} MB sweep\n")
    print("| part | cold median us | back to back median us |")
    print("|---|---|---|")
    for k in parts:
        print(f"| {k} | {np.median(cold[k]) * 1e6:.1f} | {np.median(warm[k]) * 1e6:.1f} |")


if __name__ == "__main__":
    main()
