"""kcbf: control barrier functions from learned Koopman operators."""

__version__ = "0.1.0"

from kcbf.export import CheckpointError, Controller, load_controller  # noqa: E402

__all__ = ["CheckpointError", "Controller", "load_controller", "__version__"]
