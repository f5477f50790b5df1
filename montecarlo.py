"""Monte Carlo safety report of a swarm scenario: E seeded episodes with random start perturbations;
writes episodes.jsonl, summary.json, summary.md and figures into the Hydra run folder.

    python montecarlo.py experiment=dubins_swarm mc.episodes=50
"""

import hydra
from omegaconf import DictConfig

from kcbf.cli import check_launcher
from kcbf.pipeline import run


@hydra.main(config_path="kcbf/conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    return run("montecarlo", cfg)


if __name__ == "__main__":
    check_launcher()  # hydra/launcher=slurm without kcbf[slurm]: say what to install
    main()
