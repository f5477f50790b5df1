"""End-to-end check of the GPU path (needs a CUDA device; tests run on the CPU and skip it).

    python scripts/check_gpu.py [--quick] [--json OUT]

1. `pipeline.train` with ``dictionary=neural device=cuda`` on a small Dubins data set: the trainer runs on the
   GPU, the checkpoint is written with CPU tensors and reloads.
2. The same training on the CPU, from the same seed: k-step error and rho(A') side by side.
3. Batched prediction of 10,000 states (state and sensitivity over the horizon) with the GPU-trained model on
   the GPU and on the CPU: max |difference| must be <= 1e-6 (float64 on both; expect ~1e-13), with timings.
Exits 0 when every check passes, 1 when one fails, 2 without CUDA.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from kcbf import load_controller, pipeline
from kcbf.config import load_config


def _train(device: str, run: Path, quick: bool) -> tuple[dict, float]:
    epochs = 20 if quick else 60
    cfg = load_config(
        [
            "progress=false",
            "logger=none",
            "dictionary=neural",
            f"device={device}",
            "data.n_trajectories=160",
            f"trainer.epochs={epochs}",
        ]
    )
    t0 = time.perf_counter()
    metrics = pipeline.train(cfg, run)
    return metrics, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer epochs")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("check_gpu: CUDA is not available on this machine (torch.cuda.is_available() is False)")
        return 2
    out: dict = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__}
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        m_gpu, t_gpu = _train("cuda", tmp / "gpu", args.quick)
        m_cpu, t_cpu = _train("cpu", tmp / "cpu", args.quick)
        for tag, m, t in (("gpu", m_gpu, t_gpu), ("cpu", m_cpu, t_cpu)):
            out[f"train_{tag}"] = {
                "wall_s": t,
                "train_time_s": m["train_time_s"],
                "epochs": m["epochs_run"],
                "val_err_K_mean_m": m["val_err_K_mean_m"],
                "bound_coverage": m["bound_coverage"],
                "rho_dynamic": m["spectral_radius_dynamic"],
            }
        ok &= m_gpu["bound_coverage"] == 1.0
        ctrl = load_controller(tmp / "gpu" / "controller.pt")
        assert next(ctrl.model.dictionary.parameters()).device.type == "cpu"
        gen = torch.Generator().manual_seed(0)
        lo = torch.tensor([-1.6, -1.0, 0.0, 0.0], dtype=torch.float64)
        hi = torch.tensor([1.6, 1.0, 0.15, 2 * np.pi], dtype=torch.float64)
        x = lo + (hi - lo) * torch.rand(10_000, 4, generator=gen, dtype=torch.float64)
        model_gpu = ctrl.model.to("cuda")
        with torch.no_grad():
            xs_c, Q_c = ctrl.model.predict(x)
            xg = x.to("cuda")
            xs_g, Q_g = model_gpu.predict(xg)  # warm-up
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            xs_g, Q_g = model_gpu.predict(xg)
            torch.cuda.synchronize()
            t_pred_gpu = time.perf_counter() - t0
            t0 = time.perf_counter()
            ctrl.model.predict(x)
            t_pred_cpu = time.perf_counter() - t0
        dx = float((xs_g.cpu() - xs_c).abs().max())
        dQ = float((Q_g.cpu() - Q_c).abs().max())
        out["predict_10000"] = {
            "max_abs_diff_states": dx,
            "max_abs_diff_sensitivities": dQ,
            "gpu_ms": 1e3 * t_pred_gpu,
            "cpu_ms": 1e3 * t_pred_cpu,
        }
        ok &= dx <= 1e-6 and dQ <= 1e-6
    out["ok"] = bool(ok)
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    print("check_gpu: " + ("all checks passed" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
