"""Console scripts (installed with the package): kcbf-train, kcbf-eval, kcbf-montecarlo, kcbf-sweep.

Each is the Hydra application of the top-level script of the same name (train.py, eval.py, montecarlo.py)
over the configs packaged in kcbf/conf; a user's config folder joins them with ``--config-dir DIR`` (or
``hydra.searchpath=[file://DIR]``), e.g.

    kcbf-train --config-dir my_robot/conf experiment=my_robot hydra.run.dir=runs/train
"""

from __future__ import annotations

import importlib.util
import sys

import hydra
from omegaconf import DictConfig

# hydra/launcher=<name> options whose Hydra plugin is an optional extra: (plugin module, pip requirement)
OPTIONAL_LAUNCHERS = {"slurm": ("hydra_plugins.hydra_submitit_launcher", "kcbf[slurm]")}


def check_launcher(argv: list[str] | None = None) -> None:
    """Exit naming the extra to install when the command line (default: ``sys.argv[1:]``) picks a launcher
    whose Hydra plugin is not installed: without it Hydra only says that ``hydra/launcher/submitit_slurm`` is
    not found. Runs before Hydra composes the config (train.py, eval.py, montecarlo.py, the kcbf-* scripts).

    Raises:
        SystemExit: with the message, e.g. for ``hydra/launcher=slurm`` without hydra-submitit-launcher.
    """
    for arg in sys.argv[1:] if argv is None else argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == "hydra/launcher" and value in OPTIONAL_LAUNCHERS:
            module, extra = OPTIONAL_LAUNCHERS[value]
            if importlib.util.find_spec(module) is None:
                raise SystemExit(
                    f"{arg}: the launcher's Hydra plugin ({module}) is not installed; "
                    f"install it with: pip install '{extra}'"
                )


def _main(task: str) -> None:
    from kcbf.pipeline import run

    check_launcher()
    if not any(a.startswith("hydra.job.name=") for a in sys.argv[1:]):
        sys.argv.append(f"hydra.job.name={task}")  # the run folder outputs/<task>/... as the scripts name it

    @hydra.main(config_path="conf", config_name="config", version_base="1.3")
    def app(cfg: DictConfig) -> float:
        return run(task, cfg)

    app()


def train() -> None:
    """kcbf-train: fit the Koopman backup model, its certified bound (and margins); writes controller.pt."""
    _main("train")


def evaluate() -> None:
    """kcbf-eval: run the configured scenario with the safety filter; writes metrics.json, rollouts and
    figures."""
    _main("eval")


def montecarlo() -> None:
    """kcbf-montecarlo: seeded perturbed episodes of the configured scenario; writes a safety report."""
    _main("montecarlo")


def sweep() -> None:
    """kcbf-sweep: the tables of a multirun folder (`kcbf.sweep`)."""
    from kcbf.sweep import main

    main()
