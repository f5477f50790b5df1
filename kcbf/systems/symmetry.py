"""Symmetries of a backup flow, used to measure distance to data only where the flow can differ.

If the closed loop commutes with a group action g (Phi(g x) = g Phi(x)), the true future of a data point x_d
can be carried to any state x that lies in the same orbit coordinate-wise: only the coordinates the flow is
*not* equivariant in need to be close (Remark 3 of the paper). Each symmetry offers (all arrays float64
numpy: the online path of the filter runs in numpy):

    relative(traj)       (N, K+1, n) -> (N, K+1, p): the bounded output components of a trajectory
                         expressed in the frame of its own initial state;
    apply(x, rel)        x: (B, n), rel: (B, C, K+1, p) -> (B, C, K+1, p): the same trajectories carried
                         to the frame of x;
    distance_coords      the coordinates in which |x_j - x_d,j| must be bounded by a flow gain;
    periods              for each distance coordinate, its period (0 = not periodic).
"""

from __future__ import annotations

import math

import numpy as np

from kcbf._arrays import as_index


class Symmetry:
    """Base: no symmetry, absolute outputs, distance over every coordinate.

    Args:
        n: state dimension.
        components: the bounded output coordinates (p of them, e.g. the position).
        periods: {coordinate: period} of periodic coordinates (angles); distances along them wrap.
    """

    kind = "none"

    def __init__(self, n: int, components: tuple[int, ...], periods: dict[int, float] | None = None):
        self.n = n
        self.components = tuple(int(c) for c in components)
        self.distance_coords = tuple(range(n))
        self._periods = dict(periods or {})

    @property
    def periods(self) -> tuple[float, ...]:
        """The period of each of `distance_coords` (0.0: not periodic)."""
        return tuple(float(self._periods.get(j, 0.0)) for j in self.distance_coords)

    def relative(self, traj: np.ndarray) -> np.ndarray:
        """The bounded output of recorded trajectories in the frame of each one's initial state.

        Args:
            traj: (N, K+1, n) trajectories, traj[:, 0] the initial states.

        Returns:
            (N, K+1, p) outputs (`components`), relative to the initial state's frame.
        """
        return traj[..., list(self.components)]

    def apply(self, x: np.ndarray, rel: np.ndarray) -> np.ndarray:
        """Carry relative outputs (from `relative`) to the frames of the states x.

        Args:
            x: (B, n) states.
            rel: (B, C, K+1, p) relative outputs, C candidates per state.

        Returns:
            (B, C, K+1, p) the outputs as futures of x.
        """
        return rel

    def kernel_spec(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """`apply` as the compiled bound kernel takes it (`kcbf.bounds.kernels.bound_one`): (heading, out,
        coord) with out = R(x[heading]) rel + shifts, R the planar rotation of output components 0 and 1 by
        x[heading] (heading -1: none) and out[..., out_s] += x[coord_s]. None for a symmetry it cannot
        express (a subclass with its own `apply`): the numpy path answers."""
        if type(self).apply is not Symmetry.apply:
            return None
        return -1, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)

    def config(self) -> dict:
        """Plain values that `make_symmetry` rebuilds this symmetry from (stored in checkpoints)."""
        return {
            "kind": self.kind,
            "n": self.n,
            "components": list(self.components),
            "periods": {str(k): v for k, v in self._periods.items()},
        }


NoSymmetry = Symmetry


class TranslationSymmetry(Symmetry):
    """The flow commutes with translations of the bounded components (e.g. X and Y); distances are measured
    in the other coordinates.

    Args:
        n: state dimension.
        components: the bounded, translated coordinates.
        periods: {coordinate: period} of periodic coordinates.
    """

    kind = "translation"

    def __init__(self, n: int, components: tuple[int, ...], periods: dict[int, float] | None = None):
        super().__init__(n, components, periods)
        self.distance_coords = tuple(j for j in range(n) if j not in self.components)

    def relative(self, traj: np.ndarray) -> np.ndarray:
        p = traj[..., list(self.components)]
        return p - p[:, :1]

    def apply(self, x: np.ndarray, rel: np.ndarray) -> np.ndarray:
        return x[:, None, None, list(self.components)] + rel

    def kernel_spec(self):
        if type(self).apply is not TranslationSymmetry.apply:
            return None
        p = len(self.components)
        return -1, np.arange(p, dtype=np.int64), np.array(self.components, dtype=np.int64)


class PartialTranslationSymmetry(Symmetry):
    """The flow commutes with translations of the coordinates in `translated`, a subset of the bounded
    `components`; the other components are invariant under those translations (e.g. the quadrotor's
    altitude under horizontal shifts). Output: all components, the translated ones relative to the start.

    Args:
        n: state dimension.
        components: the bounded output coordinates.
        translated: the translated coordinates, a subset of `components`.
        periods: {coordinate: period} of periodic coordinates.

    Raises:
        ValueError: translated coordinates that are not bounded components.
    """

    kind = "partial_translation"

    def __init__(
        self,
        n: int,
        components: tuple[int, ...],
        translated: tuple[int, ...],
        periods: dict[int, float] | None = None,
    ):
        super().__init__(n, components, periods)
        self.translated = tuple(int(c) for c in translated)
        if not set(self.translated) <= set(self.components):
            raise ValueError("PartialTranslationSymmetry: translated coordinates must be bounded components")
        self.distance_coords = tuple(j for j in range(n) if j not in self.translated)
        self._shift = [i for i, c in enumerate(self.components) if c in self.translated]

    def relative(self, traj: np.ndarray) -> np.ndarray:
        p = traj[..., list(self.components)].copy()
        p[..., self._shift] -= p[:, :1, self._shift]
        return p

    def apply(self, x: np.ndarray, rel: np.ndarray) -> np.ndarray:
        out = rel.copy()
        out[..., self._shift] += x[:, None, None, list(self.translated)]
        return out

    def kernel_spec(self):
        if type(self).apply is not PartialTranslationSymmetry.apply:
            return None
        return -1, np.array(self._shift, dtype=np.int64), np.array(self.translated, dtype=np.int64)

    def config(self) -> dict:
        return {**super().config(), "translated": list(self.translated)}


class SE2Symmetry(Symmetry):
    """Planar rigid motions: translations of (X, Y) and rotations of the heading theta, with positions
    rotated about the initial point. Distances are measured in the coordinates other than X, Y and theta.

    Args:
        n: state dimension.
        components: the two planar position coordinates (X, Y).
        heading: the heading coordinate theta.
        periods: {coordinate: period} of periodic coordinates.

    Raises:
        ValueError: components that are not two coordinates.
    """

    kind = "se2"

    def __init__(
        self, n: int, components: tuple[int, ...], heading: int, periods: dict[int, float] | None = None
    ):
        super().__init__(n, components, periods)
        if len(self.components) != 2:
            raise ValueError("SE2Symmetry: components must be the two planar position coordinates")
        self.heading = int(heading)
        self._comp = as_index(self.components)
        self.distance_coords = tuple(j for j in range(n) if j not in (*self.components, self.heading))

    def relative(self, traj: np.ndarray) -> np.ndarray:
        p = traj[..., list(self.components)]
        d = p - p[:, :1]
        th = traj[:, 0, self.heading]
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        # rotate by -theta0: body frame of the initial state
        return np.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]), axis=-1)

    def apply(self, x: np.ndarray, rel: np.ndarray) -> np.ndarray:
        if x.shape[0] == 1 and math.isfinite(x[0, self.heading]):  # one state: rel Rz(theta)^T + p
            th = float(x[0, self.heading])
            c, s = math.cos(th), math.sin(th)
            out = rel @ np.array([[c, s], [-s, c]])
            out += x[0, self._comp]
            return out
        th = x[:, self.heading]
        c, s = np.cos(th)[:, None, None], np.sin(th)[:, None, None]
        px = x[:, None, None, self.components[0]]
        py = x[:, None, None, self.components[1]]
        out = np.empty_like(rel)
        out[..., 0] = px + c * rel[..., 0] - s * rel[..., 1]
        out[..., 1] = py + s * rel[..., 0] + c * rel[..., 1]
        return out

    def kernel_spec(self):
        if type(self).apply is not SE2Symmetry.apply:
            return None
        return self.heading, np.arange(2, dtype=np.int64), np.array(self.components, dtype=np.int64)

    def config(self) -> dict:
        return {**super().config(), "heading": self.heading}


def make_symmetry(cfg: dict) -> Symmetry:
    """Rebuild a symmetry from its `config()`.

    Args:
        cfg: the dict `Symmetry.config` returned.

    Returns:
        The symmetry of that kind.

    Raises:
        ValueError: an unknown kind.
    """
    kind = cfg["kind"]
    periods = {int(k): float(v) for k, v in cfg.get("periods", {}).items()}
    comps = tuple(cfg["components"])
    if kind == "none":
        return Symmetry(cfg["n"], comps, periods)
    if kind == "translation":
        return TranslationSymmetry(cfg["n"], comps, periods)
    if kind == "partial_translation":
        return PartialTranslationSymmetry(cfg["n"], comps, tuple(cfg["translated"]), periods)
    if kind == "se2":
        return SE2Symmetry(cfg["n"], comps, cfg["heading"], periods)
    raise ValueError(
        f"bound.symmetry: unknown kind {kind!r}; known: none, translation, partial_translation, se2"
    )
