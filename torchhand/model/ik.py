"""Inverse kinematics: model poses whose joints match given joint positions (the MSRA-2014 ground truth's
21 joints), for the synthetic motion and for starting a tracker from a dataset's ground truth."""
from __future__ import annotations

import copy

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..torch_notices import load_forward_ad
from .hand import HandModel
from .layout import NUM_DOF


def palm_pose(joints: np.ndarray, model: HandModel) -> torch.Tensor:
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
        init = palm_pose(joints[i], md) if prev is None else prev.clone()
        if prev is not None:  # the palm moves fast: re-seed the global pose from a rigid fit each frame
            init[:6] = palm_pose(joints[i], md)[:6]
        theta, r = fit_pose(md, torch.as_tensor(joints[i]), init, iters=iters)
        thetas.append(theta)
        res.append(r)
        prev = theta
    return torch.stack(thetas).numpy(), torch.stack(res).numpy()
