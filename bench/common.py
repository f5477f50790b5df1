"""Shared helpers for the benchmarks: a controller to time, timers, result files."""

from __future__ import annotations

import json
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"


def controller(checkpoint: str | None):
    """Load `checkpoint`, or train the default Dubins controller in a temporary folder."""
    from kcbf import load_controller, pipeline
    from kcbf.config import load_config

    if checkpoint is None:
        tmp = Path(tempfile.mkdtemp())
        pipeline.train(load_config(["progress=false", "logger=none"]), tmp)
        checkpoint = str(tmp / "controller.pt")
    return load_controller(checkpoint)


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def stats(samples) -> dict:
    a = np.asarray(samples, dtype=np.float64) * 1e3
    return {
        "median_ms": float(np.median(a)),
        "mean_ms": float(a.mean()),
        "std_ms": float(a.std()),
        "p99_ms": float(np.percentile(a, 99)),
        "n": int(a.size),
    }


def machine() -> dict:
    return {
        "cpu": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "date": time.strftime("%Y-%m-%d"),
    }


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def write(name: str, result: dict, markdown: str) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2))
    (RESULTS / f"{name}.md").write_text(markdown + "\n")
    print(markdown)
    print(f"\n(written to {RESULTS / name}.json and .md)")


def speed_probe(reps: int = 3000) -> float:
    """This machine's speed now: the median microseconds of a fixed workload that touches no kcbf code (a
    short Python loop and three numpy calls on a 4 x 4 matrix, the kind of work a one-state call does). On
    the 2-core VM of docs/benchmarks.md it read 5.5 us in its fast phase and 9.5-12.3 us in its slow one
    (2026-12-21), while one Dubins `predict_np` took 6.8 and 12-14 us: every per-call figure of a benchmark
    moves with it, the ratios of calls measured in turns much less."""
    a, b = np.arange(16.0).reshape(4, 4), np.ones(4)
    pc, out = time.perf_counter, []
    for _ in range(reps):
        t = pc()
        s = 0.0
        for i in range(40):
            s += i * 0.5
        c = a @ b
        s += float(np.sqrt(c).sum())
        out.append(pc() - t)
    out.sort()
    return out[len(out) // 2] * 1e6
