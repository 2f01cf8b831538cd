"""Poses that drive synthetic sequences: the MSRA-2014 subject-1 motion (inverse kinematics onto its
ground-truth joint tracks, ``model.ik``) and a seeded sampler of plausible random poses."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from ..model.hand import HandModel
from ..model.ik import fit_sequence
from ..model.layout import NUM_DOF, finger_slice, FINGERS

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "msra14_subject1"


def subject1_motion(model: HandModel | None = None) -> np.ndarray:
    """(200, 26) poses of MSRA-2014 subject 1 (scale 1.1), fitted once and cached in the assets."""
    cache = ASSET_DIR / "subject1_poses.npy"
    if cache.exists():
        return np.load(cache)
    from ..model.calibrate import load_subject1

    model = model or HandModel(scale=1.1)
    thetas, _ = fit_sequence(model, load_subject1())
    np.save(cache, thetas.astype(np.float32))
    return thetas.astype(np.float32)


def sample_poses(model: HandModel, n: int, generator: torch.Generator, translation=(0.0, 0.0, 350.0),
                 rotation_std: float = 0.35, curl_prob: float = 0.35) -> torch.Tensor:
    """Seeded plausible random poses within the joint limits. Returns (n, 26).

    Each finger is either near-straight or curled (with probability ``curl_prob``), with PIP and DIP
    coupled (DIP ~ 2/3 PIP, Lin et al. 2000); abduction uniform in its range; the global rotation is the
    palm-toward-camera pose perturbed by N(0, rotation_std) rad per axis.
    """
    lim = model.limits.to(torch.float32)
    theta = torch.zeros(n, NUM_DOF)
    theta[:, :3] = torch.as_tensor(translation, dtype=torch.float32)
    theta[:, 3:6] = torch.randn(n, 3, generator=generator) * rotation_std
    for f in FINGERS:
        s = finger_slice(f)
        lo, hi = lim[s, 0], lim[s, 1]
        curl = torch.rand(n, 1, generator=generator) < curl_prob
        u = torch.rand(n, 4, generator=generator)
        frac = torch.where(curl, 0.5 + 0.5 * u, 0.25 * u)
        q = lo + frac * (hi - lo)
        q[:, 0] = lo[0] + u[:, 0] * (hi[0] - lo[0])  # abduction: anywhere in range
        q[:, 3] = (2.0 / 3.0) * q[:, 2] + 0.1 * (u[:, 3] - 0.5)
        theta[:, s] = q
    return model.clamp(theta)
