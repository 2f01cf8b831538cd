import math

import pytest
import torch

from torchhand.cost import Cost, ObservationTensors
from torchhand.eval.metrics import joint_error
from torchhand.eval.perturb import perturb_to_level
from torchhand.optim.icp import gauss_newton_step
from torchhand.optim.icp_pso import OptimConfig, Optimizer, _make_frame, _pack, _unpack
from torchhand.optim.kmeans import cluster_best, kmeans_particles
from torchhand.optim.particles import init_particles
from torchhand.optim.pso import constriction
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import observe
from torchhand.synth import SceneConfig, render_frame
from torchhand.tracker import wrist_cut_plane


def test_constriction_factor():
    assert constriction(2.8, 1.3) == pytest.approx(0.7298, abs=1e-4)
    with pytest.raises(ValueError):
        constriction(2.0, 1.0)


def test_kmeans_separates_groups_deterministically():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(10, 21, 3, generator=g)
    b = torch.randn(6, 21, 3, generator=g) + 100.0
    joints = torch.cat([a, b])
    cost = torch.arange(16.0)
    labels = kmeans_particles(joints, cost, 2)
    assert len(set(labels[:10].tolist())) == 1 and len(set(labels[10:].tolist())) == 1
    assert labels[0] != labels[10]
    assert torch.equal(labels, kmeans_particles(joints, cost, 2))
    best = cluster_best(labels, cost, 2)
    assert torch.equal(best[:10], torch.zeros(10, dtype=torch.long)) and torch.equal(best[10:], torch.full((6,), 10))


def test_init_particles(model):
    pose = model.rest_pose()
    g = torch.Generator().manual_seed(0)
    p = init_particles(model, pose, 4000, g)
    assert torch.equal(p[0], pose)
    # std 15 mm on position, 5 deg on angles (away from the joint limits, e.g. the global rotation)
    assert p[1:, 0].std().item() == pytest.approx(15.0, rel=0.05)
    assert p[1:, 4].std().item() == pytest.approx(math.radians(5), rel=0.05)
    assert torch.all(p >= model.limits[:, 0]) and torch.all(p <= model.limits[:, 1])
    seeds = pose[None].clone()
    seeds[0, 0] += 200
    q = init_particles(model, pose, 32, torch.Generator().manual_seed(1), seeds=seeds, seed_fraction=0.25)
    far = (q[:, 0] - pose[0]).abs() > 100
    assert far.sum() == 8 and torch.equal(q[24], model.clamp(seeds[0]))


@pytest.fixture(scope="module")
def frames(model, motion):
    cam = Camera.msra()
    out = []
    for i in (10, 90, 150):
        theta = motion[i]
        depth = render_frame(theta, scale=1.1, config=SceneConfig(), seed=i)
        # the wrist plane of the true pose stands in for a wristband the renders often bridge
        obs = observe(depth, cam, generator=torch.Generator().manual_seed(i), cut=wrist_cut_plane(model, theta, 15.0))
        out.append((theta, ObservationTensors.from_observation(obs)))
    return out


def test_gauss_newton_step_is_capped_and_clamped(model, frames):
    theta, obs = frames[0]
    cost = Cost(model, obs)
    x = theta.repeat(26, 1)
    x[:, 0] += 40.0  # far off in x: the translation step wants more than the cap
    param = torch.arange(26)
    cap = torch.full((26,), 0.2)
    cap[:3] = 10.0
    x2, e = gauss_newton_step(cost.residuals, x, param, cap, model.limits[:, 0], model.limits[:, 1])
    step = (x2 - x).abs()
    assert torch.all(step <= cap + 1e-5)
    assert step[0, 0] == pytest.approx(10.0)  # capped move toward the truth
    assert x2[0, 0] < x[0, 0]
    assert torch.allclose(e, cost(x).total, rtol=1e-4)


@pytest.mark.parametrize("subset", [1, 3])
def test_parameter_draws_are_int32_and_unchanged(model, frames, subset):
    """The ICP parameters come as int32 (cheaper to compare in the compiled step) with the values the
    int64 draws had, and a step takes the same values from either dtype, bitwise."""
    opt = Optimizer(model, OptimConfig(generations=2, particles=8, subset_size=subset))
    params, r1, _ = opt.draw_randoms(8, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    if subset == 1:
        want = torch.randint(26, (2, 10, 8), generator=g)
    else:
        want = torch.rand(2, 10, 8, 26, generator=g).argsort(-1)[..., :subset]
    assert params.dtype == torch.int32 and torch.equal(params.long(), want)
    assert torch.equal(r1, torch.rand(2, 8, 26, generator=g))  # the stream after the parameters is unchanged
    theta, obs = frames[0]
    args = opt._frame_inputs(obs, init_particles(model, theta, 8, torch.Generator().manual_seed(0)),
                             torch.Generator().manual_seed(3))
    frame = _make_frame(model.scale, opt.config, "python")  # the eager frame function Optimizer.__call__ runs
    a = frame(*args)
    b = frame(*args[:4], args[4].long(), *args[5:])
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_packed_frame_is_the_frame(model, frames):
    """The scan bodies read the frame and the constants as views of a few packed buffers: every tensor
    comes back with its dtype, shape and values, and the eager scan frame (which reads the views) gives the
    python-loop frame's outputs (which reads the originals), bitwise.  With refresh_every=5 both scan
    bodies unpack (the step's and the correspondence group's); the compiled frames' tests cover the rest."""
    theta, obs = frames[0]
    opt = Optimizer(model, OptimConfig(generations=2, particles=8, refresh_every=5))
    args = opt._frame_inputs(obs, init_particles(model, theta, 8, torch.Generator().manual_seed(0)),
                             torch.Generator().manual_seed(3))
    fr, const = args[7], args[8]
    packed = _pack(fr, const)
    assert len(packed.flat) == 2  # float32 and int64
    fr2, const2 = _unpack(packed)
    for a, b in zip((*fr, *const[:6], *const.fk), (*fr2, *const2[:6], *const2.fk)):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    a = _make_frame(model.scale, opt.config, "python")(*args)
    b = _make_frame(model.scale, opt.config, "scan")(*args)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("method,extra", [("icp-pso-k4", {}), ("icp", {}), ("pso", {}),
                                          ("icp-pso-k4", {"elitist": True}), ("icp-pso-k4", {"subset_size": 3}),
                                          ("icp-pso-k4", {"refresh_every": 5})])
def test_optimizers_lower_cost_and_error(model, frames, method, extra):
    """Tiny budgets: every method and variant must reduce the cost and (on average) the joint error."""
    g = torch.Generator().manual_seed(0)
    opt = Optimizer(model, OptimConfig.named(method, generations=6, particles=16, **extra))
    before, after = [], []
    for theta, obs in frames:
        truth = model.joints(theta[None])
        start = perturb_to_level(model, theta, 15, 25, 1, g)[0]
        init = init_particles(model, start, 16, g)
        res = opt(obs, init, g)
        cost = Cost(model, obs)
        true_best = cost(res.best[None]).total[0]
        assert res.best_cost <= cost(start[None]).total[0] + 1e-3
        # exact with fresh correspondences; stale ones (refresh_every > 1) can only overestimate
        assert res.best_cost >= true_best - 1e-3 * true_best
        if extra.get("refresh_every", 1) == 1:
            assert res.best_cost == pytest.approx(true_best.item(), rel=1e-3)
        assert torch.all(res.trace_cost[1:] <= res.trace_cost[:-1] + 1e-3)  # best cost never rises
        before.append(joint_error(model.joints(start[None]), truth))
        after.append(joint_error(model.joints(res.best[None]), truth))
    assert torch.cat(after).mean() < 0.7 * torch.cat(before).mean()


def test_same_seed_same_result(model, frames):
    theta, obs = frames[1]
    opt = Optimizer(model, OptimConfig(generations=3, particles=8))
    init = init_particles(model, theta, 8, torch.Generator().manual_seed(0))
    a = opt(obs, init, torch.Generator().manual_seed(5))
    b = opt(obs, init, torch.Generator().manual_seed(5))
    c = opt(obs, init, torch.Generator().manual_seed(6))
    assert torch.equal(a.best, b.best) and not torch.equal(a.best, c.best)


def test_the_frame_key_follows_the_compiled_vector_width(model, frames, monkeypatch):
    """The nearest-sphere key suits the width of the compiled code (cost.py): the bitcast key for 256-bit
    code (the shipped options, on any machine), fixed point for 512-bit (AVX-512 without ``cpp.simdlen``);
    and every table of the frame, eager too (the ICP steps' and the generation's evaluation), is built with
    the key chosen."""
    from torchhand import cost
    from torchhand.optim import icp_pso

    assert icp_pso._fixed_point_keys() is False
    monkeypatch.setattr(icp_pso, "AVX512", True)
    monkeypatch.setitem(icp_pso._OPTIONS, "cpp.simdlen", 256)
    assert icp_pso._fixed_point_keys() is False
    monkeypatch.delitem(icp_pso._OPTIONS, "cpp.simdlen")
    assert icp_pso._fixed_point_keys() is True
    monkeypatch.setattr(icp_pso, "AVX512", False)
    assert icp_pso._fixed_point_keys() is False

    seen, table = [], cost.nearest_sphere_t

    def spy(*args, **kwargs):
        seen.append(args[3] if len(args) > 3 else kwargs.get("fixed_point"))
        return table(*args, **kwargs)

    monkeypatch.setattr(cost, "nearest_sphere_t", spy)
    monkeypatch.setattr(icp_pso, "nearest_sphere_t", spy)
    monkeypatch.setattr(icp_pso, "_fixed_point_keys", lambda: "asked")  # what the frame passes on
    theta, obs = frames[0]
    init = init_particles(model, theta, 4, torch.Generator().manual_seed(0))
    for extra in ({}, {"refresh_every": 5}):
        seen.clear()
        icp_pso._COMPILED.clear()
        Optimizer(model, OptimConfig(generations=1, particles=4, **extra))(obs, init, torch.Generator().manual_seed(1))
        assert len(seen) >= 2 and set(seen) == {"asked"}
    icp_pso._COMPILED.clear()


# the subset step (configs/accurate.yaml) and the ICP baseline (~40-50 s of compiling each) run with
# `pytest -m slow`: the default run stays within its ~10-minute budget
@pytest.mark.parametrize("method,extra", [("icp-pso", {}), pytest.param("icp", {}, marks=pytest.mark.slow), ("pso", {}),
                                          pytest.param("icp-pso", {"subset_size": 3}, marks=pytest.mark.slow),
                                          ("icp-pso", {"refresh_every": 3})])
def test_compiled_matches_eager(model, frames, method, extra):
    """torch.compile changes float rounding only: same seed, same pose to within a fraction of a mm.
    Every method and variant compiles to its own graph (ICP once failed to compile: a scan body returned
    its velocity input unchanged; the subset step: linalg.solve in the scan; the correspondence refresh
    is a third nested scan)."""
    theta, obs = frames[2]
    start = perturb_to_level(model, theta, 15, 25, 1, torch.Generator().manual_seed(3))[0]
    init = init_particles(model, start, 8, torch.Generator().manual_seed(0))
    cfg = dict(method=method, generations=2, particles=8, icp_steps=3, **extra)
    eager = Optimizer(model, OptimConfig(**cfg))(obs, init, torch.Generator().manual_seed(1))
    comp = Optimizer(model, OptimConfig(compile=True, **cfg))(obs, init, torch.Generator().manual_seed(1))
    d = joint_error(model.joints(eager.best[None]), model.joints(comp.best[None]))
    assert d.item() < 0.5
    assert comp.best_cost.item() == pytest.approx(eager.best_cost.item(), rel=1e-3)


@pytest.mark.parametrize("compiled", [False, True])
def test_evaluate_matches_the_cost_and_the_kinematics(model, frames, compiled):
    """The tracker's one-call scoring (Optimizer.evaluate) against the public Cost and HandModel.joints:
    the same formula, so only float rounding differs (summation order in the compiled reductions; measured
    1e-6 relative, 3e-5 mm): 1e-5 relative, 1e-3 mm."""
    theta, obs = frames[1]
    poses = perturb_to_level(model, theta, 15, 45, 3, torch.Generator().manual_seed(5))
    opt = Optimizer(model, OptimConfig(compile=compiled))
    terms, joints = opt.evaluate(obs, poses)
    ref = Cost(model, obs)(poses)
    assert terms.shape == (3, 3) and joints.shape == (3, 21, 3)
    assert terms == pytest.approx(torch.stack([ref.point, ref.silhouette, ref.collision], 1), rel=1e-5, abs=1e-4)
    assert terms[:, 0].min() > 1.0  # perturbed poses: the point term is not trivially zero
    assert (joints - model.joints(poses)).abs().max() < 1e-3
    with pytest.raises(ValueError, match="finite"):
        opt.evaluate(obs, poses[:, :25])
    with pytest.raises(ValueError, match="finite"):
        opt.evaluate(obs, torch.full((1, 26), float("nan")))


def test_compiled_calls_raise_the_recompile_limit_in_any_thread(model, frames, monkeypatch):
    """Every compiled variant of the frame is one code object to dynamo, whose recompile limit (8) is
    thread-local config: the benchmark's ninth variant, compiled in Tracker.track(pipelined=True)'s
    worker thread, failed with FailOnRecompileLimitHit.  The limit the frame function runs under, called
    from a fresh thread (the frame replaced by a recorder and torch.compile by the identity: no compile
    needed to see it, and the wrapping the optimizer's compiled functions get is the one tested)."""
    import threading

    from torchhand.optim import icp_pso

    seen = []

    def recorder(x, v, pbest_x, pbest_e, params, r1, r2, fr, const):
        seen.append(torch._dynamo.config.recompile_limit)
        g = params.shape[0]
        return x, torch.zeros(g), torch.zeros(g, x.shape[0])

    monkeypatch.setattr(icp_pso, "_make_frame", lambda *a: recorder)
    monkeypatch.setattr(icp_pso, "_COMPILED", {})
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    theta, obs = frames[0]
    opt = Optimizer(model, OptimConfig(compile=True, generations=2, particles=4))
    init = init_particles(model, theta, 4, torch.Generator().manual_seed(0))
    t = threading.Thread(target=lambda: (seen.append(torch._dynamo.config.recompile_limit),
                                         opt(obs, init, torch.Generator().manual_seed(0))))
    t.start()
    t.join()
    assert seen[1] >= 64  # a new thread starts at dynamo's default (seen[0], 8 in torch 2.13); the call raises it


_CACHE_PROBE = """
import json, sys
import torch
from torch._dynamo.utils import counters
from torch._higher_order_ops import scan
from torchhand.optim.icp_pso import _compile

torch.set_num_threads(1)

def compiled(factor):
    def loop(x, xs):
        def body(carry, y):
            nxt = carry * factor + y
            return nxt, nxt.clone()
        return scan(body, x, xs)
    return _compile(loop)

runs = []
for factor in map(float, sys.argv[1:]):
    counters.clear()
    carry, _ = compiled(factor)(torch.ones(4), torch.ones(3, 4))
    runs.append({"carry": carry.tolist(), "aot": dict(counters["aot_autograd"]), "fx": dict(counters["inductor"])})
print(json.dumps(runs))
"""


def test_compiled_loops_reach_the_on_disk_cache(tmp_path):
    """The frame's scans are marked cacheable (``icp_pso._OPTIONS``): without the mark inductor's on-disk
    caches skip every graph holding a scan, and each process compiled the frame again (~60 s).  Two fresh
    processes on one empty cache directory compile a scan as the optimizer compiles its frame: the first
    saves it; the second loads it with the same result, then compiles a loop whose body differs only in a
    constant, which must not load the first one's entry (the key covers the body) and gets its own result."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path))
    env.pop("TORCHINDUCTOR_FX_GRAPH_CACHE", None)
    env.pop("TORCHINDUCTOR_AUTOGRAD_CACHE", None)

    def run(*factors):
        out = subprocess.run([sys.executable, "-c", _CACHE_PROBE, *map(str, factors)], env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    (first,), (second, other) = run(2), run(2, 3)
    # carry_t = factor * carry_{t-1} + 1 from 1, three steps: 2 -> 15, 3 -> 40
    assert first["carry"] == [15.0] * 4 and second["carry"] == [15.0] * 4 and other["carry"] == [40.0] * 4
    assert first["aot"].get("autograd_cache_saved") == 1 and not first["aot"].get("autograd_cache_bypass")
    assert second["aot"].get("autograd_cache_hit") == 1 and not second["aot"].get("autograd_cache_miss")
    assert other["aot"].get("autograd_cache_miss") == 1 and not other["aot"].get("autograd_cache_hit")
    assert other["fx"].get("fxgraph_cache_miss") == 1


def test_refresh_must_divide_the_steps():
    with pytest.raises(ValueError, match="refresh_every must divide"):
        OptimConfig(icp_steps=10, refresh_every=3)
    with pytest.raises(ValueError, match="refresh_every"):
        OptimConfig(refresh_every=0)
    OptimConfig(method="pso", icp_steps=10, refresh_every=3)  # PSO has no ICP steps


@pytest.mark.parametrize("s", [1, 2, 3, 5])
def test_small_cholesky_matches_linalg_solve(s):
    """The unrolled solver of the subset ICP step against LAPACK on random SPD systems (float64: the
    only difference is rounding, so 1e-9 relative)."""
    from torchhand.optim.icp import _cholesky_solve_small

    g = torch.Generator().manual_seed(s)
    M = torch.randn(64, s, s, generator=g, dtype=torch.float64)
    A = M @ M.transpose(1, 2) + 0.1 * torch.eye(s, dtype=torch.float64)
    b = torch.randn(64, s, generator=g, dtype=torch.float64)
    ref = torch.linalg.solve(A, b[..., None])[..., 0]
    ours = _cholesky_solve_small(A.permute(1, 2, 0), b.T).T
    assert torch.allclose(ours, ref, rtol=1e-9, atol=1e-9)
