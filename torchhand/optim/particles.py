"""The particle interface shared by every optimizer: particles are one (N, 26) tensor, clamped to the
joint limits after every move; initial sets are Gaussian perturbations of a pose (paper Sec. 3: std 5 deg
on every angle, 15 mm on position), optionally with some particles seeded from given poses."""
from __future__ import annotations

import math

import torch

from ..model.hand import HandModel
from ..model.layout import ANGLES, NUM_DOF, TRANSLATION


def noise_scale(angle_deg: float = 5.0, translation_mm: float = 15.0, dtype=torch.float32) -> torch.Tensor:
    """(26,) per-DOF standard deviations: ``angle_deg`` on every angle, ``translation_mm`` on position."""
    s = torch.empty(NUM_DOF, dtype=dtype)
    s[TRANSLATION] = translation_mm
    s[ANGLES] = math.radians(angle_deg)
    return s


def init_particles(model: HandModel, pose: torch.Tensor, n: int, generator: torch.Generator,
                   angle_std_deg: float = 5.0, translation_std_mm: float = 15.0,
                   seeds: torch.Tensor | None = None, seed_fraction: float = 0.25) -> torch.Tensor:
    """``n`` particles around ``pose`` (26,). Returns (n, 26).

    Particle 0 is ``pose`` itself, so the optimizer never returns worse than its start.  With ``seeds``
    (M, 26) (e.g. finger-based initializations), ``round(seed_fraction * n)`` particles are the seeds
    (cycled) perturbed the same way, seed 0 unperturbed.
    """
    if pose.shape != (26,):
        raise ValueError(f"pose must have shape (26,), got {tuple(pose.shape)}")
    if not torch.isfinite(pose).all():
        raise ValueError("pose contains NaN or inf")
    std = noise_scale(angle_std_deg, translation_std_mm, dtype=pose.dtype)
    noise = torch.randn(n, 26, generator=generator, dtype=pose.dtype) * std
    noise[0] = 0
    centres = pose.expand(n, 26).clone()
    if seeds is not None and len(seeds) > 0 and seed_fraction > 0:
        k = max(1, min(n - 1, round(seed_fraction * n)))
        idx = torch.arange(k) % len(seeds)
        centres[n - k:] = seeds[idx].to(pose.dtype)
        noise[n - k] = 0
    return model.clamp(centres + noise)
