"""EPIC distance (Gleave et al. 2021) between two rewards over the same states.

For rewards that depend on the state only, EPIC's canonicalisation reduces to subtracting the mean, so the
distance is the Pearson distance ``sqrt((1 - rho) / 2)`` between the two reward vectors: 0 for rewards
related by a positive affine map, about 0.707 for independent ones, 1 for negated ones.
"""

from __future__ import annotations

import torch


def pearson(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of two ``(N,)`` reward vectors, computed in float64."""
    a, b = _check_pair(r_a, r_b)
    a = a - a.mean()
    b = b - b.mean()
    denom = a.norm() * b.norm()
    if float(denom) == 0.0:
        raise ValueError("pearson: one of the rewards is constant over the states, the correlation is undefined")
    return (a @ b) / denom


def epic_distance(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """EPIC distance of two ``(N,)`` rewards over the same N states: ``sqrt((1 - pearson) / 2)``."""
    rho = pearson(r_a, r_b).clamp(-1.0, 1.0)
    return torch.sqrt((1.0 - rho) / 2.0)


def _check_pair(r_a: torch.Tensor, r_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r_a = torch.as_tensor(r_a)
    r_b = torch.as_tensor(r_b)
    if r_a.ndim != 1 or r_b.ndim != 1:
        raise ValueError(f"epic: rewards must be (N,) vectors, got shapes {tuple(r_a.shape)} and {tuple(r_b.shape)}")
    if r_a.shape != r_b.shape:
        raise ValueError(f"epic: rewards over different state sets: {tuple(r_a.shape)} vs {tuple(r_b.shape)}")
    if r_a.numel() < 2:
        raise ValueError("epic: need at least two states")
    a = r_a.detach().to(torch.float64)
    b = r_b.detach().to(torch.float64, device=a.device) if r_b.device != a.device else r_b.detach().to(torch.float64)
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        raise ValueError("epic: rewards contain NaN or inf")
    return a, b
