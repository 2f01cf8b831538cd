"""ICP-PSO (paper Algorithm 1) and its two baselines, one batched generation at a time.

Every generation: m partial Gauss-Newton (ICP) steps on all particles, evaluate, update personal bests,
k-means the particles by their joints, and move each cluster by PSO toward its own best.  The paper's
baselines are the same loop with parts removed: ICP = no PSO move (independent runs), PSO = no ICP steps
and k = 1.

All random numbers of a frame are drawn up front from the caller's generator, so one generation is a
pure tensor function: it runs eagerly or through ``torch.compile`` with the same result, and nothing
inside it synchronises with the host.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

from ..cost import CostConfig, ObservationTensors, collision_pairs, nearest_sphere_t, residual_terms_t
from ..torch_notices import load_compiler, load_forward_ad
from ..isa import AVX512
from ..model.hand import FKConstants, HandModel, fk_channels
from ..model.layout import NUM_DOF, TRANSLATION
from .icp import full_jacobian_t, gauss_newton_step_t, gauss_newton_subset_step_t, lm_delta, normal_equations_t
from .kmeans import cluster_best, kmeans_particles
from .pso import C1, C2, pso_move

DEFAULT_PARTICLES = {"icp-pso": 32, "icp": 40, "pso": 128}


@dataclass
class OptimConfig:
    """Optimizer settings; the defaults are the paper's (Sec. 3 and 5).

    method: "icp-pso", "icp" or "pso".  particles: None = the paper's equal-time budget for the method
    (32, 40, 128).  icp_steps: m.  clusters: k (forced to 1 for PSO, unused for ICP).
    subset_size: parameters per ICP step (1 = the paper's single random parameter; >1 solves a small
    Gauss-Newton system on a random subset).  max_step_mm / max_step_rad cap one ICP step.
    elitist: not in the paper: each cluster's best particle skips the PSO move and restarts the next
    generation's ICP steps from its best pose (docs/results.md, Table 1).
    refresh_every: the point-to-sphere correspondences are found anew every this many ICP steps (1 = every
    step, as ICP is usually written; must divide icp_steps).  Between refreshes the steps use the
    correspondences of the group's first step: the nearest-sphere table, the step's largest part, is
    built once per group (docs/performance.md: speed; docs/results.md: accuracy).
    step: "partial" (the paper's: each ICP step moves ``subset_size`` random parameters) or "lm" (not in
    the paper: each ICP step is a Levenberg-Marquardt step on all 26 parameters, Jacobian by forward-mode
    AD, kept only where it lowers the particle's energy; ``docs/optimizer.md``).  lm_damping: the LM
    damping every particle starts a frame with (divided by 3 after an accepted step, times 10 after a
    rejected one).
    """

    method: str = "icp-pso"
    particles: int | None = None
    generations: int = 20
    icp_steps: int = 10
    clusters: int = 4
    kmeans_iters: int = 5
    subset_size: int = 1
    max_step_mm: float = 10.0
    max_step_rad: float = 0.2
    c1: float = C1
    c2: float = C2
    elitist: bool = False
    refresh_every: int = 1
    step: str = "partial"
    lm_damping: float = 0.01
    compile: bool = False

    def __post_init__(self):
        if self.method not in DEFAULT_PARTICLES:
            raise ValueError(f"method must be one of {sorted(DEFAULT_PARTICLES)}, got {self.method!r}")
        if self.particles is not None and self.particles < 1:
            raise ValueError("particles must be >= 1")
        if self.step not in ("partial", "lm"):
            raise ValueError(f"step must be 'partial' or 'lm', got {self.step!r}")
        if self.step == "lm" and (self.subset_size != 1 or self.refresh_every != 1):
            raise ValueError("the lm step moves all parameters on fresh correspondences: subset_size and "
                             "refresh_every must stay 1")
        if self.lm_damping <= 0:
            raise ValueError(f"lm_damping must be > 0, got {self.lm_damping}")
        if self.refresh_every < 1 or (self.icp_steps % self.refresh_every and self.method != "pso"):
            raise ValueError(f"refresh_every must divide icp_steps ({self.icp_steps}), got {self.refresh_every}")

    @property
    def num_particles(self) -> int:
        return self.particles or DEFAULT_PARTICLES[self.method]

    @property
    def steps(self) -> int:
        return 0 if self.method == "pso" else self.icp_steps

    @property
    def k(self) -> int:
        return 1 if self.method == "pso" else self.clusters

    @classmethod
    def named(cls, name: str, **overrides) -> "OptimConfig":
        """Configs by the evaluation's method names: pso, icp, icp-pso-k1, icp-pso-k2, icp-pso-k4, icp-pso."""
        if name.startswith("icp-pso-k"):
            return cls(method="icp-pso", clusters=int(name[len("icp-pso-k"):]), **overrides)
        return cls(method=name, **overrides)


class OptimResult(NamedTuple):
    """best: (26,) pose; best_cost: () its cost (an upper bound of it with ``refresh_every`` > 1: a personal
    best found in an ICP step was scored on stale correspondences); trace_cost: (G,) best cost after each
    generation; trace_pose: (G, 26) best pose after each generation; particles: (N, 26) final positions."""

    best: torch.Tensor
    best_cost: torch.Tensor
    trace_cost: torch.Tensor
    trace_pose: torch.Tensor
    particles: torch.Tensor


class _Constants(NamedTuple):
    """Everything a generation reads besides the particles and the frame, as tensors, so that the
    compiled units are pure functions (no module attributes to guard on).  Particles-last layout:
    lower, upper (26, 1)."""

    lower: torch.Tensor
    upper: torch.Tensor
    max_step: torch.Tensor
    sqrt_w: torch.Tensor
    pairs: torch.Tensor
    radii: torch.Tensor
    fk: FKConstants


class _Frame(NamedTuple):
    """One frame's observation in the hot path's layout: points_t (3, S) contiguous rows, depth and
    dist_mm (H, W), intrinsics (4,)."""

    points_t: torch.Tensor
    depth: torch.Tensor
    dist_mm: torch.Tensor
    intrinsics: torch.Tensor

    @classmethod
    def of(cls, obs: ObservationTensors, dtype) -> "_Frame":
        return cls(obs.sampled.to(dtype).T.contiguous(), obs.depth.to(dtype).contiguous(),
                   obs.dist_mm.to(dtype).contiguous(), obs.intrinsics.to(dtype))


class _Packed(NamedTuple):
    """A frame and the constants as the scan bodies read them: the small tensors flattened into one buffer
    per dtype, the two maps as they are.  The C++ wrapper re-wraps every tensor a scan body reads in every
    iteration, for the loop's condition and again for its body: 48 tensor handles per ICP step unpacked, 20
    packed.  ``layout`` (static: Python ints) says where each small
    tensor lies: (dtype slot, offset, shape)."""

    flat: tuple
    depth: torch.Tensor
    dist_mm: torch.Tensor
    layout: tuple


def _pack(fr: _Frame, const: _Constants) -> _Packed:
    """``_Frame`` and ``_Constants`` as a ``_Packed`` (one small copy per frame); ``_unpack`` inverts it."""
    small = (fr.points_t, fr.intrinsics, *const[:-1], *const.fk)  # the fk constants are _Constants' last field
    dtypes = list(dict.fromkeys(t.dtype for t in small))
    sizes, layout = [0] * len(dtypes), []
    for t in small:
        slot = dtypes.index(t.dtype)
        layout.append((slot, sizes[slot], tuple(t.shape)))
        sizes[slot] += t.numel()
    flat = tuple(torch.cat([t.reshape(-1) for t in small if t.dtype == dt]) for dt in dtypes)
    return _Packed(flat, fr.depth, fr.dist_mm, tuple(layout))


def _unpack(p: _Packed) -> tuple:
    """(frame, constants) as views of a ``_Packed``'s buffers: the same values, bitwise."""
    pts, intr, *rest = (p.flat[slot][o:o + math.prod(shape)].view(shape) for slot, o, shape in p.layout)
    nf = len(FKConstants._fields)
    return _Frame(pts, p.depth, p.dist_mm, intr), _Constants(*rest[:-nf], FKConstants(*rest[-nf:]))


def _energy_terms(t, fr: _Frame, const: _Constants, scale: float, idx=None, joints: bool = True, *,
                  fixed_point: bool):
    """Residual terms (point (S, N), silhouette (48, N), collision (P, N)) and joints_t (3, 21, N) at t (26, N)
    (None if not ``joints``); idx (S, N): fixed correspondences (default: nearest spheres, ranked by the
    ``fixed_point`` key or not, required so that no caller falls back to the machine's default instead of
    ``_fixed_point_keys()``)."""
    centers_t, joints_t = fk_channels(t, const.fk, scale, joints)
    r = residual_terms_t(centers_t, const.radii, fr.points_t, fr.depth, fr.dist_mm, fr.intrinsics,
                         const.sqrt_w, const.pairs, idx, fixed_point)
    return r, joints_t


def _fixed_point_keys() -> bool:
    """The nearest-sphere key of every frame and evaluation, read when one is built (before it is traced):
    the key that suits code compiled with ``_OPTIONS`` now, fixed point where inductor emits 512-bit vectors,
    the bitcast key where it emits 256-bit ones (cost.py's keys).  Eager code takes the same key: there the
    two cost the same, and one key keeps the eager and compiled optimizers apart by float rounding only."""
    return AVX512 and _OPTIONS.get("cpp.simdlen", 512) > 256


def _compile(fn):
    """``torch.compile`` as every hot-path function here is compiled: one static graph, inductor options
    of ``_OPTIONS``; every call first makes room for recompiles in the calling thread."""
    load_compiler()
    compiled = torch.compile(fn, dynamic=False, fullgraph=True, options=dict(_OPTIONS) or None)

    def call(*args):
        _make_room_for_recompiles()
        return compiled(*args)

    return call


def _make_steps(scale: float, cfg: OptimConfig):
    """The two units of a generation as pure functions of tensors (``scale`` and the settings are baked
    in): ``icp_step`` (one partial Gauss-Newton step on all particles with the personal-best update) and
    ``finish`` (evaluate, update bests, k-means, PSO move); also ``nearest`` (the correspondences of
    poses) and ``finish_scored`` (``finish`` given the poses' energy and joints).  State is particles last: x, v, pbest_x (26, N)."""
    k, move = cfg.k, cfg.method != "icp"
    kmeans_iters, subset, c1, c2, elitist = cfg.kmeans_iters, cfg.subset_size, cfg.c1, cfg.c2, cfg.elitist
    fixed = _fixed_point_keys()

    def nearest(t, fr: _Frame, const: _Constants):
        centers_t, _ = fk_channels(t.detach(), const.fk, scale, joints=False)
        return nearest_sphere_t(fr.points_t, centers_t, const.radii, fixed)

    def icp_step(x, pbest_x, pbest_e, param, fr: _Frame, const: _Constants, idx=None):
        """idx (S, N): correspondences to use (default: found at x).  With stale ones e_in is an upper
        bound of the energy at x (the nearest sphere minimises each point's residual)."""
        if subset == 1:
            fn = lambda t: _energy_terms(t, fr, const, scale, idx, joints=False, fixed_point=fixed)[0]
            x_new, e_in = gauss_newton_step_t(fn, x, param, const.max_step, const.lower, const.upper)
        else:
            x_new, e_in = gauss_newton_subset_step_t(
                lambda t, i: _energy_terms(t, fr, const, scale, i, joints=False, fixed_point=fixed)[0],
                (lambda t: nearest(t, fr, const)) if idx is None else (lambda t: idx), x, param,
                const.max_step, const.lower, const.upper)
        better = e_in < pbest_e
        return x_new, torch.where(better, x, pbest_x), torch.where(better, e_in, pbest_e)

    def finish(x, v, pbest_x, pbest_e, r1, r2, fr: _Frame, const: _Constants):
        r, joints_t = _energy_terms(x, fr, const, scale, fixed_point=fixed)
        return finish_scored(x, v, pbest_x, pbest_e, sum((a * a).sum(0) for a in r), joints_t, r1, r2, const)

    def finish_scored(x, v, pbest_x, pbest_e, e, joints_t, r1, r2, const: _Constants):
        """``finish`` given the energy e (N,) and joints_t (3, 21, N) of x."""
        better = e < pbest_e
        pbest_x = torch.where(better, x, pbest_x)
        pbest_e = torch.where(better, e, pbest_e)
        if move:
            labels = kmeans_particles(joints_t.permute(2, 1, 0), e, k, kmeans_iters)
            gi = cluster_best(labels, pbest_e, k)
            g = pbest_x.index_select(1, gi)
            x, v = pso_move(x, v, pbest_x, g, r1, r2, const.lower, const.upper, c1, c2)
            if elitist:  # each cluster's best stays at its best pose, at rest, for the next ICP steps
                elite = gi == torch.arange(gi.shape[0], device=gi.device)
                x = torch.where(elite, pbest_x, x)
                v = torch.where(elite, torch.zeros_like(v), v)
        else:  # ICP has no velocity; a scan body must not return its input unchanged (aliasing)
            v = v.clone()
        best_e, best = pbest_e.min(0, keepdim=True)
        return x, v, pbest_x, pbest_e, best_e[0], pbest_x.index_select(1, best)[:, 0]

    return icp_step, finish, nearest, finish_scored


def _make_frame(scale: float, cfg: OptimConfig, loop: str):
    """One frame of the method as a pure function of tensors:
    ``run(x, v, pbest_x, pbest_e, params (G, m, N), r1, r2 (G, 26, N), frame, const) -> (x, trace_cost (G,),
    trace_pose (G, 26))``.

    loop: "python" (plain loops, the eager path), "scan" (the m steps of a generation are one
    ``torch._higher_order_ops.scan``, nested in a scan over the generations: one compiled call per frame,
    each unit compiled once), "scan-steps" (scan over the steps only, Python loop over generations).
    """
    icp_step, finish, nearest, _ = _make_steps(scale, cfg)
    m, c = cfg.steps, cfg.refresh_every

    def steps_python(x, pbest_x, pbest_e, params_g, fr, const):
        idx = None
        for si in range(m):
            if c > 1 and si % c == 0:
                idx = nearest(x, fr, const)
            x, pbest_x, pbest_e = icp_step(x, pbest_x, pbest_e, params_g[si], fr, const, idx)
        return x, pbest_x, pbest_e

    def steps_scan(x, pbest_x, pbest_e, params_g, packed: _Packed):
        if m == 0:
            return x, pbest_x, pbest_e
        from torch._higher_order_ops import scan

        def steps_on(idx):  # a scan body: one ICP step, on fixed correspondences unless idx is None
            def body(carry, param):
                fr, const = _unpack(packed)
                out = icp_step(*carry, param, fr, const, idx)
                return out, out[2].clone()
            return body

        if c == 1:
            (x, pbest_x, pbest_e), _ = scan(steps_on(None), (x, pbest_x, pbest_e), params_g[:m])
            return x, pbest_x, pbest_e

        def group(carry, params_c):  # c steps on the correspondences of the first
            fr, const = _unpack(packed)
            out, _ = scan(steps_on(nearest(carry[0], fr, const)), carry, params_c)
            return out, out[2].clone()

        groups = params_g[:m].reshape(m // c, c, *params_g.shape[1:])
        (x, pbest_x, pbest_e), _ = scan(group, (x, pbest_x, pbest_e), groups)
        return x, pbest_x, pbest_e

    def generation(x, v, pbest_x, pbest_e, params_g, r1_g, r2_g, fr, const, packed=None):
        if loop == "python":
            x, pbest_x, pbest_e = steps_python(x, pbest_x, pbest_e, params_g, fr, const)
        else:
            x, pbest_x, pbest_e = steps_scan(x, pbest_x, pbest_e, params_g, packed)
        return finish(x, v, pbest_x, pbest_e, r1_g, r2_g, fr, const)

    def run(x, v, pbest_x, pbest_e, params, r1, r2, fr: _Frame, const: _Constants):
        packed = _pack(fr, const) if loop != "python" else None
        if loop == "scan":
            from torch._higher_order_ops import scan

            def body(carry, xs):
                x, v, pbest_x, pbest_e, bc, bp = generation(*carry, *xs, *_unpack(packed), packed)
                return (x, v, pbest_x, pbest_e), (bc, bp)
            (x, v, pbest_x, pbest_e), (costs, poses) = scan(body, (x, v, pbest_x, pbest_e), (params, r1, r2))
            return x, costs, poses
        costs, poses = [], []
        for gi in range(params.shape[0]):
            x, v, pbest_x, pbest_e, bc, bp = generation(x, v, pbest_x, pbest_e, params[gi], r1[gi], r2[gi], fr, const,
                                                        packed)
            costs.append(bc)
            poses.append(bp)
        return x, torch.stack(costs), torch.stack(poses)

    return run


def _make_lm_steps(scale: float, cfg: OptimConfig):
    """The Levenberg-Marquardt ICP step (``OptimConfig.step == "lm"``) as pure functions of tensors,
    particles last: ``start(x, fr, const) -> (e (N,), idx (S, N))`` scores poses x (26, N) on their nearest
    spheres; ``lm_step(x, e, idx, lam, fr, const) -> (x, e, idx, lam)`` takes one step on every particle.

    One step: the residuals and their (R, 26) Jacobian (forward-mode AD) on the correspondences idx of
    the current pose, the damped normal equations solved (``lm_delta``), the candidate clamped into the
    joint limits and scored on its own nearest spheres, and kept only if its energy is lower: then the
    damping lam (N,) falls by 3, else it rises by 10 and the particle stays.  So e is always the true
    energy of x (with x's own correspondences), and it never rises."""
    nearest = _make_steps(scale, cfg)[2]
    fixed, d = _fixed_point_keys(), NUM_DOF

    def energy(t, idx, fr, const):
        r = _energy_terms(t, fr, const, scale, idx, joints=False, fixed_point=fixed)[0]
        return sum((a * a).sum(0) for a in r)

    def start(x, fr, const):
        idx = nearest(x, fr, const)
        return energy(x, idx, fr, const), idx

    def lm_step(x, e, idx, lam, fr, const):
        s, n = idx.shape
        idx_rep = idx[:, None, :].expand(s, d, n).reshape(s, d * n)
        r, J = full_jacobian_t(
            lambda t: _energy_terms(t, fr, const, scale, idx_rep, joints=False, fixed_point=fixed)[0], x)
        A, g, _ = normal_equations_t(r, J)
        delta = lm_delta(A, g, lam, const.max_step)
        cand = torch.maximum(torch.minimum(x + delta.T, const.upper), const.lower)
        e_c, idx_c = start(cand, fr, const)
        ok = e_c < e  # False for a NaN candidate: the particle stays
        return (torch.where(ok, cand, x), torch.where(ok, e_c, e), torch.where(ok, idx_c, idx),
                torch.where(ok, lam * (1.0 / 3.0), lam * 10.0).clamp(1e-6, 1e6))

    return start, lm_step


def _make_lm_frame(scale: float, cfg: OptimConfig, compiled: bool = False):
    """``_make_frame``'s ``run`` with ``_make_lm_steps``' steps, the same signature (the partial steps'
    parameter draws are unused): every generation, ``icp_steps`` LM steps on all particles, then the
    paper's personal-best update, k-means and PSO move.

    compiled: the three units (score, LM step, generation's end) are each compiled once and called from a
    Python loop, a few calls per generation, instead of one compiled call per frame: ``torch.linalg``'s
    solve does not compile inside inductor's scan bodies (torch 2.13), and the frame unrolled into one
    graph took 20 minutes to compile on the shared 2-core machine (5 generations x 2 steps), once per
    particle, generation and step count.  No unit synchronises with the host."""
    finish_scored = _make_steps(scale, cfg)[3]
    start, lm_step = _make_lm_steps(scale, cfg)
    m = cfg.steps

    def end(x, v, pbest_x, pbest_e, e, r1, r2, fr, const):
        # x's energy is known from its last step: only its joints (for k-means) are left to compute
        _, joints_t = fk_channels(x, const.fk, scale, joints=True)
        return finish_scored(x, v, pbest_x, pbest_e, e, joints_t, r1, r2, const)

    if compiled:
        start, lm_step, end = _compile(start), _compile(lm_step), _compile(end)

    def run(x, v, pbest_x, pbest_e, params, r1, r2, fr: _Frame, const: _Constants):
        lam = torch.full_like(pbest_e, cfg.lm_damping)
        costs, poses = [], []
        for gi in range(params.shape[0]):
            e, idx = start(x, fr, const)
            for _ in range(m):
                x, e, idx, lam = lm_step(x, e, idx, lam, fr, const)
            x, v, pbest_x, pbest_e, bc, bp = end(x, v, pbest_x, pbest_e, e, r1[gi], r2[gi], fr, const)
            costs.append(bc)
            poses.append(bp)
        return x, torch.stack(costs), torch.stack(poses)

    return run


_COMPILED: dict = {}
_LOOP = "scan"
# Inductor options of the compiled frame (`python benchmarks/ablate_optimizer.py` and
# `benchmarks/ablate_cost_terms.py` measure them against inductor's defaults):
# - cpp_wrapper: the Python wrapper of a compiled call allocates buffers and checks inputs per call.
# - assert_indirect_indexing off: no bounds check per gathered element.  Every index in the hot path is
#   in range by construction: sphere slots are masked to 6 bits and clamped, map lookups are clamped as
#   integers (cost.py), the rest are constant tables.
# - cpp.min_chunk_size 512 (inductor's default, set so that a change of default shows): one ICP step is
#   one kernel with one parallel region, so small loops inside it (silhouette, collision, Gauss-Newton
#   sums, forward kinematics) are split between the threads instead of leaving one waiting.
# - the two loop operators marked cacheable: inductor's on-disk caches skip any graph holding an unmarked
#   higher-order operator, so every process would compile the frame anew.  torch calls the mark unsafe
#   because a cache key might miss what an operator's body depends on; scan and while_loop bodies are
#   plain graph modules, which the key hashes with the graph (tests/test_optim.py holds a changed body to
#   a cache miss).  Keyed by the torch version, as the option's comment in torch/_inductor/config.py asks.
# - realize_reads_threshold 8 (default 4): the ICP step's parallel loop then stores the point residual
#   itself rather than its squared distance, so the Gauss-Newton sums do not recompute a square root and a
#   radius gather per point and particle.  A narrow optimum: 6-7 and 10-16 measure no better or worse.
# - cpp.simdlen 256 on AVX-512 machines only (elsewhere 256 may match no vector ISA and inductor would fall
#   back to scalar code): the frame's loops are bound by the vector ports, and 256-bit instructions issue
#   on more ports than 512-bit ones.  The nearest-sphere key follows the width (``_fixed_point_keys``).
_CACHEABLE_LOOPS = {f"torch.ops.higher_order.{op}": torch.__version__ for op in ("scan", "while_loop")}
_OPTIONS: dict = {"cpp_wrapper": True, "assert_indirect_indexing": False, "cpp.min_chunk_size": 512,
                  "realize_reads_threshold": 8, "unsafe_marked_cacheable_functions": _CACHEABLE_LOOPS,
                  **({"cpp.simdlen": 256} if AVX512 else {})}


def _frame_fn(scale: float, cfg: OptimConfig, shape: tuple):
    """Module-level cache of the frame function, compiled or not, keyed by everything baked into it:
    the scale, the settings, and (compiled) the shapes, so that every particle/point count gets its own
    static graph instead of recompiling one (and hitting torch.compile's recompile limit)."""
    key = (scale, repr(replace(cfg, particles=None, generations=0)), shape if cfg.compile else None)
    fn = _COMPILED.get(key)
    if fn is None:
        if cfg.step == "lm":
            fn = _make_lm_frame(scale, cfg, cfg.compile)
        else:
            fn = _make_frame(scale, cfg, _LOOP if cfg.compile else "python")
            if cfg.compile:
                fn = _compile(fn)
        _COMPILED[key] = fn
    return fn


def _make_room_for_recompiles() -> None:
    """Called before every compiled frame or evaluation (``_compile``), in the calling thread.  Every key of ``_COMPILED``
    compiles the same code object (``run``, ``evaluate``) and dynamo counts compilations per code object
    (limit 8; torch's thread count adds one per variant, as dynamo guards on it), so a benchmark sweeping
    particle and point counts, or presets tracked in both ``step`` and ``pipelined`` mode, would hit it.
    Dynamo's config is thread-local (torch 2.13): raised once at compile time, the limit was the default 8
    again in ``Tracker.track(pipelined=True)``'s worker thread.  (A ``config.patch`` per call costs ~1 ms;
    this check ~1 us.)"""
    if torch._dynamo.config.recompile_limit < 64:
        torch._dynamo.config.recompile_limit = 64


def _evaluate_fn(scale: float, compiled: bool, shape: tuple):
    """Cached ``evaluate(theta_t (26, N), frame, const) -> (terms (3, N), joints_t (3, 21, N))``: the
    weighted point, silhouette and collision sums of Eq. 1 and the joints, one call (compiled or not)."""
    key = ("evaluate", scale, shape if compiled else None)
    fn = _COMPILED.get(key)
    if fn is None:
        fixed = _fixed_point_keys()

        def evaluate(theta_t, fr: _Frame, const: _Constants):
            r, joints_t = _energy_terms(theta_t, fr, const, scale, fixed_point=fixed)
            return torch.stack([(a * a).sum(0) for a in r]), joints_t
        fn = _compile(evaluate) if compiled else evaluate
        _COMPILED[key] = fn
    return fn


class Optimizer:
    """Runs one method of the family on a cost.

    ``Optimizer(model, config)(obs, init, generator)`` with obs an ObservationTensors, init (N, 26) the
    initial particles (see ``init_particles``) -> OptimResult.
    """

    def __init__(self, model: HandModel, config: OptimConfig | None = None, cost_config: CostConfig | None = None):
        load_forward_ad()  # before the first jvp, eager or traced
        self.model = model
        self.config = config or OptimConfig()
        cc = cost_config or CostConfig()
        dtype = model.limits.dtype
        max_step = torch.full((NUM_DOF,), self.config.max_step_rad, dtype=dtype)
        max_step[TRANSLATION] = self.config.max_step_mm
        self.const = _Constants(
            model.limits[:, 0, None].clone(), model.limits[:, 1, None].clone(), max_step,
            torch.tensor([cc.point_weight, cc.silhouette_weight, cc.collision_weight], dtype=dtype).sqrt(),
            collision_pairs(model), model.radii.to(dtype).clone(),
            FKConstants(*(t.clone() for t in model.fk_constants())),
        )

    def evaluate(self, obs: ObservationTensors, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The cost's terms and the joints of poses, as the optimizer scores them.

        theta (N, 26) -> (terms (N, 3): weighted point, silhouette and collision sums, E = terms.sum(-1);
        joints (N, 21, 3) mm).  One call, compiled like the optimizer (``config.compile``): the tracker's
        per-frame bookkeeping, which as separate eager calls (Cost and the FK) took ~1-2 ms a frame.
        """
        if theta.ndim != 2 or theta.shape[1] != NUM_DOF or not torch.isfinite(theta).all():
            raise ValueError(f"poses must be finite and (N, {NUM_DOF}), got shape {tuple(theta.shape)}")
        dtype = self.model.limits.dtype
        fr = _Frame.of(obs, dtype)
        theta_t = theta.to(dtype).T.contiguous()
        fn = _evaluate_fn(self.model.scale, self.config.compile,
                          (tuple(theta_t.shape), tuple(fr.points_t.shape), tuple(fr.depth.shape)))
        terms, joints_t = fn(theta_t, fr, self.const)
        return terms.T.contiguous(), joints_t.permute(2, 1, 0).contiguous()

    def draw_randoms(self, n: int, generator: torch.Generator, dtype=torch.float32):
        """All random numbers of one frame: ICP parameter choices (G, m, N[, s]) int32 and PSO r1, r2 (G, N, 26)."""
        cfg = self.config
        G, m = cfg.generations, max(cfg.steps, 1)
        if cfg.subset_size == 1:
            params = torch.randint(NUM_DOF, (G, m, n), generator=generator)
        else:
            keys = torch.rand(G, m, n, NUM_DOF, generator=generator)
            params = keys.argsort(-1)[..., : cfg.subset_size]
        # int32, the same draws: the compiled step compares them with every parameter's index wherever the
        # one-hot tangent is read, and on AVX2 an int64 comparison is two registers and a repacking
        params = params.to(torch.int32)
        r1 = torch.rand(G, n, NUM_DOF, generator=generator, dtype=dtype)
        r2 = torch.rand(G, n, NUM_DOF, generator=generator, dtype=dtype)
        return params, r1, r2

    def _frame_inputs(self, obs: ObservationTensors, init: torch.Tensor, generator: torch.Generator) -> tuple:
        """The arguments of one frame's function (``_make_frame``'s ``run``), in the hot path's layout:
        (x, v, pbest_x, pbest_e, params, r1, r2, frame, const).  Also what benchmarks call a frame
        function of their own with."""
        if init.ndim != 2 or init.shape[1] != NUM_DOF:
            raise ValueError(f"initial particles must be (N, {NUM_DOF}), got {tuple(init.shape)}")
        x = self.model.clamp(init).T.contiguous()  # particles last from here on
        n = x.shape[1]
        params, r1, r2 = self.draw_randoms(n, generator, x.dtype)
        r1, r2 = r1.transpose(1, 2).contiguous(), r2.transpose(1, 2).contiguous()
        pbest_e = torch.full((n,), math.inf, dtype=x.dtype)
        return x, torch.zeros_like(x), x.clone(), pbest_e, params, r1, r2, _Frame.of(obs, x.dtype), self.const

    def __call__(self, obs: ObservationTensors, init: torch.Tensor, generator: torch.Generator) -> OptimResult:
        args = self._frame_inputs(obs, init, generator)
        x, params, fr = args[0], args[4], args[7]
        run = _frame_fn(self.model.scale, self.config, (tuple(params.shape), tuple(fr.points_t.shape),
                                                        tuple(fr.depth.shape), x.dtype))
        x, trace_cost, trace_pose = run(*args)
        return OptimResult(trace_pose[-1].clone(), trace_cost[-1].clone(), trace_cost, trace_pose, x.T.contiguous())
