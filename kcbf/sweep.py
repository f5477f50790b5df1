"""Aggregate a Hydra sweep folder (``python train.py -m ...``) into one table, markdown + CSV.

    python -m kcbf.sweep multirun/train/2026-12-13/10-00-00

Every job folder (``<sweep>/<num>/``) holding a ``train_metrics.json`` gives one row: its overrides, the
k-step error on held-out trajectories (mean and max at k = K over every window; at k = 1 and 10 and pooled
over k = 1..K on recorded samples only, from every start and from the first), the bound's coverage (jointly
over k) and tightness (median bound / true error), rho(A') and rho(A), ||A|| raw and scaled by the features'
RMS, and the training time. A second table groups
runs that differ only in ``seed`` (mean +- std). Jobs without metrics are listed as failed; a metric that is
null in train_metrics.json (not measured, e.g. a bound that is infinite everywhere) shows as "—". Writes
``sweep_table.md`` and ``sweep_table.csv`` into the sweep folder (or --out) and prints the markdown.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from kcbf._io import write_text

COLUMNS = [  # (metrics key, header, format)
    ("val_err_K_mean_m", "k-step err at K, mean (mm)", lambda v: f"{1e3 * v:.3f}"),
    ("val_err_K_max_m", "max (mm)", lambda v: f"{1e3 * v:.2f}"),
    ("val_recorded_err_k1_m", "err k=1 (mm)", lambda v: f"{1e3 * v:.4f}"),
    ("val_recorded_err_k10_m", "err k=10 (mm)", lambda v: f"{1e3 * v:.3f}"),
    ("val_recorded_err_mean_m", "err k=1..K pooled (mm)", lambda v: f"{1e3 * v:.3f}"),
    ("val_recorded_err_mean_m_from_first", "pooled, from the first sample (mm)", lambda v: f"{1e3 * v:.3f}"),
    ("val_recorded_err_max_m", "pooled max (mm)", lambda v: f"{1e3 * v:.2f}"),
    ("bound_coverage", "bound coverage", lambda v: f"{100 * v:.1f}%"),
    ("bound_tightness_median", "tightness (bound / err, median)", lambda v: f"{v:.3g}"),
    ("bound_K_median_m", "bound at K, median (mm)", lambda v: f"{1e3 * v:.3f}"),
    ("spectral_radius_dynamic", "rho(A')", lambda v: f"{v:.5f}"),
    ("spectral_radius_A", "rho(A)", lambda v: f"{v:.5f}"),
    ("norm_A", "||A||", lambda v: f"{v:.3g}"),
    ("norm_A_scaled", "||S^-1 A S||", lambda v: f"{v:.3g}"),
    ("train_time_s", "training time (s)", lambda v: f"{v:.1f}"),
]


def _overrides(job: Path) -> list[str]:
    f = job / ".hydra" / "overrides.yaml"
    if not f.exists():
        return []
    import yaml

    return [str(o) for o in (yaml.safe_load(f.read_text()) or [])]


def collect(sweep_dir: str | Path) -> list[dict]:
    """One dict per job folder: {"job", "overrides", "ok", **metrics}."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep: no such folder {str(sweep_dir)!r}")
    jobs = sorted(
        (p for p in sweep_dir.iterdir() if p.is_dir() and (p / ".hydra").is_dir()),
        key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name),
    )
    if not jobs:
        raise ValueError(f"sweep: {sweep_dir} holds no Hydra job folders (<num>/.hydra/)")
    rows = []
    for job in jobs:
        mfile = job / "train_metrics.json"
        row = {"job": job.name, "overrides": _overrides(job), "ok": mfile.exists()}
        if mfile.exists():
            row.update(json.loads(mfile.read_text()))
        rows.append(row)
    return rows


def _label(overrides: list[str], drop: tuple[str, ...] = ()) -> str:
    keep = [o for o in overrides if o.split("=", 1)[0] not in drop]
    return " ".join(keep) if keep else "(defaults)"


def _fmt(row: dict, key: str, fn) -> str:
    v = row.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        return "—"
    return fn(v)


def tables(rows: list[dict]) -> tuple[str, list[list[str]]]:
    """Markdown (per-run table, then per-setting mean +- std over seeds) and the CSV rows."""
    head = ["job", "overrides"] + [h for _, h, _ in COLUMNS]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    csv_rows = [["job", "overrides", "ok"] + [k for k, _, _ in COLUMNS]]
    for r in rows:
        cells = [r["job"], _label(r["overrides"])]
        cells += [
            _fmt(r, k, fn) if r["ok"] else ("failed" if i == 0 else "")
            for i, (k, _, fn) in enumerate(COLUMNS)
        ]
        md.append("| " + " | ".join(cells) + " |")
        csv_rows.append(
            [r["job"], " ".join(r["overrides"]), str(r["ok"])]
            + [repr(r.get(k)) if r["ok"] else "" for k, _, _ in COLUMNS]
        )
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if r["ok"]:
            groups.setdefault(_label(r["overrides"], drop=("seed",)), []).append(r)
    if groups and any(len(g) > 1 for g in groups.values()):
        md += [
            "",
            "| setting | runs | " + " | ".join(h for _, h, _ in COLUMNS) + " |",
            "|" + "---|" * (len(COLUMNS) + 2),
        ]
        for label, g in groups.items():
            cells = [label, str(len(g))]
            for k, _, fn in COLUMNS:
                vals = np.array(
                    [r[k] for r in g if isinstance(r.get(k), (int, float)) and math.isfinite(r[k])]
                )
                if vals.size == 0:
                    cells.append("—")
                elif k == "bound_coverage":
                    cells.append(f"{fn(vals.min())} (min)")
                else:
                    cells.append(f"{fn(vals.mean())} ± {fn(vals.std())}" if vals.size > 1 else fn(vals[0]))
            md.append("| " + " | ".join(cells) + " |")
    return "\n".join(md) + "\n", csv_rows


def aggregate(sweep_dir: str | Path, out_dir: str | Path | None = None) -> str:
    """Write sweep_table.md and sweep_table.csv; return the markdown."""
    rows = collect(sweep_dir)
    md, csv_rows = tables(rows)
    out = Path(out_dir) if out_dir is not None else Path(sweep_dir)
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows(csv_rows)
    write_text(out / "sweep_table.md", md)
    write_text(out / "sweep_table.csv", buf.getvalue())
    return md


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", help="a multirun folder written by `python train.py -m ...`")
    ap.add_argument(
        "--out", default=None, help="where to write sweep_table.md/.csv (default: the sweep folder)"
    )
    args = ap.parse_args(argv)
    print(aggregate(args.sweep_dir, args.out), end="")


if __name__ == "__main__":
    main()
