"""`YawFrameModel`: predict a quadrotor's backup in its own heading frame.

The quadrotor's backup closed loop (hover PD on body-frame velocities) and the world (gravity along z, ground
effect a function of z only) commute with horizontal translations and with rotations about the vertical axis:
moving the start by (dx, dy) and turning it by an angle a moves and turns the whole future the same way, and
adds a to the yaw. So a prediction need only be made from the canonical state

    c(x) = x with (p_x, p_y) = 0, (v_x, v_y) -> Rz(-psi) (v_x, v_y), psi = 0,

and carried back: p_xy,k = p_xy + Rz(psi) p~_xy,k, v_xy,k = Rz(psi) v~_xy,k, psi_k = psi + psi~_k, the rest as
predicted. The Koopman model then only has to be right at psi = 0 and p_xy = 0, where its data are (the
landing data hold |psi| < 0.05 rad, and a filtered quadrotor yaws well beyond that: docs/landing.md).

Sensitivities follow by the chain rule: with x_hat_k = T(x, P~_k(c(x))),
    Q_k = dT/dx + dT/dP~ Q~_k dc/dx.

A filter needs only a few rows of this (the positions) times a few directions (g(x), f_pi(x)):
`predict_rows_np` multiplies dc/dx and the directions into the dictionary's Jacobian first and takes only
those rows of C_x A^k into the GEMM (the landing filter: 3 of 16 rows, 5 of 16 columns).

Which coordinates are the position, velocity and yaw is the system's to say: a system declares the frames it
may be predicted in (`ControlAffineSystem.prediction_frames`, e.g. the quadrotor's {"yaw": {"position":
(0, 1), "velocity": (6, 7), "yaw": 5}}), `frame_model` wraps a model in one of them, and a checkpoint stores
the wrapper's `frame_spec` so that `model_from_frame_spec` rebuilds it with the same indices.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from kcbf._arrays import as_index

if TYPE_CHECKING:
    from kcbf.koopman.model import KoopmanModel
    from kcbf.systems.base import ControlAffineSystem


def _rot(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rz(psi) and its derivative, (B, 2, 2) each."""
    c, s = np.cos(psi), np.sin(psi)
    R, dR = np.empty(psi.shape + (2, 2)), np.empty(psi.shape + (2, 2))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    dR[..., 0, 0], dR[..., 0, 1], dR[..., 1, 0], dR[..., 1, 1] = -s, -c, c, -s
    return R, dR


def _turn_back(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rz(psi)^T v: R (B, 2, 2), v (B, 2) -> (B, 2)."""
    return np.matmul(v[:, None, :], R)[:, 0]


class YawFrameModel:
    """Wraps a `KoopmanModel` (everything but the predictions is delegated to it).

    Args:
        model: the model, fitted in the world frame (it is evaluated at psi = 0, p_xy = 0 only).
        position: the indices of (p_x, p_y) (the defaults are the quadrotor's; build the wrapper with
            `frame_model` from what the system declares).
        velocity: the indices of (v_x, v_y).
        yaw: the index of psi.

    Raises:
        ValueError: indices that are not two + two + one distinct state indices of the model.
    """

    frame = "yaw"

    def __init__(
        self,
        model: KoopmanModel,
        position: Sequence[int] = (0, 1),
        velocity: Sequence[int] = (6, 7),
        yaw: int = 5,
    ):
        self.model = model
        self.pos, self.vel, self.yaw = _indices(position, 2), _indices(velocity, 2), _indices([yaw], 1)[0]
        every = self.pos + self.vel + [self.yaw]
        n = getattr(model, "n", None)
        if len(set(every)) != 5 or (n is not None and max(every) >= n):
            below = "" if n is None else f" below n = {n}"
            raise ValueError(f"predict_frame=yaw: position {self.pos}, velocity {self.vel} and yaw "
                             f"{self.yaw} must be distinct state indices{below}")

    def frame_spec(self) -> dict:
        """What rebuilds this frame (`model_from_frame_spec`; stored in checkpoints):
        {"kind": "yaw", "position": [i, j], "velocity": [k, l], "yaw": m}."""
        return {"kind": self.frame, "position": list(self.pos), "velocity": list(self.vel), "yaw": self.yaw}

    def __getattr__(self, name):
        if name == "model":  # not set yet (unpickling)
            raise AttributeError(name)
        return getattr(self.model, name)

    def to(self, device: torch.device | str) -> YawFrameModel:
        """The wrapped model on `device`, still predicting in the yaw frame (numpy path only)."""
        return YawFrameModel(self.model.to(device), self.pos, self.vel, self.yaw)

    def canonical_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> c(x) (B, n)."""
        return self._canonical(x, _rot(x[:, self.yaw])[0])

    def _canonical(self, x: np.ndarray, R: np.ndarray) -> np.ndarray:
        """c(x) (B, n) from x (B, n) and Rz(psi) (B, 2, 2)."""
        p, v = as_index(self.pos), as_index(self.vel)
        c = np.array(x, dtype=np.float64, copy=True)
        c[:, p] = 0.0
        c[:, v] = _turn_back(R, x[:, v])  # Rz(-psi) v = Rz(psi)^T v
        c[:, self.yaw] = 0.0
        return c

    def _frame(self, x: np.ndarray):
        """x (B, n) -> psi (B,), Rz(psi) and its derivative (B, 2, 2), c(x) (B, n), dc/dx (B, n, n)."""
        B, n = x.shape
        psi = x[:, self.yaw]
        R, dR = _rot(psi)
        v, y = self.vel, self.yaw
        dc = np.repeat(self._dc_template(n)[None], B, axis=0)
        dc[:, v[0], v[0]], dc[:, v[0], v[1]] = R[:, 0, 0], R[:, 1, 0]  # rows of Rz(psi)^T
        dc[:, v[1], v[0]], dc[:, v[1], v[1]] = R[:, 0, 1], R[:, 1, 1]
        dv = _turn_back(dR, x[:, v])  # d(Rz(psi)^T v)/dpsi
        dc[:, v[0], y], dc[:, v[1], y] = dv[:, 0], dv[:, 1]
        return psi, R, dR, self._canonical(x, R), dc

    def _dc_template(self, n: int) -> np.ndarray:
        """The constant part of dc/dx (n, n): the identity without the rows p_xy, v_xy and psi; cached."""
        cache = self.__dict__.setdefault("_dc0", {})
        if n not in cache:
            T = np.eye(n)
            T[self.pos + self.vel + [self.yaw]] = 0.0
            cache[n] = T
        return cache[n]

    def _carry_states(self, x: np.ndarray, psi: np.ndarray, R: np.ndarray, xt: np.ndarray) -> np.ndarray:
        """Canonical predictions xt (B, K+1, n) -> world-frame predictions (B, K+1, n)."""
        p, v, y = self.pos, self.vel, self.yaw
        xs = xt.copy()
        xs[..., p] = x[:, None, p] + np.einsum("bij,bkj->bki", R, xt[..., p])
        xs[..., v] = np.einsum("bij,bkj->bki", R, xt[..., v])
        xs[..., y] = psi[:, None] + xt[..., y]
        return xs

    def predict_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prediction and sensitivity in the world frame, made in the canonical frame (module docstring).

        Args:
            x: (B, n) float64 states.

        Returns:
            xs (B, K+1, n) and Q (B, K+1, n, n).
        """
        x = np.asarray(x, dtype=np.float64)
        psi, R, dR, c, dc = self._frame(x)
        p, v, y = self.pos, self.vel, self.yaw
        xt, G = self._predict_canonical(c, dc)  # G = Q~_k dc/dx
        xs = self._carry_states(x, psi, R, xt)
        Q = G
        Rb = R[:, None]  # (B, 1, 2, 2)
        Q[:, :, p, :] = np.matmul(Rb, G[:, :, p, :])
        Q[:, :, v, :] = np.matmul(Rb, G[:, :, v, :])
        # dT/dx at fixed P~: p_xy,k depends on p_xy and psi; v_xy,k and psi_k on psi
        Q[:, :, p[0], p[0]] += 1.0
        Q[:, :, p[1], p[1]] += 1.0
        Q[:, :, p, y] += np.einsum("bij,bkj->bki", dR, xt[..., p])
        Q[:, :, v, y] += np.einsum("bij,bkj->bki", dR, xt[..., v])
        Q[:, :, y, y] += 1.0
        return xs, Q

    def predict_directions_np(self, x: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prediction and Q @ right in the world frame, from `predict_np`.

        `kcbf.koopman.model.KoopmanModel.predict_directions_np` has the contract.

        Args:
            x: (B, n) float64 states.
            right: (B, n, c) directions the sensitivity is multiplied by.

        Returns:
            xs (B, K+1, n) and Q @ right (B, K+1, n, c).
        """
        xs, Q = self.predict_np(x)
        return xs, np.matmul(Q, right[:, None])

    def predict_rows_np(
        self, x: np.ndarray, rows: Sequence[int], right: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a filter needs of `predict_np`, for less.

        dc/dx and `right` are multiplied into the dictionary's Jacobian first, and the one GEMM takes only
        the rows of C_x A^k that these rows need (with their partners under the rotation).

        Args:
            x: (B, n) float64 states.
            rows: (r,) state indices of the predicted rows wanted (e.g. the position).
            right: (B, n, c) directions the sensitivity is multiplied by (e.g. [g(x), f_pi(x)]).

        Returns:
            xs[:, :, rows] (B, K+1, r), Q[:, :, rows] @ right (B, K+1, r, c) (views, k innermost in memory),
            and finite (B,) bool: whether all of `predict_np`'s xs and Q are finite.
        """
        x = np.asarray(x, dtype=np.float64)
        rows = [int(r) for r in rows]
        m, d = self.model, self.model.dictionary
        if not hasattr(d, "features_and_jacobian_np"):
            xs, Q = self.predict_np(x)
            return xs[:, :, rows], np.matmul(Q[:, :, rows], right[:, None]), _all_finite(xs, Q)
        psi, R, dR, c, dc = self._frame(x)
        need, CA_need, ca_row_sum = self._row_plan(rows)
        B, K1, r, cols = x.shape[0], m.K + 1, len(need), right.shape[2]
        with np.errstate(over="ignore", invalid="ignore"):
            z, J = d.features_and_jacobian_np(c)
            D = z.shape[1]
            rhs = np.empty((D, B, 1 + cols))  # per sample: z, then the Jacobian times dc/dx right
            rhs[:, :, 0] = z.T
            rhs[:, :, 1:] = np.matmul(J, np.matmul(dc, right)).transpose(1, 0, 2)
            O = (CA_need @ rhs.reshape(D, -1)).reshape(K1, r, B, 1 + cols)  # canonical [x~_k, Q~_k dc right]
            O = np.ascontiguousarray(O.transpose(2, 1, 3, 0))  # (B, r', 1 + c, K+1): long inner loops
            self._carry_rows(O, need, x, psi, R, dR, right)
            # predict_np's J dc, C_x A^k J dc and C_x A^k z have entries below `bound`: all finite below 1e300
            dc_col_sum = np.abs(dc).sum(axis=1).max()
            bound = ca_row_sum * np.maximum(np.abs(z).max(), np.abs(J).max() * dc_col_sum)  # NaN stays
        sel = [need.index(j) for j in rows]
        O = O[:, sel] if sel != list(range(r)) else O
        xs, S = O[:, :, 0].transpose(0, 2, 1), O[:, :, 1:].transpose(0, 3, 1, 2)  # views, k innermost
        finite = np.full(B, bound < 1e300)  # False for NaN
        if not finite.all():  # rare (a pole of the dictionary, an overflow): exactly as predict_np says
            bad = np.flatnonzero(~finite)
            xs_b, Q_b = self.predict_np(x[bad])
            finite[bad] = _all_finite(xs_b, Q_b)
            xs[bad], S[bad] = xs_b[:, :, rows], np.matmul(Q_b[:, :, rows], right[bad][:, None])
        return xs, S, finite

    def _row_plan(self, rows: list[int]):
        """The canonical rows that world rows `rows` need (sorted), their C_x A^k ((K+1) r', D) and the
        largest absolute row sum of all of C_x A^k; cached per `rows` (and per C_x A^k array)."""
        plans = self.__dict__.setdefault("_row_plans", {})
        key, CA = tuple(rows), self.model._CA_np
        if key not in plans or plans[key][0] is not CA:
            need = set(rows)
            for group in (self.pos, self.vel):
                if need & set(group):
                    need |= set(group)
            need = sorted(need)
            CA_need = np.ascontiguousarray(CA[:, need, :].reshape(-1, CA.shape[-1]))
            plans[key] = (CA, need, CA_need, float(np.abs(self.model._CA_flat).sum(1).max()))
        return plans[key][1:]

    def _carry_rows(self, O, need, x, psi, R, dR, right) -> None:
        """Rows `need` of the canonical [x~_k, Q~_k dc/dx right], O (B, r', 1 + c, K+1), -> the same rows of
        the world's [x_hat_k, Q_k right], in place, with Q_k = dT/dx + dT/dP~ Q~_k dc/dx as in `predict_np`:
        p_xy,k = p_xy + Rz(psi) p~_k, v_xy,k = Rz(psi) v~_k, psi_k = psi + psi~_k. x (B, n), psi (B,), R, dR
        (B, 2, 2), right (B, n, c)."""
        p, v, y = self.pos, self.vel, self.yaw
        at = {j: i for i, j in enumerate(need)}
        B = x.shape[0]
        for group in (p, v):
            if group[0] not in at:
                continue
            ig = as_index([at[group[0]], at[group[1]]])
            Og = O[:, ig]  # (B, 2, 1 + c, K+1)
            out = np.matmul(R, Og.reshape(B, 2, -1)).reshape(Og.shape)
            # d/dpsi Rz(psi) x~_k times the yaw row of `right`
            out[:, :, 1:] += np.matmul(dR, Og[:, :, 0])[:, :, None] * right[:, None, y, :, None]
            if group == p:  # dT/dx: the translation (p_xy,k moves with p_xy)
                out[:, :, 0] += x[:, p, None]
                out[:, :, 1:] += right[:, p, :, None]
            O[:, ig] = out
        if y in at:
            O[:, at[y], 0] += psi[:, None]
            O[:, at[y], 1:] += right[:, y, :, None]

    def _predict_canonical(self, c: np.ndarray, dc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prediction from c (B, n) and its sensitivity times dc (B, n, n): the dictionary's Jacobian is
        multiplied by dc before the one GEMM with C_x A^k (cheaper than on the (B, K+1, n, n) result)."""
        m = self.model
        d = m.dictionary
        if not hasattr(d, "features_and_jacobian_np"):
            xt, Qt = m.predict_np(c)
            return xt, np.matmul(Qt, dc[:, None])
        with np.errstate(over="ignore", invalid="ignore"):
            z, J = d.features_and_jacobian_np(c)
            J = np.matmul(J, dc)  # (B, D, n)
            B, D = z.shape
            K1, n = m.K + 1, m.n
            xt = (z @ m._CA_flat.T).reshape(B, K1, n)
            G = (m._CA_flat @ J.transpose(1, 0, 2).reshape(D, B * n)).reshape(K1, n, B, n)
        return xt, np.ascontiguousarray(G.transpose(2, 0, 1, 3))

    def predict(
        self, x: torch.Tensor, with_sensitivity: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`KoopmanModel.predict`'s interface, through the numpy path (no autograd).

        Args:
            x: (B, n) states.
            with_sensitivity: also return Q.

        Returns:
            xs (B, K+1, n) and Q (B, K+1, n, n) (None when not asked), like x's dtype and device.
        """
        xs, Q = self.predict_np(x.detach().cpu().numpy().astype(np.float64))
        xs = torch.from_numpy(xs).to(x)
        return (xs, torch.from_numpy(Q).to(x)) if with_sensitivity else (xs, None)


FRAME_MODELS = {"yaw": YawFrameModel}  # frame kind -> the wrapper that predicts in it


def frame_model(
    model: KoopmanModel, system: ControlAffineSystem, frame: str
) -> KoopmanModel | YawFrameModel:
    """The model predicting in a frame.

    Args:
        model: the model.
        system: the system, which declares its frames (`system.prediction_frames`, {name: keyword
            arguments}).
        frame: "world" or a frame the system declares (`predict_frame`).

    Returns:
        `model` itself for "world", else its wrapper, e.g. YawFrameModel(model,
        **system.prediction_frames["yaw"]).

    Raises:
        ValueError: naming predict_frame, for a frame the system does not declare (listing those it does).
    """
    if frame == "world":
        return model
    frames = dict(getattr(system, "prediction_frames", None) or {})
    name = getattr(system, "name", type(system).__name__)
    if frame not in frames or frame not in FRAME_MODELS:
        known = ", ".join(["world", *(f for f in frames if f in FRAME_MODELS)])
        raise ValueError(f"predict_frame: system {name} declares no prediction frame {frame!r}; its frames: "
                         f"{known}")
    return FRAME_MODELS[frame](model, **frames[frame])


def model_from_frame_spec(model: KoopmanModel, spec: dict) -> YawFrameModel:
    """The frame wrapper of a model that a `frame_spec()` describes (e.g. a checkpoint's).

    Args:
        model: the model.
        spec: {"kind": "yaw", "position": [...], "velocity": [...], "yaw": i}.

    Returns:
        The wrapper, e.g. YawFrameModel(model, ...).

    Raises:
        ValueError: not a mapping with a known "kind"; the wrapper's own errors for bad indices.
    """
    if not isinstance(spec, dict) or spec.get("kind") not in FRAME_MODELS:
        raise ValueError(f"frame_spec: must be a mapping with kind one of {sorted(FRAME_MODELS)}, "
                         f"got {spec!r}")
    return FRAME_MODELS[spec["kind"]](model, **{k: v for k, v in spec.items() if k != "kind"})


def _indices(vals, count: int) -> list[int]:
    """`count` integer state indices >= 0 (ValueError naming predict_frame otherwise)."""
    out = list(vals)
    if len(out) != count or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0
                                    for v in out):
        raise ValueError(f"predict_frame: expected {count} state index(es) >= 0, got {list(vals)!r}")
    return [int(v) for v in out]


def _all_finite(xs: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(B,) whether xs (B, K+1, n) and Q (B, K+1, n, n) are finite."""
    return np.isfinite(xs).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2, 3))
