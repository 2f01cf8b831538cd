"""Hand shapes that are not the model's: per-bone lengths and finger / palm thickness around LibHand's.

A :class:`HandShape` holds one length factor per finger bone (proximal, middle, distal; the thumb's
proximal link runs from its base through its mcp), a palm length factor (the finger bases' distance from
the wrist) and thickness factors (per finger, radial about each bone's axis; the palm's along its normal).
It acts through the link frames of the kinematic model, at scale 1 and in each link's own coordinates:

- bone lengths: every child offset of a link (the next joint, the output mcp point) is multiplied by the
  link's length factor, so the forward kinematics of :func:`shaped_model` carries the changed skeleton and
  its joints are the ground truth of a shaped render;
- the mesh: each LibHand bone's transform gets the link-local linear map ``S = t I + (l - t) a a^T``
  (``a`` the bone's unit axis, ``l`` its length factor, ``t`` the thickness factor) between the link
  frame and its bind offset, so the skin stretches along the bone by ``l`` and thickens about its axis by
  ``t``; the palm's map is ``diag(1, l_palm, t_palm)`` in the palm frame (y: wrist to fingers, z: normal).

Sampling is uniform within +-``length`` and +-``thickness`` around 1 from a seed or generator.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..model.hand import HandModel
from ..model.layout import FINGERS

NUM_LINKS = 16  # palm, then 3 per finger (FINGERS order): link 1 + 3 f + k


@dataclass(frozen=True)
class HandShape:
    """bone_length: (5, 3) factors per finger (FINGERS order) x (proximal, middle, distal);
    finger_thickness: (5,); palm_length, palm_thickness: scalars.  1 everywhere = the model's hand."""

    bone_length: tuple[tuple[float, float, float], ...] = ((1.0, 1.0, 1.0),) * 5
    finger_thickness: tuple[float, ...] = (1.0,) * 5
    palm_length: float = 1.0
    palm_thickness: float = 1.0

    def __post_init__(self):
        bl = np.asarray(self.bone_length, dtype=np.float64)
        ft = np.asarray(self.finger_thickness, dtype=np.float64)
        if bl.shape != (5, 3) or ft.shape != (5,):
            raise ValueError(f"bone_length must be (5, 3) and finger_thickness (5,), got {bl.shape}, {ft.shape}")
        allv = np.concatenate([bl.ravel(), ft, [self.palm_length, self.palm_thickness]])
        if not (np.isfinite(allv).all() and (allv > 0).all()):
            raise ValueError(f"shape factors must be positive and finite, got {allv}")
        # store plain nested tuples (YAML lists or arrays in, hashable value out)
        object.__setattr__(self, "bone_length", tuple(tuple(float(v) for v in r) for r in bl))
        object.__setattr__(self, "finger_thickness", tuple(float(v) for v in ft))
        object.__setattr__(self, "palm_length", float(self.palm_length))
        object.__setattr__(self, "palm_thickness", float(self.palm_thickness))

    @classmethod
    def sample(cls, seed=None, length: float = 0.10, thickness: float = 0.15) -> "HandShape":
        """Factors uniform in [1 - length, 1 + length] (bones, palm length) and [1 - thickness,
        1 + thickness]; ``seed``: int, numpy or torch Generator."""
        from .noise import make_rng

        if not (0 <= length < 1 and 0 <= thickness < 1):
            raise ValueError(f"length and thickness spreads must be in [0, 1), got {length}, {thickness}")
        rng = make_rng(seed)
        bl = rng.uniform(1 - length, 1 + length, (5, 3))
        ft = rng.uniform(1 - thickness, 1 + thickness, 5)
        pl = rng.uniform(1 - length, 1 + length)
        pt = rng.uniform(1 - thickness, 1 + thickness)
        return cls(tuple(map(tuple, bl)), tuple(ft), pl, pt)

    @property
    def is_identity(self) -> bool:
        return self == HandShape()

    def link_length(self) -> np.ndarray:
        """(16,) length factor of each link (palm first)."""
        return np.concatenate([[self.palm_length], np.asarray(self.bone_length).ravel()])

    def link_maps(self, model: HandModel) -> torch.Tensor:
        """(16, 3, 3) float64 link-local linear maps S (see the module docstring)."""
        S = torch.zeros(NUM_LINKS, 3, 3, dtype=torch.float64)
        S[0] = torch.diag(torch.tensor([1.0, self.palm_length, self.palm_thickness], dtype=torch.float64))
        bones = model.bone_offsets.double()  # (5, 3, 3): each link's child offset = its axis
        eye = torch.eye(3, dtype=torch.float64)
        for f in range(len(FINGERS)):
            t = self.finger_thickness[f]
            for k in range(3):
                a = bones[f, k] / bones[f, k].norm()
                S[1 + 3 * f + k] = t * eye + (self.bone_length[f][k] - t) * torch.outer(a, a)
        return S


def shaped_model(model: HandModel, shape: HandShape | None) -> HandModel:
    """A HandModel whose skeleton has ``shape``'s bone lengths (it shares every other buffer with
    ``model``); its ``joints(theta)`` are the shaped hand's.  Sphere centres move with their links'
    maps and radii grow with the thickness, so the sphere model roughly follows the shaped mesh too."""
    if shape is None or shape.is_identity:
        return model
    dt = model.bone_offsets.dtype
    other = object.__new__(HandModel)
    other.__dict__ = {**model.__dict__}
    other._buffers = dict(model._buffers)
    other.__dict__.pop("_fk_cache", None)
    L = torch.as_tensor(shape.bone_length, dtype=torch.float64)  # (5, 3)
    other._buffers["bone_offsets"] = (model.bone_offsets.double() * L[..., None]).to(dt)
    other._buffers["mcp_offsets"] = (model.mcp_offsets.double() * L[:, :1]).to(dt)
    S = shape.link_maps(model)
    other._buffers["base_t"] = (model.base_t.double() @ S[0].T).to(dt)
    link = model.sphere_link
    off = model.sphere_offset.double()
    other._buffers["sphere_offset"] = (S[link] @ off[..., None])[..., 0].to(model.sphere_offset.dtype)
    thick = torch.tensor([shape.palm_thickness] + [t for t in shape.finger_thickness for _ in range(3)],
                         dtype=torch.float64)
    other._buffers["radii_unit"] = (model.radii_unit.double() * thick[link]).to(model.radii_unit.dtype)
    return other


def bone_length_table(model: HandModel) -> np.ndarray:
    """(5, 3) lengths (mm, scale 1) of the bones joining each finger's mcp-pip, pip-dip, dip-tip, from
    the rest pose's joints (for checking a shape: shaped / plain = the sampled factors)."""
    with torch.no_grad():
        j = model.joints(torch.zeros(1, 26, dtype=model.bone_offsets.dtype), scale=1.0)[0].double().numpy()
    f = j[1:].reshape(5, 4, 3)
    return np.linalg.norm(np.diff(f, axis=1), axis=-1)
