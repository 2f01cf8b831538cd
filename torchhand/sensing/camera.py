"""Pinhole camera: intrinsics, projection and back-projection (OpenCV frame: x right, y down, z forward)."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels; image size ``width`` x ``height``.

    fx, fy: positive; cx, cy: finite, anywhere (a crop of a larger image keeps the full image's principal
    point, which may then lie outside the crop); width, height: positive integers.  Anything else raises
    ValueError naming the field."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        # every projection divides by fx, fy and adds cx, cy: a NaN, inf or non-number here would only show
        # up frames later as NaN points, so each field is checked by name when the camera is made
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ValueError(f"camera {name} must be a finite number, got {name}={v!r}")
            if name in ("fx", "fy") and not v > 0:
                raise ValueError(f"camera focal length {name} must be positive, got {name}={v!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0:
                raise ValueError(f"camera image {name} must be a positive integer, got {name}={v!r}")

    @classmethod
    def msra(cls) -> "Camera":
        """The MSRA-2014 dataset's camera (Intel Creative Interactive Gesture Camera, 320x240)."""
        return cls(241.42, 241.42, 160.0, 120.0, 320, 240)

    @classmethod
    def sr305(cls) -> "Camera":
        """Intel RealSense SR305 at 640x480 (the bundled real frames)."""
        return cls(476.0068, 476.0068, 313.6830, 242.7547, 640, 480)

    @classmethod
    def primesense(cls) -> "Camera":
        """A PrimeSense / Kinect v1-like depth camera at 640x480: fx = fy = 588, centre (320, 240) (the
        commonly quoted factory values of the Carmine 1.09 / Kinect v1 depth stream, 575-595 px)."""
        return cls(588.0, 588.0, 320.0, 240.0, 640, 480)

    #: names :meth:`parse` accepts
    PRESETS = ("msra", "sr305", "primesense")

    def to_dict(self) -> dict:
        """``dict(fx, fy, cx, cy, width, height)``, the inverse of ``Camera(**d)`` (e.g. for camera.json)."""
        return dict(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, width=self.width, height=self.height)

    @classmethod
    def parse(cls, spec: "str | Camera | dict | None", width: int | None = None, height: int | None = None) -> "Camera":
        """From 'msra', 'sr305', 'primesense', 'fx,fy,cx,cy' (size from width/height), a dict or a Camera."""
        if spec is None or isinstance(spec, Camera):
            return spec or cls.msra()
        if isinstance(spec, dict):
            return cls(**spec)
        if spec.lower() in cls.PRESETS:
            return getattr(cls, spec.lower())()
        try:
            parts = [float(p) for p in spec.split(",")]
        except ValueError:
            parts = []
        if len(parts) != 4:
            raise ValueError(f"camera must be one of {cls.PRESETS} or 'fx,fy,cx,cy', got {spec!r}")
        if width is None or height is None:
            raise ValueError("a 'fx,fy,cx,cy' camera needs the image size")
        return cls(*parts, width=width, height=height)

    def scaled(self, factor: float) -> "Camera":
        """The same camera for an image resized by ``factor`` (e.g. 0.5 for 160x120)."""
        return Camera(self.fx * factor, self.fy * factor, (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5,
                      round(self.width * factor), round(self.height * factor))

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., 3) mm -> pixels (..., 2) as (u, v)."""
        z = points[..., 2].clamp_min(1e-6)
        u = self.fx * points[..., 0] / z + self.cx
        v = self.fy * points[..., 1] / z + self.cy
        return torch.stack([u, v], dim=-1)

    def backproject(self, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Pixels (u, v) with depth (mm), all (...) -> points (..., 3) mm."""
        return torch.stack([(u - self.cx) * depth / self.fx, (v - self.cy) * depth / self.fy, depth], dim=-1)

    def backproject_image(self, depth: torch.Tensor) -> torch.Tensor:
        """depth (H, W) -> points (H, W, 3); pixels with depth 0 back-project to the origin."""
        h, w = depth.shape
        v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
        return self.backproject(u, v, depth)
