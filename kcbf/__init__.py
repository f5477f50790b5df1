"""kcbf: control barrier functions from learned Koopman operators."""

__version__ = "0.1.0"

from kcbf.export import CheckpointError, Controller, load_controller  # noqa: E402
from kcbf.reference_data import register_resolver as _register_resolver  # noqa: E402

# ${kcbf_data:...} in configs: every entry point (train.py, the kcbf-* scripts, kcbf.config.load_config)
# imports kcbf before Hydra composes and resolves a config.
_register_resolver()

__all__ = ["CheckpointError", "Controller", "load_controller", "__version__"]
