import copy
import platform

import pytest
import torch

from torchhand.baselines.sphere_render import render_spheres
import torchhand.cost
from torchhand.cost import (Cost, ObservationTensors, collision_pairs, collision_residuals, nearest_sphere,
                            nearest_sphere_t, point_residuals, residual_terms_t, silhouette_residuals)
from torchhand.eval.perturb import LEVELS, perturb_to_level
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import observe


def test_point_term_zero_on_sphere_surfaces():
    centers = torch.tensor([[[0.0, 0.0, 100.0], [50.0, 0.0, 100.0]]])
    radii = torch.tensor([10.0, 5.0])
    on = torch.tensor([[0.0, 0.0, 90.0], [55.0, 0.0, 100.0], [50.0, 5.0, 100.0]])
    assert point_residuals(on, centers, radii).abs().max() < 1e-3
    off = torch.tensor([[0.0, 0.0, 80.0], [50.0, 0.0, 100.0]])  # 10 mm out; at a centre: 5 mm inside
    assert torch.allclose(point_residuals(off, centers, radii)[0], torch.tensor([10.0, 5.0]), atol=1e-3)


def _use_keys(fixed_point, monkeypatch):
    """Either key as the default on any x86 machine (the cost's own default: fixed point on AVX-512 only).
    The fixed-point key relies on x86's float-to-int conversion of NaN and overflow (0x80000000); ARM's
    saturates instead."""
    if fixed_point and platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the fixed-point keys rely on x86's float-to-int conversion")
    monkeypatch.setattr(torchhand.cost, "_FIXED_POINT_KEYS", fixed_point)


@pytest.mark.parametrize("fixed_point", [False, True], ids=["bitcast keys", "fixed-point keys"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nearest_sphere_keys_pick_the_nearest_surface(dtype, fixed_point, monkeypatch):
    """Both integer keys (the surface distance's bits, or its fixed-point value on AVX-512, low bits replaced
    by the index) against a float64 argmin of |d - r|: the same sphere wherever the best two surfaces differ
    by more than the keys' tie resolution (a relative 2^-17 in float32, or 2^-14 mm, plus float32's rounding
    of the distances; measured differences above it are real, not rounding), the lowest index among exact
    ties, a valid index when a centre is NaN (never the NaN sphere)."""
    _use_keys(fixed_point, monkeypatch)
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(512, 3, generator=g, dtype=torch.float64) * 60
    cen = torch.randn(4, 48, 3, generator=g, dtype=torch.float64) * 60
    rad = torch.rand(48, generator=g, dtype=torch.float64) * 15 + 2
    cen[:, 7] = cen[:, 3]  # two identical spheres: 3 always wins over 7
    rad[7] = rad[3]
    cen[0, 40] = float("nan")
    idx = nearest_sphere(pts.to(dtype), cen.to(dtype), rad.to(dtype))
    assert idx.shape == (4, 512) and idx.dtype == torch.int64
    dist = ((pts[None, :, None] - cen[:, None]).norm(dim=-1) - rad).abs().nan_to_num(float("inf"))  # (4, 512, 48)
    dist[..., 7] = float("inf")  # 7 ties with 3 exactly, and 3 must win
    two = dist.topk(2, -1, largest=False).values
    tie = 2.0 ** -13 if fixed_point else 1e-6  # twice the fixed-point keys' 2^-14 mm
    clear = (two[..., 1] - two[..., 0]) > 2e-5 * two[..., 1] + tie  # not a tie at the keys' resolution
    assert clear.float().mean() > 0.99
    assert torch.equal(idx[clear], dist.argmin(-1)[clear])
    assert not (idx == 7).any() and (idx == 3).any() and not (idx[0] == 40).any()
    assert ((idx >= 0) & (idx < 48)).all()


@pytest.mark.parametrize("fixed_point", [False, True], ids=["bitcast keys", "fixed-point keys"])
def test_nearest_sphere_keys_far_from_every_sphere(fixed_point, monkeypatch):
    """Beyond 2048 mm (float32) the fixed-point keys saturate: every sphere ties and the lowest index wins,
    a NaN sphere among them (the documented limit; the bitcast keys still rank them).  Below it a NaN sphere
    never wins, however far the finite ones are."""
    _use_keys(fixed_point, monkeypatch)
    cen = torch.zeros(1, 4, 3)
    cen[0, :, 0] = torch.tensor([4000.0, 3000.0, 2500.0, 2040.0])
    rad = torch.zeros(4)
    pts = torch.zeros(1, 3)
    assert nearest_sphere(pts, cen, rad).item() == 3  # 2040 mm: below the limit
    cen[0, 3, 0] = 2100.0
    assert nearest_sphere(pts, cen, rad).item() == (0 if fixed_point else 3)
    cen[0, 0] = float("nan")
    assert nearest_sphere(pts, cen, rad).item() == (0 if fixed_point else 3)
    cen[0, 3, 0] = 2000.0
    assert nearest_sphere(pts, cen, rad).item() == 3


@pytest.mark.parametrize("default", [False, True], ids=["bitcast default", "fixed-point default"])
def test_the_key_argument_overrides_the_default_down_to_the_residuals(default, monkeypatch):
    """``fixed_point`` picks the key whatever the machine's default (the optimizer asks for the one that suits
    its compiled code's vector width), and residual_terms_t passes it on: beyond 2048 mm the keys choose
    different spheres (4000 mm vs 2100 mm away), and so different point residuals."""
    _use_keys(True, monkeypatch)
    monkeypatch.setattr(torchhand.cost, "_FIXED_POINT_KEYS", default)
    cen_t = torch.zeros(3, 4, 1)
    cen_t[0, :, 0] = torch.tensor([4000.0, 3000.0, 2500.0, 2100.0])
    rad, pts_t = torch.zeros(4), torch.zeros(3, 1)
    assert nearest_sphere_t(pts_t, cen_t, rad, fixed_point=True).item() == 0
    assert nearest_sphere_t(pts_t, cen_t, rad, fixed_point=False).item() == 3
    assert nearest_sphere_t(pts_t, cen_t, rad).item() == (0 if default else 3)
    depth, dist = torch.zeros(8, 8), torch.zeros(8, 8)
    args = (cen_t, rad, pts_t, depth, dist, torch.tensor([100.0, 100.0, 4.0, 4.0]), torch.ones(3),
            torch.zeros(0, 2, dtype=torch.long))
    for fixed_point, mm in ((True, 4000.0), (False, 2100.0)):
        assert residual_terms_t(*args, fixed_point=fixed_point)[0].item() == pytest.approx(mm)


def test_silhouette_term_cases():
    cam = Camera(100.0, 100.0, 10.0, 10.0, 21, 21)
    depth = torch.zeros(21, 21)
    depth[5:16, 5:16] = 500.0
    dist_mm = torch.zeros(21, 21)
    uu = torch.arange(21.0)
    dx = torch.clamp(5 - uu, min=0) + torch.clamp(uu - 15, min=0)
    dist_mm[:] = torch.sqrt(dx[None] ** 2 + dx[:, None] ** 2) * 5.0  # 5 mm per px at 500 mm
    intr = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy])
    c = torch.tensor([[[0.0, 0.0, 520.0],  # behind the surface: 0
                       [0.0, 0.0, 480.0],  # 20 mm in front of the surface
                       [9.0 * 5.0 * 520 / 500, 0.0, 520.0]]])  # projects 9 px right of centre: 4 px outside
    r = silhouette_residuals(c, depth, dist_mm, intr)[0]
    assert r[0] == 0 and r[1] == pytest.approx(20.0, abs=1e-3)
    assert r[2] == pytest.approx(4 * 5.0, rel=0.02)


def test_collision_only_between_adjacent_fingers(model):
    pairs = collision_pairs(model)
    owner = [n.split("_")[0] for n in model.sphere_names]
    kinds = {tuple(sorted((owner[i], owner[j]))) for i, j in pairs.tolist()}
    assert kinds == {("index", "thumb"), ("index", "middle"), ("middle", "ring"), ("little", "ring")}
    c = torch.zeros(1, 48, 3)
    c[0, :, 0] = torch.arange(48) * 100.0  # far apart: no collision
    assert collision_residuals(c, model.radii, pairs).abs().max() == 0
    c[0, pairs[0, 1]] = c[0, pairs[0, 0]]  # two adjacent-finger spheres on top of each other
    assert collision_residuals(c, model.radii, pairs).max() == pytest.approx(
        float(model.radii[pairs[0, 0]] + model.radii[pairs[0, 1]]), abs=1e-3)


@pytest.fixture(scope="module")
def frames(model, motion):
    cam = Camera.msra()
    out = []
    for i in range(0, 200, 40):
        theta = motion[i : i + 1]
        centers, _ = model(theta)
        obs = observe(render_spheres(centers, model.radii, cam)[0], cam, generator=torch.Generator().manual_seed(i))
        out.append((theta, obs))
    return out


def test_gradcheck_float64(model, frames):
    theta, obs = frames[0]
    md = copy.deepcopy(model).double()
    cost = Cost(md, ObservationTensors.from_observation(obs, torch.float64))
    th = (theta.double() + 0.05 * torch.randn(2, 26, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    th.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: cost(t).total, (th,), eps=1e-6, atol=1e-3, rtol=1e-3)


def test_cost_terms_zero_where_they_should_be(model, frames):
    theta, obs = frames[0]
    terms = Cost(model, obs)(theta)
    # rendered from theta: the point term is only median-filter residue, the others vanish
    assert terms.silhouette.item() < 1.0 and terms.collision.item() == 0.0
    assert terms.point.item() < 0.2 * 256  # < 0.2 mm^2 per point after weighting
    shifted = theta.clone()
    shifted[0, 0] += 30.0
    t2 = Cost(model, obs)(shifted)
    assert t2.point.item() > 100 * terms.point.item() and t2.silhouette.item() > 100


def test_ground_truth_is_the_minimum(model, frames):
    """The paper's premise: E(theta*) below E at >= 95% of perturbed poses at each error level."""
    g = torch.Generator().manual_seed(0)
    for low, high in LEVELS:
        wins = []
        for theta, obs in frames:
            cost = Cost(model, obs)
            e0 = cost(theta).total
            perturbed = perturb_to_level(model, theta[0], low, high, 100, g)
            wins.append((cost(perturbed).total > e0).float().mean())
        assert torch.stack(wins).mean() >= 0.95, (low, high, wins)


def test_ground_truth_is_the_minimum_on_polygon_renders(model, motion):
    """The same premise on LibHand polygon renders with sensor noise, forearm and wristband (the mesh is not
    the sphere model).  Measured over 20 frames of subject 1: 97.7 / 98.3 / 99.3 % at the three levels
    (worst frame 79 %); on these 4 frames we require 90 % at every level."""
    from torchhand.synth import SceneConfig, render_frame

    cam = Camera.msra()
    g = torch.Generator().manual_seed(1)
    wins = {lv: [] for lv in LEVELS}
    for i in (20, 70, 120, 170):
        theta = motion[i : i + 1]
        obs = observe(render_frame(theta[0], scale=1.1, config=SceneConfig(), seed=i), cam,
                      generator=torch.Generator().manual_seed(i))
        cost = Cost(model, obs)
        e0 = cost(theta).total
        for lv in LEVELS:
            wins[lv].append((cost(perturb_to_level(model, theta[0], *lv, 100, g)).total > e0).float().mean())
    for lv, w in wins.items():
        assert torch.stack(w).mean() >= 0.90, (lv, w)
