"""Sensor noise for synthetic depth maps (time-of-flight / structured-light artefacts).

Every effect has its own switch; all randomness comes from one explicit generator, so a seed reproduces a
frame exactly, and ``NoiseConfig(enabled=False)`` (or every switch off) returns the clean depth unchanged.

Effects, applied in this order to a depth map in mm (0 = no depth):

0. **projector shadow** (structured light): the projector sits ``focal_baseline / fx`` mm beside the
   camera (on its left for ``projector_side = -1``), so a surface just beside a nearer one, on the side
   away from the projector, gets no pattern and no depth: a band of width
   ``focal_baseline * (1/z_near - 1/z_far)`` pixels (exact per image row: a pixel is lost when a pixel
   nearer the projector's side maps past it in projector coordinates ``u - side * focal_baseline / z``);
1. **flying pixels**: a pixel next to a depth discontinuity (a neighbour farther by more than ``edge_jump``
   mm, or a neighbour with no depth) takes, with probability ``flying_prob``, a mixture of its own depth and
   the far side's, ``d + a (d_far - d)`` with ``a ~ U(0.15, 0.85)``; with nothing behind it,
   ``d_far = d + flying_tail``.  Pixels on the far side of a jump fly toward the near side the same way.
2. **edge dropout**: a pixel on either side of a discontinuity is lost (0) with probability
   ``edge_dropout_prob`` (missing pixels along silhouettes); with ``jump_dropout_width`` > 0, pixels
   closer than ``jump_dropout_width * U(0.5, 1.5)`` pixels (the factor varying smoothly along the edge)
   to a jump of more than ``edge_jump`` mm between two surfaces are lost too (the wider bands real
   sensors leave where a hand passes over the body);
3. **depth noise**: Gaussian, ``sigma = sigma_a + sigma_b * d^2`` (d in mm);
4. **disparity quantisation** (structured light): depth comes from a disparity ``fb / d`` measured in
   steps of ``disparity_step`` pixels (``fb`` = focal length x baseline, px mm), so the depth step grows
   with depth squared, ``step(d) = disparity_step * d^2 / fb``;
5. **quantisation** to ``quant_step`` mm (the output's depth unit);
6. **holes**: discs of radius uniform in ``hole_radius`` pixels lose their depth (specular spots, dark or
   grazing surfaces), centred on pixels with depth with a density per 10^4 pixels of
   ``hole_density + hole_edge_density * exp(-dist / hole_edge_scale)``, ``dist`` the pixel's distance to
   the nearest large empty region (> 200 px: the silhouette against nothing), as on the SR305, where
   holes crowd along silhouettes.

``NoiseConfig.preset(name)`` gives the named sensor models ("structured-light", "time-of-flight"); every
number there is documented in ``docs/synthetic-scenes.md`` with its source or measurement.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class NoiseConfig:
    """Switches and parameters of :func:`apply_noise` (mm).  The defaults give a mild time-of-flight look:
    sigma = 0.5 + 2.5e-6 d^2 mm (0.9 mm at 400 mm, 1.4 mm at 600 mm), 1 mm steps, 30 % of edge pixels lost,
    5 % flying."""

    enabled: bool = True
    depth_noise: bool = True
    sigma_a: float = 0.5
    sigma_b: float = 2.5e-6
    quantize: bool = True
    quant_step: float = 1.0
    edge_dropout: bool = True
    edge_dropout_prob: float = 0.3
    flying_pixels: bool = True
    flying_prob: float = 0.05
    flying_tail: float = 80.0
    edge_jump: float = 15.0
    projector_shadow: bool = False
    projector_side: int = -1
    jump_dropout_width: float = 0.0
    disparity_quant: bool = False
    focal_baseline: float = 0.0
    disparity_step: float = 0.125
    holes: bool = False
    hole_density: float = 0.0
    hole_radius: tuple[float, float] = (1.0, 3.0)
    hole_edge_density: float = 0.0
    hole_edge_scale: float = 6.0

    @classmethod
    def off(cls) -> "NoiseConfig":
        return cls(enabled=False)

    @classmethod
    def preset(cls, name: str, camera: str | None = None) -> "NoiseConfig":
        """A named sensor model: 'sr305' (coded light, measured on the bundled frames), 'primesense'
        (Kinect v1-like structured light), 'time-of-flight', or 'structured-light' = the camera's own
        ('sr305' for ``camera='sr305'``, else 'primesense').  Sources beside ``NOISE_PRESETS``."""
        if name == "structured-light":
            name = "sr305" if camera == "sr305" else "primesense"
        if name not in NOISE_PRESETS:
            raise ValueError(f"noise preset must be 'structured-light' or one of {sorted(NOISE_PRESETS)}, "
                             f"got {name!r}")
        return cls(**NOISE_PRESETS[name])

    def depth_step(self, d):
        """The quantisation step (mm) at depth d (mm): the disparity step's and the output unit's, larger."""
        step = np.zeros_like(np.asarray(d, dtype=np.float64))
        if self.disparity_quant and self.focal_baseline > 0:
            step = self.disparity_step * np.asarray(d, dtype=np.float64) ** 2 / self.focal_baseline
        return np.maximum(step, self.quant_step if self.quantize else 0.0)


# The named sensor models.  Sources (docs/synthetic-scenes.md has the full table):
# - "sr305": measured on the 19 bundled SR305 frames with sensor_stats.py (noise sigma 0.14/0.16/0.22/0.29 mm
#   at 500/600/700/800 mm, close to d^2; sigma_b is the value whose renders measure the same; every 0.125 mm
#   depth count occurs, so no coarser quantisation is visible; zero runs beside a nearer surface 23 px on
#   its right vs 9 px on its left for hand-over-body jumps -> a projector on the camera's left; holes 28 per 1e4 px within 3 px of the silhouette, 0.66
#   beyond 40 px, median area 2 px); the shadow's f*b (476 x 85 px mm), the dropout and the hole densities
#   are fitted so the same statistics of renders match (docs/synthetic-scenes.md has both).
# - "primesense": Kinect v1 / PrimeSense geometry: f ~ 580 px, projector-camera baseline 75 mm (on the
#   camera's +x side), 1/8-pixel disparity steps, so the depth step is 2.9 mm at 1 m and ~7 cm at 5 m, and
#   a random error growing with d^2 to ~4 cm at 5 m (Khoshelham & Elberink, Sensors 12(2), 2012); OpenNI
#   outputs whole mm.  Edge dropout and holes as measured on the SR305 (no Kinect frames are bundled).
# - "time-of-flight": Kinect v2 / pmd-like: no projector shadow, many flying (mixed) pixels along
#   silhouettes, ~1 mm noise growing slowly with depth, 1 mm output steps.  Assumed values of the order
#   reported for Kinect v2 (Sarbolandi, Lefloch & Kolb, CVIU 139, 2015), not measured here.
NOISE_PRESETS = {
    "sr305": dict(
        sigma_a=0.0, sigma_b=3.6e-7, quant_step=0.124987, projector_shadow=True, projector_side=-1,
        focal_baseline=476.0 * 85.0, edge_dropout_prob=0.04, jump_dropout_width=2.5, flying_prob=0.03,
        holes=True, hole_density=0.7, hole_edge_density=30.0, hole_edge_scale=6.0, hole_radius=(0.0, 1.8)),
    "primesense": dict(
        sigma_a=0.0, sigma_b=1.6e-6, quant_step=1.0, projector_shadow=True, projector_side=1,
        focal_baseline=580.0 * 75.0, disparity_quant=True, disparity_step=0.125, edge_dropout_prob=0.04,
        jump_dropout_width=2.5, flying_prob=0.03, holes=True, hole_density=0.7, hole_edge_density=30.0,
        hole_edge_scale=6.0, hole_radius=(0.0, 1.8)),
    "time-of-flight": dict(
        sigma_a=0.8, sigma_b=1.0e-6, quant_step=1.0, edge_dropout_prob=0.15, flying_prob=0.35,
        flying_tail=150.0, holes=True, hole_density=1.0, hole_radius=(0.0, 1.0)),
}


def make_rng(seed=None) -> np.random.Generator:
    """numpy Generator from None, an int, a numpy Generator or a torch.Generator (one draw from it)."""
    if isinstance(seed, np.random.Generator):
        return seed
    try:
        import torch

        if isinstance(seed, torch.Generator):
            return np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=seed)))
    except ImportError:  # pragma: no cover
        pass
    return np.random.default_rng(seed)


_K3 = np.ones((3, 3), dtype=np.uint8)


def edge_masks(depth: np.ndarray, jump: float):
    """Pixels with depth next to a discontinuity (8-neighbourhood; the image border is no discontinuity).

    Returns near (H, W) bool: a neighbour is farther by > jump or has no depth; far: a neighbour is nearer
    by > jump; d_far (H, W): the depth a near pixel mixes with (the farthest neighbour, or 0 when only
    empty neighbours are behind it); d_near: nearest nearer neighbour for far pixels (inf if none).
    3x3 max/min filters (OpenCV) give these exactly: the farthest neighbour is farther by > jump iff some
    neighbour is, and then it is the one to mix with."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d > 0
    border = cv2.BORDER_REPLICATE
    nb_max = cv2.dilate(d, _K3, borderType=border).astype(np.float64)
    nb_min = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), _K3, borderType=border).astype(np.float64)
    empty_nb = cv2.erode(valid.astype(np.uint8), _K3, borderType=border) == 0
    dd = d.astype(np.float64)
    farther = nb_max > dd + jump
    nearer = nb_min < dd - jump
    near = valid & (farther | empty_nb)
    far = valid & nearer
    return near, far, np.where(farther, nb_max, 0.0), np.where(nearer, nb_min, np.inf)


def apply_noise(depth: np.ndarray, config: NoiseConfig | None = None, seed=None) -> np.ndarray:
    """Noisy copy of ``depth`` (H, W) mm, 0 = no depth.  ``seed``: int, numpy/torch Generator or None."""
    cfg = config or NoiseConfig()
    out = np.array(depth, dtype=np.float64)
    if not cfg.enabled:
        return out.astype(np.float32)
    rng = make_rng(seed)
    if cfg.projector_shadow and cfg.focal_baseline > 0:
        out = np.where(projector_shadow(out, cfg.focal_baseline, cfg.projector_side), 0.0, out)
    valid = out > 0
    if cfg.flying_pixels or cfg.edge_dropout:
        near, far, d_far, d_near = edge_masks(out, cfg.edge_jump)
        edge = near | far
        u = rng.random(out.shape)
        p_fly = cfg.flying_prob if cfg.flying_pixels else 0.0
        p_drop = cfg.edge_dropout_prob if cfg.edge_dropout else 0.0
        if cfg.flying_pixels:
            a = rng.uniform(0.15, 0.85, out.shape)
            fly = edge & (u < p_fly)
            target_near = np.where(d_far > 0, d_far, out + cfg.flying_tail)
            fly_near = fly & near
            fly_far = fly & far & ~near
            out = np.where(fly_near, out + a * (target_near - out), out)
            out = np.where(fly_far, out + a * (np.where(np.isfinite(d_near), d_near, out) - out), out)
        if cfg.edge_dropout:
            drop = edge & (u >= p_fly) & (u < p_fly + p_drop)
            if cfg.jump_dropout_width > 0:
                jumps = (near & (d_far > 0)) | far  # between two surfaces, not against empty space
                dist = cv2.distanceTransform((~jumps).astype(np.uint8), cv2.DIST_L2, 3)
                # the band's width varies smoothly along the edge (a coarse random field, 8 px cells,
                # interpolated), not pixel by pixel: real bands have ragged but coherent borders
                h, w = out.shape
                coarse = rng.uniform(0.5, 1.5, (h // 8 + 2, w // 8 + 2)).astype(np.float32)
                width = cv2.resize(coarse, (w + 16, h + 16), interpolation=cv2.INTER_LINEAR)[8:8 + h, 8:8 + w]
                drop |= valid & (dist < cfg.jump_dropout_width * width)
            out[drop] = 0.0
            valid = valid & ~drop
    if cfg.depth_noise:
        sigma = cfg.sigma_a + cfg.sigma_b * out ** 2
        out = np.where(valid, out + sigma * rng.standard_normal(out.shape), 0.0)
    if cfg.disparity_quant and cfg.focal_baseline > 0 and cfg.disparity_step > 0:
        with np.errstate(divide="ignore"):
            disp = np.round(cfg.focal_baseline / out / cfg.disparity_step) * cfg.disparity_step
            out = np.where(valid & (disp > 0), cfg.focal_baseline / np.where(disp > 0, disp, 1.0), 0.0)
    if cfg.quantize and cfg.quant_step > 0:
        out = np.where(valid, np.round(out / cfg.quant_step) * cfg.quant_step, 0.0)
    if cfg.holes and (cfg.hole_density > 0 or cfg.hole_edge_density > 0):
        out = punch_holes(out, cfg.hole_density, cfg.hole_radius, rng, cfg.hole_edge_density, cfg.hole_edge_scale)
    out[out < 0] = 0.0
    return out.astype(np.float32)


def projector_shadow(depth: np.ndarray, focal_baseline: float, side: int = -1, tol: float = 0.5) -> np.ndarray:
    """(H, W) bool: pixels the projector does not light (see the module docstring, effect 0).

    Along each row, projector column ``p = u - side * fb / z``; with the projector on the left (side -1)
    a pixel is shadowed when some pixel to its left has a larger p (by > ``tol`` px), i.e. stands between
    it and the projector.  Mirrored for side +1.  Empty pixels cast no shadow."""
    if side not in (-1, 1):
        raise ValueError(f"projector_side must be -1 (left) or +1 (right), got {side}")
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    u = np.arange(d.shape[1], dtype=np.float64)[None]
    with np.errstate(divide="ignore"):
        p = np.where(valid, u - side * focal_baseline / np.where(valid, d, 1.0), -np.inf if side < 0 else np.inf)
    if side > 0:
        p = -p[:, ::-1]  # mirror: the same scan from the right
    ahead = np.maximum.accumulate(p, axis=1)
    prev = np.concatenate([np.full((d.shape[0], 1), -np.inf), ahead[:, :-1]], 1)  # max over pixels before
    shadow = prev > p + tol
    return valid & (shadow[:, ::-1] if side > 0 else shadow)


def punch_holes(depth: np.ndarray, density: float, radius, rng: np.random.Generator, edge_density: float = 0.0,
                edge_scale: float = 6.0, big_empty: int = 200) -> np.ndarray:
    """Zero discs of radius U(radius) px centred on pixels with depth, each one a centre with probability
    ``(density + edge_density * exp(-dist / edge_scale)) / 1e4`` (see the module docstring, effect 6)."""
    valid = depth > 0
    p = np.full(depth.shape, density / 1e4)
    if edge_density > 0:
        n, lab, stats, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=4)
        big = np.isin(lab, np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > big_empty)) & ~valid
        dist = cv2.distanceTransform((~big).astype(np.uint8), cv2.DIST_L2, 3)
        p = p + edge_density / 1e4 * np.exp(-dist / edge_scale)
    ys, xs = np.nonzero(valid & (rng.random(depth.shape) < p))
    if len(ys) == 0:
        return depth
    r = rng.uniform(float(radius[0]), float(radius[1]), len(ys))
    mask = np.zeros(depth.shape, dtype=np.uint8)
    for y, x, rr in zip(ys, xs, r):  # a few dozen per frame
        cv2.circle(mask, (int(x), int(y)), int(round(rr)), 1, thickness=-1)
    return np.where(mask > 0, 0.0, depth)
