"""Safety filter for quadrotors landing on one pad (paper V.C, SPEC §3): decentralised robust CBF-QPs with a
ground barrier and pairwise collision barriers on every agent's predicted backup trajectory.

Every control step, for the active (not yet landed) agents:

1. a *predictor* gives each agent's backup trajectory xs (N, K+1, n), its sensitivity Q (N, K+1, n, n) and
   error radii (N, K+1): "xy" (horizontal error ball), "z_below" and "z_above" (how far the true altitude can
   lie below / above the prediction; the sound bound's one-sided z parts, `kcbf.bounds.error_bound`):
   - `KoopmanPredictor`: the learned model, with the sound bound (`certificate="sound"`, the controller's
     `ErrorBound`) or the calibrated conformal margins (`certificate="statistical"`, `ConformalMargin`);
   - `NominalFlowPredictor`: forward integration of the nominal model (no ground effect) with its
     sensitivity, the model-based flow of scenario 2 (radii 0: the model is taken as truth, which it is not).
2. agent i solves  min ||u - u0_i||^2 + c_s s  over its own voltages, u in U, s >= 0, subject to, for
   k = 0..K:

   ground     h_g = (z_k - zb_k) - z_0 - c (r_k + rxy_k)^2 >= 0,   r_k = ||(x_k, y_k)||   (paraboloid pad)
   pairwise   h_ij = ||p_i,k - p_j,k||^2 - (d_min + rho_i,k + rho_j,k)^2 >= 0,
              rho = sqrt(rxy^2 + max(zb, za)^2)   (the other agent's prediction fixed)

   each as a robust CBF row  grad h (x_hat_k) Q_k[pos] (f(x_i) + g(x_i) u) + alpha h + s >= 0 (alpha: the
   class-K gain of the row's kind, filter.ground_alpha or filter.pair_alpha), i.e.

       grad h Q_k g (u - pi(x_i)) + grad h Q_k f_pi(x_i) + alpha h + s >= 0,

   with the gradient w.r.t. the own predicted position. The drift term grad h Q_k f_pi = d/dtau h(x_hat_tau)
   at tau = k Ts (for an exact flow Q_k f_pi(x) = f_pi(x_k)) is what eq. (15) as printed (f(x, u) - f_pi(x))
   leaves out; it vanishes where the backup trajectory has stopped (the Dubins car's), not where it is still
   moving at the end of the horizon (a quadrotor slowly settling into hover): without it the robust barrier
   at k = K drifts below 0 with every step while every row is met (measured in the landing). For a pair,
   each agent takes half of the pair's drift, so the two rows add up to the pair's CBF condition with gain
   2 alpha. At interior k the time shift only re-indexes the same predicted trajectory, so the default
   (`drift="end"`) adds the term at k = K only (see `LandingCBFFilter`). zb, za, rxy are the radii plus the
   inter-sample margin (m_g for the ground, m_p for pairs), 0 at k = 0 (the present is measured). The ground
   barrier (`kcbf.safety.barriers.GroundParaboloid`) is the exact worst case over the uncertainty set (an xy
   disc and a z interval); the pair barrier is the worst case over the ball of radius rho that contains it.
   (The exact worst case over the two boxes, (||dxy|| - rxy_i - rxy_j)_+^2 + dist(0, dz interval)^2, is
   tighter but has no vertical gradient whenever the vertical separation is within the uncertainty: tried,
   the quadrotors then could only separate horizontally, through their slow attitude, and lost the
   certificate while the lander pulled them together.)

Inter-sample margins (Assumption 1). h_g is concave in p, so on the chord between two samples it is at
least the smaller end value; the true path leaves the chord by at most a_max Ts^2 / 8 (a_max a bound on the
acceleration of the world), so m_g = a_max Ts^2 / 8 (0.8 mm at Ts = 0.01 s) suffices. The pairwise barrier
is convex, so it keeps the speed margin m_p = max_speed Ts / 2 of the Dubins filter.

An agent whose backup is not certified now (a robust barrier < 0 at some k, or a radius +inf: outside the
bound's region or the margins' calibration regions), or whose QP fails or needs slack, applies its backup
pi(x_i) and says why in its `FilterInfo`. (With h < 0 a CBF row can still be met by inputs that push h up;
the filter does not rely on that: only a certified backup trajectory is a certificate. Tried and dropped:
applying that "recovery" input instead of the backup; in the seeded landing it let two quadrotors come
within 0.07 m.)
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from kcbf.bounds.kinds import bound_kind, require_option, requirement, unmet_reason, weakest
from kcbf.safety.barriers import GroundParaboloid
from kcbf.safety.certify import (
    barrier_violation,
    bounded_nominal,
    choice,
    flag,
    nominal_reach,
    number,
    rows_met,
)
from kcbf.safety.filter import (
    FilterInfo,
    box_redundant,
    margin_value,
    normalise_rows,
    qp_options,
)
from kcbf.safety.qp import CBFQP

if TYPE_CHECKING:
    from kcbf.backup.base import BackupPolicy
    from kcbf.export import Controller
    from kcbf.systems.base import ControlAffineSystem

__all__ = ["KoopmanPredictor", "NominalFlowPredictor", "LandingCBFFilter"]

CERTIFICATES = ("sound", "statistical", "none")
RADII = ("xy", "z_below", "z_above")  # horizontal error ball; how far the true z can lie below / above x_hat


class KoopmanPredictor:
    """Backup predictions of a `kcbf.Controller` with error radii per group.

    certificate: "sound" (the controller's `ErrorBound`: its xy part and the one-sided parts z_below and
    z_above of its z group when it has those groups, else the position bound for every radius),
    "statistical" (its `ConformalMargin`, groups "xy", "z_below", "z_above"), or "none" (radii 0: the
    paper's non-robust QP).

    The filter asks for `rows`: the position rows of the prediction and of its sensitivity times [g, f_pi]
    only, which a `YawFrameModel` computes for a fraction of the full prediction's cost.

    Args:
        ctrl: the controller.
        certificate: "sound", "statistical" or "none" (above).

    Raises:
        ValueError: an unknown certificate, or "statistical" for a controller without margins.
    """

    def __init__(self, ctrl: Controller, certificate: str = "sound"):
        if certificate not in CERTIFICATES:
            raise ValueError(f"filter.certificate: must be one of {CERTIFICATES}, got {certificate!r}")
        if certificate == "statistical" and getattr(ctrl, "margin", None) is None:
            raise ValueError(
                "filter.certificate=statistical: this checkpoint has no calibrated margins "
                "(train it with experiment=quadrotor_landing, whose `margin` section calibrates them)"
            )
        self.ctrl, self.certificate = ctrl, certificate
        self.adaptive = None  # an AdaptiveConformal, set by the filter with filter.adaptive
        self.last_base_finite = None  # (N,) the last call's calibrated margins were finite (statistical)
        self.K, self.Ts = ctrl.K, ctrl.Ts
        self.kind = f"koopman/{certificate}"
        # the kind of certificate (kcbf.bounds.kinds): the bound's, the margins' (statistical), or none
        self.certificate_kind = {"sound": bound_kind(ctrl.bound), "statistical": "statistical"}.get(
            certificate, "none")
        # the strongest kind at some state: a bound with a PAC check is "pac" inside its box (`kinds`)
        self.best_kind = (getattr(ctrl.bound, "best_kind", self.certificate_kind) if certificate == "sound"
                          else self.certificate_kind)

    def kinds(self, X: np.ndarray) -> list[str]:
        """(N, n) -> the kind of certificate each state's radii have (`ErrorBound.kinds_np` for the sound
        bound: "pac" inside a checked box, its own kind elsewhere)."""
        if self.best_kind == self.certificate_kind:
            return [self.certificate_kind] * X.shape[0]
        return self.ctrl.bound.kinds_np(X)

    def __call__(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """Predictions with their error radii.

        Args:
            X: (N, n) float64 states.

        Returns:
            xs (N, K+1, n), Q (N, K+1, n, n), radii {"xy", "z_below", "z_above"} (N, K+1) each, and ok (N,)
            bool: the prediction is finite and inside the certified region.
        """
        ctrl = self.ctrl
        if self.certificate == "sound":
            xs, Q, e, info = ctrl.step_quantities(X)
            in_region = info["in_region"]
        else:  # the bound is not needed: skip its evaluation
            xs, Q = ctrl.model.predict_np(X)
            in_region = ctrl.certified_region_np(X)
        ok = in_region & np.isfinite(xs).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2, 3))
        radii = sound_radii(e, info) if self.certificate == "sound" else self._radii(X, xs.shape[:2])
        return xs, Q, radii, ok

    def rows(
        self, X: np.ndarray, rows: Sequence[int], right: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """What the filter needs, for less. Only the model's `predict_rows_np` (a `YawFrameModel`) makes it
        cheaper; else it is `__call__` sliced.

        Args:
            X: (N, n) float64 states.
            rows: (r,) state indices.
            right: (N, n, c) directions the sensitivity is multiplied by.

        Returns:
            xs[:, :, rows] (N, K+1, r), Q[:, :, rows] @ right (N, K+1, r, c), radii and ok (N,) as
            `__call__`.
        """
        model = self.ctrl.model
        if self.certificate == "sound":  # the bound read on the rows (`Controller.step_rows`) when it can be
            out = self.ctrl.step_rows(X, rows, right)
            if out is not None:
                P, S, e, info, finite = out
                return P, S, sound_radii(e, info), info["in_region"] & finite
        if self.certificate == "sound" or not hasattr(model, "predict_rows_np"):
            xs, Q, radii, ok = self(X)
            return xs[:, :, rows], np.matmul(Q[:, :, rows], right[:, None]), radii, ok
        P, S, finite = model.predict_rows_np(X, rows, right)
        ok = self.ctrl.certified_region_np(X) & finite
        return P, S, self._radii(X, P.shape[:2]), ok

    def _radii(self, X: np.ndarray, shape: tuple[int, int]) -> dict:
        """The statistical margins or zero radii (certificate "none"), (N, K+1) each."""
        if self.certificate == "statistical":
            m = self.ctrl.margins_np(X)
            self.last_base_finite = np.isfinite(m).all(axis=(1, 2))  # calibrated here (before any ACI factor)
            if self.adaptive is not None:  # ACI: the margins at level 1 - alpha_t (kcbf.bounds.adaptive)
                at = getattr(self.ctrl.model, "canonical_np", None)
                f = self.adaptive.factor(self.ctrl.margin.region_of(X if at is None else at(X)))
                m = np.where(np.isinf(m), np.inf, m * f[:, None, None])
            return {g: m[..., self.ctrl.margin.group(g)] for g in RADII}
        z = np.zeros(shape)
        return {g: z for g in RADII}


def sound_radii(e: np.ndarray, info: dict) -> dict[str, np.ndarray]:
    """The filter's radii from the sound bound: its xy part and the one-sided parts of its z group
    (`kcbf.bounds.error_bound`), the whole-position bound e (B, K+1) for what it does not have."""
    parts = info.get("parts", {})
    ez = parts.get("z", e)
    return {"xy": parts.get("xy", e), "z_below": parts.get("z_below", ez),
            "z_above": parts.get("z_above", ez)}


class NominalFlowPredictor:
    """Model-based flow (scenario 2): the nominal model's continuous backup closed loop, integrated with
    its sensitivity by the backup's capability `continuous_flow_sensitivity_np` (`BackupPolicy`; for the
    quadrotor's hover PD RK4 without ground effect, whatever the world has). Radii are 0: the model is
    trusted, as in the paper's scenario 2.

    Args:
        system: the nominal model whose closed loop is integrated.
        backup: a policy offering `continuous_flow_sensitivity_np(system, x0, Ts, K, substeps)`.
        K: horizon (samples).
        Ts: sample period (s).
        substeps: integration steps per Ts.

    Raises:
        ValueError: the backup offers no `continuous_flow_sensitivity_np`.
    """

    kind = "nominal-model"
    certificate = "model"
    certificate_kind = "none"  # the model is taken as exact: no error radius (kcbf.bounds.kinds)

    def __init__(
        self, system: ControlAffineSystem, backup: BackupPolicy, K: int, Ts: float, substeps: int = 1
    ):
        flow = getattr(backup, "continuous_flow_sensitivity_np", None)
        if not callable(flow):
            name = getattr(backup, "name", type(backup).__name__)
            raise ValueError(f"scenario.variant=2 (nominal-model flow): backup policy {name!r} offers no "
                             f"continuous_flow_sensitivity_np(system, x0, Ts, K, substeps) (a capability of "
                             f"kcbf.backup.base.BackupPolicy)")
        self._flow = flow
        self.system, self.backup, self.K, self.Ts, self.substeps = (
            system,
            backup,
            int(K),
            float(Ts),
            int(substeps),
        )

    def __call__(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """As `KoopmanPredictor.__call__`, with radii 0."""
        xs, Q = self._flow(self.system, X, self.Ts, self.K, substeps=self.substeps)
        ok = np.isfinite(xs).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2, 3))
        z = np.zeros(xs.shape[:2])
        return xs, Q, {g: z for g in RADII}, ok


def _max_acceleration(system) -> float:
    """The system's declared bound on ||d velocity / dt|| (`ControlAffineSystem.max_acceleration`), which the
    ground margin "auto" needs."""
    try:
        return float(system.max_acceleration)
    except NotImplementedError as exc:
        raise ValueError(f"filter.ground_margin=auto: {exc}; set filter.ground_margin in metres") from exc


class LandingCBFFilter:
    """Robust CBF filter of N quadrotors over their voltages: ground and pairwise rows on every agent's
    predicted backup (module docstring).

    Args:
        predictor: `KoopmanPredictor` or `NominalFlowPredictor`.
        system: the nominal quadrotor model (g(x), the input box).
        backup: the backup policy (pi(x)).
        n_agents: N.
        ground_alpha: class-K gain of the ground rows (filter.ground_alpha).
        d_min: collision distance (m), barrier ||p_i - p_j||^2 - d_min^2.
        ground: None (scenario 1: no ground barrier) or a `GroundParaboloid`, h_g = z - z0 - curvature
            (x^2 + y^2) (a mapping {z0, curvature}, both required, is converted:
            `GroundParaboloid.from_config`).
        pair_margin: inter-sample margin of the pair rows (m); "auto" = max_speed Ts / 2.
        ground_margin: inter-sample margin of the ground rows (m); "auto" = a_max Ts^2 / 8.
        buffer: extra radius (m) at k = K, growing linearly from 0 at k = 0, in the QP's rows only, not in
            the certificate check: the QP keeps the prediction this much inside the certified set, so that
            the small jumps of the radii from one control step to the next (region changes, a new nearest
            anchor) do not lose the certificate.
        drift: the drift term d/dt h(x_hat_k) at u = pi(x) (module docstring): "end" (default) adds it at
            k = K only, where the horizon's end brings new, unchecked trajectory into view; at interior k the
            time shift only re-indexes the same trajectory (its minimum over k does not move), and there the
            term would make u = pi(x) violate rows wherever the backup still approaches a barrier (QPs
            infeasible while the backup is certified). "flow" computes Q_k f_pi(x) with the nominal f, the
            exact rate of the model's own prediction; "shift" the predicted trajectory's rate along k,
            (x_hat_{k+1} - x_hat_{k-1}) / (2 Ts), equal for an exact flow but not for a learned model;
            "none" drops it (eq. 15 as printed).
        slack_cost: as in `RobustCBFFilter`.
        slack_tol: as in `RobustCBFFilter`.
        backend: as in `RobustCBFFilter`.
        deadline: as in `RobustCBFFilter`.
        torque_weight: >= 1; the QP's cost is d_0^2 + torque_weight (d_1^2 + ... + d_{m-1}^2) of the change
            from the lander's input in the backup's orthonormal input patterns, u - u0 = P d (its capability
            `input_patterns`, `BackupPolicy`; for the hover PD collective^2 + torque_weight (roll^2 + pitch^2
            + yaw^2) in the mixer's voltage patterns), so the filter moves the collective thrust rather than
            passing a lander's saturated torques through (docs/landing.md). 1: the plain ||u - u0||^2. Other
            values need a backup offering input_patterns.
        pair_alpha: class-K gain of the pairwise rows (None: ground_alpha). The landing uses 150 on the
            ground (at 2 the quadrotor hovers at 0.11 m: the rows cap how far the voltage may drop below the
            backup's, which climbs in the ground effect) and 2 on pairs (at 150 the agents close in fast and
            the next jump of the radii loses the pair).
        drop_redundant: leave out rows that every voltage of the box meets and solve the smallest prebuilt
            QP (8, 16, 32, ... rows) that holds the rest: the same feasible set and solution, fewer rows.
        require: None or the least certificate kind acceptable (`kcbf.bounds.kinds`; as in
            `RobustCBFFilter`). The kind is the predictor's `certificate_kind`: filter.certificate=sound
            gives the bound's (certified, pac or estimated), statistical the margins' ("statistical"), none
            and the nominal-model flow "none". Unmet, every active agent applies its backup at every step.
            A sound bound with a PAC check (`bound.pac_check`) is "pac" inside its box only: the kind is
            then decided per agent and step (`FilterInfo.certificate`, the weakest over the agents whose
            radii its rows use), and an agent whose step does not meet the requirement falls back.
        adaptive: None, or ``filter.adaptive`` {enabled, gamma, alpha, source, every, batch}: online
            recalibration of the statistical margins by adaptive conformal inference from the filter's past
            predictions against the states that followed (`kcbf.safety.adaptive`; needs
            certificate=statistical and margins that keep their scores). Off unless enabled: true.
        control_period: the period of the filter's calls (s; the scenario's dt), for filter.adaptive.
        truth: for filter.adaptive.source=simulator, x0 (B, n) -> (B, K+1, n) the true backup flow (the
            scenario gives its world's).

    Call: ``U, infos = filt(X, U0, active)`` with X (N, n), U0 (N, m) and active (N,) bool; inactive agents
    get U0 back untouched and are not neighbours of anyone. After a call: `last_prediction`, `last_radii`,
    `last_timing` (predict, qp, total seconds).

    Raises:
        ValueError: an option out of range (naming `filter.<key>`), a system without three position
            coordinates, nothing to enforce (one agent and no ground barrier).
    """

    kind = "landing"  # what a scenario asks for (filter=...)

    def __init__(
        self,
        predictor: KoopmanPredictor | NominalFlowPredictor,
        system: ControlAffineSystem,
        backup: BackupPolicy,
        n_agents: int,
        ground_alpha: float = 1.0,
        d_min: float = 0.15,
        ground: GroundParaboloid | Mapping | None = None,
        pair_margin: float | str = "auto",
        ground_margin: float | str = "auto",
        buffer: float = 0.01,
        drift: str = "end",
        slack_cost: float = 1e6,
        slack_tol: float = 1e-6,
        backend: str = "daqp",
        deadline: float | None = None,
        torque_weight: float = 1.0,
        pair_alpha: float | None = None,
        drop_redundant: bool = True,
        require: str | None = None,
        adaptive: Mapping | None = None,
        control_period: float | None = None,
        truth: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        self.ground_alpha = number("filter.ground_alpha", ground_alpha, low=0.0, low_open=True)
        slack_cost, self.slack_tol, backend, self.deadline = qp_options(slack_cost, slack_tol, backend,
                                                                        deadline)
        self.N = number("scenario.n_agents", n_agents, low=1, integer=True)
        self.d_min = number("scenario.d_min", d_min, low=0.0, low_open=True)
        if len(tuple(system.position_coords)) != 3:
            raise ValueError(f"filter=landing: needs a system with 3 position coordinates (x, y, z); "
                             f"{system.name!r} has {list(system.position_coords)}")
        self.pred, self.system, self.backup = predictor, system, backup
        self.require = require_option(require)
        self.certificate = getattr(predictor, "certificate_kind", "none")  # at every state (the weakest)
        # filter.require met nowhere: the backup at every step; met only at some states (a PAC-checked box):
        # decided per agent and step (`_step_kinds`)
        best = getattr(predictor, "best_kind", self.certificate)
        self._unmet, self._per_state = requirement(self.certificate, best, self.require)
        self.K, self.Ts = int(predictor.K), float(predictor.Ts)
        self.pair_alpha = (self.ground_alpha if pair_alpha is None
                           else number("filter.pair_alpha", pair_alpha, low=0.0, low_open=True))
        self.ground = ground = GroundParaboloid.from_config(ground)
        self.pair_margin = margin_value(pair_margin, system.max_speed * self.Ts / 2, "filter.pair_margin")
        self.ground_margin = margin_value(ground_margin, _max_acceleration(system) * self.Ts**2 / 8,
                                          "filter.ground_margin")
        self.buffer = number("filter.buffer", buffer, low=0.0)
        self.drift = choice("filter.drift", drift, ("end", "flow", "shift", "none"))
        self.pos = list(system.position_coords)
        K1 = self.K + 1
        self.n_rows = K1 * (int(ground is not None) + self.N - 1)
        if self.n_rows == 0:
            raise ValueError("filter: nothing to enforce (one agent and no ground barrier)")
        self._u_min, self._u_max = system.u_min.numpy(), system.u_max.numpy()
        self.torque_weight = number("filter.torque_weight", torque_weight, low=1.0)
        self._M = None
        qp_rows, qp_lo, qp_hi = self.n_rows, self._u_min, self._u_max
        if self.torque_weight != 1.0:
            # the backup's orthonormal input patterns, all but the first scaled by 1 / sqrt(torque_weight)
            scale = np.array([1.0] + [1.0 / math.sqrt(self.torque_weight)] * (system.m - 1))
            self._M = _input_patterns(backup, system.m) * scale[None]
            self._M_neg = -self._M
            qp_rows += 2 * system.m  # the voltage box becomes rows in the weighted coordinates
            qp_lo, qp_hi = np.full(system.m, -1e3), np.full(system.m, 1e3)
        self._extra = qp_rows - self.n_rows
        self._qp_args = dict(slack_cost=slack_cost, backend=backend, time_limit=deadline)
        self._qp_box = (qp_lo, qp_hi)
        self.drop_redundant = flag("filter.drop_redundant", drop_redundant)
        self._reach = nominal_reach(self._u_min, self._u_max)
        self._qps: dict[int, tuple[CBFQP, np.ndarray, np.ndarray]] = {}
        self.qp = self._qp_for(qp_rows)[0]  # the largest; smaller ones are built when first needed
        self._d0 = np.zeros(system.m)
        self._G = np.zeros((self.n_rows, system.m))
        self._b = np.zeros(self.n_rows)
        self.row_floor = (
            1e-4  # as the Dubins filter: smaller floors gave Clarabel DualInfeasible on benign rows
        )
        self._last = (None, None)  # the active agents' states of the last call, their predictions or None
        self.last_radii = None
        self.last_timing: dict = {}
        self.feedback = self._adaptive(adaptive, control_period, truth)

    def _adaptive(self, adaptive, control_period, truth):
        """The `ConformalFeedback` of filter.adaptive, or None (off)."""
        from kcbf.safety.adaptive import check_adaptive

        opts = check_adaptive(adaptive)
        if opts is None:
            return None
        if not hasattr(self.pred, "adaptive"):
            return None  # the nominal-model flow (scenario 2) has no margins to recalibrate
        if getattr(self.pred, "certificate", None) != "statistical":
            raise ValueError("filter.adaptive: needs filter.certificate=statistical (it recalibrates the "
                             "conformal margins)")
        from kcbf.bounds.adaptive import AdaptiveConformal
        from kcbf.safety.adaptive import ConformalFeedback

        if control_period is None:
            raise ValueError("filter.adaptive: the scenario gave no control period")
        aci = AdaptiveConformal(self.pred.ctrl.margin, gamma=opts["gamma"], alpha=opts["alpha"])
        self.pred.adaptive = aci
        return ConformalFeedback(aci, self.pos, self.K, self.Ts, float(control_period), source=opts["source"],
                                 truth=truth, every=opts["every"], batch=opts["batch"])

    def ground_value(self, P: np.ndarray, rz: np.ndarray, rxy: np.ndarray) -> np.ndarray:
        """Robust ground barrier (z - rz) - z0 - c (||(x, y)|| + rxy)^2 (`GroundParaboloid.robust_h`):
        P (..., K+1, 3), rz, rxy (..., K+1)."""
        return self.ground.robust_h(P, rz, rxy)

    @staticmethod
    def ball_radii(pr: dict) -> np.ndarray:
        """Radius of the ball containing the xy disc and the z interval, (N, K+1)."""
        return np.sqrt(pr["xy"] ** 2 + np.maximum(pr["z_below"], pr["z_above"]) ** 2)

    def pair_value(self, P: np.ndarray, rho: np.ndarray, i: int, others) -> np.ndarray:
        """Robust pair barriers of agent i against `others`: P (N, K+1, 3), rho (N, K+1) -> (J, K+1)."""
        o = np.asarray(others)
        d = _k_last(P[i][None] - P[o])
        return self._pair_terms(d, rho[i][None], rho[o], None)[1]

    def ground_rows(
        self,
        P: np.ndarray,
        rz: np.ndarray,
        rxy: np.ndarray,
        Bm: np.ndarray,
        u_b: np.ndarray,
        D: np.ndarray | None = None,
    ):
        """Robust ground rows, batched: P (..., K+1, 3), rz, rxy (..., K+1), Bm (..., K+1, 3, m),
        u_b (..., m), D (..., K+1, 3) drift of the predicted positions (None: 0) -> a (..., K+1, m),
        b (..., K+1), h."""
        grad, h, drift = self._ground_terms(_k_last(P), rz, rxy, None if D is None else _k_last(D))
        a, b = _cbf_rows(grad, h, drift, np.moveaxis(Bm, -3, -1), u_b, self.ground_alpha)
        return _k_last(a), b, h

    def _ground_terms(self, P, rz, rxy, D):
        """The ground barrier h (..., K+1) (`ground_value`), its gradient in the predicted position
        (..., 3, K+1) and its drift term grad h . D (..., K+1) (None without D): P (..., 3, K+1), rz, rxy
        (..., K+1), D (..., 3, K+1) or None -> grad, h, drift."""
        h = self.ground.robust_h(P, rz, rxy, axis=-2)
        grad = self.ground.grad(P, rxy, axis=-2)
        return grad, h, None if D is None else np.einsum("...pk,...pk->...k", grad, D)

    def pair_rows(
        self,
        P: np.ndarray,
        pr: dict,
        Bm: np.ndarray,
        U_b: np.ndarray,
        i: int,
        others: list[int],
        D: np.ndarray | None = None,
    ):
        """Robust pairwise rows of agent i against `others` (module docstring): P (N, K+1, 3), radii pr
        (N, K+1) each, Bm (N, K+1, 3, m), U_b (N, m), D (N, K+1, 3) drifts (None: 0) -> a (J, K+1, m),
        b (J, K+1), h (J, K+1). Each agent takes half of the pair's drift term."""
        o = np.asarray(others)
        rho = self.ball_radii(pr)
        dD = None if D is None else _k_last(D[i][None] - D[o])
        grad, h, drift = self._pair_terms(_k_last(P[i][None] - P[o]), rho[i][None], rho[o], dD)
        a, b = _cbf_rows(grad, h, drift, np.moveaxis(Bm[i], -3, -1), U_b[i], self.pair_alpha)
        return _k_last(a), b, h

    def _pair_terms(self, d, rho_i, rho_j, dD):
        """The pair barrier h, its gradient in p_i and agent i's half of the drift term, broadcast over
        leading dimensions: d = p_i - p_j (..., 3, K+1), rho_i, rho_j (..., K+1), dD = D_i - D_j (..., 3, K+1)
        or None -> grad (..., 3, K+1), h (..., K+1), drift (..., K+1) or None."""
        h = np.einsum("...pk,...pk->...k", d, d) - (self.d_min + rho_i + rho_j) ** 2
        grad = 2 * d
        # h depends on p_i - p_j only: grad_j h = -grad_i h
        return grad, h, None if dD is None else 0.5 * np.einsum("...pk,...pk->...k", grad, dD)

    @property
    def last_prediction(self) -> np.ndarray | None:
        """The predicted backups xs (N_active, K+1, n) of the last call; predicted again on first access when
        the predictor gave the filter its position rows only (`KoopmanPredictor.rows`)."""
        X, xs = self._last
        if xs is None and X is not None:
            xs = self.pred(X)[0]
            self._last = (X, xs)
        return xs

    def __call__(
        self, X: ArrayLike, U0: ArrayLike, active: ArrayLike | None = None
    ) -> tuple[np.ndarray, list[FilterInfo]]:
        """Filter the legacy inputs of all agents for one control step.

        Args:
            X: (N, n) states.
            U0: (N, m) legacy inputs.
            active: (N,) bool, the agents still flying (None: all); the others get U0 back and are nobody's
                neighbour.

        Returns:
            The applied inputs (N, m) and one `FilterInfo` per agent.

        Raises:
            ValueError: X or U0 of the wrong shape, or not finite.
        """
        t0 = time.perf_counter()
        X = np.ascontiguousarray(np.asarray(X, dtype=np.float64))
        U0 = np.asarray(U0, dtype=np.float64)
        N, n, m = self.N, self.system.n, self.system.m
        if X.shape != (N, n) or U0.shape != (N, m):
            raise ValueError(f"X, U0: expected ({N}, {n}) and ({N}, {m}), got {X.shape} and {U0.shape}")
        if not (np.isfinite(X).all() and np.isfinite(U0).all()):
            raise ValueError("X, U0: contain NaN or inf")
        active = np.ones(N, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        U = U0.copy()
        infos: list[FilterInfo] = [FilterInfo(status="inactive", fallback=False, certificate=self.certificate)
                                   for _ in range(N)]
        ids = np.flatnonzero(active)
        if ids.size == 0:
            return U, infos
        if self.feedback is not None:
            self.feedback.observe(X)
        Xa = X[ids]
        U0a = bounded_nominal(U0[ids], self._u_min, self._u_max, self._reach)  # a huge U0: same answer
        U_b = self.backup.pi_np(Xa)
        P, Bm, D, radii, ok = self._predict(Xa, U_b)
        kinds = self._step_kinds(Xa) if self._per_state else None
        t_pred = time.perf_counter()
        self.last_radii = radii
        rows = self._rows(P, Bm, D, radii, ok, U_b)
        rows["h_now"], rows["h_k0"] = self._present_barriers(Xa[:, self.pos], P[..., 0])
        self._qp_rows(rows, U0a)
        xy_K, zb_K, za_K = (radii[g][:, -1].tolist() for g in RADII)
        qp_time = 0.0
        for a_i, i in enumerate(ids):
            info = infos[i]
            info.status, info.bound_K = "", float(np.hypot(xy_K[a_i], max(zb_K[a_i], za_K[a_i])))
            reason = None
            if kinds is not None:
                info.certificate = kinds[a_i]
                reason = unmet_reason(kinds[a_i], self.require, per_step=True) or None
            reason = reason or self._certify(a_i, ids, rows, info)
            if reason is None:
                ti = time.perf_counter()
                u, reason = self._solve(a_i, rows, U0a[a_i], info)
                qp_time += time.perf_counter() - ti
            U[i] = _clip(U_b[a_i], self._u_min, self._u_max) if reason else u
            if reason:
                info.fallback, info.reason = True, reason
                info.status = info.status or "not_solved"
        if self.feedback is not None:
            # a calibrated prediction: ok before the radii (rows["ok"] also asks for finite radii, and ACI may
            # have made them +inf: such a window is a covered round, else alpha_t could never recover)
            usable = ok & self.pred.last_base_finite
            self.feedback.record(ids, Xa, P, radii, usable, np.array([infos[i].fallback for i in ids]))
        t_end = time.perf_counter()
        self.last_timing = {"predict": t_pred - t0, "qp": qp_time, "total": t_end - t0}
        for i in ids:
            infos[i].step_time = (t_end - t0) / ids.size
        return U, infos

    def _step_kinds(self, X: np.ndarray) -> list[str]:
        """The kind of each active agent's certificate this step, X (N, n) its state: the weakest over the
        states whose radii its rows use (its own; with other agents, theirs too: the pair rows)."""
        kinds = self.pred.kinds(X)
        if len(kinds) > 1:
            return [weakest(*kinds)] * len(kinds)
        return kinds

    def _certify(self, a_i: int, ids: np.ndarray, rows: dict, info: FilterInfo) -> str | None:
        """Whether active agent a_i's backup is certified (its prediction, its neighbours', its robust
        barriers): None, or the reason for the fallback. Records the barriers in `info` and the agent's
        normalised rows in `_G`, `_b` (unused rows 0 u >= -1)."""
        if self._unmet:  # filter.require is not met: the backup at every step
            return self._unmet
        min_h = np.inf
        if self.ground is not None:
            min_h = info.extra["min_robust_ground"] = float(rows["min_ground"][a_i])
        ok = rows["ok"]
        if not ok[a_i]:
            return ("prediction or error radius not certified (outside the bound's region or the margins' "
                    "calibration regions)")
        bad = [j for j in range(ids.size) if j != a_i and not ok[j]]
        if bad:
            return f"neighbour {int(ids[bad[0]])}: backup prediction not certified"
        if ids.size > 1:
            min_p = info.extra["min_robust_pair"] = float(rows["min_pair"][a_i])
            min_h = min(min_h, min_p)
        n_r = rows["b_n"].shape[1]
        self._G[:n_r], self._b[:n_r] = rows["a_n"][a_i], rows["b_n"][a_i]
        self._G[n_r:], self._b[n_r:] = 0.0, -1.0
        info.min_robust_h = min_h
        return barrier_violation(float(rows["h_now"][a_i]), float(rows["h_k0"][a_i]), min_h) or None

    def _present_barriers(self, p: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The active agents' smallest barriers now (`kcbf.safety.certify`, conditions 1-2): the ground and
        every other active agent, at the measured positions p (N, 3) and at the predictions of the present
        P0 (N, 3) (error radius 0; a NaN there counts as a violation) -> (h_now (N,), h_k0 (N,))."""
        out = []
        for q in (p, P0):
            h = np.full(q.shape[0], np.inf)
            if self.ground is not None:
                h = np.minimum(h, self.ground.h(q))
            if q.shape[0] > 1:
                d = q[:, None] - q[None]
                hp = np.einsum("ijp,ijp->ij", d, d) - self.d_min**2
                np.fill_diagonal(hp, np.inf)
                h = np.minimum(h, hp.min(axis=1))
            out.append(np.where(np.isnan(h), -np.inf, h))
        return out[0], out[1]

    def _solve(self, a_i: int, rows: dict, u0: np.ndarray, info: FilterInfo):
        """Agent a_i's QP (nominal input u0 (m,)) on its rows that are not box-redundant, in the smallest
        prebuilt QP that holds them -> (u (m,), "") or (None, the reason for the fallback)."""
        m = self.system.m
        need, k = rows["need"][a_i], int(rows["n_need"][a_i])
        qp, Gq, bq = self._qp_for(k + self._extra)  # its prebuilt data buffers, filled in place
        np.compress(need, rows["G_qp"][a_i], axis=0, out=Gq[:k])  # the rows in the QP's coordinates
        np.compress(need, rows["b_qp"][a_i], out=bq[:k])
        if self._M is None:
            uq = u0
        else:  # u = u0 + M d, min ||d||^2 = d_0^2 + torque_weight (d_1^2 + ...) in the input patterns
            # the voltage box in these coordinates
            Gq[k : k + m], Gq[k + m : k + 2 * m] = self._M, self._M_neg
            bq[k : k + m], bq[k + m : k + 2 * m] = self._u_min - u0, u0 - self._u_max
            uq = self._d0
        Gq[k + self._extra :], bq[k + self._extra :] = 0.0, -1.0  # unused rows 0 u >= -1 up to the QP's size
        res = qp.solve(Gq, bq, uq)
        if res.u is not None and self._M is not None:
            res.u = u0 + self._M @ res.u
        info.solve_time, info.status = res.solve_time, res.status
        if not res.ok:
            return None, f"QP failed ({res.status})"
        if res.u is None or not np.all(np.isfinite(res.u)):
            return None, "QP returned a non-finite input"
        if self.deadline is not None and res.solve_time > self.deadline:
            return None, f"QP took {res.solve_time * 1e3:.2f} ms > deadline {self.deadline * 1e3:.2f} ms"
        info.slack = res.slack
        info.n_active = int(res.active[:k].sum())
        info.extra["qp_rows"] = k
        u = _clip(res.u, self._u_min, self._u_max)
        if not rows_met(rows["a_n"][a_i], rows["b_n"][a_i], u, self.slack_tol):
            return None, (f"no certified input (a row is missed beyond the relative tolerance "
                          f"{self.slack_tol:g}; QP slack {res.slack:.3g})")
        return u, ""

    def _predict(self, X: np.ndarray, U_b: np.ndarray):
        """Backup predictions of the active agents X (N, n) with backup inputs U_b (N, m) -> positions P
        (N, 3, K+1), Bm = Q_k[pos] g(x) (N, 3, m, K+1), drifts D (N, 3, K+1) or None, radii (N, K+1) each, ok
        (N,); k last (numpy's loops run along it). With a predictor's `rows` only the position rows of Q,
        times [g, f_pi], are computed; else they are taken from its full Q."""
        m = self.system.m
        right = self.system.g_np(X)  # (N, n, m), with f_pi(x) as a last column when the drift needs it
        if self.drift in ("flow", "end"):
            right = np.concatenate((right, self.system.xdot_np(X, U_b)[:, :, None]), axis=2)
        if hasattr(self.pred, "rows"):
            P, S, radii, ok = self.pred.rows(X, self.pos, right)
            self._last = (X, None)  # the full prediction only when asked for (`last_prediction`)
        else:
            xs, Q, radii, ok = self.pred(X)
            P, S = xs[:, :, self.pos], np.matmul(Q[:, :, self.pos], right[:, None])
            self._last = (X, xs)
        P, S = np.ascontiguousarray(_k_last(P)), np.ascontiguousarray(np.moveaxis(S, 1, -1))
        radii = {g: np.asarray(radii[g], dtype=np.float64) for g in RADII}
        if self.drift == "none":
            D = None
        elif self.drift == "shift":
            D = self._shift_drift(P)
        else:  # Q_k f_pi(x) = d x_hat_k / dt at u = pi(x)
            D = np.array(S[:, :, m], copy=True)
            if self.drift == "end":
                D[..., :-1] = 0.0
        return P, S[:, :, :m], D, radii, ok

    def _rows(self, P, Bm, D, radii: dict, ok: np.ndarray, U_b: np.ndarray) -> dict:
        """Every active agent's QP rows and certificate values at once: P (N, 3, K+1), Bm (N, 3, m, K+1), D
        (N, 3, K+1) or None, radii (N, K+1) each, ok (N,), U_b (N, m) -> dict of
            a_n (N, r, m), b_n (N, r): the rows a u >= b, normalised (`normalise_rows`), ground first (K+1),
                then each other agent's (K+1) in increasing order; need (N, r): not box-redundant (all True
                without drop_redundant), n_need (N,) their number;
            min_ground, min_pair (N,): the smallest robust barriers of the certificate (without the buffer);
            ok (N,): ok and every radius finite.
        Rows use radii + inter-sample margin + buffer (growing with k: a row at small k has little control
        authority, a buffer there would make a certified state infeasible); the certificate check is made
        without the buffer. Radii are 0 at k = 0 (the present is measured)."""
        K1, Na = self.K + 1, P.shape[0]
        R3 = np.stack([radii[g] for g in RADII])  # (3, N, K+1): xy, z_below, z_above
        finite = np.isfinite(R3)
        if not finite.all():
            ok = ok & finite.all(axis=(0, 2))
            R3 = np.where(finite, R3, 0.0)
        xy, zb, za = R3
        z_ball = np.maximum(zb, za)  # max(zb + c, za + c) = max(zb, za) + c, rounding included
        buf = self.buffer * np.arange(K1) / max(self.K, 1)

        def inflate(r, margin):
            out = r + margin
            out[:, 0] = 0.0
            return out

        out = {"ok": ok}
        G = int(self.ground is not None) + Na - 1  # groups of K+1 rows: the ground, every other agent
        grad, h = np.empty((Na, G, 3, K1)), np.empty((Na, G, K1))
        drift = None if D is None else np.empty((Na, G, K1))
        alpha = np.full((G, 1), self.pair_alpha)
        with np.errstate(invalid="ignore", over="ignore"):
            if self.ground is not None:
                gm = self.ground_margin
                gg, gh, gd = self._ground_terms(P, inflate(zb, gm + buf), inflate(xy, gm + buf), D)
                grad[:, 0], h[:, 0], alpha[0] = gg, gh, self.ground_alpha
                if D is not None:
                    drift[:, 0] = gd
                hg = self.ground.robust_h(P, inflate(zb, gm), inflate(xy, gm), axis=-2)
                out["min_ground"] = hg.min(axis=1)
            if Na > 1:
                pm = self.pair_margin
                rho = np.sqrt(inflate(xy, pm + buf) ** 2 + inflate(z_ball, pm + buf) ** 2)
                rho0 = np.sqrt(inflate(xy, pm) ** 2 + inflate(z_ball, pm) ** 2)
                i, j = _ordered_pairs(Na)
                d = P[i] - P[j]
                pg, ph, pd = self._pair_terms(d, rho[i], rho[j], None if D is None else D[i] - D[j])
                g0 = G - (Na - 1)
                grad[:, g0:], h[:, g0:] = pg.reshape(Na, Na - 1, 3, K1), ph.reshape(Na, Na - 1, K1)
                if D is not None:
                    drift[:, g0:] = pd.reshape(Na, Na - 1, K1)
                h0 = self._pair_terms(d, rho0[i], rho0[j], None)[1]
                out["min_pair"] = h0.reshape(Na, -1).min(axis=1)
            a, b = _cbf_rows(grad, h, drift, Bm[:, None], U_b[:, None], alpha)  # (N, G, m, K+1), (N, G, K+1)
            rows = _k_last(a)  # (N, G, K+1, m), a view
            if self.drop_redundant:
                need = ~box_redundant(rows, b, self._u_min, self._u_max)
            else:
                need = np.ones(b.shape, dtype=bool)
            normalise_rows(rows, b, self.row_floor)
        m = Bm.shape[2]
        out["a_n"], out["b_n"] = np.ascontiguousarray(rows).reshape(Na, -1, m), b.reshape(Na, -1)
        out["need"] = need.reshape(Na, -1)
        out["n_need"] = out["need"].sum(axis=1)
        return out

    def _qp_rows(self, rows: dict, U0: np.ndarray) -> None:
        """The normalised rows a_n u >= b_n (N, r, m), (N, r) of `_rows` in the QP's coordinates, added to
        `rows` as G_qp, b_qp: themselves, or with torque_weight rows in d for u = u0 + M d (U0 (N, m))."""
        if self._M is None:
            rows["G_qp"], rows["b_qp"] = rows["a_n"], rows["b_n"]
            return
        rows["G_qp"] = rows["a_n"] @ self._M
        rows["b_qp"] = rows["b_n"] - (rows["a_n"] @ U0[:, :, None])[..., 0]

    def _qp_for(self, rows: int) -> tuple[CBFQP, np.ndarray, np.ndarray]:
        """The prebuilt QP with the fewest rows >= `rows` (sizes 8, 16, 32, ... and the full size; each is
        built once, its data overwritten in full on every solve) and its (size, m) / (size,) data buffers."""
        full = self.n_rows + self._extra
        size = full if not self.drop_redundant else min(full, max(8, 1 << max(0, int(rows - 1).bit_length())))
        if size not in self._qps:
            m = self.system.m
            qp = CBFQP(m, size, *self._qp_box, **self._qp_args)
            self._qps[size] = (qp, np.zeros((size, m)), np.full(size, -1.0))
        return self._qps[size]

    def _shift_drift(self, P: np.ndarray) -> np.ndarray:
        """drift="shift": the predicted positions' own rate along k, P (N, 3, K+1) -> (N, 3, K+1)."""
        D = np.empty_like(P)
        D[..., 1:-1] = (P[..., 2:] - P[..., :-2]) / (2 * self.Ts)
        D[..., 0] = (P[..., 1] - P[..., 0]) / self.Ts
        D[..., -1] = (P[..., -1] - P[..., -2]) / self.Ts
        return D



@functools.cache
def _ordered_pairs(N: int) -> tuple[np.ndarray, np.ndarray]:
    """The N (N - 1) ordered pairs (i, j), i != j, i major, j increasing: i, j (N (N - 1),) each."""
    return np.nonzero(~np.eye(N, dtype=bool))


def _k_last(a: np.ndarray) -> np.ndarray:
    """The last two axes swapped, a view: (..., K+1, 3) <-> (..., 3, K+1)."""
    return np.swapaxes(a, -1, -2)


def _cbf_rows(grad, h, drift, Bm, u_b, alpha):
    """Robust CBF rows grad h Q_k g (u - pi(x)) + drift + alpha h >= 0 as a u >= b, broadcast over leading
    dimensions: grad (..., 3, K+1), h (..., K+1), drift (..., K+1) or None, Bm (..., 3, m, K+1), u_b (..., m)
    the backup input, alpha a gain (broadcast with h) -> a (..., m, K+1), b (..., K+1)."""
    a = np.einsum("...pk,...pmk->...mk", grad, Bm)
    b = np.einsum("...mk,...m->...k", a, u_b) - alpha * h
    return a, b if drift is None else b - drift


def _input_patterns(backup, m: int) -> np.ndarray:
    """The backup's capability `input_patterns()` (m, m), orthonormal columns, checked.

    Raises:
        ValueError: naming filter.torque_weight, when the backup offers none or they are not orthonormal.
    """
    patterns = getattr(backup, "input_patterns", None)
    if not callable(patterns):
        name = getattr(backup, "name", type(backup).__name__)
        raise ValueError(f"filter.torque_weight: backup policy {name!r} offers no input_patterns() "
                         f"(orthonormal input directions, a capability of kcbf.backup.base.BackupPolicy) to "
                         f"weight; set filter.torque_weight=1")
    P = np.asarray(patterns(), dtype=np.float64)
    orthonormal = P.shape == (m, m) and np.isfinite(P).all() and np.allclose(P.T @ P, np.eye(m), rtol=0,
                                                                            atol=1e-12)
    if not orthonormal:
        raise ValueError(f"filter.torque_weight: the backup's input_patterns() must be ({m}, {m}) with "
                         f"orthonormal columns, got shape {P.shape}")
    return P


def _clip(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """np.clip(u, lo, hi), without its wrapper's overhead."""
    return np.minimum(np.maximum(u, lo), hi)
