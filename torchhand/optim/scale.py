"""The user's global hand scale from the first frames of a sequence (``TrackerConfig.scale: auto``).

The model's size is one number, the scale s: sphere centres are ``t + s * R c(theta)`` and radii
``s * r`` (``model/hand.py``).  The estimate is a profile over a grid of scales: for every frame and
candidate the pose tracked at the current guess is refined by Levenberg-Marquardt on Eq. 1 with the scale
held fixed (all candidates of a frame are one batch of particles, each with its own scale), and the
candidate whose refined fits overlap the hand's silhouette best (IoU, summed over the frames) wins; a
parabola through the best grid point and its neighbours refines it.  The silhouette decides, not the
energy: the energy does not penalise a hand that is too large, whose spheres can sit behind the observed
surface and inside the silhouette with bent fingers, so its minimum lies above the true scale when the
pose was tracked at a scale too large; the drawn silhouette of a hand too large or too small overflows or
underfills the mask either way.  Fixing the scale per particle also keeps the pose from absorbing a scale
change along the shallow valley a joint descent over (scale, pose) follows.  ``tracker.estimate_scale``
runs rounds (``profile_scale``): each tracks the frames again at the last estimate and searches a finer grid
around it, because a pose tracked at a wrong scale starts the refinement in a biased place.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..cost import ObservationTensors, collision_pairs, nearest_sphere_t, residual_terms_t
from ..model.hand import HandModel
from .icp import full_jacobian_t, lm_delta, normal_equations_t

__all__ = ["ScaleConfig", "ScaleEstimate", "profile_fit", "silhouette_overlap", "profile_scale"]


@dataclass
class ScaleConfig:
    """frames: how many frames from the start of the sequence the estimate uses.  steps_per_frame:
    tracker steps per frame in a round (the first frame starts from no pose).  grids: one per round,
    (half-width, points) of the candidate grid around the round's guess, relative (0.25 = +-25 %).
    lm_iters: LM iterations per frame and candidate.  initial: the first guess.  bounds: the scale's
    admissible range (adult hands are within about +-30 % of LibHand's).  keep_rms_ratio: frames whose
    tracked point RMS exceeds this times the best frame's, or ``max_rms_mm`` when the best frame is within
    it, are left out (a pose in the wrong place biases the profile toward large scales, which cover it)."""

    frames: int = 4
    steps_per_frame: int = 2
    grids: tuple = ((0.3, 13), (0.15, 9), (0.06, 7))
    lm_iters: int = 8
    initial: float = 1.0
    bounds: tuple = (0.65, 1.45)
    keep_rms_ratio: float = 1.6
    max_rms_mm: float = 4.0


@dataclass
class ScaleEstimate:
    """scale: the estimate; history: the estimate after each round; frames_used: per round, the indices
    of the frames that entered the profile; point_rms_mm: per round, each frame's tracked point RMS (NaN
    where the tracker found no hand); profiles: per round, (candidates, mean silhouette IoU)."""

    scale: float
    history: list
    frames_used: list
    point_rms_mm: list
    profiles: list


def _energy_terms(model: HandModel, obs: ObservationTensors, theta_t, scales, sqrt_w, pairs, idx=None):
    """Weighted residual terms of poses theta_t (26, N) with per-particle scales (N,)."""
    centers_t, _ = model.forward_channels(theta_t, scale=scales, joints=False)
    radii = model.radii_unit[:, None] * scales
    return residual_terms_t(centers_t, radii, obs.sampled.T.contiguous(), obs.depth, obs.dist_mm, obs.intrinsics,
                            sqrt_w, pairs, idx)


def profile_fit(model: HandModel, obs: ObservationTensors, pose: torch.Tensor, pose_scale: float,
                candidates: torch.Tensor, cost_config, iters: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """The best fit at each candidate scale (C,): (energy (C,), poses (C, 26)), each refined from ``pose``
    (26,) (tracked at ``pose_scale``) by ``iters`` LM steps on all 26 parameters (the candidates are one
    batch of particles); the start keeps the model's sphere centroid where ``pose`` put it, so every
    candidate starts on the hand."""
    c = candidates.to(torch.float32)
    n = c.shape[0]
    cc = cost_config
    sqrt_w = torch.tensor([cc.point_weight, cc.silhouette_weight, cc.collision_weight]).sqrt()
    pairs = collision_pairs(model)
    lower, upper = model.limits[:, :1], model.limits[:, 1:]
    max_step = torch.tensor([10.0] * 3 + [0.2] * 23)
    with torch.no_grad():
        centers, _ = model.forward_channels(pose[:, None], scale=pose_scale, joints=False)
        mean = centers[:, :, 0].mean(1)  # (3,)
        x = pose[:, None].repeat(1, n)
        x[:3] = mean[:, None] - (c / pose_scale) * (mean - pose[:3])[:, None]

    def energy(t, idx):
        return sum((a * a).sum(0) for a in _energy_terms(model, obs, t, c, sqrt_w, pairs, idx))

    def nearest(t):
        centers_t, _ = model.forward_channels(t, scale=c, joints=False)
        return nearest_sphere_t(obs.sampled.T.contiguous(), centers_t, model.radii_unit[:, None] * c)

    idx = nearest(x)
    e = energy(x, idx)
    lam = torch.full((n,), 1e-2)
    s_pts = idx.shape[0]
    for _ in range(iters):
        idx_rep = idx[:, None, :].expand(s_pts, 26, n).reshape(s_pts, 26 * n)
        c_rep = c[None].expand(26, n).reshape(-1)
        r, J = full_jacobian_t(lambda t: _energy_terms(model, obs, t, c_rep, sqrt_w, pairs, idx_rep), x)
        A, g, _ = normal_equations_t(r, J)
        with torch.no_grad():
            cand = torch.maximum(torch.minimum(x + lm_delta(A, g, lam, max_step).T, upper), lower)
            idx_c = nearest(cand)
            e_c = energy(cand, idx_c)
            ok = e_c < e
            x = torch.where(ok, cand, x)
            e = torch.where(ok, e_c, e)
            idx = torch.where(ok, idx_c, idx)
            lam = torch.where(ok, lam / 3, lam * 10).clamp(1e-6, 1e6)
    return e.detach(), x.T.contiguous()


def silhouette_overlap(model: HandModel, poses: torch.Tensor, scales: torch.Tensor, mask: torch.Tensor, camera,
                       step: int = 4) -> torch.Tensor:
    """IoU of each pose's sphere silhouette with the hand mask (H, W) bool, on every ``step``-th pixel:
    poses (C, 26) at scales (C,) -> (C,).  Each sphere is drawn as the disc of radius f r / z around its
    centre's projection (a sphere's outline, to first order in r / z)."""
    with torch.no_grad():
        centers_t, _ = model.forward_channels(poses.T.contiguous(), scale=scales, joints=False)  # (3, 48, C)
        r = model.radii_unit[:, None] * scales  # (48, C)
        z = centers_t[2].clamp_min(1.0)
        u = camera.fx * centers_t[0] / z + camera.cx
        v = camera.fy * centers_t[1] / z + camera.cy
        rad = camera.fx * r / z
        m = torch.as_tensor(mask, dtype=torch.bool)[::step, ::step]
        vs, us = torch.meshgrid(torch.arange(0, mask.shape[0], step, dtype=torch.float32),
                                torch.arange(0, mask.shape[1], step, dtype=torch.float32), indexing="ij")
        sel = m.reshape(-1)
        pu, pv = us.reshape(-1), vs.reshape(-1)
        ious = []
        for j in range(poses.shape[0]):  # per candidate: (P, 48) pixel-in-disc tests
            inside = (((pu[:, None] - u[:, j]) ** 2 + (pv[:, None] - v[:, j]) ** 2) <= rad[:, j] ** 2).any(1)
            union = (inside | sel).sum()
            ious.append(float((inside & sel).sum()) / max(int(union), 1))
    return torch.tensor(ious)


def _parabola_min(x: torch.Tensor, y: torch.Tensor) -> float:
    """The minimum of the parabola through the lowest grid point and its two neighbours (the grid point
    itself at the grid's ends)."""
    i = int(torch.argmin(y))
    if i == 0 or i == len(x) - 1:
        return float(x[i])
    x0, x1, x2 = (float(v) for v in x[i - 1:i + 2])
    y0, y1, y2 = (float(v) for v in y[i - 1:i + 2])
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    if a <= 0:
        return x1
    return min(max(-b / (2 * a), x0), x2)


def profile_scale(model: HandModel, fits: list, scale: float, cost_config, half: float, points: int,
                  iters: int = 8, bounds: tuple = (0.65, 1.45)) -> tuple[float, torch.Tensor, torch.Tensor]:
    """One round of the estimate: ``fits`` are (observation, pose (26,)) tracked at ``scale``; returns
    (the best scale, candidates (points,), mean IoU per candidate) on the grid ``scale * (1 +- half)``."""
    lo, hi = bounds
    cands = torch.linspace(max(lo, scale * (1 - half)), min(hi, scale * (1 + half)), points)
    total = torch.zeros(points)
    for obs, pose in fits:
        _, poses = profile_fit(model, ObservationTensors.from_observation(obs), pose, scale, cands, cost_config, iters)
        total += silhouette_overlap(model, poses, cands, obs.mask, obs.camera)
    return _parabola_min(cands, -total), cands, total / max(len(fits), 1)
