"""Flow gains G_k: how much the bounded output of the true backup flow can move per unit change of each
distance coordinate. Certified gains come from the backup policy (`BackupPolicy.flow_gain`); when a policy
offers none, `estimate_flow_gain` measures true sensitivities (autograd through the simulator) at sample
states and inflates the maximum: an *estimate*, flagged as such in the checkpoint."""

from __future__ import annotations

import torch

from kcbf.backup.base import BackupPolicy, rollout_unchecked


def estimate_flow_gain(policy: BackupPolicy, states: torch.Tensor, ts: float, Ts: float, K: int,
                       coords: tuple[int, ...], components: tuple[int, ...], inflate: float = 1.5,
                       max_states: int = 256) -> torch.Tensor:
    """Estimated flow gains: the largest true sensitivity ||dPhi_k[components] / dx_j|| over sample states.

    At most `max_states` states are used, drawn evenly at random (seeded) from `states`, so long data sets
    are sampled across all trajectories rather than by their first rows.

    Fast path: a policy that offers the capability `flow_sensitivity_np` (`BackupPolicy`) and keeps the base
    (identity) `snap` gives the sensitivities itself, with scheme="richardson": the same derivative of the
    same discrete zero-order-hold map as the autograd path (to rounding), much faster (the quadrotor's
    `HoverPD`: docs/benchmarks.md), for the noise-free flow (thrust noise is not modelled there). Every other
    policy uses autograd (torch.func.jacfwd through `rollout_unchecked`).

    Args:
        policy: the backup policy (its `system` is simulated).
        states: (S, n) sample states (e.g. the data's anchors).
        ts: inner (hold) step (s).
        Ts: sample period (s).
        K: horizon.
        coords: the distance coordinates j.
        components: the bounded output coordinates.
        inflate: factor on the maximum (> 1: an estimate, not a certificate).
        max_states: most states used.

    Returns:
        (K+1, len(coords)) gains.
    """
    system = policy.system
    xs = states.detach()
    if xs.shape[0] > max_states:
        pick = torch.randperm(xs.shape[0], generator=torch.Generator().manual_seed(0))[:max_states]
        xs = xs[pick.sort().values]

    if _has_fast_path(policy):
        x0 = xs.cpu().numpy().astype("float64", copy=False)
        _, S = policy.flow_sensitivity_np(x0, ts, Ts, K, scheme="richardson")
        cols = torch.from_numpy(S[:, :, list(components)][..., list(coords)]).to(xs.device)  # (S, K+1, p, c)
        return inflate * torch.linalg.vector_norm(cols, dim=2).amax(dim=0)

    def flow(x0):
        return rollout_unchecked(system, policy, x0[None], ts, Ts, K + 1)[0][:, list(components)]  # (K+1, p)

    jac = torch.func.vmap(torch.func.jacfwd(flow))(xs)  # (S, K+1, p, n)
    cols = jac[..., list(coords)]  # (S, K+1, p, c)
    return inflate * torch.linalg.vector_norm(cols, dim=2).amax(dim=0)


def _has_fast_path(policy) -> bool:
    """The policy offers `flow_sensitivity_np` and has no snap rule (a post-step rule the capability's flow,
    the plain zero-order hold, does not contain)."""
    snap = getattr(type(policy), "snap", None)
    return (callable(getattr(policy, "flow_sensitivity_np", None))
            and (snap is None or snap is BackupPolicy.snap))
