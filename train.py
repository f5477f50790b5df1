"""Train a Koopman backup model and its certified bound; writes controller.pt into the Hydra run folder.

    python train.py experiment=dubins_obstacle
"""

import hydra
from omegaconf import DictConfig

from kcbf.cli import check_launcher
from kcbf.pipeline import run


@hydra.main(config_path="kcbf/conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return run("train", cfg)


if __name__ == "__main__":
    check_launcher()  # hydra/launcher=slurm without kcbf[slurm]: say what to install
    main()
