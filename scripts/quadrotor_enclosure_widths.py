"""Which coordinate breaks the quadrotor's along-anchor enclosure? (issue 15, docs/landing.md)

For a few final-descent anchors of a landing checkpoint (the first-order anchors with z in [0.042, 0.1] m and
v_z in [-0.3, 0] m/s, x and y set to 0 as the bound's symmetry carries them), `certify_along_anchor` encloses
the world's closed loop (HoverPD on `Quadrotor.step`) over a box of 1e-3 in every distance coordinate but the
named ones, which get a wider half-width, and prints the certified remainder r sum_j slope_kj at delta = r
(median / max over the anchors) per k, and the first k at which a box is lost (infinite). Each row can switch
off the ground effect ("no GE") or move the voltage limits out of reach ("no clamps") to separate them.

    PYTHONPATH=. python scripts/quadrotor_enclosure_widths.py --checkpoint runs/landing/train/controller.pt \
        [--anchors 4] [--K 30] [--rows default|z]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import kcbf
from kcbf.backup.quadrotor import HoverPD
from kcbf.bounds.along_anchor import certify_along_anchor
from kcbf.systems.quadrotor import Quadrotor

ROTORS, REST = (12, 13, 14, 15), (2, 3, 4, 5, 6, 7, 8, 9, 10, 11)
# (label, ground effect, voltage clamps, {coordinates: half-width}); every other distance coordinate: 1e-3
ROWS = {
    "default": [
        ("1e-3 everywhere", True, True, {}),
        ("rotor speeds 20 rad/s", True, True, {ROTORS: 20.0}),
        ("rotor speeds 20 rad/s, no GE", False, True, {ROTORS: 20.0}),
        ("rotor speeds 20 rad/s, no clamps", True, False, {ROTORS: 20.0}),
        ("the 10 other coordinates 0.05", True, True, {REST: 0.05}),
        ("the 10 other coordinates 0.05, no GE, no clamps", False, False, {REST: 0.05}),
        ("z 0.05", True, True, {(2,): 0.05}),
        ("z 0.05, no GE", False, True, {(2,): 0.05}),
        ("roll, pitch, yaw 0.05", True, True, {(3, 4, 5): 0.05}),
        ("velocities 0.05", True, True, {(6, 7, 8): 0.05}),
        ("body rates 0.05", True, True, {(9, 10, 11): 0.05}),
    ],
    "z": [(f"z {w:g}", True, True, {(2,): w}) for w in (0.005, 0.01, 0.02)],
}


def closed_loop_step(system: Quadrotor, policy: HoverPD, ts: float, ground_effect: bool, clamps: bool):
    """One inner step of HoverPD on a copy of `system` with the ground effect on or off and the voltage
    limits as they are or out of reach; (B, 16) -> (B, 16) on tensors and Intervals."""
    cfg = {**system.config(), "ground_effect": ground_effect}
    if not clamps:
        cfg.update(voltage_min=-1e3, voltage_max=1e3)
    s = Quadrotor(**cfg)
    p = HoverPD(s, **policy.config())
    return lambda x: s.step(x, p(x), ts, noise=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--anchors", type=int, default=4)
    ap.add_argument("--K", type=int, default=30, help="recorded steps propagated")
    ap.add_argument("--rows", default="default", choices=sorted(ROWS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ctrl = kcbf.load_controller(args.checkpoint, allow_imports=True)
    b, fo, pol = ctrl.bound, ctrl.bound.first_order, ctrl.backup
    if not isinstance(pol, HoverPD):
        raise SystemExit(f"{args.checkpoint}: the backup is {type(pol).__name__}, this study needs hover_pd")
    n_inner, K = round(ctrl.Ts / ctrl.ts), int(args.K)
    dc, comps = list(b.dcoords), list(b.symmetry.components)
    starts = b.anchors[fo["index"]].copy()
    starts[:, [0, 1]] = 0.0
    inside = (starts[:, 2] >= 0.042) & (starts[:, 2] <= 0.1) & (starts[:, 8] >= -0.3) & (starts[:, 8] <= 0.0)
    rng = np.random.default_rng(args.seed)
    pool = np.flatnonzero(inside)
    x0 = starts[np.sort(rng.choice(pool, min(args.anchors, pool.size), replace=False))]
    print(f"{x0.shape[0]} anchors at z = {x0[:, 2].round(3).tolist()} m, K = {K}, {n_inner} inner steps each")
    ks = [k for k in (1, 5, 10, 20, 30, 50, 100) if k <= K]
    print("| box | " + " | ".join(f"k = {k}" for k in ks) + " | first k with an infinite box | s |")
    print("|---|" + "---|" * (len(ks) + 2))
    for label, ge, clamps, wide in ROWS[args.rows]:
        r = np.full(len(dc), 1e-3)
        for coords, w in wide.items():
            r[[dc.index(c) for c in coords]] = w
        t = time.perf_counter()
        res = certify_along_anchor(closed_loop_step(pol.system, pol, ctrl.ts, ge, clamps), x0,
                                   np.tile(r, (x0.shape[0], 1)), n_inner, K, dc, comps)
        rem = np.einsum("akc,c->ak", res["slope"], r)  # (A, K+1) the remainder at delta = r
        finite = np.isfinite(rem).all(axis=0)
        first = "none" if finite.all() else str(int(np.argmin(finite)))
        cells = " | ".join(f"{np.median(rem[:, k]):.1e} / {rem[:, k].max():.1e}" for k in ks)
        print(f"| {label} | {cells} | {first} | {time.perf_counter() - t:.0f} |", flush=True)


if __name__ == "__main__":
    main()
