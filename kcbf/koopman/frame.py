"""`YawFrameModel`: predict a quadrotor's backup in its own heading frame.

The quadrotor's backup closed loop (hover PD on body-frame velocities) and the world (gravity along z, ground
effect a function of z only) commute with horizontal translations and with rotations about the vertical axis:
moving the start by (dx, dy) and turning it by an angle a moves and turns the whole future the same way, and
adds a to the yaw. So a prediction need only be made from the canonical state

    c(x) = x with (p_x, p_y) = 0, (v_x, v_y) -> Rz(-psi) (v_x, v_y), psi = 0,

and carried back: p_xy,k = p_xy + Rz(psi) p~_xy,k, v_xy,k = Rz(psi) v~_xy,k, psi_k = psi + psi~_k, the rest as
predicted. The Koopman model then only has to be right at psi = 0 and p_xy = 0, where its data are (the
landing data hold |psi| < 0.05 rad; a filtered quadrotor was measured at 0.27 rad, where the model in the
world frame predicted a hovering quadrotor 1.1 m lower than it flew).

Sensitivities follow by the chain rule: with x_hat_k = T(x, P~_k(c(x))),
    Q_k = dT/dx + dT/dP~ Q~_k dc/dx.
"""

from __future__ import annotations

import numpy as np
import torch


def _rot(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rz(psi) and its derivative, (B, 2, 2) each."""
    c, s = np.cos(psi), np.sin(psi)
    R = np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)
    dR = np.stack((np.stack((-s, -c), -1), np.stack((c, -s), -1)), -2)
    return R, dR


class YawFrameModel:
    """Wraps a `KoopmanModel` (everything but the predictions is delegated to it).

    Args:
        model: the model, fitted in the world frame (it is evaluated at psi = 0, p_xy = 0 only).
        position, velocity: the indices of (p_x, p_y) and (v_x, v_y); yaw: the index of psi.
    """

    frame = "yaw"

    def __init__(self, model, position=(0, 1), velocity=(6, 7), yaw: int = 5):
        self.model = model
        self.pos, self.vel, self.yaw = list(position), list(velocity), int(yaw)

    def __getattr__(self, name):
        if name == "model":  # not set yet (unpickling)
            raise AttributeError(name)
        return getattr(self.model, name)

    def to(self, device) -> YawFrameModel:
        """The wrapped model on `device`, still predicting in the yaw frame (numpy path only)."""
        return YawFrameModel(self.model.to(device), self.pos, self.vel, self.yaw)

    def canonical_np(self, x: np.ndarray) -> np.ndarray:
        """(B, n) -> c(x) (B, n)."""
        R, _ = _rot(x[:, self.yaw])
        c = np.array(x, dtype=np.float64, copy=True)
        c[:, self.pos] = 0.0
        c[:, self.vel] = np.einsum("bji,bj->bi", R, x[:, self.vel])  # Rz(-psi) v = Rz(psi)^T v
        c[:, self.yaw] = 0.0
        return c

    def predict_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, n) -> xs (B, K+1, n), Q (B, K+1, n, n), in the world frame."""
        x = np.asarray(x, dtype=np.float64)
        B, n = x.shape
        psi = x[:, self.yaw]
        R, dR = _rot(psi)
        c = self.canonical_np(x)
        p, v, y = self.pos, self.vel, self.yaw
        # dc/dx (B, n, n)
        dc = np.broadcast_to(np.eye(n), (B, n, n)).copy()
        dc[:, p, :] = 0.0
        dc[:, y, :] = 0.0
        dc[:, v[0], v[0]], dc[:, v[0], v[1]] = R[:, 0, 0], R[:, 1, 0]  # rows of Rz(psi)^T
        dc[:, v[1], v[0]], dc[:, v[1], v[1]] = R[:, 0, 1], R[:, 1, 1]
        dc[:, v, y] = np.einsum("bji,bj->bi", dR, x[:, v])  # d(Rz(psi)^T v)/dpsi
        xt, G = self._predict_canonical(c, dc)  # G = Q~_k dc/dx
        xs = xt.copy()
        xs[..., p] = x[:, None, p] + np.einsum("bij,bkj->bki", R, xt[..., p])
        xs[..., v] = np.einsum("bij,bkj->bki", R, xt[..., v])
        xs[..., y] = psi[:, None] + xt[..., y]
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

    def predict(self, x: torch.Tensor, with_sensitivity: bool = True):
        """torch in and out (through the numpy path; no autograd)."""
        xs, Q = self.predict_np(x.detach().cpu().numpy().astype(np.float64))
        xs = torch.from_numpy(xs).to(x)
        return (xs, torch.from_numpy(Q).to(x)) if with_sensitivity else (xs, None)
