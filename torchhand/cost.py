"""The paper's cost (Eq. 1-4), batched over particles.

    E(theta) = lambda * sum_p D(p, s_x(p))^2 + sum_i B(c_i, D)^2 + sum_{i,j} L(s_i, s_j)^2

Each term is a plain function of tensors so that it can be compiled and differentiated (autograd,
``torch.func.jvp``); ``Cost`` binds the hand model and an observation and composes them.  The same terms
are also exposed as one residual vector r(theta) with E = sum r^2, which the Gauss-Newton ICP step uses.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from .isa import AVX512
from .model.hand import HandModel
from .model.layout import ADJACENT_FINGERS, FINGERS
from .sensing.observation import Observation


@dataclass
class CostConfig:
    """Weights of Eq. 1.

    point_weight: lambda.  The paper sets it "so that its gradient is comparable to term 2" without a
        value.  Term 1 sums 256 point residuals, term 2 only 48 sphere residuals, both in mm; the default
        48/256 gives both terms the same weight per residual count, so the balance does not change with
        the number of sampled points.  tests/test_cost.py checks the global-minimum property with it.
    silhouette_weight, collision_weight: multipliers of terms 2 and 3 (1 in the paper).
    """

    point_weight: float = 48.0 / 256.0
    silhouette_weight: float = 1.0
    collision_weight: float = 1.0


class CostTerms(NamedTuple):
    """Per-particle values, each (N,): the total and the three terms of Eq. 1 (weights applied)."""

    total: torch.Tensor
    point: torch.Tensor
    silhouette: torch.Tensor
    collision: torch.Tensor


# Nearest-sphere keys: the (S, K, N) table reduces with one vectorised integer ``amin`` over keys whose
# low 6 bits hold the sphere index k < 64, because an index-tracking ``argmin`` compiles to much slower
# code.  Two keys, both ranking surface distances |D| = |sqrt(d2) - r| as a float would, lower index on ties:
# - bitcast: |D|'s bits read as an integer (a non-negative float's bits order as the float does); ties at
#   a relative 2^-17 (float32; 2^-46 float64); a NaN ranks above every finite distance.
# - fixed point: |D| in units of 2^-20 mm by a vectorised float-to-int conversion, sign bit flipped so that
#   x86's "integer indefinite" (a NaN, or anything from 2048 mm up) ranks above every nearer sphere; ties
#   at an absolute 2^-14 mm, and beyond 2048 mm every sphere ties.  It exists for 512-bit code, where the
#   compiler scalarises the bitcast through a stack store its reload cannot be forwarded from.
# The key follows the vector width of the code that computes it: fixed point by default on AVX-512
# machines (where torch.compile emits 512-bit code), bitcast for torchhand's optimizer, which compiles
# 256-bit code everywhere (``optim.icp_pso._OPTIONS``).  Eagerly both keys cost the same.
_KEY_BITS = 6
_INT_OF = {torch.float32: torch.int32, torch.float64: torch.int64}
_FIXED_POINT_KEYS = AVX512
_FIXED_UNITS_PER_MM = 2.0 ** 20
_SLOT_KEYS = {t: torch.arange(1 << _KEY_BITS, dtype=t) | torch.iinfo(t).min for t in _INT_OF.values()}


def _radii_kn(radii: torch.Tensor) -> torch.Tensor:
    """Radii (K,) shared by every particle, or (K, N) per particle (a per-particle hand size), as (K, 1|N)."""
    return radii[:, None] if radii.ndim == 1 else radii


def nearest_sphere_t(points_t: torch.Tensor, centers_t: torch.Tensor, radii: torch.Tensor,
                     fixed_point: bool | None = None) -> torch.Tensor:
    """x(p), particles last: points_t (3, S), centers_t (3, K, N), radii (K,) or (K, N) -> (S, N) long, the index of
    the sphere whose surface is nearest to each point (to a relative 2^-17 in float32, or 2^-14 mm with the
    fixed-point key, where surfaces 2048 mm away or more all tie in float32: see the keys above).
    fixed_point: which key (default: fixed point on AVX-512 machines, for 512-bit compiled code).  Not
    differentiated: a correspondence."""
    k = centers_t.shape[1]
    if k > 1 << _KEY_BITS:
        raise ValueError(f"nearest_sphere supports at most {1 << _KEY_BITS} spheres, got {k}")
    c = centers_t.detach()
    itype = _INT_OF.get(c.dtype)
    if itype is None:
        raise TypeError(f"nearest_sphere needs float32 or float64 centres, got {c.dtype}")
    px, py, pz = (points_t[i][:, None, None] for i in range(3))
    d2 = (px - c[0]) ** 2 + (py - c[1]) ** 2 + (pz - c[2]) ** 2  # (S, K, N)
    signed = d2.sqrt() - _radii_kn(radii.detach().to(c.dtype))
    low = (1 << _KEY_BITS) - 1
    if _FIXED_POINT_KEYS if fixed_point is None else fixed_point:
        q = (signed.abs() * _FIXED_UNITS_PER_MM).to(itype)
        key = ((q & ~low) ^ _SLOT_KEYS[itype][:k, None].to(c.device)).amin(1)  # (S, N)
    else:
        slot = torch.arange(k, dtype=itype, device=c.device)[:, None]
        key = ((signed.view(itype) & (torch.iinfo(itype).max ^ low)) | slot).amin(1)  # (S, N)
    return (key & low).long()


def nearest_sphere(points: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """x(p): index of the sphere whose surface is nearest to each point. points (S, 3), centers (N, K, 3),
    radii (K,) -> (N, S) long.  A correspondence, not differentiated (centres are detached); surface
    distances that agree to a relative 2^-17 (float32; 2^-14 mm on AVX-512) count as ties (lowest index wins)."""
    return nearest_sphere_t(points.T, centers.permute(2, 1, 0), radii).T


def point_residuals_t(points_t: torch.Tensor, centers_t: torch.Tensor, radii: torch.Tensor,
                      idx: torch.Tensor | None = None, fixed_point: bool | None = None) -> torch.Tensor:
    """``point_residuals`` particles last: points_t (3, S), centers_t (3, K, N), radii (K,) or (K, N) -> (S, N) mm.
    idx (S, N): given correspondences (default: the nearest spheres of these centres, ranked by the
    ``fixed_point`` key or not: ``nearest_sphere_t``)."""
    if idx is None:
        idx = nearest_sphere_t(points_t, centers_t, radii, fixed_point)
    s, n = idx.shape
    sel = torch.gather(centers_t, 1, idx[None].expand(3, s, n))  # (3, S, N)
    d2 = ((points_t[:, :, None] - sel) ** 2).sum(0)
    # the radii by gather, not indexing: an index may be negative (Python's wrap-around), which the compiled
    # lookup then tests for per element, a gather's may not
    rad = torch.gather(_radii_kn(radii).expand(-1, n), 0, idx)
    return (d2.clamp_min(1e-12).sqrt() - rad).abs()


def point_residuals(points: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Term 1 residuals: distance of each point to the surface of its nearest sphere, D(p, s_x(p)) (Eq. 2).

    points (S, 3), centers (N, K, 3), radii (K,) -> (N, S) mm.  The (S, K, N) table only picks the
    correspondences; residuals and their derivatives are then taken on the S assigned pairs, which
    keeps forward-mode AD off the table (measured 2.5x cheaper for the ICP step than differentiating
    a min over the table).
    """
    return point_residuals_t(points.T, centers.permute(2, 1, 0), radii).T


def silhouette_residuals_t(centers_t: torch.Tensor, depth: torch.Tensor, dist_mm: torch.Tensor,
                           intrinsics: torch.Tensor) -> torch.Tensor:
    """``silhouette_residuals`` particles last: centers_t (3, K, N) -> (K, N) mm."""
    h, w = depth.shape
    fx, fy, cx, cy = intrinsics.unbind()
    z = centers_t[2].clamp_min(1.0)
    u = fx * centers_t[0] / z + cx
    v = fy * centers_t[1] / z + cy
    uc, vc = u.clamp(0, w - 1), v.clamp(0, h - 1)
    beyond = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2 + 1e-12) * (z / fx)
    u0f, v0f = uc.floor().clamp(max=w - 2), vc.floor().clamp(max=h - 2)
    au, av = uc - u0f, vc - v0f
    # integer clamps keep every lookup inside the maps even for a NaN centre (the compiled optimizer
    # runs without per-lookup bounds checks); int32 (a frame's pixel count fits) because a vector of int64
    # indices takes two AVX2 registers
    i0 = (v0f * w + u0f).int().clamp(0, (h - 2) * w + w - 2)
    flat = dist_mm.reshape(-1)
    d00, d01, d10, d11 = flat[i0], flat[i0 + 1], flat[i0 + w], flat[i0 + w + 1]
    dist = (1 - av) * ((1 - au) * d00 + au * d01) + av * ((1 - au) * d10 + au * d11)
    near = (vc.round() * w + uc.round()).int().clamp(0, h * w - 1)
    obs_z = depth.reshape(-1)[near]
    inside = (obs_z > 0) & (beyond < 1e-3)
    return torch.where(inside, torch.relu(obs_z - centers_t[2]), dist + beyond)


def silhouette_residuals(centers: torch.Tensor, depth: torch.Tensor, dist_mm: torch.Tensor,
                         intrinsics: torch.Tensor) -> torch.Tensor:
    """Term 2 residuals B(c, D) (Eq. 3) for every sphere centre.

    centers (N, K, 3); depth (H, W) hand depth, 0 = not hand; dist_mm (H, W) distance to the silhouette
    in mm; intrinsics (4,) fx, fy, cx, cy -> (N, K) mm.
    Where the centre projects onto the hand: max(0, D(j(c)) - c_z), a centre in front of the observed
    surface is penalised.  Elsewhere: the distance to the silhouette, bilinearly interpolated so that
    it has a gradient; beyond the image border the distance to the border is added.
    """
    return silhouette_residuals_t(centers.permute(2, 1, 0), depth, dist_mm, intrinsics).T


def collision_pairs(model: HandModel) -> torch.Tensor:
    """(P, 2) sphere index pairs between adjacent fingers (Eq. 4 only applies to those)."""
    owner = [n.split("_")[0] for n in model.sphere_names]
    pairs = []
    for a, b in ADJACENT_FINGERS:
        ia = [i for i, o in enumerate(owner) if o == a]
        ib = [i for i, o in enumerate(owner) if o == b]
        pairs += [(i, j) for i in ia for j in ib]
    assert set(owner) <= set(FINGERS) | {"palm"}
    return torch.tensor(pairs, dtype=torch.long)


def collision_residuals_t(centers_t: torch.Tensor, radii: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """``collision_residuals`` particles last: centers_t (3, K, N), radii (K,) or (K, N) -> (P, N) mm."""
    gap = ((centers_t[:, pairs[:, 0]] - centers_t[:, pairs[:, 1]]) ** 2).sum(0).clamp_min(1e-9).sqrt()
    r = _radii_kn(radii)
    return torch.relu(r[pairs[:, 0]] + r[pairs[:, 1]] - gap)


def collision_residuals(centers: torch.Tensor, radii: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """Term 3 residuals L(s_i, s_j) = max(r_i + r_j - |c_i - c_j|, 0) (Eq. 4). -> (N, P) mm."""
    return collision_residuals_t(centers.permute(2, 1, 0), radii, pairs).T


class ObservationTensors(NamedTuple):
    """What the cost needs from an observation, as tensors: sampled (S, 3), depth (H, W),
    dist_mm (H, W), intrinsics (4,)."""

    sampled: torch.Tensor
    depth: torch.Tensor
    dist_mm: torch.Tensor
    intrinsics: torch.Tensor

    @classmethod
    def from_observation(cls, obs: Observation, dtype=torch.float32) -> "ObservationTensors":
        if obs.empty:
            raise ValueError(f"cannot evaluate the cost on an empty observation ({obs.reason})")
        return cls(obs.sampled.to(dtype), obs.depth.to(dtype), obs.dist_mm.to(dtype), obs.intrinsics().to(dtype))


def residual_vector(model: HandModel, theta: torch.Tensor, obs: ObservationTensors, sqrt_w: torch.Tensor,
                    pairs: torch.Tensor) -> torch.Tensor:
    """All weighted residuals of Eq. 1 as one (N, S + 48 + P) tensor; a pure function of tensors, so it
    composes with torch.func.jvp and torch.compile. sqrt_w (3,) square roots of the three weights."""
    centers_t, _ = model.forward_channels(theta.T, joints=False)
    parts = residual_terms_t(centers_t, model.radii.to(theta.dtype), obs.sampled.T, obs.depth, obs.dist_mm,
                             obs.intrinsics, sqrt_w, pairs)
    return torch.cat(parts, dim=0).T


def residuals_from_centers(centers: torch.Tensor, radii: torch.Tensor, obs: ObservationTensors,
                           sqrt_w: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """``residual_vector`` for given sphere centres (N, 48, 3) -> (N, R)."""
    parts = residual_terms_t(centers.permute(2, 1, 0), radii, obs.sampled.T, obs.depth, obs.dist_mm,
                             obs.intrinsics, sqrt_w, pairs)
    return torch.cat(parts, dim=0).T


def residual_terms_t(centers_t: torch.Tensor, radii: torch.Tensor, points_t: torch.Tensor, depth: torch.Tensor,
                     dist_mm: torch.Tensor, intrinsics: torch.Tensor, sqrt_w: torch.Tensor, pairs: torch.Tensor,
                     idx: torch.Tensor | None = None, fixed_point: bool | None = None):
    """The hot path's form of the residuals, particles last: centers_t (3, 48, N), points_t (3, S)
    -> (point (S, N), silhouette (48, N), collision (P, N)), weighted.  Kept as three tensors (no
    concatenation) so that a compiled caller reduces each where it is produced.  idx (S, N): fixed
    point-to-sphere correspondences (default: recomputed from ``centers_t`` with the ``fixed_point``
    key or not: ``nearest_sphere_t``)."""
    return (
        sqrt_w[0] * point_residuals_t(points_t, centers_t, radii, idx, fixed_point),
        sqrt_w[1] * silhouette_residuals_t(centers_t, depth, dist_mm, intrinsics),
        sqrt_w[2] * collision_residuals_t(centers_t, radii, pairs),
    )


class Cost:
    """E(theta) of Eq. 1 for one observation and hand model.

    ``cost(theta)`` -> CostTerms with each (N,); ``cost.residuals(theta)`` -> (N, R) with
    E = sum(r ** 2, -1); theta: (N, 26).
    """

    def __init__(self, model: HandModel, obs: Observation | ObservationTensors, config: CostConfig | None = None):
        self.model = model
        self.config = config or CostConfig()
        self.obs = obs if isinstance(obs, ObservationTensors) else ObservationTensors.from_observation(obs)
        self.pairs = collision_pairs(model)
        c = self.config
        self.sqrt_w = torch.tensor([c.point_weight, c.silhouette_weight, c.collision_weight]).sqrt()

    def residual_terms(self, theta: torch.Tensor):
        """theta (N, 26) -> (point (N, S), silhouette (N, 48), collision (N, P)) weighted residuals."""
        centers_t, _ = self.model.forward_channels(theta.T, joints=False)
        o = self.obs
        parts = residual_terms_t(centers_t, self.model.radii.to(theta.dtype), o.sampled.T, o.depth, o.dist_mm,
                                 o.intrinsics, self.sqrt_w.to(theta.dtype), self.pairs)
        return tuple(p.T for p in parts)

    def residuals(self, theta: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.residual_terms(theta), dim=-1)

    def __call__(self, theta: torch.Tensor) -> CostTerms:
        p, s, c = (r.pow(2).sum(-1) for r in self.residual_terms(theta))
        return CostTerms(p + s + c, p, s, c)
