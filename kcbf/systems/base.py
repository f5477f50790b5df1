"""Abstract control-affine system x_dot = f(x) + g(x) u, batched over the first dimension."""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from kcbf.dictionaries.base import Dictionary
    from kcbf.systems.symmetry import Symmetry


class ControlAffineSystem(abc.ABC):
    """Contract for every system, shipped or a user's: everything the pipeline reads is declared here, with
    a default that is correct or loud.

    Attributes:
        name: a label stored in checkpoints and printed in messages (default: the class name).
        version: bump whenever the dynamics change, so old checkpoints are recognised (default "0").
        n: state dimension (required).
        m: input dimension (required).
        state_names: labels of the state coordinates for plots and metrics (default x0, x1, ...).
        input_names: labels of the inputs (default u0, u1, ...).
        u_min: (m,) float64 lower input bounds (default -u_max).
        u_max: (m,) float64 upper input bounds (required): [u_min, u_max] is the input set U of the paper.
        position_coords: indices of the Cartesian position in x: what barriers constrain and what the error
            bound bounds (default (): a system without one has no obstacle scenario).
        periodic_coords: {index: period} of coordinates the flow is periodic in (Phi(x + P e_j) =
            Phi(x) + P e_j), e.g. a heading angle. Generic dictionaries lift them as angles (cos, sin); the
            controller predicts from such a coordinate wrapped towards its data (`kcbf.export.Controller`).
        translation_coords: the coordinates the closed-loop flow is equivariant to under shifts
            (Phi(x + d e_j) = Phi(x) + d e_j; positions of a robot whose dynamics and backup ignore where it
            is). The error bound carries recorded futures along them instead of measuring a distance there
            (`symmetry`); declaring none is correct but makes the bound much larger (default ()).
        prediction_frames: {name: keyword arguments} of frames a model may predict in (e.g. the quadrotor's
            "yaw" frame, `kcbf.koopman.frame`); default {}.

    Optional capability (None here; a system offers it by defining the method, and the method side asks
    ``callable(getattr(system, name, None))``):

        linear_dynamics() -> (F (n, n), G (n, m)) float64: the system IS x' = F x + G u (f(x) = F x,
            g(x) = G), stepped by the base RK4 `step` without a `project` rule. With a policy declaring
            `clipped_affine_feedback` kcbf certifies the bound's flow gains (`kcbf.bounds.pwa`); the
            declaration is checked against `f`, `g` and `step` at the anchors.
        step_np(x (B, n), u (B, m), dt) -> (B, n) float64: `step` in numpy, the same map to rounding; the
            closed-loop simulation (`kcbf.sim.closed_loop`) advances the world with it between control steps
            (torch's small-op dispatch costs more than the step, and leaves the filter's caches cold), and the
            pac checks simulate their true futures with it (`kcbf.backup.base.rollout_np`).

    Checkpoints record the class ("package.module.QualName"), `name`, `version` and `config()`;
    `kcbf.load_controller` rebuilds a system as ``cls(**config)``. A class outside kcbf is imported only
    with ``allow_imports=True``, else the object is passed (``system=MyRobot(...)``) and checked against the
    record.
    """

    version: str = "0"
    n: int
    m: int
    position_coords: tuple[int, ...] = ()
    periodic_coords: dict[int, float] = {}
    translation_coords: tuple[int, ...] = ()
    prediction_frames: dict[str, dict] = {}
    linear_dynamics: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None  # optional capability
    step_np: Callable[[np.ndarray, np.ndarray, float], np.ndarray] | None = None  # optional capability

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" not in cls.__dict__:  # each class its own default label
            cls.name = cls.__name__

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.__dict__.get("_state_names") or tuple(f"x{i}" for i in range(self.n))

    @state_names.setter
    def state_names(self, names) -> None:
        self.__dict__["_state_names"] = tuple(names)

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.__dict__.get("_input_names") or tuple(f"u{i}" for i in range(self.m))

    @input_names.setter
    def input_names(self, names) -> None:
        self.__dict__["_input_names"] = tuple(names)

    @property
    def max_speed(self) -> float:
        """Upper bound on ||d position / dt|| (used for the inter-sample margin of Assumption 1)."""
        raise NotImplementedError(f"{type(self).__name__} does not state a maximum speed")

    @property
    def max_acceleration(self) -> float:
        """Upper bound on ||d velocity / dt|| of the world (for the landing filter's inter-sample ground
        margin)."""
        raise NotImplementedError(f"{type(self).__name__} does not state a maximum acceleration")

    @property
    def u_min(self) -> torch.Tensor:
        """Lower input bounds (m,); symmetric bounds (-u_max) unless a system overrides it."""
        return -self.u_max

    @property
    @abc.abstractmethod
    def u_max(self) -> torch.Tensor:
        """Upper input bounds (m,) float64 (required): [u_min, u_max] is the input set U."""

    @abc.abstractmethod
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift f(x) of x_dot = f(x) + g(x) u.

        Args:
            x: (B, n) states.

        Returns:
            (B, n) drift vectors.
        """

    @abc.abstractmethod
    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix g(x) of x_dot = f(x) + g(x) u.

        Args:
            x: (B, n) states.

        Returns:
            (B, n, m) input matrices.
        """

    def g_np(self, x: np.ndarray) -> np.ndarray:
        """`g` in numpy for the per-control-step path: (B, n) float64 -> (B, n, m)."""
        with torch.no_grad():
            return self.g(torch.from_numpy(x)).numpy()

    def xdot(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Vector field f(x) + g(x) u.

        Args:
            x: (B, n) states.
            u: (B, m) inputs.

        Returns:
            (B, n) state derivatives.
        """
        return self.f(x) + torch.einsum("bnm,bm->bn", self.g(x), u)

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """Advance the true (world) system by dt with u held constant (zero-order hold).

        The default is one classical RK4 step followed by `project`; systems with a closed form override it.

        Args:
            x: (B, n) states.
            u: (B, m) inputs, held over the step.
            dt: step length (s).

        Returns:
            (B, n) states after dt.
        """
        k1 = self.xdot(x, u)
        k2 = self.xdot(x + 0.5 * dt * k1, u)
        k3 = self.xdot(x + 0.5 * dt * k2, u)
        k4 = self.xdot(x + dt * k3, u)
        return self.project(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Apply state constraints of the physical system (e.g. speed saturation). (B, n) -> (B, n)."""
        return x

    def clip_input(self, u: torch.Tensor) -> torch.Tensor:
        """Clamp inputs to [u_min, u_max]. (B, m) -> (B, m)."""
        return torch.maximum(torch.minimum(u, self.u_max), self.u_min)

    def xdot_np(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """`xdot` in numpy: (B, n), (B, m) float64 -> (B, n)."""
        with torch.no_grad():
            return self.xdot(torch.from_numpy(x), torch.from_numpy(u)).numpy()

    # ---- what the method side asks of a system ---------------------------------------------------------
    symmetry_kinds: tuple[str, ...] = ("auto", "translation", "none")

    def symmetry(self, kind: str = "auto") -> Symmetry:
        """The flow symmetry the error bound uses (`bound.symmetry`), on the position coordinates.

        Systems with more symmetry (the Dubins car's SE(2)) override this and extend `symmetry_kinds`.

        Args:
            kind: one of `symmetry_kinds`:

                - "translation": shifts of `translation_coords` (they must be position coordinates); the
                  other position coordinates are bounded as they are;
                - "none": no symmetry, distances measured in every coordinate (sound, larger);
                - "auto" (the default): "translation" when the system declares translation coordinates,
                  else "none".

        Returns:
            The symmetry object (`kcbf.systems.symmetry`) for the bound's output `position_coords`.

        Raises:
            ValueError: an unknown kind, no `position_coords`, or translation coordinates that are not
                position coordinates.
        """
        from kcbf.systems.symmetry import PartialTranslationSymmetry, Symmetry, TranslationSymmetry

        pos, tr = tuple(self.position_coords), tuple(self.translation_coords)
        if kind == "auto":
            kind = "translation" if tr else "none"
        if not pos:
            raise ValueError(
                f"bound.symmetry: system {self.name} declares no position_coords, the bound's "
                f"output; declare them in the system class"
            )
        periods = dict(self.periodic_coords)
        if kind == "none":
            return Symmetry(self.n, pos, periods)
        if kind == "translation":
            if not tr or not set(tr) <= set(pos):
                raise ValueError(
                    f"bound.symmetry=translation: system {self.name} declares "
                    f"translation_coords {list(tr)}; they must be non-empty position coordinates "
                    f"{list(pos)}"
                )
            if set(tr) == set(pos):
                return TranslationSymmetry(self.n, pos, periods)
            return PartialTranslationSymmetry(self.n, pos, tr, periods)
        raise ValueError(
            f"bound.symmetry: unknown symmetry {kind!r} for {self.name}; known: "
            f"{', '.join(self.symmetry_kinds)}"
        )

    def handcrafted_dictionary(self, **kwargs: Any) -> Dictionary:
        """The hand-crafted lift of this system (`dictionary=handcrafted`), if it has one.

        Args:
            **kwargs: options of the system's dictionary (the `dictionary` config node's keys).

        Returns:
            The dictionary.

        Raises:
            ValueError: the system has none (the default).
        """
        raise ValueError(
            f"dictionary=handcrafted: system {self.name} has no hand-crafted dictionary; use "
            f"dictionary=monomial or dictionary=neural"
        )

    def config(self) -> dict:
        """Constructor keyword arguments, stored in checkpoints so that `load_controller` can rebuild the
        system as ``cls(**config)`` and check a passed one (equal configs: the same values, exactly); a system
        whose constructor takes arguments must return them. Plain Python values only (dict, list, tuple, str,
        int, float, bool, None): a checkpoint is loaded with ``weights_only=True``."""
        return {}
