"""The data stage: backup trajectories simulated from a box of starts, from a collector plug-in
(``data.collector._target_``, e.g. the landing's on-policy starts), or recorded ones (``data.path``).

A data box belongs to a system: ``data.for_system`` names the system it was written for (the shipped boxes
say which), and a run with another system refuses it at start. Giving the box on the command line
(``data.omega_lo=[...] data.omega_hi=[...]``) makes it the user's: `kcbf.pipeline.plugins.apply_overrides`
then clears ``data.for_system``.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from omegaconf import DictConfig

from kcbf.config_checks import require, vector
from kcbf.data import TrajectoryDataset, collect_backup_data, extend_with_backup, load_dataset
from kcbf.pipeline.common import data_file
from kcbf.pipeline.plugins import build

if TYPE_CHECKING:
    from kcbf.backup.base import BackupPolicy
    from kcbf.systems.base import ControlAffineSystem

log = logging.getLogger(__name__)


def check_data_config(cfg: DictConfig, system: ControlAffineSystem) -> None:
    """Check that the data box fits the system: written for it (``data.for_system``: its name, or null) and n
    values per corner, lo <= hi. A collector or recorded data need no box.

    Args:
        cfg: the composed config.
        system: the run's system.

    Raises:
        ValueError: naming the key that does not fit.
    """
    d = cfg.data
    if d.path is not None or d.get("collector") is not None:
        return
    written_for = d.get("for_system")
    if written_for is not None and written_for != system.name:
        raise ValueError(
            f"data.omega_lo / data.omega_hi: this data box is written for system {written_for!r}, "
            f"not {system.name!r}; give the box of starts of yours, data.omega_lo=[...] "
            f"data.omega_hi=[...] ({system.n} values each: {', '.join(system.state_names)})"
        )
    lo, hi = vector(cfg, "data.omega_lo", system.n), vector(cfg, "data.omega_hi", system.n)
    require(
        all(a <= b for a, b in zip(lo, hi, strict=True)),
        "data.omega_lo",
        f"must be <= data.omega_hi entry by entry, got {lo} and {hi}",
    )


def get_data(
    cfg: DictConfig,
    system: ControlAffineSystem,
    backup: BackupPolicy,
    seed: int | None = None,
    n_trajectories: int | None = None,
) -> TrajectoryDataset:
    """Simulate backup trajectories (from the box, or the collector plug-in), or load recorded ones when
    `data.path` is set.

    Args:
        cfg: the composed config (its `data` node).
        system: the run's system.
        backup: its backup policy.
        seed: overrides cfg.seed (e.g. for a calibration set).
        n_trajectories: overrides data.n_trajectories.

    Returns:
        The trajectories.

    Raises:
        ValueError: recorded data of another state dimension, or what the loader or collector refuses.
    """
    d = cfg.data
    if d.path is not None:
        ds = load_dataset(data_file(d.path), Ts=d.get("Ts"))
        if ds.n != system.n:
            raise ValueError(
                f"data.path: trajectories have {ds.n} states, system {system.name} has {system.n}"
            )
        K = cfg.get("horizon")
        if K is not None and int(ds.lengths.min()) < int(K) + 1:
            short = int((ds.lengths < int(K) + 1).sum())
            log.warning(
                "data.path: %d of %d recorded trajectories have fewer than horizon + 1 = %d samples "
                "(shortest %d); continuing them by the simulated backup %s from their last state, so "
                "their starts get a %d-step future for the bound and the margins "
                "(meta['recorded_lengths'] keeps what was recorded)",
                short,
                ds.n_trajectories,
                int(K) + 1,
                int(ds.lengths.min()),
                backup.name,
                int(K),
            )
            ds = extend_with_backup(ds, system, backup, float(d.ts), int(K) + 1)
        return ds
    n = int(d.n_trajectories) if n_trajectories is None else int(n_trajectories)
    seed = int(cfg.seed) if seed is None else int(seed)
    progress = bool(cfg.get("progress", True))
    if d.get("collector") is not None:
        return build(
            d.collector,
            "data.collector",
            system,
            backup,
            n,
            int(d.n_samples),
            float(d.Ts),
            float(d.ts),
            seed=seed,
            progress=progress,
        )
    return collect_backup_data(
        system,
        backup,
        list(d.omega_lo),
        list(d.omega_hi),
        n,
        int(d.n_samples),
        float(d.Ts),
        float(d.ts),
        seed=seed,
        progress=progress,
    )
