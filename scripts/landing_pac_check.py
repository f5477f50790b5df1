"""A PAC check of a landing checkpoint's sound bound at the eps and beta asked for (issue 15).

    python scripts/landing_pac_check.py --checkpoint runs/landing/train/controller.pt [--box 0] [--eps 1e-4]
        [--beta 1e-6] [--samples N] [--hidden 600] [--json OUT]

The box is one of `experiment=quadrotor_landing_pac`'s (0: the final descent, the hidden final-descent states'
own distribution; 1: the descent corridor of scenario 3). `kcbf.bounds.pac_check.pac_check_controller` draws
the samples uniform on it (the seed the training would use: the run's seed + 104729 + box), simulates their
true backups (numpy world step) and finds the least scale of the bound's worst-case terms that covers every
one; `checked_bound` keeps the bound scaled by max(that, 1). Both bounds, as built and as checked, are then
scored on the final-descent check of training (`descent_certification`: `--hidden` hidden states, seed +
12345): joint coverage, the share of the truly safe states they certify, unsafe states certified. Prints a
table (docs/certificate.md has the runs).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch

import kcbf
from kcbf.bounds.pac_check import checked_bound, pac_check_controller
from kcbf.config import load_config
from kcbf.pipeline.scenarios.landing import descent_certification


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--box", type=int, default=0, help="index into quadrotor_landing_pac's boxes")
    ap.add_argument("--eps", type=float, default=1e-3)
    ap.add_argument("--beta", type=float, default=1e-6)
    ap.add_argument("--samples", type=int, default=None, help="None: the least eps and beta need")
    ap.add_argument("--hidden", type=int, default=600, help="hidden final-descent states scored")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ctrl = kcbf.load_controller(args.checkpoint, allow_imports=True)
    cfg = load_config(["experiment=quadrotor_landing_pac"])
    boxes = cfg.bound.pac_check.boxes
    if not 0 <= args.box < len(boxes):
        raise SystemExit(f"--box: 0..{len(boxes) - 1}, got {args.box}")
    box = {int(k): [float(v[0]), float(v[1])] for k, v in boxes[args.box].items()}
    seed = int(ctrl.cfg.get("seed", 0))
    options = {"box": box, "eps": args.eps, "beta": args.beta, "samples": args.samples,
               "seed": seed + 104729 + args.box}
    world = ctrl.system
    if not getattr(world, "ground_effect", False):
        raise SystemExit(f"{args.checkpoint}: its system has no ground effect; this check is for the landing")
    ground = dict(ctrl.cfg["scenario"]["ground"])
    t0 = time.perf_counter()
    res = pac_check_controller(ctrl, options, seed=seed, progress=True)
    t_check = time.perf_counter() - t0
    built = descent_certification(ctrl, world, n=args.hidden, seed=seed + 12345, ground=ground)
    as_built = ctrl.bound
    ctrl.bound = checked_bound(as_built, res)
    checked = descent_certification(ctrl, world, n=args.hidden, seed=seed + 12345, ground=ground)
    a = res["assumptions"]
    rows = [("as built", built), (f"checked (scale {a['scale']:.3g})", checked)]
    print(f"{args.checkpoint}: box {args.box}, eps {a['eps']:g}, beta {a['beta']:g}, {a['n_samples']} "
          f"samples, scale needed {a['needed']:.4g}, kept {a['scale']:.4g}; {t_check:.0f} s")
    print("| bound | kinds on the hidden states | joint coverage | certified share of the truly safe | "
          "unsafe certified |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['sound_kinds']} | {100 * r['sound_coverage_joint']:.2f}% | "
              f"{100 * r['sound_certified_share_of_safe']:.1f}% of {r['truly_safe']} | "
              f"{r['sound_certified_unsafe']} |")
    if args.json:
        out = {"checkpoint": os.path.abspath(args.checkpoint), "box": args.box, "options": options,
               "assumptions": {k: v for k, v in a.items() if k != "checks"}, "check_s": t_check,
               "as_built": built, "checked": checked, "machine": platform.machine(),
               "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
