"""Compose the project's Hydra config without the command line (for tests and notebooks)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

CONF_DIR = Path(__file__).resolve().parent / "conf"


def load_config(overrides: list[str] | None = None, config_dir: str | Path | None = None) -> DictConfig:
    """`hydra.compose` of the packaged config (kcbf/conf/config.yaml) with command-line style overrides, e.g.
    ``load_config(["experiment=dubins_obstacle", "data.n_trajectories=100"])``, read as the command line is
    (`kcbf.pipeline.plugins.apply_overrides`: ``system._target_=mymod.MyRobot`` replaces the node).

    Args:
        overrides: Hydra overrides.
        config_dir: a folder of the user's configs searched too (as ``--config-dir`` does), e.g. one with
            system/my_robot.yaml for ``system=my_robot``.
    """
    from hydra import compose, initialize_config_dir

    from kcbf.pipeline.plugins import apply_overrides

    overrides = list(overrides or [])
    if config_dir is not None:
        extra = Path(config_dir).resolve()
        if not extra.is_dir():
            raise FileNotFoundError(f"config_dir: no such folder {str(extra)!r}")
        overrides.append(f"hydra.searchpath=[file://{extra}]")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    return apply_overrides(cfg, overrides)
