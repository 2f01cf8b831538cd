"""Poses that drive synthetic sequences: inverse kinematics onto joint tracks (the MSRA-2014 subject-1
ground truth) and a seeded sampler of plausible random poses."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..torch_notices import load_forward_ad
from ..model.hand import HandModel
from ..model.layout import NUM_DOF, finger_slice, FINGERS

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "msra14_subject1"


def _palm_pose(joints: np.ndarray, model: HandModel) -> torch.Tensor:
    """Global 6 DOF from a rigid fit of the model's wrist + 4 MCPs to ``joints`` (21, 3)."""
    idx = [0, 1, 5, 9, 13]
    local = model.joints(torch.zeros(1, NUM_DOF, dtype=model.limits.dtype))[0, idx].double().numpy()
    dst = joints[idx]
    ms, md = local.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((dst - md).T @ (local - ms))
    R = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    theta = torch.zeros(NUM_DOF, dtype=torch.float64)
    theta[:3] = torch.as_tensor(md - R @ ms)
    theta[3:6] = torch.as_tensor(Rotation.from_matrix(R).as_euler("XYZ"))
    return theta


def fit_pose(model: HandModel, joints: torch.Tensor, init: torch.Tensor, iters: int = 30,
             damping: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Projected Levenberg-Marquardt fit of theta so that model joints match ``joints`` (21, 3).

    init (26,) float64; every step is clamped into the joint limits.  Returns (theta (26,), per-joint
    residual (21,) mm).
    """
    load_forward_ad()
    target = joints.reshape(-1).double()
    theta = model.clamp(init.double())

    def f(t):
        return model.joints(t[None])[0].reshape(-1)

    lam = damping
    r = f(theta) - target
    for _ in range(iters):
        Jm = torch.func.jacfwd(f)(theta)
        A = Jm.T @ Jm
        g = Jm.T @ r
        step = torch.linalg.solve(A + lam * torch.diag(A.diagonal() + 1e-6), -g)
        cand = model.clamp(theta + step)
        rc = f(cand) - target
        if rc.pow(2).sum() < r.pow(2).sum():
            theta, r, lam = cand, rc, max(lam / 3, 1e-7)
        else:
            lam *= 4
    return theta, r.reshape(21, 3).norm(dim=-1)


def fit_sequence(model: HandModel, joints: np.ndarray, iters: int = 30, progress: bool = False):
    """IK for every frame of a joint track, warm-started from the previous frame.

    joints (F, 21, 3) mm, OpenCV frame.  Returns thetas (F, 26) float64 and residuals (F, 21) mm.
    """
    md = copy.deepcopy(model).double()  # nn.Module.double() converts in place
    thetas, res = [], []
    prev = None
    it = range(len(joints))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="IK", unit="frame")
    for i in it:
        init = _palm_pose(joints[i], md) if prev is None else prev.clone()
        if prev is not None:  # the palm moves fast: re-seed the global pose from a rigid fit each frame
            init[:6] = _palm_pose(joints[i], md)[:6]
        theta, r = fit_pose(md, torch.as_tensor(joints[i]), init, iters=iters)
        thetas.append(theta)
        res.append(r)
        prev = theta
    return torch.stack(thetas).numpy(), torch.stack(res).numpy()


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
