"""Initial poses for the single-frame protocol: perturb a ground-truth pose until the 6-joint mean
error falls in a band, e.g. [15, 25] mm (paper Sec. 5, Table 1)."""
from __future__ import annotations

import torch

from ..model.hand import HandModel
from ..model.layout import NUM_DOF
from ..optim.particles import noise_scale
from .metrics import joint_error

LEVELS = ((15.0, 25.0), (25.0, 35.0), (35.0, 45.0))


@torch.no_grad()
def perturb_to_level(model: HandModel, theta: torch.Tensor, low: float, high: float, n: int,
                     generator: torch.Generator, iters: int = 24, max_rounds: int = 20) -> torch.Tensor:
    """``n`` poses whose mean wrist+tip error to ``theta`` (26,) lies in [low, high] mm.

    Each pose is theta + alpha * delta with delta ~ N(0, noise_scale()) and alpha found by bisection so
    the error hits a target drawn uniformly in [low, high]; poses are clamped to the joint limits.
    Returns (n, 26).
    """
    truth = model.joints(theta[None])
    out = []
    scale = noise_scale(dtype=theta.dtype)
    for _ in range(max_rounds):
        m = 2 * (n - sum(len(o) for o in out))
        delta = torch.randn(m, NUM_DOF, generator=generator, dtype=theta.dtype) * scale
        target = low + (high - low) * torch.rand(m, generator=generator, dtype=theta.dtype)
        lo, hi = torch.zeros(m, dtype=theta.dtype), torch.full((m,), 20.0, dtype=theta.dtype)
        for _ in range(iters):
            mid = (lo + hi) / 2
            err = joint_error(model.joints(model.clamp(theta + mid[:, None] * delta)), truth)
            small = err < target
            lo, hi = torch.where(small, mid, lo), torch.where(small, hi, mid)
        cand = model.clamp(theta + ((lo + hi) / 2)[:, None] * delta)
        err = joint_error(model.joints(cand), truth)
        out.append(cand[(err >= low) & (err <= high)])
        if sum(len(o) for o in out) >= n:
            return torch.cat(out)[:n]
    raise RuntimeError(f"could not reach a perturbation error in [{low}, {high}] mm from this pose")
