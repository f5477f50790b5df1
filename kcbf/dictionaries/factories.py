"""The dictionaries a config can name (``dictionary._target_``), built for the system at hand.

Every factory is called ``factory(ctx, **options)`` with a `LiftContext` (the system, its backup, the training
data, the bound's symmetry) and reads what it needs from the system's declared contract
(`kcbf.systems.base.ControlAffineSystem`): angle coordinates are the system's `periodic_coords`, the
coordinates a flow is equivariant to are its `translation_coords` and the bound's symmetry. Nothing here
asks which robot it serves; a system with a hand-crafted lift offers it through `handcrafted_dictionary`.

A factory's ``fit`` attribute says how the pipeline fits the model on its lift (`kcbf.pipeline.fit`):
"closed_form" (least squares), "gated" (one closed-form block per band) or "learned" (the trainer first).
A user's factory without the attribute is fitted in closed form.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from kcbf.dictionaries.base import Dictionary
from kcbf.dictionaries.eigenfunction import make_eigenfunction_dictionary
from kcbf.dictionaries.gated import GatedDictionary
from kcbf.dictionaries.neural import NeuralDictionary
from kcbf.dictionaries.polytrig import monomial_dictionary

if TYPE_CHECKING:
    from kcbf.backup.base import BackupPolicy
    from kcbf.data.dataset import TrajectoryDataset
    from kcbf.systems.base import ControlAffineSystem
    from kcbf.systems.symmetry import Symmetry


@dataclass
class LiftContext:
    """What a dictionary factory may use.

    Attributes:
        system: the system (`ControlAffineSystem`).
        backup: its backup policy (`BackupPolicy`).
        data: the training data (`TrajectoryDataset`), None in a dry build that only checks the options.
        symmetry: the bound's symmetry (`kcbf.systems.symmetry.Symmetry`).
        Ts: sampling period of the data (s).
        ts: inner (hold) step of the data (s).
        seed: the run's seed.
    """

    system: ControlAffineSystem
    backup: BackupPolicy
    data: TrajectoryDataset | None
    symmetry: Symmetry
    Ts: float
    ts: float
    seed: int = 0

    def box(self) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
        """The box of the training states.

        Returns:
            (lo, hi), (n,) each, or (None, None) without data.
        """
        if self.data is None:
            return None, None
        states = np.concatenate([self.data.x[i, :L] for i, L in enumerate(self.data.lengths)])
        return states.min(0), states.max(0)


def _angles(ctx: LiftContext, value, key: str, allowed: set[int] | None = None) -> list[int]:
    """`dictionary.angle_coords`: "auto" (the system's periodic coordinates of period 2 pi) or a list, each of
    which the system declares periodic (or `allowed` adds, e.g. an SE(2) heading)."""
    periodic = {int(j): float(P) for j, P in dict(ctx.system.periodic_coords).items()}
    ok = set(periodic) | (allowed or set())
    if value == "auto":
        out = sorted(ok)
    else:
        out = [int(j) for j in value]
        bad = [j for j in out if j not in ok]
        if bad:
            raise ValueError(
                f"{key}: {bad} are not angle coordinates of system {ctx.system.name} (its "
                f"periodic_coords: {sorted(periodic) or 'none'}); declare them in the system or "
                f"leave {key}=auto"
            )
    off = [j for j in out if j in periodic and not math.isclose(periodic[j], 2 * math.pi, rel_tol=1e-12)]
    if off:
        raise ValueError(
            f"{key}: coordinates {off} have periods {[periodic[j] for j in off]}; this dictionary "
            f"lifts angles of period 2 pi (cos x, sin x) only"
        )
    return out


def handcrafted(ctx: LiftContext, **options: Any) -> Dictionary:
    """The system's own hand-crafted lift.

    Args:
        ctx: the build context.
        **options: passed to `system.handcrafted_dictionary`.

    Returns:
        The system's dictionary.
    """
    return ctx.system.handcrafted_dictionary(**options)


def monomial(
    ctx: LiftContext,
    degree: int = 3,
    poly_coords: Sequence[int] | str = "auto",
    angle_coords: Sequence[int] | str = "auto",
    trig_degree: int | None = None,
) -> Dictionary:
    """[1, x, monomials up to `degree`, cos/sin of the angle coordinates times monomials up to `trig_degree`].

    See `kcbf.dictionaries.polytrig.monomial_dictionary`.

    Args:
        ctx: the build context.
        degree: highest total degree of the monomials.
        poly_coords: the coordinates in the monomials; "auto": those that are neither angles nor
            translation coordinates of the system (positions of a translation-invariant flow enter linearly).
        angle_coords: the angles lifted as cos/sin; "auto": the system's periodic coordinates (period 2 pi).
        trig_degree: highest degree of the monomials multiplying cos/sin (None: degree - 1).

    Returns:
        The dictionary.

    Raises:
        ValueError: angle coordinates the system does not declare periodic, or of another period than 2 pi.
    """
    n = ctx.system.n
    angles = _angles(ctx, angle_coords, "dictionary.angle_coords")
    if poly_coords == "auto":
        skip = set(angles) | {int(j) for j in ctx.system.translation_coords}
        poly_coords = [j for j in range(n) if j not in skip]
    return monomial_dictionary(
        n, degree=int(degree), angle_coords=angles, poly_coords=list(poly_coords), trig_degree=trig_degree
    )


def rest_set(data: TrajectoryDataset, tolerance: float = 0.1) -> tuple[list[int], list[float]]:
    """The backup's rest set as the data show it: the coordinates in which the recorded trajectories end at
    one value.

    A coordinate j is a rest coordinate when the spread (5% to 95% quantile) of the trajectories' last states
    in j is below `tolerance` times the range of all training states in j; its rest value is their median.
    Dubins braking: v (every trajectory ends stopped, v = 0); a hovering quadrotor: tilt, velocities, rates
    and rotor speeds (position and yaw end anywhere); a loop with an isolated equilibrium: every coordinate.

    Args:
        data: the training trajectories (they must run until the backup has (nearly) settled).
        tolerance: the spread allowed, relative to the coordinate's range.

    Returns:
        (coordinates, values): sorted rest coordinates and their rest values (empty when none settles).
    """
    ends = np.stack([data.x[i, L - 1] for i, L in enumerate(data.lengths)])
    states = np.concatenate([data.x[i, :L] for i, L in enumerate(data.lengths)])
    span = states.max(0) - states.min(0)
    q05, q50, q95 = np.quantile(ends, [0.05, 0.5, 0.95], axis=0)
    coords = [j for j in range(data.n) if span[j] > 0 and q95[j] - q05[j] < tolerance * span[j]]
    return coords, [float(q50[j]) for j in coords]


def neural(
    ctx: LiftContext,
    width: int = 32,
    depth: int = 2,
    features: int = 8,
    activation: str = "tanh",
    input_coords: Sequence[int] | str | None = "auto",
    angle_coords: Sequence[int] | str = "auto",
    rest_coords: Sequence[int] | str | None = None,
    rest_tolerance: float = 0.1,
    modulate_coords: Sequence[int] | str | None = "auto",
) -> Dictionary:
    """phi(x) = [1, x, f(x)] (`kcbf.dictionaries.neural.NeuralDictionary`), normalised on the data box.

    Args:
        ctx: the build context (its data give the normalisation box and the rest set, its seed the initial
            weights).
        width: hidden units per layer of the MLP N.
        depth: hidden layers.
        features: outputs of N (learned features before the modulation).
        activation: "tanh" or "softplus" (the Lipschitz certificates assume a 1-Lipschitz activation).
        input_coords: the coordinates N sees; "auto": those the backup flow is not invariant to under the
            bound's symmetry (an SE(2) heading too unless it is modulated: the features then turn with it);
            None: all.
        angle_coords: which of them are angles (fed as cos/sin); "auto": those the system declares periodic.
        rest_coords: the rest gate's coordinates; "auto": where the data's trajectories end at one value
            (`rest_set`), values from the data, unless every coordinate settles (an isolated equilibrium:
            no gate); None or [] (default): no gate; a list: those, values from the data.
        rest_tolerance: `rest_set`'s tolerance (auto).
        modulate_coords: angles whose (cos, sin) multiply the features; "auto": the bound's SE(2) heading
            (Dubins: theta), none otherwise; None or []: no modulation.

    Returns:
        The (untrained) dictionary.

    Raises:
        ValueError: width, depth or features not an integer >= 1, bad coordinates.
    """
    sym = ctx.symmetry
    heading = getattr(sym, "heading", None)
    if modulate_coords == "auto":
        modulate = [] if heading is None else [int(heading)]
    else:
        modulate = [] if modulate_coords is None else [int(j) for j in modulate_coords]
        extra_angle = None if heading is None else {int(heading)}
        allowed = _angles(ctx, "auto", "dictionary.modulate_coords", extra_angle)
        bad = [j for j in modulate if j not in allowed]
        if bad:
            raise ValueError(
                f"dictionary.modulate_coords: {bad} are not angle coordinates of system {ctx.system.name} "
                "(its periodic_coords or the bound's SE(2) heading)"
            )
    extra = {int(heading)} if heading is not None and int(heading) not in modulate else set()
    if input_coords == "auto":
        input_coords = sorted(set(sym.distance_coords) | extra)
    elif input_coords is None:  # every coordinate
        input_coords = range(ctx.system.n)
    input_coords = [int(j) for j in input_coords]
    if angle_coords == "auto":
        angles = [j for j in _angles(ctx, "auto", "dictionary.angle_coords", extra) if j in input_coords]
    else:
        angles = _angles(ctx, angle_coords, "dictionary.angle_coords", extra)
    for key, val in (("width", width), ("depth", depth), ("features", features)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"dictionary.{key}: must be an integer >= 1, got {val!r}")
    if not (isinstance(rest_tolerance, (int, float)) and 0 < float(rest_tolerance) < 1):
        raise ValueError(f"dictionary.rest_tolerance: must be in (0, 1), got {rest_tolerance!r}")
    rest, values = [], []
    if rest_coords is not None and rest_coords != [] and ctx.data is not None:
        found, found_values = rest_set(ctx.data, float(rest_tolerance))
        if rest_coords == "auto" and len(found) < ctx.system.n:
            rest, values = found, found_values
        elif rest_coords == "auto":  # an isolated equilibrium: no gate (measured: the slow manifold's
            rest, values = [], []  # eigenvalue mu1^2 is missed by 1.3e-2 with it, 2e-4 without)
        else:
            rest = [int(j) for j in rest_coords]
            ends = np.stack([ctx.data.x[i, L - 1] for i, L in enumerate(ctx.data.lengths)])
            values = [float(np.median(ends[:, j])) for j in rest]
    elif rest_coords not in (None, "auto") and list(rest_coords):
        rest = [int(j) for j in rest_coords]  # a dry build: only the indices are checked
        values = [0.0] * len(rest)
    lo, hi = ctx.box()
    return NeuralDictionary(
        ctx.system.n,
        width=width,
        depth=depth,
        features=features,
        activation=activation,
        lo=lo,
        hi=hi,
        input_coords=input_coords,
        angle_coords=angles,
        seed=ctx.seed,
        rest_coords=rest,
        rest_values=values,
        modulate_coords=modulate,
    )


def eigenfunction(
    ctx: LiftContext, degree: int = 2, width: int = 32, depth: int = 2, activation: str = "tanh"
) -> Dictionary:
    """Eigenfunctions of the linearised backup loop composed with a learned diffeomorphism.

    See `kcbf.dictionaries.eigenfunction.make_eigenfunction_dictionary`.

    Args:
        ctx: the build context (system, backup, Ts, ts, data box, seed).
        degree: highest degree of the eigenfunction products.
        width: hidden units per layer of the diffeomorphism's network.
        depth: its hidden layers.
        activation: its activation.

    Returns:
        The (untrained) dictionary.

    Raises:
        ValueError: a bad option, or a backup loop without a hyperbolic equilibrium (or not C^1).
    """
    for key, val in (("degree", degree), ("width", width), ("depth", depth)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"dictionary.{key}: must be an integer >= 1, got {val!r}")
    lo, hi = ctx.box()
    return make_eigenfunction_dictionary(
        ctx.system,
        ctx.backup,
        Ts=ctx.Ts,
        ts=ctx.ts,
        degree=degree,
        width=width,
        depth=depth,
        activation=activation,
        lo=lo,
        hi=hi,
        seed=ctx.seed,
    )


def gated(
    ctx: LiftContext,
    base: dict,
    coord: int,
    edges: Sequence[float],
    width: float,
    fit_bands: Sequence[Sequence[float | None]] | None = None,
) -> Dictionary:
    """One block of a closed-form dictionary per band of one coordinate (`kcbf.dictionaries.gated`).

    Args:
        ctx: the build context.
        base: the blocks' dictionary config, with its own ``_target_`` (a closed-form one).
        coord: the coordinate whose bands select the blocks.
        edges: the P - 1 band edges, sorted.
        width: half-width of the smooth step at each edge.
        fit_bands: one [lo, hi] per block (None = unbounded): the samples each block is fitted on.

    Returns:
        The gated dictionary, its `fit_bands` set.

    Raises:
        ValueError: a base that is not fitted in closed form, fit_bands missing or not one per block.
    """
    from kcbf.pipeline.plugins import build, target_of

    if getattr(target_of(base, "dictionary.base"), "fit", "closed_form") != "closed_form":
        raise ValueError(
            "dictionary.base: the blocks of a gated dictionary are fitted in closed form; name a "
            "closed-form dictionary (handcrafted, monomial)"
        )
    if fit_bands is None:
        raise ValueError("dictionary.fit_bands: needs one [lo, hi] (null: unbounded) per block")
    d = GatedDictionary(build(base, "dictionary.base", ctx), coord, edges, width)
    bands = [tuple(b) for b in fit_bands]
    if len(bands) != d.P:
        raise ValueError(f"dictionary.fit_bands: need {d.P} bands (one [lo, hi] per block), got {len(bands)}")
    d.fit_bands = bands
    return d


handcrafted.fit = monomial.fit = "closed_form"
neural.fit = eigenfunction.fit = "learned"
gated.fit = "gated"
