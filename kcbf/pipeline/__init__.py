"""The only package that knows both sides: it builds the task side (system, backup, data, scenario) from
`_target_` configs and runs the method side over it.

    train(cfg, run_dir)         data -> fit -> bound -> (margins) -> controller.pt   (kcbf.pipeline.training)
    evaluate(cfg, run_dir)      checkpoint -> filter -> closed loop -> metrics       (any scenario plug-in)
    monte_carlo(cfg, run_dir)   seeded perturbed episodes of any scenario
    episode(cfg, ctrl)          one episode of the configured scenario, nothing written (notebooks, tests)

Every function takes an OmegaConf config (the Hydra one, or `kcbf.config.load_config(...)` in tests and
notebooks) and a run folder.
"""

from kcbf.pipeline.checks import check_config
from kcbf.pipeline.common import format_table, user_path
from kcbf.pipeline.data import get_data
from kcbf.pipeline.evaluation import episode, evaluate, monte_carlo
from kcbf.pipeline.fit import build_dictionary, fit_controller, fit_model, validate_controller
from kcbf.pipeline.run import run
from kcbf.pipeline.scenarios import make_scenario
from kcbf.pipeline.training import train
from kcbf.pipeline.world import load_checked_controller, make_world

__all__ = [
    "build_dictionary",
    "check_config",
    "episode",
    "evaluate",
    "fit_controller",
    "fit_model",
    "format_table",
    "get_data",
    "load_checked_controller",
    "make_scenario",
    "make_world",
    "monte_carlo",
    "run",
    "train",
    "user_path",
    "validate_controller",
]
