"""Run a scenario with the robust Koopman CBF filter; writes metrics.json, rollout.npz and path.png.

    python eval.py experiment=dubins_obstacle checkpoint=PATH/controller.pt
"""

import hydra
from omegaconf import DictConfig

from kcbf.cli import check_launcher
from kcbf.pipeline import run


@hydra.main(config_path="kcbf/conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return run("eval", cfg)


if __name__ == "__main__":
    check_launcher()  # hydra/launcher=slurm without kcbf[slurm]: say what to install
    main()
