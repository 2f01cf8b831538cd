"""FORTH baseline: render-and-compare PSO (Oikonomidis, Kyriazis, Argyros, "Efficient model-based 3D
tracking of hand articulations using Kinect", BMVC 2011), as the CVPR 2014 paper re-implemented it
(64 particles x 40 generations, Table 2), on our 48-sphere hand model.

    opt = ForthOptimizer(model, ForthConfig())              # the same interface as optim.Optimizer
    result = opt(obs, init_particles(model, pose, opt.config.num_particles, g), g)   # -> OptimResult

Every particle h is rendered into the hand's crop box and compared with the observation O:

    E(h, O) = D(O, h, C) + lambda_k * kc(h)
    D = sum min(|o_d - r_d|, d_M) / (sum(o_m OR r_m) + eps)
        + lambda * (1 - 2 sum(o_m AND r_m) / (sum(o_m AND r_m) + sum(o_m OR r_m)))
    kc = sum over (index, middle), (middle, ring), (ring, little) of -min(phi(k) - phi(k + 1), 0)

o_d / r_d: observed / rendered depth (mm, 0 = none); o_m: the observed hand mask (FORTH used a skin-colour
map, which depth-only MSRA-2014 data cannot give); r_m: the rendered silhouette.  The sums run over the
crop box (``Observation.crop``: hand box + 24 px margin) sampled every ``stride`` pixels, with the literal
formula: a pixel with depth in one map only costs d_M, a pixel with none costs 0.

Constants.  d_M = 40 mm, lambda = 20, lambda_k = 10 (ForthConfig defaults) are the values attributed to
BMVC 2011; the paper's text could not be retrieved here, so they are NOT verified against it.  A
third-party GitHub re-implementation of BMVC 2011 (an OpenCL ``calculateImageCharacteristics`` kernel and a
``Scorer`` class) has the same functional form (clamped depth sum over the union, 1 - Dice term,
-min(phi_k - phi_k+1, 0) over three adjacent finger pairs, eps = 1e-6) and d_M = 40 mm, but lambda = 10,
lambda_k = 10 and a depth-matched r_m (rendered pixels within d_m = 10 mm of the observation), which
``match_mm`` switches on.  Units are mm and radians (the paper's angle unit for kc is not verified).

Abduction sign.  theta[6 + 4 i] (i = index, middle, ring, little, thumb) turns the finger about its base's
palm-normal axis; positive turns every finger toward the palm's +x side, where the index finger is
(from FK: +0.2 rad moves each tip +9..15 mm in palm x).  With fingers ordered index -> little the
natural fan is phi(k) > phi(k + 1) and crossing is phi(k) < phi(k + 1), FORTH's penalised case.  phi is
the finger's direction in the palm plane, mcp_abd + its rest yaw (+3.3, -4.5, -7.0, -8.4 deg for index
.. little, from the model), so that parallel or fanned fingers cost nothing.  The thumb is excluded, as
in FORTH.

Renderer.  Exact ray-sphere casting (as ``sphere_render.render_depth``) but culled: each sphere of each
particle is cast only over the grid window its silhouette can cover (exact tangent-plane extents; one
window size per radius quartile, the max over the batch), and a scatter-min z-buffers the windows.  No
Python loop over particles; ``cast_windows`` is one elementwise function that ``torch.compile`` fuses.
Measured (64 particles, MSRA 320x240, subject-1 synthetic frames, one thread, shared 2-core machine):
vs the dense ``render_spheres`` (stride 2: ~600 ms eager), the culled render takes ~8 ms, and matches a
float64 dense render to 4e-4 mm on every pixel.

Stride (default 2), measured on 5 frames x 64 particles around the truth (std 5 deg / 15 mm; and 1.5 deg
/ 3 mm for the fine case), against stride 1:
    stride            1      2      3      4
    objective (ms)   24-48  10-11  5-7    4-5     eager  (compiled: 9-12, 4-5, 4, 3)
    rank corr         1     0.999  0.999  0.997   (fine: 0.997, 0.991-0.995, 0.983-0.994)
    fine case: stride 4 ranked a 5.7 mm-off particle above the truth on 1 of 3 frames; 1-3 never did.
Stride 2 keeps the objective's ranking (rank correlation >= 0.996 at every scale) for 1/4 of the pixels;
end to end (8 PSO runs from 15-25 mm) strides 1-4 all reached ~7 mm, so stride 3-4 are fair speed options.

PSO.  Constriction PSO (``pso_move``, c1 = 2.8, c2 = 1.3), one swarm with a global best, particles
clamped after every move, 40 evaluations of 64 particles per frame.  FORTH's randomisation (recalled from
BMVC 2011, not verified against its text: every 3 generations half of the particles are disturbed in one
random finger DOF) follows the third-party re-implementation by default: the DOF moves by U(-pi/10,
pi/10).  ``disturb_rad=None`` re-draws it uniformly within its limits instead, ``disturb_every=0`` turns
it off.  Measured on 16 single-frame runs from 15-25 mm (stride 2): off 4.8 mm, +-pi/10 5.0 mm, uniform
6.1 mm mean final error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..model.hand import HandModel
from ..model.layout import NUM_DOF
from ..optim.icp_pso import OptimResult
from ..optim.pso import C1, C2, pso_move
from ..torch_notices import load_compiler

ABD_INDEX = (6, 10, 14, 18)  # mcp_abd of index, middle, ring, little (thumb excluded, as in FORTH)


@dataclass
class ForthConfig:
    """FORTH settings (see the module docstring for sources and measurements).

    particles / generations: CVPR 2014's 64 x 40.  stride: render every stride-th pixel of the crop.
    d_max_mm: d_M.  lam: lambda (silhouette term).  lam_k: lambda_k (abduction-crossing prior).  eps: the
    denominators' epsilon.  match_mm: None = r_m is the rendered silhouette; a number = the rendered
    pixels within that depth of the observation (the third-party variant, 10).
    disturb_every / disturb_fraction / disturb_rad: every disturb_every generations (0 = off) that
    fraction of the particles gets one random finger DOF moved by U(-disturb_rad, disturb_rad), or re-drawn
    uniformly within its limits when disturb_rad is None.  margin_px: crop margin when the observation
    has no crop box (``ObservationTensors``: box = depth > 0 bounding box + margin, as ``observe`` does).
    compile: torch.compile the ray casting and the discrepancy (dynamic shapes; ~15 s on first use,
    ~2x faster per evaluation).
    """

    particles: int = 64
    generations: int = 40
    stride: int = 2
    d_max_mm: float = 40.0
    lam: float = 20.0
    lam_k: float = 10.0
    eps: float = 1e-6
    match_mm: float | None = None
    disturb_every: int = 3
    disturb_fraction: float = 0.5
    disturb_rad: float | None = math.pi / 10
    margin_px: int = 24
    c1: float = C1
    c2: float = C2
    compile: bool = False

    def __post_init__(self):
        if self.particles < 1 or self.generations < 1:
            raise ValueError("particles and generations must be >= 1")
        if self.stride < 1:
            raise ValueError("stride must be >= 1")

    @property
    def num_particles(self) -> int:
        return self.particles


# --- rendering ---------------------------------------------------------------------------------------

def crop_grid(intrinsics: torch.Tensor, box, stride: int, dtype=torch.float32):
    """Normalised ray coordinates of the grid: xs (w,) = (u - cx) / fx, ys (h,) = (v - cy) / fy for
    u = u0, u0 + stride, ... < u1 (and v likewise)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    u0, v0, u1, v1 = box
    u = torch.arange(u0, u1, stride, dtype=dtype)
    v = torch.arange(v0, v1, stride, dtype=dtype)
    return (u - cx) / fx, (v - cy) / fy


def _extent(a: torch.Tensor, z: torch.Tensor, r: torch.Tensor):
    """Exact range of a / z over a sphere (centre coordinates a, z; radius r) along one image axis: the
    planes a = k z through the camera tangent to the sphere, k = tan(beta -+ alpha)."""
    rho = torch.sqrt(a * a + z * z)
    alpha = torch.asin((r / rho.clamp_min(1e-6)).clamp(max=1.0))
    beta = torch.atan2(a, z)
    lim = math.pi / 2 - 1e-3
    return torch.tan((beta - alpha).clamp(-lim, lim)), torch.tan((beta + alpha).clamp(-lim, lim))


def _grid_range(lo, hi, f: float, c: float, origin: int, stride: int, size: int):
    """Grid indices [first, last] of the pixels whose rays fall in normalised coordinates [lo, hi]
    (clamped to the grid; last < first when none)."""
    first = torch.ceil((f * lo + c - origin) / stride).clamp(0, size)
    last = torch.floor((f * hi + c - origin) / stride).clamp(-1, size - 1)
    return first, last


def cast_windows(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Ray-sphere depth over per-sphere pixel windows (pure elementwise: one fused loop when compiled).

    x (N, k, wu), y (N, k, wv): normalised ray coordinates of each sphere's window columns / rows (NaN =
    outside the grid); c (N, k, 3) centres; r (N, k) radii -> t (N, k, wv, wu), the z of the first hit, inf
    where the ray misses.  Ray d = (x, y, 1): t = (d.c - sqrt(disc)) / |d|^2 with
    disc = |d|^2 r^2 - |d x c|^2 (Lagrange's identity).  The cross product avoids the float32 cancellation
    of the textbook (d.c)^2 - |d|^2 (|c|^2 - r^2) at grazing rays (measured: the textbook form flips ~100
    silhouette pixels per 64-particle render and is off by up to 40 mm there; this form matches a float64
    render to 4e-4 mm).  Spheres not entirely in front of the camera (Z <= r) are dropped.
    """
    X, Y, Z = (v[..., None] for v in c.unbind(-1))
    r = torch.where(Z[..., 0] > r, r, 0.0)[..., None]
    r2 = r * r
    # disc = [r^2 (1 + y^2) - (y Z - Y)^2]_rows + [r^2 x^2 - (X - x Z)^2]_cols - (x Y - y X)^2
    p_row = r2 * (1 + y * y) - (y * Z - Y) ** 2
    q_col = r2 * (x * x) - (X - x * Z) ** 2
    disc = p_row[..., :, None] + q_col[..., None, :] - ((x * Y)[..., None, :] - (y * X)[..., :, None]) ** 2
    dc = (y * Y + Z)[..., :, None] + (x * X)[..., None, :]  # d . c
    dd = (1 + y * y)[..., :, None] + (x * x)[..., None, :]  # |d|^2
    t = (dc - disc.clamp_min(0).sqrt()) / dd
    return torch.where(disc > 0, t, math.inf)


def render_culled(centers: torch.Tensor, radii: torch.Tensor, intrinsics, box, stride: int,
                  groups: list[torch.Tensor] | None = None, cast=cast_windows, as_depth: bool = True) -> torch.Tensor:
    """Depth (z, mm; 0 = no sphere) of N sphere sets over the stride grid of ``box`` = (u0, v0, u1, v1).

    centers (N, K, 3), radii (K,), intrinsics (4,) fx, fy, cx, cy -> (N, h, w); the same values as
    ``sphere_render.render_spheres(...)[:, ::stride, ::stride]`` (to float32 rounding).  Every sphere of
    every particle is cast only over the grid window its silhouette can cover (exact tangent extents; one
    window size per group, the max over the batch), then a scatter-min z-buffers the windows.
    ``groups``: sphere index sets sharing one window size (default: one group).  ``as_depth=False``
    returns inf instead of 0 where no sphere is hit.  One host sync (the window sizes) per call.
    """
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    u0, v0, u1, v1 = box
    xs, ys = crop_grid((fx, fy, cx, cy), box, stride, centers.dtype)
    h, w = ys.numel(), xs.numel()
    n, k = centers.shape[:2]
    groups = groups if groups is not None else [torch.arange(k)]
    perm = torch.cat(list(groups))
    split = [len(g) for g in groups]
    c = centers[:, perm]
    X, Y, Z = c.unbind(-1)
    r = radii[perm].to(c.dtype).expand(n, -1)
    r = torch.where(Z > r, r, 0.0)  # spheres reaching the camera plane are dropped (as in cast_windows)
    col0, col1 = _grid_range(*_extent(X, Z, r), fx, cx, u0, stride, w)
    row0, row1 = _grid_range(*_extent(Y, Z, r), fy, cy, v0, stride, h)
    span = torch.stack([col1 - col0, row1 - row0])  # (2, N, K)
    sizes = torch.stack([s.amax(dim=(1, 2)) for s in span.split(split, dim=2)]) + 1  # (G, 2)
    sizes = sizes.clamp_min(1).long().tolist()
    nan = torch.tensor([math.nan], dtype=c.dtype)
    xs_pad, ys_pad = torch.cat([xs, nan]), torch.cat([ys, nan])  # index w / h = outside the grid
    buf = torch.full((n, h * w), math.inf, dtype=c.dtype)
    k0 = 0
    for kg, (wu, wv) in zip(split, sizes):
        sl = slice(k0, k0 + kg)
        k0 += kg
        wu, wv = min(wu, w), min(wv, h)
        start_c = col0[:, sl].clamp(max=w - wu).long()  # windows start inside the grid where they fit
        start_r = row0[:, sl].clamp(max=h - wv).long()
        cols = (start_c[..., None] + torch.arange(wu)).clamp(max=w)  # (N, kg, wu); w = outside the grid
        rows = (start_r[..., None] + torch.arange(wv)).clamp(max=h)
        t = cast(xs_pad[cols], ys_pad[rows], c[:, sl], r[:, sl])
        pix = (rows.clamp(max=h - 1) * w)[..., :, None] + cols.clamp(max=w - 1)[..., None, :]
        buf.scatter_reduce_(1, pix.reshape(n, -1), t.reshape(n, -1), "amin", include_self=True)
    buf = buf.reshape(n, h, w)
    return buf.masked_fill(buf == math.inf, 0.0) if as_depth else buf


# --- objective -----------------------------------------------------------------------------------------

def discrepancy(rendered: torch.Tensor, obs_depth: torch.Tensor, obs_mask: torch.Tensor, d_max: float,
                lam: float, eps: float = 1e-6, match_mm: float | None = None) -> torch.Tensor:
    """FORTH's D(O, h, C). rendered (N, h, w) z, inf = no sphere (``render_culled(..., as_depth=False)``);
    obs_depth (h, w) mm, 0 = none; obs_mask (h, w) bool, = obs_depth > 0 -> (N,).

    The depth sum is the literal sum over all grid pixels of min(|o_d - r_d|, d_M) with 0 for missing
    depth: a pixel with depth in one map only costs d_M (depths are > d_M), one with none costs 0.  It is
    computed as sum min(|o_d - r|, d_M) with r = inf for no sphere, minus d_M per pixel in neither map.
    """
    r_sil = rendered < math.inf
    diff = (obs_depth - rendered).abs()
    n_o = obs_mask.sum()
    n_r = r_sil.flatten(1).sum(1)
    inter_sil = (r_sil & obs_mask).flatten(1).sum(1)
    union_sil = n_r + n_o - inter_sil
    depth_sum = diff.clamp(max=d_max).flatten(1).sum(1) - d_max * (obs_mask.numel() - union_sil).to(rendered.dtype)
    if match_mm is None:
        inter, union = inter_sil.to(rendered.dtype), union_sil.to(rendered.dtype)
    else:  # r_m = rendered pixels whose depth is within match_mm of the observation
        r_m = diff < match_mm
        inter = (r_m & obs_mask).flatten(1).sum(1).to(rendered.dtype)
        union = (r_m.flatten(1).sum(1) + n_o).to(rendered.dtype) - inter
    return depth_sum / (union + eps) + lam * (1 - 2 * inter / (inter + union).clamp_min(eps))


def rest_yaw(model: HandModel) -> torch.Tensor:
    """(4,) direction angles (rad) of index..little in the palm plane at the zero pose, measured toward the
    palm's +x (index) side: the offsets that turn mcp_abd into FORTH's abduction angle phi."""
    with torch.no_grad():
        j = model.joints(torch.zeros(1, NUM_DOF, dtype=model.limits.dtype), scale=1.0)[0]
    d = j[[4, 8, 12, 16]] - j[[1, 5, 9, 13]]  # tip - mcp, palm frame (fingers point along -y)
    return torch.atan2(d[:, 0], -d[:, 1])


def abduction_penalty(theta: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """kc(h) = sum over adjacent pairs of -min(phi(k) - phi(k + 1), 0). theta (N, 26), yaw (4,) -> (N,) rad."""
    phi = theta[:, list(ABD_INDEX)] + yaw.to(theta.dtype)
    return (phi[:, 1:] - phi[:, :-1]).clamp_min(0).sum(1)


# --- observation ---------------------------------------------------------------------------------------

@dataclass
class ForthObservation:
    """What the objective needs, on the stride grid of the crop: depth (h, w) mm, mask (h, w) bool,
    intrinsics (4,), box (u0, v0, u1, v1), stride."""

    depth: torch.Tensor
    mask: torch.Tensor
    intrinsics: torch.Tensor
    box: tuple
    stride: int

    @classmethod
    def build(cls, obs, stride: int, margin_px: int = 24, dtype=torch.float32) -> "ForthObservation":
        """From an ``Observation`` (uses its crop box and mask) or ``ObservationTensors`` (box = bounding box
        of the depth > 0 pixels plus ``margin_px``, the same rule as ``observe``)."""
        depth = obs.depth.to(dtype)
        intr = obs.intrinsics() if callable(getattr(obs, "intrinsics", None)) else obs.intrinsics
        mask = obs.mask if hasattr(obs, "mask") else depth > 0
        box = getattr(obs, "crop", None)
        if box is None:
            H, W = depth.shape
            vs, us = torch.nonzero(depth > 0, as_tuple=True)
            if vs.numel() == 0:
                raise ValueError("the observation has no depth pixels")
            box = (max(int(us.min()) - margin_px, 0), max(int(vs.min()) - margin_px, 0),
                   min(int(us.max()) + margin_px + 1, W), min(int(vs.max()) + margin_px + 1, H))
        u0, v0, u1, v1 = box
        sl = (slice(v0, v1, stride), slice(u0, u1, stride))
        return cls(depth[sl].contiguous(), mask[sl].contiguous() & (depth[sl] > 0), intr.to(dtype), tuple(box), stride)


# --- optimizer -----------------------------------------------------------------------------------------

class ForthObjective:
    """E(h, O) for a batch of poses: ``ForthObjective(model, config)(theta (N, 26), fobs) -> (N,)``."""

    def __init__(self, model: HandModel, config: ForthConfig | None = None):
        self.model = model
        self.config = config or ForthConfig()
        self.yaw = rest_yaw(model)
        # window-size groups: spheres by radius quartile (measured 1.8x faster than palm / fingers)
        self.groups = list(model.radii_unit.argsort(descending=True).chunk(4))
        self._disc, self._cast = discrepancy, cast_windows
        if self.config.compile:
            load_compiler()
            self._disc = torch.compile(discrepancy, dynamic=True)
            self._cast = torch.compile(cast_windows, dynamic=True)

    def render(self, theta: torch.Tensor, fobs: ForthObservation) -> torch.Tensor:
        """theta (N, 26) -> rendered z (N, h, w) on the observation's grid, inf = no sphere."""
        centers, _ = self.model(theta)
        return render_culled(centers, self.model.radii, fobs.intrinsics, fobs.box, fobs.stride, self.groups,
                             self._cast, as_depth=False)

    def terms(self, theta: torch.Tensor, fobs: ForthObservation):
        """(D (N,), kc (N,))."""
        c = self.config
        with torch.no_grad():
            r = self.render(theta, fobs)
            d = self._disc(r, fobs.depth, fobs.mask, c.d_max_mm, c.lam, c.eps, c.match_mm)
            return d, abduction_penalty(theta, self.yaw)

    def __call__(self, theta: torch.Tensor, fobs: ForthObservation) -> torch.Tensor:
        d, kc = self.terms(theta, fobs)
        return d + self.config.lam_k * kc


class ForthOptimizer:
    """Render-and-compare PSO with the shared particle interface.

    ``ForthOptimizer(model, config)(obs, init (N, 26), generator) -> OptimResult``; obs is an
    ``Observation`` or ``ObservationTensors`` (or a prepared ``ForthObservation``).  ``config.num_particles``
    tells the caller how many particles to initialise (``init_particles``).
    """

    def __init__(self, model: HandModel, config: ForthConfig | None = None, cost_config=None):
        self.model = model
        self.config = config or ForthConfig()
        self.objective = ForthObjective(model, self.config)
        self.lower, self.upper = model.limits[:, 0].clone(), model.limits[:, 1].clone()

    def prepare(self, obs) -> ForthObservation:
        if isinstance(obs, ForthObservation):
            return obs
        return ForthObservation.build(obs, self.config.stride, self.config.margin_px, self.model.limits.dtype)

    def draw_randoms(self, n: int, generator: torch.Generator, dtype=torch.float32):
        """PSO r1, r2 (G, N, 26); disturbance: which particles (G, N) bool, which finger DOF (G, N), value
        in [0, 1) of its range (G, N)."""
        c = self.config
        G = c.generations
        r1 = torch.rand(G, n, NUM_DOF, generator=generator, dtype=dtype)
        r2 = torch.rand(G, n, NUM_DOF, generator=generator, dtype=dtype)
        keys = torch.rand(G, n, generator=generator)
        pick = keys.argsort(1).argsort(1) < round(c.disturb_fraction * n)  # a random subset of fixed size
        dof = torch.randint(6, NUM_DOF, (G, n), generator=generator)
        val = torch.rand(G, n, generator=generator, dtype=dtype)
        return r1, r2, pick, dof, val

    def _disturb(self, x, pick, dof, val):
        lo, hi = self.lower[dof], self.upper[dof]
        if self.config.disturb_rad is None:
            value = lo + val * (hi - lo)
        else:
            value = x.gather(1, dof[:, None])[:, 0] + (2 * val - 1) * self.config.disturb_rad
        new = x.scatter(1, dof[:, None], torch.minimum(torch.maximum(value, lo), hi)[:, None])
        return torch.where(pick[:, None], new, x)

    def __call__(self, obs, init: torch.Tensor, generator: torch.Generator) -> OptimResult:
        if init.ndim != 2 or init.shape[1] != NUM_DOF:
            raise ValueError(f"initial particles must be (N, {NUM_DOF}), got {tuple(init.shape)}")
        c = self.config
        fobs = self.prepare(obs)
        x = self.model.clamp(init)
        n = x.shape[0]
        r1, r2, pick, dof, val = self.draw_randoms(n, generator, x.dtype)
        v = torch.zeros_like(x)
        pbest_x, pbest_e = x.clone(), torch.full((n,), math.inf, dtype=x.dtype)
        costs, poses = [], []
        for gi in range(c.generations):
            e = self.objective(x, fobs)
            better = e < pbest_e
            pbest_x = torch.where(better[:, None], x, pbest_x)
            pbest_e = torch.where(better, e, pbest_e)
            best_e, best = pbest_e.min(0, keepdim=True)
            g = pbest_x.index_select(0, best)
            costs.append(best_e[0])
            poses.append(g[0])
            if gi + 1 < c.generations:
                x, v = pso_move(x, v, pbest_x, g.expand_as(x), r1[gi], r2[gi], self.lower, self.upper, c.c1, c.c2)
                if c.disturb_every > 0 and (gi + 1) % c.disturb_every == 0:
                    x = self._disturb(x, pick[gi], dof[gi], val[gi])
        trace_cost, trace_pose = torch.stack(costs), torch.stack(poses)
        return OptimResult(trace_pose[-1].clone(), trace_cost[-1].clone(), trace_cost, trace_pose, x)
