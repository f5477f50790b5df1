"""Input checks shared by every public entry point: clear errors that name the argument."""

from __future__ import annotations

import numpy as np
import torch

from kcbf._arrays import all_finite


def as_state_batch(x, n: int, name: str = "x", allow_nonfinite: bool = False) -> torch.Tensor:
    """Check and return a batch of states as a float64 tensor.

    Args:
        x: (B, n) float64 torch tensor or numpy array. A single state (n,) is not accepted: the batch
            dimension is part of the contract.
        n: expected state dimension.
        name: argument name used in error messages.
        allow_nonfinite: skip the NaN/inf check (the filter handles those itself).

    Returns:
        (B, n) float64 tensor (no copy when the input already is one).

    Raises:
        ValueError: wrong type, dtype, shape, or non-finite entries.
    """
    if isinstance(x, np.ndarray):
        return torch.from_numpy(as_state_array(x, n, name, allow_nonfinite))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a (B, {n}) float64 torch.Tensor, got {type(x).__name__}")
    if x.dtype != torch.float64:
        raise ValueError(f"{name}: expected dtype torch.float64, got {x.dtype}")
    if x.layout is not torch.strided:
        raise ValueError(f"{name}: expected a dense tensor, got layout {x.layout} (call .to_dense() first)")
    _check_shape(tuple(x.shape), n, name)
    if not allow_nonfinite and not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{name}: contains NaN or inf (first at index {tuple(bad)})")
    return x


def as_state_array(x, n: int, name: str = "x", allow_nonfinite: bool = False) -> np.ndarray:
    """`as_state_batch` returning a numpy array: the same checks and error messages, done with numpy for a
    numpy input (no conversion to torch; the per-step path of the filter; `as_state_batch` checks numpy
    input through it).

    Args:
        x: (B, n) float64 numpy array or torch tensor (then checked by `as_state_batch`).
        n, name, allow_nonfinite: as in `as_state_batch`.

    Returns:
        (B, n) float64 numpy array (the input itself for a numpy array; a view of a CPU tensor).

    Raises:
        ValueError: wrong type, dtype, shape, or non-finite entries.
    """
    if not isinstance(x, np.ndarray):
        return as_state_batch(x, n, name, allow_nonfinite).numpy()
    if x.dtype != np.float64:
        raise ValueError(f"{name}: expected dtype float64, got numpy {x.dtype}")
    _check_shape(x.shape, n, name)
    if not allow_nonfinite and not all_finite(x):
        bad = np.argwhere(~np.isfinite(x))[0].tolist()
        raise ValueError(f"{name}: contains NaN or inf (first at index {tuple(bad)})")
    return x


def _check_shape(shape: tuple, n: int, name: str) -> None:
    """(B, n) with B >= 1, else ValueError naming `name`."""
    if len(shape) != 2 or shape[1] != n:
        raise ValueError(f"{name}: expected shape (B, {n}), got {tuple(shape)}")
    if shape[0] == 0:
        raise ValueError(f"{name}: empty batch (B = 0)")


def check_finite_array(a: np.ndarray, name: str) -> None:
    """Raise ValueError naming `name` if `a` has NaN or inf."""
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
