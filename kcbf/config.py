"""Compose the project's Hydra config without the command line (for tests and notebooks)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def load_config(overrides: list[str] | None = None, config_dir: str | Path | None = None) -> DictConfig:
    """`hydra.compose` of conf/config.yaml with command-line style overrides, e.g.
    ``load_config(["experiment=dubins_obstacle", "data.n_trajectories=100"])``."""
    from hydra import compose, initialize_config_dir

    conf = Path(config_dir) if config_dir is not None else CONF_DIR
    if not (conf / "config.yaml").exists():
        raise FileNotFoundError(f"config: no config.yaml in {conf} (pass config_dir=)")
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides or []))
