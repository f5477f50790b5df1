"""Training loop for learned dictionaries (neural, eigenfunction) with the differentiable EDMD head.

Each step, on a batch of training trajectories (B, L, n):

    Z = phi_theta(x)                                   lift every state           (B, L, D)
    A = ridge_head(Z_k, Z_{k+1}; ridge * N_pairs)     closed-form A of the batch (a linear solve)
    loss = mean_{k=1..K, j} ||(C_x A^k z_j - x_{j+k}) / sigma_x||^2 / n         multi-step state error
         + w_rho (max(0, rho_m(A') - rho_target))^2                              stability (kcbf.koopman.head)
         + w_L   (max(0, L_N - L_target))^2                                      Lipschitz of the network
         + w_eig mean ||((Z_{k+1} - Z_k A^T) / rms(Z))[fixed rows]||^2           eigenfunction residual

sigma_x is the per-coordinate standard deviation of the training states. Validation (by trajectory, every
epoch): A is fitted in closed form on all training trajectories and the k-step state error is measured on the
validation trajectories; early stopping keeps the best epoch. Everything is seeded (initialisation by the
dictionary's seed, batches by a torch.Generator whose state is checkpointed), so a run is reproducible and
resuming from `last.pt` continues it exactly.

Checkpoints (``<run_dir>/trainer/{last,best}.pt``, torch.save to a temporary file + os.replace, loadable with
``weights_only=True``): dictionary spec and state_dict, optimizer state, generator state, epoch, history,
best epoch and validation error. A non-finite loss stops training with `TrainingDivergedError`; `last.pt` is
only ever written after a finite epoch, so it stays the last good state.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from kcbf._io import atomic_write, save_figure
from kcbf.data.dataset import TrajectoryDataset
from kcbf.dictionaries.base import Dictionary
from kcbf.koopman.head import ridge_head, spectral_norm_estimate, spectral_summary, stability_penalty

log = logging.getLogger(__name__)

TRAINER_FORMAT = "kcbf-trainer"


class TrainingDivergedError(RuntimeError):
    """The training loss became NaN or inf; the last good checkpoint is kept."""


def resolve_device(name: str) -> torch.device:
    """'auto' (CUDA when torch sees a GPU, else the CPU), 'cpu', 'cuda' or 'cuda:N'; a clear error when CUDA
    is asked for but absent."""
    name = str(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"device: {name!r} asked for but CUDA is not available on this machine "
                "(torch.cuda.is_available() is False); use device=cpu"
            )
        return torch.device(name)
    if name != "cpu":
        raise ValueError(f"device: unknown device {name!r}; use auto, cpu or cuda")
    return torch.device("cpu")


def padded_tensors(data: TrajectoryDataset, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, L, n) states with padding set to 0 and the (M, L) bool mask of valid samples."""
    x = np.nan_to_num(data.x, nan=0.0)
    mask = np.arange(data.x.shape[1])[None] < data.lengths[:, None]
    return torch.as_tensor(x, device=device), torch.as_tensor(mask, device=device)


def fixed_rows_of(dictionary: Dictionary, Ts: float, fix_constant: bool = True) -> dict[int, np.ndarray]:
    """Rows of A fixed by the dictionary's structure (eigenvalues) and the constant feature."""
    fixed = dict(dictionary.fixed_rows(Ts)) if hasattr(dictionary, "fixed_rows") else {}
    c = getattr(dictionary, "constant_index", None)
    if fix_constant and c is not None and c not in fixed:
        fixed[c] = np.eye(dictionary.D)[c]
    return fixed


def network_lipschitz_estimate(
    dictionary: Dictionary, vectors: dict | None = None, iters: int = 3
) -> torch.Tensor | None:
    """Differentiable product of power-iteration spectral norms of the dictionary's MLP (None if none).
    `vectors` carries the power-iteration vectors from step to step (warm start), so a few iterations do."""
    net, norm = getattr(dictionary, "net", None), getattr(dictionary, "norm", None)
    if net is None or norm is None:
        return None
    vectors = {} if vectors is None else vectors
    g = norm.slot_gains()
    out = None
    for i, lin in enumerate(net.layers):
        W = lin.weight * g[None] if i == 0 else lin.weight
        s, vectors[i] = spectral_norm_estimate(
            W, iters=iters if i in vectors else 30, v0=vectors.get(i), return_vector=True
        )
        out = s if out is None else out * s
    return out


class _Batch:
    """A batch of (padded) trajectories, lifted once: Z (B, L, D) and the snapshot pairs Z0, Z1 (N, D).

    The multi-step targets are the windows that start at `starts` ((S,) sample indices, shared by the
    batch; None: every sample): Zs (B, S, D), target (B, K, S, n) and valid (B, K, S). The head is fitted on
    every snapshot pair of the batch either way."""

    def __init__(self, x, mask, dictionary, K, starts: torch.Tensor | None = None):
        self.x, self.mask = x, mask
        B, L, n = x.shape
        self.Z = dictionary(x.reshape(B * L, n)).reshape(B, L, -1)
        pair = mask[:, :-1] & mask[:, 1:]
        if bool(pair.all()):
            D = self.Z.shape[-1]
            self.Z0, self.Z1 = self.Z[:, :-1].reshape(-1, D), self.Z[:, 1:].reshape(-1, D)
        else:
            self.Z0, self.Z1 = self.Z[:, :-1][pair], self.Z[:, 1:][pair]
        self.K = K
        # targets x_{j+k} for the starts j and k = 1..K, with their validity (padding and trajectory ends)
        j = torch.arange(L, device=x.device) if starts is None else starts.to(x.device)
        self.Zs = self.Z if starts is None else self.Z[:, j]
        steps = torch.arange(1, K + 1, device=x.device)
        idx = j[None] + steps[:, None]  # (K, S)
        xpad = torch.cat((x, x.new_zeros(B, K, n)), dim=1)
        mpad = torch.cat((mask, mask.new_zeros(B, K)), dim=1)
        self.target = xpad[:, idx]  # (B, K, S, n)
        self.valid = (mpad[:, idx] & mask[:, None, j]).to(x.dtype)  # (B, K, S)


def _prediction_error(A, batch: _Batch, state_index, sigma) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean normalised squared k-step state error over all valid (start j, k = 1..K), and the per-k RMS error
    (K,). Predictions x_hat_{j+k} = C_x A^k z_j for all j at once, with C_x A^k = (A^k)[state rows]."""
    powers, P = [], A.index_select(0, state_index)  # C_x A
    for _ in range(batch.K):
        powers.append(P)
        P = P @ A
    CA = torch.stack(powers)  # (K, n, D)
    xhat = torch.einsum("bld,knd->bkln", batch.Zs, CA)  # (B, K, S, n)
    diff = xhat - batch.target
    V = batch.valid
    n = batch.x.shape[-1]
    count = V.sum().clamp_min(1.0)
    loss = (((diff / sigma) ** 2).sum(-1) * V).sum() / count / n
    with torch.no_grad():
        per_k = torch.sqrt(((diff**2).sum(-1) * V).sum(dim=(0, 2)) / V.sum(dim=(0, 2)).clamp_min(1.0))
    return loss, per_k


def _eigen_residual(A, batch: _Batch, rows: list[int]) -> torch.Tensor:
    """Mean squared residual of the fixed (eigenfunction) rows, psi(x+) - Lambda psi(x), per feature RMS."""
    idx = torch.tensor(rows, device=batch.Z0.device)
    R = batch.Z1[:, idx] - batch.Z0 @ A[idx].T
    rms = torch.sqrt(torch.mean(batch.Z0[:, idx] ** 2, dim=0)).clamp_min(1e-12)
    return torch.mean((R / rms) ** 2)


def _save_atomic(obj: dict, path: Path) -> None:
    atomic_write(path, lambda fh: torch.save(obj, fh))


def load_trainer_checkpoint(path: str | os.PathLike) -> dict:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != TRAINER_FORMAT:
        raise ValueError(f"trainer checkpoint {path}: not a kcbf trainer checkpoint")
    return ck


def _cpu_state(module: torch.nn.Module) -> dict:
    return {k: v.detach().to("cpu").clone() for k, v in module.state_dict().items()}


def train_dictionary(
    dictionary: Dictionary,
    data_train: TrajectoryDataset,
    data_val: TrajectoryDataset,
    cfg,
    writer=None,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
):
    """Train `dictionary`'s parameters (module docstring).

    Args:
        dictionary: a Dictionary with trainable parameters (e.g. `NeuralDictionary`).
        data_train, data_val: trajectories to fit on and to early-stop on (split by trajectory).
        cfg: the full config (uses cfg.trainer, cfg.horizon, cfg.seed, cfg.device, cfg.edmd, cfg.progress).
        writer: optional TensorBoard SummaryWriter.
        run_dir: folder for ``trainer/{last,best}.pt`` and ``trainer/predictions.png`` (None: no files).
        resume: continue from ``trainer/last.pt`` when it exists.

    Returns:
        (dictionary on CPU with the best epoch's parameters, A (D, D) float64 fitted in closed form on all of
        data_train, history dict of per-epoch lists).

    Raises:
        TrainingDivergedError: non-finite loss or validation error.
    """
    threads = cfg.trainer.get("threads")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _train(dictionary, data_train, data_val, cfg, writer, run_dir, resume)
    finally:
        torch.set_num_threads(previous)


def _train(dictionary, data_train, data_val, cfg, writer, run_dir, resume):
    tc = cfg.trainer
    K = int(cfg.horizon)
    device = resolve_device(cfg.get("device", "cpu"))
    Ts = float(data_train.Ts)
    ckdir = None if run_dir is None else Path(run_dir) / "trainer"
    fixed_np = fixed_rows_of(dictionary, Ts, bool(cfg.edmd.fix_constant))
    const = getattr(dictionary, "constant_index", None) if bool(cfg.edmd.fix_constant) else None
    eig_rows = [r for r in fixed_np if r != const]
    stab = tc.stability
    lip = tc.lipschitz

    dictionary.to(device=device, dtype=torch.float64)
    fixed = {r: torch.as_tensor(v, dtype=torch.float64, device=device) for r, v in fixed_np.items()}
    state_index = dictionary.state_index.to(device)
    Xtr, Mtr = padded_tensors(data_train, device)
    Xva, Mva = padded_tensors(data_val, device)
    valid_states = Xtr[Mtr]
    sigma = valid_states.std(dim=0)
    sigma = torch.where(sigma > 1e-8 * (1 + valid_states.abs().max()), sigma, torch.ones_like(sigma))
    ridge = float(tc.ridge)

    params = [p for p in dictionary.parameters() if p.requires_grad]
    if not params:
        raise ValueError(
            "trainer: the dictionary has no trainable parameters (use edmd for closed-form ones)"
        )
    opt = torch.optim.Adam(params, lr=float(tc.lr), weight_decay=float(tc.weight_decay))
    sched = _scheduler(opt, str(tc.get("lr_schedule", "constant")), int(tc.epochs))
    gen = torch.Generator().manual_seed(int(cfg.seed))
    hist: dict[str, list] = {
        k: []
        for k in (
            "epoch",
            "loss",
            "prediction",
            "stability",
            "lipschitz",
            "eigen",
            "val_err",
            "val_eigen",
            "val_score",
            "val_err_K",
            "rho_dynamic",
            "rho_estimate",
            "norm_A",
            "L_certified",
            "L_empirical",
            "eps_max",
            "time_s",
        )
    }
    start, best_val, best_epoch, bad, best_ok = 0, math.inf, -1, 0, False
    best_state = _cpu_state(dictionary)
    last_path = None if ckdir is None else ckdir / "last.pt"
    if resume and last_path is not None and last_path.exists():
        ck = load_trainer_checkpoint(last_path)
        if ck["dictionary_spec"] != dictionary.spec():
            raise ValueError(
                f"trainer: {last_path} was written for another dictionary ({ck['dictionary_spec']['type']}"
                f" with other settings); remove it or set trainer.resume=false"
            )
        dictionary.load_state_dict(ck["dictionary_state"])
        dictionary.to(device=device, dtype=torch.float64)
        opt.load_state_dict(ck["optimizer"])
        if sched is not None and ck.get("scheduler") is not None:
            sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["generator"])
        hist = {k: list(v) for k, v in ck["history"].items()}
        start, best_val, best_epoch, bad = ck["epoch"] + 1, ck["best_val"], ck["best_epoch"], ck["bad_epochs"]
        best_ok = bool(ck.get("best_stable", False))
        best_path = ckdir / "best.pt"
        best_state = (
            load_trainer_checkpoint(best_path)["dictionary_state"]
            if best_path.exists()
            else _cpu_state(dictionary)
        )
        log.info("trainer: resumed from %s at epoch %d", last_path, start)

    epochs, patience = int(tc.epochs), int(tc.patience)
    n_starts = tc.get("window_starts")  # windows per trajectory and step (None: all)
    n_starts = None if n_starts is None or int(n_starts) <= 0 else int(n_starts)
    power_vectors: dict = {}  # warm-started power iteration for the Lipschitz penalty
    M = Xtr.shape[0]
    bs = M if int(tc.batch_size) <= 0 else min(int(tc.batch_size), M)
    lo_box = valid_states.min(0).values.detach().cpu().numpy()
    hi_box = valid_states.max(0).values.detach().cpu().numpy()
    t0 = time.perf_counter() - (hist["time_s"][-1] if hist["time_s"] else 0.0)
    stopped = bad >= patience if start > 0 else False
    bar = tqdm(
        range(start, epochs),
        desc=f"train {dictionary.spec()['type']} dictionary",
        disable=not bool(cfg.get("progress", True)) or stopped,
        unit="epoch",
    )
    for epoch in bar:
        if stopped:
            break
        dictionary.train()
        perm = torch.randperm(M, generator=gen)
        sums = {"loss": 0.0, "prediction": 0.0, "stability": 0.0, "lipschitz": 0.0, "eigen": 0.0}
        n_steps = 0
        rho_est = math.nan
        for b0 in range(0, M, bs):
            idx = perm[b0 : b0 + bs].to(device)
            starts = None
            if n_starts is not None and n_starts < Xtr.shape[1] - 1:
                starts = torch.randperm(Xtr.shape[1] - 1, generator=gen)[:n_starts].sort().values
            batch = _Batch(Xtr[idx], Mtr[idx], dictionary, K, starts)
            A = ridge_head(batch.Z0, batch.Z1, ridge * batch.Z0.shape[0], bool(cfg.edmd.increment), fixed)
            pred, _ = _prediction_error(A, batch, state_index, sigma)
            loss = pred
            parts = {"prediction": pred}
            if float(stab.weight) > 0:
                pen, s = stability_penalty(A, float(stab.target), str(stab.kind), const, int(stab.log2_power))
                loss = loss + float(stab.weight) * pen
                parts["stability"] = pen
                rho_est = float(s.detach())
            if float(lip.weight) > 0:
                LN = network_lipschitz_estimate(dictionary, power_vectors)
                if LN is not None:
                    pen = torch.clamp(LN - float(lip.target), min=0.0) ** 2
                    loss = loss + float(lip.weight) * pen
                    parts["lipschitz"] = pen
            if eig_rows and float(tc.eigen_weight) > 0:
                pen = _eigen_residual(A, batch, eig_rows)
                loss = loss + float(tc.eigen_weight) * pen
                parts["eigen"] = pen
            if not bool(torch.isfinite(loss)):
                raise TrainingDivergedError(_diverged_msg(float(loss), epoch, n_steps, last_path, hist, tc))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tc.get("grad_clip") is not None:
                torch.nn.utils.clip_grad_norm_(params, float(tc.grad_clip))
            opt.step()
            sums["loss"] += float(loss.detach())
            for k, v in parts.items():
                sums[k] += float(v.detach())
            n_steps += 1

        if sched is not None:
            sched.step()

        # ---- validation: A on all training trajectories, k-step error on held-out ones ------------------
        dictionary.eval()
        with torch.no_grad():
            full = _Batch(Xtr, Mtr, dictionary, K)
            A_full = ridge_head(full.Z0, full.Z1, ridge * full.Z0.shape[0], bool(cfg.edmd.increment), fixed)
            val = _Batch(Xva, Mva, dictionary, K)
            val_loss, per_k = _prediction_error(A_full, val, state_index, sigma)
            val_eig = _eigen_residual(A_full, val, eig_rows) if eig_rows else torch.zeros(())
            eps_max = float(torch.linalg.vector_norm(full.Z1 - full.Z0 @ A_full.T, dim=1).max())
        val_loss = float(val_loss)
        # selection criterion: the training objective's data terms on the validation trajectories
        score = val_loss + float(tc.eigen_weight) * float(val_eig)
        if not math.isfinite(score):
            raise TrainingDivergedError(
                _diverged_msg(val_loss, epoch, n_steps, last_path, hist, tc, "validation")
            )
        summ = spectral_summary(A_full.cpu().numpy(), const)
        L_cert = L_emp = math.nan
        if int(tc.log_every) > 0 and (epoch % int(tc.log_every) == 0 or epoch == epochs - 1):
            from kcbf.bounds.lipschitz import empirical_lipschitz

            L_cert = _lipschitz(dictionary, lo_box, hi_box)  # a certificate costs more than an epoch
            L_emp = empirical_lipschitz(
                dictionary, lo_box, hi_box, n_samples=1000, ascent_steps=0, seed=int(cfg.seed)
            )["max"]
        row = {
            "epoch": epoch,
            **{k: v / max(n_steps, 1) for k, v in sums.items()},
            "val_err": val_loss,
            "val_eigen": float(val_eig),
            "val_score": score,
            "val_err_K": float(per_k[-1]) if per_k.numel() else math.nan,
            "rho_dynamic": summ["spectral_radius_dynamic"],
            "rho_estimate": rho_est,
            "norm_A": summ["norm_A"],
            "L_certified": L_cert,
            "L_empirical": L_emp,
            "eps_max": eps_max,
            "time_s": time.perf_counter() - t0,
        }
        for k, v in row.items():
            hist[k].append(float(v) if k != "epoch" else int(v))
        if writer is not None:
            _log_epoch(writer, row)
        bar.set_postfix(loss=f"{row['loss']:.3g}", val=f"{val_loss:.3g}", rho=f"{row['rho_dynamic']:.4f}")

        # best epoch: lowest validation error, among the epochs whose A meets the stability target if any does
        ok = float(stab.weight) <= 0 or row["rho_dynamic"] <= float(stab.target)
        improved = (ok and not best_ok) or (ok == best_ok and score < best_val * (1 - float(tc.min_delta)))
        if improved:
            best_val, best_epoch, bad, best_ok = score, epoch, 0, ok
            best_state = _cpu_state(dictionary)
        else:
            bad += 1
        if ckdir is not None:
            state = {
                "format": TRAINER_FORMAT,
                "version": 1,
                "epoch": epoch,
                "dictionary_spec": dictionary.spec(),
                "dictionary_state": _cpu_state(dictionary),
                "optimizer": _cpu_optimizer(opt),
                "scheduler": None if sched is None else sched.state_dict(),
                "generator": gen.get_state(),
                "history": hist,
                "best_val": best_val,
                "best_epoch": best_epoch,
                "bad_epochs": bad,
                "best_stable": best_ok,
            }
            if improved:
                _save_atomic({**state, "dictionary_state": best_state}, ckdir / "best.pt")
            _save_atomic(state, ckdir / "last.pt")
        if bad >= patience:
            log.info("trainer: early stop at epoch %d (best %d, val %.4g)", epoch, best_epoch, best_val)
            break
    bar.close()

    dictionary.load_state_dict(best_state)
    dictionary.eval()
    with torch.no_grad():
        full = _Batch(Xtr, Mtr, dictionary, K)
        A_full = ridge_head(full.Z0, full.Z1, ridge * full.Z0.shape[0], bool(cfg.edmd.increment), fixed)
    hist["best_epoch"] = [best_epoch]
    hist["best_val"] = [best_val]
    if writer is not None or ckdir is not None:
        fig = prediction_figure(dictionary, A_full, Xva, Mva, K, list(tc.plot_coords))
        if writer is not None:
            writer.add_figure("charts/backup_predictions", fig, max(best_epoch, 0))
        if ckdir is not None:
            ckdir.mkdir(parents=True, exist_ok=True)
            save_figure(fig, ckdir / "predictions.png", dpi=110)
        import matplotlib.pyplot as plt

        plt.close(fig)
    dictionary.to("cpu")
    return dictionary, A_full.detach().cpu(), hist


def _scheduler(opt, kind: str, epochs: int):
    if kind == "constant":
        return None
    if kind == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(epochs, 1), eta_min=0.02 * opt.param_groups[0]["lr"]
        )
    raise ValueError(f"trainer.lr_schedule: unknown {kind!r}; known: constant, cosine")


def _cpu_optimizer(opt: torch.optim.Optimizer) -> dict:
    sd = copy.deepcopy(opt.state_dict())
    for st in sd["state"].values():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                st[k] = v.cpu()
    return sd


def _lipschitz(dictionary: Dictionary, lo, hi) -> float:
    try:
        return float(dictionary.lipschitz_bound(lo, hi))
    except Exception:  # noqa: BLE001 - a diagnostic; never stop training for it
        return math.nan


def _diverged_msg(value, epoch, step, last_path, hist, tc, where="training") -> str:
    kept = (
        f"the last good checkpoint {last_path} (epoch {hist['epoch'][-1]}) is kept"
        if last_path is not None and hist["epoch"]
        else "no checkpoint had been written yet"
    )
    return (
        f"trainer: non-finite {where} loss ({value}) at epoch {epoch}, step {step}: training stopped; "
        f"{kept}. Lower trainer.lr (now {tc.lr}) or raise trainer.ridge (now {tc.ridge})."
    )


def _log_epoch(writer, row: dict) -> None:
    e = int(row["epoch"])
    for key in ("loss", "prediction", "stability", "lipschitz", "eigen"):
        writer.add_scalar(f"losses/{key}", row[key], e)
    writer.add_scalar("val/k_step_err", row["val_err"], e)
    writer.add_scalar("val/eigen_residual", row["val_eigen"], e)
    writer.add_scalar("val/k_step_err_K", row["val_err_K"], e)
    for key, tag in (
        ("rho_dynamic", "charts/rho_A"),
        ("norm_A", "charts/norm_A"),
        ("L_certified", "charts/L_certified"),
        ("L_empirical", "charts/L_empirical"),
        ("eps_max", "charts/eps_max"),
        ("rho_estimate", "charts/rho_estimate"),
    ):
        if math.isfinite(row[key]):
            writer.add_scalar(tag, row[key], e)


def prediction_figure(dictionary, A, X, mask, K, coords, n_show: int = 6):
    """Predicted (dashed) vs true (solid) backup trajectories of the first validation trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    c0, c1 = (coords + [0, 1])[:2] if len(coords) < 2 else coords[:2]
    with torch.no_grad():
        for i in range(min(n_show, X.shape[0])):
            L = int(mask[i].sum())
            true = X[i, : min(L, K + 1)].cpu().numpy()
            z = dictionary(X[i, :1])
            pred = [X[i, 0].cpu().numpy()]
            for _ in range(true.shape[0] - 1):
                z = z @ A.T
                pred.append(z[0, dictionary.state_index].cpu().numpy())
            pred = np.stack(pred)
            (h,) = ax.plot(true[:, c0], true[:, c1], "-", lw=1.5)
            ax.plot(pred[:, c0], pred[:, c1], "--", color=h.get_color(), lw=1.2)
            ax.plot(true[0, c0], true[0, c1], "o", color=h.get_color(), ms=3)
    ax.set_xlabel(f"x[{c0}]")
    ax.set_ylabel(f"x[{c1}]")
    ax.set_title(f"backup trajectories, K = {K}: true (solid) vs Koopman (dashed)")
    fig.tight_layout()
    return fig
