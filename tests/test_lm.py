"""The Levenberg-Marquardt ICP step (OptimConfig(step="lm")): its Jacobian, its acceptance test, and what
it does to a perturbed frame."""
import pytest
import torch

from torchhand.eval.metrics import joint_error
from torchhand.eval.perturb import perturb_to_level
from torchhand.model.hand import FKConstants, fk_channels
from torchhand.optim.icp import full_jacobian_t, lm_delta
from torchhand.optim.icp_pso import (OptimConfig, Optimizer, _Constants, _energy_terms, _fixed_point_keys, _Frame,
                                     _make_lm_steps)
from torchhand.cost import ObservationTensors, nearest_sphere_t
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import observe
from torchhand.synth import render_frame
from torchhand.tracker import wrist_cut_plane


@pytest.fixture(scope="module")
def frame(model, motion):
    theta = motion[90]
    depth = render_frame(theta, scale=1.1, seed=90)
    obs = observe(depth, Camera.msra(), generator=torch.Generator().manual_seed(90),
                  cut=wrist_cut_plane(model, theta, 15.0))
    return theta, ObservationTensors.from_observation(obs)


def _double(opt: Optimizer, obs: ObservationTensors):
    c = opt.const
    const = _Constants(*(t.double() if t.is_floating_point() else t for t in c[:-1]),
                       FKConstants(*(t.double() if t.is_floating_point() else t for t in c.fk)))
    return _Frame.of(obs, torch.float64), const


def test_jacobian_matches_finite_differences(model, frame):
    """Forward-mode AD against central differences, in float64 on fixed correspondences: the residuals are
    smooth there but for the silhouette map's pixel edges and the inside/outside switch, which a 1e-6 step
    crosses with negligible probability.  Agreement to 1e-5 of the largest entry; an error in the FK's
    tangent (e.g. a dropped cos/sin term) would be of the order of the entry itself."""
    theta, obs = frame
    opt = Optimizer(model, OptimConfig(step="lm"))
    fr, const = _double(opt, obs)
    g = torch.Generator().manual_seed(0)
    x = perturb_to_level(model, theta, 10, 20, 3, g).double().T.contiguous()  # (26, 3)
    centers, _ = fk_channels(x, const.fk, model.scale, joints=False)
    idx = nearest_sphere_t(fr.points_t, centers, const.radii, _fixed_point_keys())

    def fn(t, i=idx):
        return _energy_terms(t, fr, const, model.scale, i, joints=False, fixed_point=_fixed_point_keys())[0]

    # full_jacobian_t's columns j * N + n hold particle n: its correspondences repeated the same way
    d, n = x.shape
    r, J = full_jacobian_t(lambda t: fn(t, idx.repeat(1, d)), x)
    h = 1e-6
    for term in range(3):
        fd = torch.stack([(fn(x + h * torch.eye(d, dtype=x.dtype)[:, j:j + 1])[term]
                           - fn(x - h * torch.eye(d, dtype=x.dtype)[:, j:j + 1])[term]) / (2 * h) for j in range(d)], 1)
        scale = J[term].abs().max()
        assert scale > 0
        assert (J[term] - fd).abs().max() <= 1e-5 * scale, f"term {term}"
        assert torch.allclose(r[term], fn(x)[term])


def test_lm_delta_solves_the_damped_system():
    """lm_delta against a dense solve of (A + lam (diag A + floor)) delta = -g, and its per-parameter clamp."""
    g = torch.Generator().manual_seed(0)
    M = torch.randn(4, 30, 26, generator=g, dtype=torch.float64)
    A = M.transpose(1, 2) @ M
    b = torch.randn(4, 26, generator=g, dtype=torch.float64)
    lam = torch.tensor([1e-3, 1e-1, 1.0, 10.0], dtype=torch.float64)
    big = torch.full((26,), 1e9, dtype=torch.float64)
    want = torch.linalg.solve(A + torch.diag_embed(lam[:, None] * (A.diagonal(dim1=-2, dim2=-1) + 1e-3)), -b)
    assert torch.allclose(lm_delta(A, b, lam, big), want, rtol=1e-9, atol=1e-12)
    cap = torch.full((26,), 1e-3, dtype=torch.float64)
    assert torch.allclose(lm_delta(A, b, lam, cap), want.clamp(-1e-3, 1e-3), rtol=1e-9, atol=1e-12)


def test_lm_step_never_raises_the_energy(model, frame):
    """Every step either lowers a particle's energy (the value it reports is then the true energy of the new
    pose, on its own nearest spheres) or rejects the candidate and keeps the particle as it was."""
    theta, obs = frame
    cfg = OptimConfig(step="lm")
    opt = Optimizer(model, cfg)
    fr, const = _Frame.of(obs, torch.float32), opt.const
    start, lm_step = _make_lm_steps(model.scale, cfg)
    x = perturb_to_level(model, theta, 15, 25, 8, torch.Generator().manual_seed(1)).T.contiguous()
    e, idx = start(x, fr, const)
    lam = torch.full((8,), cfg.lm_damping)
    e0, accepted = e.clone(), 0
    for _ in range(4):
        x2, e2, idx2, lam2 = lm_step(x, e, idx, lam, fr, const)
        ok = e2 < e
        assert torch.all(ok | ((e2 == e) & torch.all(x2 == x, 0)))
        assert torch.allclose(lam2[ok], lam[ok] / 3)
        assert torch.allclose(lam2[~ok], lam[~ok] * 10)
        assert torch.allclose(e2, start(x2, fr, const)[0], rtol=1e-5)
        accepted += int(ok.sum())
        x, e, idx, lam = x2, e2, idx2, lam2
    assert accepted >= 16  # most of the 32 steps help: the linear model is a good one
    assert torch.all(e <= e0) and e.mean() < 0.5 * e0.mean()


def test_lm_optimizer_recovers_a_20mm_perturbation(model, frame):
    """ICP-PSO with LM steps from 16 particles around a pose 20 mm off: within a few mm of the truth."""
    theta, obs = frame
    truth = model.joints(theta[None])
    g = torch.Generator().manual_seed(2)
    start = perturb_to_level(model, theta, 19, 21, 1, g)[0]
    from torchhand.optim.particles import init_particles

    opt = Optimizer(model, OptimConfig(step="lm", particles=16, generations=4, icp_steps=3))
    res = opt(obs, init_particles(model, start, 16, g), g)
    err = float(joint_error(model.joints(res.best[None]), truth)[0])
    assert err < 8.0, err  # 6.5 mm measured (the start: 19-21 mm)


@pytest.mark.slow
def test_lm_eager_and_compiled_agree(model, frame):
    """The compiled LM units against the eager frame on the same draws: the same best pose to float
    rounding (an acceptance test decided the other way would move a particle by a whole step, ~mm)."""
    theta, obs = frame
    from torchhand.optim.particles import init_particles

    init = init_particles(model, perturb_to_level(model, theta, 15, 25, 1, torch.Generator().manual_seed(3))[0], 8,
                          torch.Generator().manual_seed(3))
    out = [Optimizer(model, OptimConfig(step="lm", particles=8, generations=2, icp_steps=2, compile=c))(
        obs, init, torch.Generator().manual_seed(4)) for c in (False, True)]
    assert torch.allclose(model.joints(out[0].best[None]), model.joints(out[1].best[None]), atol=0.05)
    assert torch.allclose(out[0].trace_cost, out[1].trace_cost, rtol=1e-4)
