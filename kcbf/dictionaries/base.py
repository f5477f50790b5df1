"""`Dictionary`: the lift phi and its exact Jacobian."""

from __future__ import annotations

import abc

import torch
from numpy.typing import ArrayLike
from torch import nn


class Dictionary(nn.Module, abc.ABC):
    """Contract.

    forward(x: (B, n)) -> (B, D)         the lifted state z = phi(x)
    jacobian(x: (B, n)) -> (B, D, n)     d phi / dx, exact (analytic or autograd), never finite differences
    state_index: (n,) long               phi(x)[:, state_index] == x, so C_x is a selector
    lipschitz_bound(lo, hi) -> float     a sound Lipschitz constant of phi on the box [lo, hi]
    spec() -> dict                       plain-type description, enough to rebuild it (checkpoints)
    from_spec(spec) -> Dictionary        (classmethod) the dictionary `spec` describes; its trained tensors
                                         come after, from `load_state_dict`

    A checkpoint records the class ("package.module.QualName"), `spec()` and `state_dict()`;
    `kcbf.load_controller` rebuilds it as ``cls.from_spec(spec)`` and loads the state_dict (a class outside
    kcbf only with ``allow_imports=True``).
    """

    n: int
    D: int

    @abc.abstractmethod
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The lifted state z = phi(x).

        Args:
            x: (B, n) states.

        Returns:
            (B, D) features; the columns `state_index` are x itself.
        """

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """The exact Jacobian d phi / dx (autograd here; subclasses with a closed form override it).

        Args:
            x: (B, n) states.

        Returns:
            (B, D, n) Jacobians.
        """
        jac = torch.func.vmap(torch.func.jacrev(lambda xi: self.forward(xi[None])[0]))
        return jac(x)

    @property
    @abc.abstractmethod
    def state_index(self) -> torch.Tensor:
        """(n,) long: phi(x)[:, state_index] == x, so C_x is a selector."""

    def selector(self) -> torch.Tensor:
        """C_x (n, D) float64 with C_x phi(x) = x."""
        C = torch.zeros(self.n, self.D, dtype=torch.float64)
        C[torch.arange(self.n), self.state_index] = 1.0
        return C

    @abc.abstractmethod
    def lipschitz_bound(self, lo: ArrayLike, hi: ArrayLike) -> float:
        """A sound Lipschitz constant of phi on a box (a certificate, not an estimate).

        Args:
            lo: (n,) lower corner of the box.
            hi: (n,) upper corner.

        Returns:
            L with ||phi(x) - phi(y)|| <= L ||x - y|| for x, y in [lo, hi].
        """

    @abc.abstractmethod
    def spec(self) -> dict:
        """A plain-type description (dict, list, str, int, float, bool, None), enough for `from_spec` to
        rebuild the dictionary before its trained tensors are loaded (checkpoints)."""

    @classmethod
    def from_spec(cls, spec: dict) -> Dictionary:
        """Rebuild a dictionary from its `spec`, before its state_dict is loaded.

        Args:
            spec: the output of `spec`.

        Returns:
            The dictionary it describes.

        Raises:
            NotImplementedError: the class cannot be rebuilt (the default).
        """
        raise NotImplementedError(f"{cls.__name__} has no from_spec: checkpoints cannot rebuild it")
