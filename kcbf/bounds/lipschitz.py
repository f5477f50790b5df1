"""Empirical Lipschitz constant of a dictionary: the counterpart of the certified `lipschitz_bound`.

    max_x ||J_phi(x)||_2 over x in the box [lo, hi],

searched by uniform sampling and then projected gradient ascent (Adam on the box-normalised coordinates)
from the best samples. Any value found is a *lower* bound of the true Lipschitz constant on the (convex) box,
so a certified L must be >= it; the ratio certified / empirical measures how tight the certificate is.
"""

from __future__ import annotations

import numpy as np
import torch

from kcbf.dictionaries.base import Dictionary


def jacobian_norms(dictionary: Dictionary, x: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """||J_phi(x)||_2 for a batch (B, n) -> (B,)."""
    out = []
    for i in range(0, x.shape[0], chunk):
        out.append(torch.linalg.matrix_norm(dictionary.jacobian(x[i : i + chunk]), ord=2))
    return torch.cat(out)


def empirical_lipschitz(
    dictionary: Dictionary,
    lo,
    hi,
    n_samples: int = 10_000,
    ascent_steps: int = 100,
    n_starts: int = 16,
    lr: float = 0.02,
    seed: int = 0,
) -> dict:
    """Largest Jacobian norm found on the box.

    Returns:
        {"sampled": max over the uniform samples, "ascent": max after gradient ascent (= sampled when
        ascent_steps = 0), "max": the larger, "argmax": (n,) the state where it was found}.
    """
    p = next(iter(dictionary.parameters()), None)
    device = p.device if p is not None else torch.device("cpu")
    lo = torch.as_tensor(np.asarray(lo, dtype=np.float64), device=device)
    hi = torch.as_tensor(np.asarray(hi, dtype=np.float64), device=device)
    width = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    gen = torch.Generator().manual_seed(int(seed))
    u = torch.rand(int(n_samples), lo.numel(), generator=gen, dtype=torch.float64).to(device)
    with torch.no_grad():
        norms = jacobian_norms(dictionary, lo + (hi - lo) * u)
    best = float(norms.max())
    arg = (lo + (hi - lo) * u[int(norms.argmax())]).clone()
    sampled = best
    if ascent_steps > 0:
        top = torch.topk(norms, min(int(n_starts), norms.numel())).indices
        v = u[top].clone().requires_grad_(True)
        opt = torch.optim.Adam([v], lr=lr)
        for _ in range(int(ascent_steps)):
            x = lo + width * v
            s = torch.linalg.matrix_norm(dictionary.jacobian(x), ord=2)
            i = int(s.argmax())
            if float(s[i].detach()) > best:
                best, arg = float(s[i].detach()), x[i].detach().clone()
            opt.zero_grad()
            (-s.sum()).backward()
            v.grad.nan_to_num_(0.0)  # e.g. d(x^0)/dx at x = 0 on the box edge
            opt.step()
            with torch.no_grad():
                v.clamp_(0.0, 1.0)
                if bool((hi == lo).any()):
                    v[:, hi == lo] = 0.0
        with torch.no_grad():
            s = torch.linalg.matrix_norm(dictionary.jacobian(lo + width * v), ord=2)
            i = int(s.argmax())
            if float(s[i]) > best:
                best, arg = float(s[i]), (lo + width * v[i]).clone()
        dictionary.zero_grad(set_to_none=True)
    return {"sampled": sampled, "ascent": best, "max": best, "argmax": arg.detach().cpu().numpy()}
