"""How well a pose explains a frame without ground truth: point residual and silhouette overlap.

    q = fit_quality(model, result.pose, result.observation)   # {"scale", "point_rms_mm", "silhouette_iou"}

* point_rms_mm: RMS over the observation's sampled points of the distance to the model's surface, taken
  as the nearest sphere surface, min_i | ||p - c_i|| - r_i | (the paper's D(p, s_x(p)), Eq. 2).
* silhouette_iou: intersection over union of the model's silhouette (every pixel whose ray meets a sphere,
  ``render_spheres``) and the observation's hand mask, over the whole image.

On real frames these are what tells a good fit from a bad one (with the overlay): a fit on our synthetic
frames leaves ~2-4 mm of point residual.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..baselines.sphere_render import render_spheres
from ..sensing.camera import Camera


def point_rms_mm(points: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> float:
    """points (S, 3), centers (K, 3), radii (K,) mm -> RMS of each point's distance to the nearest sphere
    surface (mm); nan for no points."""
    if points.ndim != 2 or points.shape[-1] != 3 or centers.shape != (radii.shape[0], 3):
        raise ValueError(f"expected points (S, 3), centers (K, 3), radii (K,); got {tuple(points.shape)}, "
                         f"{tuple(centers.shape)}, {tuple(radii.shape)}")
    if points.shape[0] == 0:
        return float("nan")
    p, c, r = points.double(), centers.double(), radii.double()
    d = ((p[:, None, :] - c[None]).norm(dim=-1) - r[None]).abs().min(dim=1).values  # (S,)
    return float(d.pow(2).mean().sqrt())


def sphere_box(centers: torch.Tensor, radii: torch.Tensor, camera: Camera) -> tuple[int, int, int, int] | None:
    """(u0, v0, u1, v1) exclusive pixel box holding the projection of every sphere in front of the camera
    (centers (K, 3), radii (K,)), clipped to the image; None if none projects into it.  A sphere at depth z
    projects within r f / (z - r) px of its centre's projection, a bound for z > r."""
    c, r = centers.double(), radii.double()
    front = c[:, 2] > r + 1.0
    if not bool(front.any()):
        return None
    c, r = c[front], r[front]
    uv = camera.project(c)
    half = r * max(camera.fx, camera.fy) / (c[:, 2] - r)
    u0 = max(int(math.floor(float((uv[:, 0] - half).min()))), 0)
    v0 = max(int(math.floor(float((uv[:, 1] - half).min()))), 0)
    u1 = min(int(math.ceil(float((uv[:, 0] + half).max()))) + 1, camera.width)
    v1 = min(int(math.ceil(float((uv[:, 1] + half).max()))) + 1, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def model_silhouette(centers: torch.Tensor, radii: torch.Tensor, camera: Camera) -> np.ndarray:
    """(H, W) bool: the pixels whose ray meets one of the spheres (centers (K, 3), radii (K,) mm)."""
    out = np.zeros((camera.height, camera.width), bool)
    box = sphere_box(centers, radii, camera)
    if box is None:
        return out
    u0, v0, u1, v1 = box
    with torch.no_grad():
        d = render_spheres(centers.float()[None], radii.float(), camera, box)[0]
    out[v0:v1, u0:u1] = d.numpy() > 0
    return out


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks; nan when both are empty."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"masks differ in shape: {a.shape} vs {b.shape}")
    union = int(np.count_nonzero(a | b))
    return float(np.count_nonzero(a & b)) / union if union else float("nan")


def fit_quality(model, pose: torch.Tensor, obs) -> dict:
    """{"scale", "point_rms_mm", "silhouette_iou"} of ``pose`` (26,) against an Observation; the two
    measures are None when there is no pose (NaN) or no hand in the observation."""
    out = {"scale": float(model.scale), "point_rms_mm": None, "silhouette_iou": None}
    pose = torch.as_tensor(pose)
    if obs is None or getattr(obs, "empty", False) or not bool(torch.isfinite(pose).all()):
        return out
    with torch.no_grad():
        centers = model(pose.float()[None])[0][0]
    radii = model.radii
    rms = point_rms_mm(obs.sampled, centers, radii)
    mask = obs.mask.numpy() if isinstance(obs.mask, torch.Tensor) else np.asarray(obs.mask)
    iou = silhouette_iou(model_silhouette(centers, radii, obs.camera), mask)
    out["point_rms_mm"] = rms if math.isfinite(rms) else None
    out["silhouette_iou"] = iou if math.isfinite(iou) else None
    return out
