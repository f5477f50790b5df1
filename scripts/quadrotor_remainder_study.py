"""Can the quadrotor landing's first-order remainder be certified along the anchors' trajectories? (issue 15)

For final-descent anchors of a landing checkpoint (the first-order anchors with z in [0.042, 0.1] m, v_z in
[-0.3, 0] m/s), `kcbf.bounds.along_anchor.certify_along_anchor` encloses the one-step Jacobian of the world's
closed loop (HoverPD on the world simulator's step: Richardson RK4, ground effect, voltage clamps) over boxes
of half-width r around the recorded states and propagates it along k = 0..K. It prints per k:

- the certified remainder at delta = r in every distance coordinate, r sum_j slope[k, j] (metres), against
  the checkpoint's estimated one at the same delta, M_k / 2 (r sum_j w_j)^2;
- the enclosure's blow-up (half-width of the box of Phi_k(B_0) in z over r; width of the Jacobian enclosure);
- the wall time;
- on the final-descent query states (`final_descent_states`, the train report's 600): the share whose
  nearest anchors' boxes contain them (only there can the certified term be used), the share of the truly
  safe ones certified for k <= K by the certified first-order term, and by the checkpoint's (estimated) one;
- soundness on hidden states in the boxes against the world step and against the simulator's step at 10x
  finer integration (integration_step 1e-4 s; the input held every ts as the world does).

    PYTHONPATH=. python scripts/quadrotor_remainder_study.py --checkpoint runs/landing/train/controller.pt
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import kcbf
from kcbf.bounds.along_anchor import certify_along_anchor
from kcbf.pipeline.scenarios.landing import final_descent_states
from kcbf.systems.quadrotor import Quadrotor


def world_step(system: Quadrotor, policy, ts: float):
    """One inner step of the world's closed loop: x -> `Quadrotor.step(x, pi(x), ts, noise=False)`, the
    ground effect as configured and no noise; (B, 16) -> (B, 16), on tensors and on Intervals."""
    return lambda x: system.step(x, policy(x), ts, noise=False)


def flow(step, x: np.ndarray, n_inner: int, K: int) -> np.ndarray:
    x = torch.from_numpy(np.asarray(x, dtype=np.float64))
    out = [x]
    with torch.no_grad():
        for _ in range(K):
            for _ in range(n_inner):
                x = step(x)
            out.append(x)
    return torch.stack(out, 1).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--anchors", type=int, default=16, help="final-descent anchors sampled")
    ap.add_argument("--radii", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2])
    ap.add_argument("--K", type=int, default=10, help="recorded steps propagated (the checkpoint's K = 100)")
    ap.add_argument("--hidden", type=int, default=240,
                    help="hidden states per radius for the soundness check")
    ap.add_argument("--queries", type=int, default=600)
    ap.add_argument("--query-boxes", type=int, default=0,
                    help="also certify this many query states with a box around their nearest anchor "
                         "sized to contain them (per coordinate)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t_all = time.perf_counter()
    torch.set_num_threads(1)
    ctrl = kcbf.load_controller(args.checkpoint, allow_imports=True)
    b, fo, pol = ctrl.bound, ctrl.bound.first_order, ctrl.backup
    system = pol.system
    ts, Ts, K = ctrl.ts, ctrl.Ts, int(args.K)
    n_inner = round(Ts / ts)
    dc, comps = list(b.dcoords), list(b.symmetry.components)
    step = world_step(system, pol, ts)
    rng = np.random.default_rng(args.seed)

    starts = b.anchors[fo["index"]].copy()
    starts[:, [0, 1]] = 0.0  # x, y carried by translation (the bound's symmetry)
    inside = (starts[:, 2] >= 0.042) & (starts[:, 2] <= 0.1) & (starts[:, 8] >= -0.3) & (starts[:, 8] <= 0.0)
    pool = np.flatnonzero(inside)
    pick = np.sort(rng.choice(pool, min(args.anchors, pool.size), replace=False))
    x0 = starts[pick]
    S = fo["S"][pick, : K + 1].astype(np.float64)
    M = fo["M"][: K + 1]
    w = fo["weights"]
    print(f"checkpoint {args.checkpoint}: ts {ts}, Ts {Ts}, n_inner {n_inner}; {fo['index'].size} "
          f"first-order anchors, {pool.size} in the final-descent box, {pick.size} sampled; "
          f"K = {K} of {ctrl.K}")
    rec = b.rel_future[fo["index"][pick], : K + 1]  # (A, K+1, p) the recorded (carried) futures
    own = flow(step, x0, n_inner, K)[..., comps]
    print(f"recorded futures vs this script's point trajectories: max |diff| {np.abs(rec - own).max():.1e} m")

    # ---- per radius: certify, tabulate --------------------------------------------------------------------
    A = pick.size
    res = certify_along_anchor(step, np.concatenate([x0] * len(args.radii)),
                               np.repeat(np.asarray(args.radii), A)[:, None] * np.ones(len(dc)),
                               n_inner, K, dc, comps, S=np.concatenate([S] * len(args.radii)))
    sec = res["seconds"]
    print(f"\ncertify_along_anchor: {A * len(args.radii)} boxes, {K * n_inner} interval steps, "
          f"{sec:.0f} s wall ({sec / (K * n_inner):.2f} s per step)\n")
    ks = sorted({k for k in (0, 1, 2, 5, 10, 20, 50, 100) if k <= K} | {K})
    print("| r | k | certified remainder at delta = r (median / max over anchors) "
          "| estimated M_k/2 (r sum w)^2 | certified / estimated (median) | box half-width in z / r (max) "
          "| Jacobian enclosure width (max) "
          "| broken |")
    print("|---|---|---|---|---|---|---|---|")
    for i, r in enumerate(args.radii):
        sl = slice(i * A, (i + 1) * A)
        cert = r * res["slope"][sl].sum(axis=2)  # (A, K+1)
        est = 0.5 * M * (r * w.sum()) ** 2
        for k in ks:
            ratio = np.median(cert[:, k]) / est[k] if est[k] > 0 else float("nan")
            print(f"| {r:g} | {k} | {np.median(cert[:, k]):.2e} / {cert[:, k].max():.2e} | {est[k]:.2e} | "
                  f"{ratio:.3g} | {res['box_radius'][sl, k, 2].max() / r:.3g} | "
                  f"{res['d_width'][sl, k].max():.2e} | {int(res['broken'][sl, k].sum())} |")

    # ---- soundness on hidden states ----------------------------------------------------------------------
    fine_sys = Quadrotor(**{**system.config(), "integration_step": system.integration_step / 10})
    fine_step = world_step(fine_sys, pol, ts)
    print("\n| r | hidden states | max remainder / certified (world step) | violations "
          "| value outside the box | violations vs 10x finer integration (anchor's own fine-vs-world gap "
          "allowed) | fine-vs-world gap |")
    print("|---|---|---|---|---|---|---|")
    for i, r in enumerate(args.radii):
        sl = slice(i * A, (i + 1) * A)
        a = rng.integers(0, A, args.hidden)
        delta = rng.uniform(-r, r, (args.hidden, len(dc)))
        corner = rng.random(args.hidden) < 0.5
        delta[corner] = r * np.sign(delta[corner])  # corners of the box too
        x = x0[a].copy()
        x[:, dc] += delta
        lin = np.einsum("hkpc,hc->hkp", S[a], delta)
        bound = np.einsum("hkc,hc->hk", res["slope"][sl][a], np.abs(delta))
        ref = res["states"][sl][a]
        tw = flow(step, x, n_inner, K)
        rem = np.linalg.norm(tw[..., comps] - ref[..., comps] - lin, axis=-1)
        outside = int((np.abs(tw - ref) > res["box_radius"][sl][a] + 1e-12).any(axis=(1, 2)).sum())
        tf = flow(fine_step, x, n_inner, K)
        af = flow(fine_step, x0[a], n_inner, K)
        gap = np.linalg.norm(af[..., comps] - ref[..., comps], axis=-1)
        rem_f = np.linalg.norm(tf[..., comps] - ref[..., comps] - lin, axis=-1)
        q = rem[:, 1:] / np.maximum(bound[:, 1:], 1e-300)
        print(f"| {r:g} | {args.hidden} | {q.max():.3f} | {int((rem > bound + 1e-12).any(axis=1).sum())} | "
              f"{outside} | {int((rem_f > bound + 2 * gap + 1e-12).any(axis=1).sum())} | {gap.max():.1e} |")

    # ---- the final-descent query states --------------------------------------------------------------------
    X = final_descent_states(args.queries, 12345 + args.seed, system.hover_speed)
    C1 = int(min(b.n_candidates, fo["index"].size))
    _, j = b._fo_tree.query(b._embed(X), k=C1)
    j = np.asarray(j, dtype=np.int64).reshape(X.shape[0], -1)
    idx = fo["index"][j]
    delta = b._coord_delta(X, idx)  # (Q, C1, c)
    need = np.abs(delta).max(axis=2).min(axis=1)  # the smallest box (cube) radius holding the query
    print(f"\nfinal-descent queries ({X.shape[0]}): the cube radius a candidate anchor's box needs to "
          f"hold the query, quantiles 10/50/90%: {np.quantile(need, [0.1, 0.5, 0.9]).round(3).tolist()} "
          f"(max over 14 "
          f"coordinates; rotor speeds dominate: median nearest |dOmega| "
          f"{np.median(np.abs(delta[:, 0, -4:])):.1f} rad/s)")
    for r in args.radii:
        print(f"  r = {r:g}: queries inside some candidate's box: {(need <= r).mean():.1%}")
    if args.query_boxes > 0:
        query_boxes(args, ctrl, step, X, idx, j, delta, K, n_inner, dc, comps, rng)
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")


def query_boxes(args, ctrl, step, X, idx, j, delta, K, n_inner, dc, comps, rng) -> None:
    """Boxes sized to the queries: around each query's nearest first-order anchor, half-widths |delta| per
    coordinate; the certified first-order bound for k <= K, and which safe queries it certifies."""
    from kcbf.backup.base import rollout_np
    from kcbf.safety.barriers import GroundParaboloid

    b, fo = ctrl.bound, ctrl.bound.first_order
    Q = int(min(args.query_boxes, X.shape[0]))
    sel = np.sort(rng.choice(X.shape[0], Q, replace=False))
    a = j[sel, 0]
    x0 = b.anchors[fo["index"][a]].copy()
    x0[:, [0, 1]] = 0.0
    d = delta[sel, 0]
    S = fo["S"][a, : K + 1].astype(np.float64)
    res = certify_along_anchor(step, x0, np.abs(d), n_inner, K, dc, comps, S=S)
    xs, _ = ctrl.model.predict_np(X[sel])
    carried = b.symmetry.apply(X[sel], b.rel_future[idx[sel, 0]][:, None, : K + 1])[:, 0]
    lin = np.einsum("qkpc,qc->qkp", S, d)
    diff = carried + lin - xs[:, : K + 1][..., comps]
    rem_c = np.einsum("qkc,qc->qk", res["slope"], np.abs(d))
    rem_e = 0.5 * fo["M"][None, : K + 1] * ((np.abs(d) @ fo["weights"]) ** 2)[:, None]
    true = rollout_np(ctrl.backup.system, ctrl.backup, X[sel], ctrl.ts, ctrl.Ts, K + 1)
    ground = GroundParaboloid.from_config({"z0": 0.04, "curvature": 5.0})
    m_g = ctrl.backup.system.max_acceleration * ctrl.Ts**2 / 8
    hg = ground.radial
    safe = (hg(true[..., 2], np.hypot(true[..., 0], true[..., 1])) >= 0).all(axis=1)
    r_hat = np.hypot(xs[:, : K + 1, 0], xs[:, : K + 1, 1])

    def certified(rem):
        ez = np.abs(diff[..., 2]) + rem + m_g
        exy = np.linalg.norm(diff[..., :2], axis=-1) + rem + m_g
        ez[:, 0] = exy[:, 0] = 0.0
        return (hg(xs[:, : K + 1, 2] - ez, r_hat + exy) >= 0).all(axis=1)

    err = np.linalg.norm(true[..., comps] - xs[:, : K + 1][..., comps], axis=-1)
    cover = (err <= np.linalg.norm(diff, axis=-1) + rem_c + 1e-12).all(axis=1)
    rem_true = np.linalg.norm(true[..., comps] - carried - lin, axis=-1)  # the queries are hidden states too
    print(f"\nremainder at the queries (numpy world rollout, an independent implementation): max true / "
          f"certified {np.max(rem_true[:, 1:] / rem_c[:, 1:]):.3f}, violations "
          f"{int((rem_true > rem_c + 1e-12).any(axis=1).sum())} of {Q}")
    print(f"\nquery-sized boxes ({Q} queries, nearest first-order anchor, k <= {K}; {res['seconds']:.0f} s): "
          f"finite slopes {np.isfinite(res['slope']).all(axis=(1, 2)).mean():.0%}, "
          f"broken {res['broken'][:, -1].mean():.0%}, "
          f"certified bound covers the truth jointly: {cover.mean():.0%}")
    print("| k | certified remainder (median) | estimated remainder (median) "
          "| ||linear-part residual|| (median) | finite |")
    print("|---|---|---|---|---|")
    for k in sorted({1, 2, 5, 10, 20, 30, 50, K} & set(range(1, K + 1))):
        print(f"| {k} | {np.median(rem_c[:, k]):.2e} | {np.median(rem_e[:, k]):.2e} | "
              f"{np.median(np.linalg.norm(diff[:, k], axis=-1)):.2e} | "
              f"{np.isfinite(rem_c[:, k]).mean():.0%} |")
    cc, ce = certified(rem_c), certified(rem_e)
    # today's bound (the checkpoint's: zeroth-order candidates with estimated gains and the estimated
    # first-order term), with the train report's criterion, on the same queries and k <= K
    xs_full, _ = ctrl.model.predict_np(X[sel])
    e, info = b.evaluate_np(X[sel], xs_full, ctrl.backup.certified_region(torch.from_numpy(X[sel])).numpy())
    ez_t, exy_t = info["parts"]["z"][:, : K + 1] + m_g, info["parts"]["xy"][:, : K + 1] + m_g
    ez_t[:, 0] = exy_t[:, 0] = 0.0
    ct = (hg(xs[:, : K + 1, 2] - ez_t, r_hat + exy_t) >= 0).all(axis=1)
    print(f"today's bound on the same queries, k <= {K}: {ct[safe].mean():.1%} of the safe certified "
          f"(unsafe certified {int((ct & ~safe).sum())})")
    print(f"truly safe (for k <= {K}): {int(safe.sum())} of {Q}; certified for k <= {K} (first-order term "
          f"only, nearest anchor): certified remainder {cc[safe].mean():.1%} "
          f"(unsafe certified {int((cc & ~safe).sum())}), "
          f"estimated remainder {ce[safe].mean():.1%} (unsafe certified {int((ce & ~safe).sum())})")


if __name__ == "__main__":
    main()
