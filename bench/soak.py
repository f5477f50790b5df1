"""Soak benchmark: run the Dubins robust filter in closed loop for many control steps and report memory
growth and step-time drift. Figures, not a test.

    python bench/soak.py [--steps 100000] [--checkpoint PATH]

The robot patrols between two goals on either side of an obstacle (a new leg starts whenever the legacy
controller finishes one), so the filter sees active constraints throughout.
"""

from __future__ import annotations

import argparse
import gc
import resource
import tracemalloc

import numpy as np
import torch
from common import controller
from kcbf.sim.legacy import GoToGoalAndReturn
from tqdm.auto import tqdm

from kcbf.safety.barriers import CircleObstacle
from kcbf.safety.filter import RobustCBFFilter


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations (2-3x slower)")
    args = ap.parse_args()
    ctrl = controller(args.checkpoint)
    s = ctrl.system
    obstacles = [CircleObstacle(0.0, 0.0, 0.2)]
    filt = RobustCBFFilter(ctrl, obstacles, alpha=1.1)
    a, b = np.array([-0.8, 0.0]), np.array([0.8, 0.0])
    legacy = GoToGoalAndReturn(a, b, s.v_max, s.u_min.numpy(), s.u_max.numpy())
    x = np.array([-0.8, 0.0, 0.0, 0.0])
    n_inner = round(ctrl.Ts / ctrl.ts)
    step_t = np.empty(args.steps)
    min_h, fallbacks, rss = np.inf, 0, []
    if args.tracemalloc:
        tracemalloc.start()
    snap0 = None
    objs0 = None
    for i in tqdm(range(args.steps), desc="soak", unit="step", mininterval=2.0):
        if legacy.phase == 2:
            legacy = GoToGoalAndReturn(
                x[:2], b if np.linalg.norm(x[:2] - a) < 0.2 else a, s.v_max, s.u_min.numpy(), s.u_max.numpy()
            )
        u0 = legacy(x, i * ctrl.Ts)
        u, info = filt(x, u0)
        step_t[i] = info.step_time
        fallbacks += info.fallback
        xt, ut = torch.from_numpy(x)[None], torch.from_numpy(u)[None]
        for _ in range(n_inner):
            xt = s.step(xt, ut, ctrl.ts)
        x = xt[0].numpy().copy()
        min_h = min(min_h, float(obstacles[0].h(x[:2])))
        if i == min(1000, args.steps - 1):
            objs0 = len(gc.get_objects())
            if args.tracemalloc:
                snap0 = tracemalloc.take_snapshot()
        if i % 10_000 == 0:
            rss.append(rss_mb())
    gc.collect()
    objs1 = len(gc.get_objects())
    growth = float("nan")
    if args.tracemalloc:
        growth = sum(st.size_diff for st in tracemalloc.take_snapshot().compare_to(snap0, "filename")) / 1024
    tenth = max(args.steps // 10, 1)
    first, last = np.median(step_t[:tenth]) * 1e3, np.median(step_t[-tenth:]) * 1e3
    print(f"soak: {args.steps} control steps ({args.steps * ctrl.Ts / 3600:.2f} h of robot time)")
    print(f"  min true barrier {min_h:.4g} (>= 0 is safe), fallback steps {fallbacks}")
    print(
        f"  step time median first 10% {first:.3f} ms, last 10% {last:.3f} ms, "
        f"drift {100 * (last / first - 1):+.1f}%"
    )
    print(f"  RSS every 10k steps (MB): {', '.join(f'{r:.0f}' for r in rss)}")
    print(f"  live Python objects after warm-up: {objs0} -> {objs1} ({objs1 - objs0:+d})")
    if args.tracemalloc:
        print(f"  Python heap growth after warm-up (tracemalloc): {growth:.1f} KiB")


if __name__ == "__main__":
    main()
