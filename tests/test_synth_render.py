"""Synthetic depth: LibHand retargeting + skinning, the z-buffer against exact ray casting, scene and noise."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchhand.model.hand import HandModel
from torchhand.model.layout import TIP_JOINTS
from torchhand.synth.mesh import LibHandMesh, surface_distance, winding_number
from torchhand.synth.noise import NoiseConfig, apply_noise
from torchhand.synth.render import MSRA_CAMERA, rasterize
from torchhand.synth.scene import BACKGROUND, FOREARM, HAND, SceneConfig, render_frame, render_scene

SCALE = 1.1


@pytest.fixture(scope="module")
def hand():
    model = HandModel(scale=SCALE)
    return model, LibHandMesh.load(model)


def _poses(model, n, seed=0, depth=400.0):
    """theta 0 at (0, 0, depth), then n - 1 random poses within the joint limits (mild global rotation)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = model.limits[:, 0], model.limits[:, 1]
    out = []
    for i in range(n):
        th = torch.zeros(26)
        th[2] = depth
        if i:
            th[6:] = lo[6:] + (hi[6:] - lo[6:]) * torch.rand(20, generator=g)
            th[3:6] = (torch.rand(3, generator=g) - 0.5) * 1.2
        out.append(model.clamp(th))
    return out


def moller_trumbore(dirs: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Independent reference: nearest hit distance t along rays from the origin with direction dirs (R, 3)
    (z component 1, so t is the depth); inf where the ray misses every triangle."""
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    s = -v0  # ray origin 0
    q = np.cross(s, e1)
    out = np.full(len(dirs), np.inf)
    for i, d in enumerate(dirs):
        p = np.cross(d, e2)
        det = (e1 * p).sum(1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = (s * p).sum(1) * inv
        v = (q @ d) * inv
        t = (e2 * q).sum(1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
        if hit.any():
            out[i] = t[hit].min()
    return out


def test_retarget_joints_and_inside(hand):
    model, mesh = hand
    for th in _poses(model, 3, seed=1):
        V = mesh.pose(th).double().numpy()
        J = model.joints(th[None])[0].double().numpy()
        err = np.linalg.norm(mesh.pose_joints(th).numpy() - J, axis=1)
        assert err.max() < 1.0 and err.mean() < 0.2  # mesh skeleton on ours (palm affine residual at the wrist)
        w = winding_number(J, V, mesh.closed_faces)
        inner = [i for i in range(21) if i not in TIP_JOINTS]
        assert (w[inner] > 0.5).all(), w
        tips = surface_distance(J[list(TIP_JOINTS)], V, mesh.closed_faces)
        assert (tips < 2.0).all(), tips


def test_pose_batched_matches_single(hand):
    model, mesh = hand
    ths = torch.stack(_poses(model, 3, seed=2))
    batched = mesh.pose(ths)
    assert batched.shape == (3, mesh.num_vertices, 3)
    for i in range(3):
        assert torch.allclose(batched[i], mesh.pose(ths[i]), atol=1e-3)
    # the global scale scales the hand about the wrist
    d1 = mesh.pose(ths[0], 1.0) - ths[0, :3]
    d2 = mesh.pose(ths[0], 0.9) - ths[0, :3]
    assert torch.allclose(d2, 0.9 * d1, atol=1e-3)


def test_zbuffer_matches_exact_ray_intersection(hand):
    model, mesh = hand
    th = _poses(model, 2, seed=3, depth=350.0)[1]
    V = mesh.pose(th).double().numpy()
    cam = {"fx": 120.71, "fy": 120.71, "cx": 80.0, "cy": 60.0, "width": 160, "height": 120}
    depth, face = rasterize(V, mesh.closed_faces, cam)
    assert (depth > 0).sum() > 500
    rng = np.random.default_rng(0)
    fg = np.flatnonzero(depth.ravel() > 0)
    # near the silhouette: pixels whose 4-neighbourhood mixes hit and miss
    m = depth > 0
    edge = m ^ (np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1))
    picks = np.concatenate([rng.choice(fg, 100, replace=False), rng.choice(np.flatnonzero(edge), 60, replace=False),
                            rng.choice(depth.size, 40, replace=False)])
    v, u = np.divmod(picks, cam["width"])
    dirs = np.stack([(u - cam["cx"]) / cam["fx"], (v - cam["cy"]) / cam["fy"], np.ones(len(u))], 1)
    ref = moller_trumbore(dirs, V, mesh.closed_faces)
    got = depth.ravel()[picks].astype(np.float64)
    hit = np.isfinite(ref)
    assert ((got > 0) == hit).all()
    assert np.abs(got[hit] - ref[hit]).max() < 0.5
    assert hit.sum() > 150
    # back-face culling keeps the silhouette; depths differ only where the skinned surface self-intersects
    # (a random pose within the limits can press fingers into each other)
    culled = rasterize(V, mesh.closed_faces, cam, cull_backfaces=True)[0]
    assert np.array_equal(culled > 0, depth > 0) and (culled != depth).mean() < 0.002


def test_visible_fingertips_inside_silhouette(hand):
    model, mesh = hand
    cfg = SceneConfig.clean(wristband=False, forearm=False)
    seen = 0
    for th in _poses(model, 4, seed=4):
        depth = render_frame(th, SCALE, config=cfg, mesh=mesh)
        J = model.joints(th[None])[0].numpy()
        for j in TIP_JOINTS:
            x, y, z = J[j]
            u = int(round(MSRA_CAMERA["fx"] * x / z + MSRA_CAMERA["cx"]))
            v = int(round(MSRA_CAMERA["fy"] * y / z + MSRA_CAMERA["cy"]))
            win = depth[v - 1:v + 2, u - 1:u + 2]
            if (win > 0).any() and win[win > 0].max() < z - 10.0:
                continue  # something at least 10 mm nearer covers the tip: not visible
            assert (win > 0).any(), f"visible tip {j} at ({u}, {v}) outside the silhouette"
            seen += 1
    assert seen >= 12


def test_scene_wristband_and_forearm(hand):
    import cv2

    model, mesh = hand
    th = _poses(model, 1)[0]
    fr = render_scene(th, SCALE, config=SceneConfig.clean(background=True, background_depth=650.0), mesh=mesh)
    assert (fr.labels == HAND).sum() > 2000 and (fr.labels == FOREARM).sum() > 1000
    assert (fr.labels == BACKGROUND).sum() > 0.5 * fr.labels.size
    # the band leaves no depth between hand and forearm: they are separate connected components
    fg = ((fr.labels == HAND) | (fr.labels == FOREARM)).astype(np.uint8)
    _, comp = cv2.connectedComponents(fg, connectivity=8)
    assert set(np.unique(comp[fr.labels == HAND])).isdisjoint(np.unique(comp[fr.labels == FOREARM]))
    assert np.allclose(fr.clean[fr.labels == BACKGROUND], 650.0, atol=0.5 * 650 / 240)  # plane at z = 650
    # no forearm, no band: only the hand (with its short stub)
    only = render_scene(th, SCALE, config=SceneConfig.clean(forearm=False, wristband=False), mesh=mesh)
    assert set(np.unique(only.labels)) == {0, HAND}


def test_seeded_noise_is_deterministic(hand):
    model, mesh = hand
    th = _poses(model, 2, seed=5)[1]
    cfg = SceneConfig(background=True)
    a = render_frame(th, SCALE, config=cfg, seed=7, mesh=mesh)
    b = render_frame(th, SCALE, config=cfg, seed=7, mesh=mesh)
    c = render_frame(th, SCALE, config=cfg, seed=8, mesh=mesh)
    assert a.dtype == np.float32 and a.shape == (240, 320)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert np.array_equal(render_frame(th, SCALE, config=cfg, seed=g1, mesh=mesh),
                          render_frame(th, SCALE, config=cfg, seed=g2, mesh=mesh))


def test_noise_switches_off_exactly(hand):
    model, mesh = hand
    th = _poses(model, 2, seed=6)[1]
    clean = render_scene(th, SCALE, config=SceneConfig(background=True), seed=1, mesh=mesh).clean
    off = render_frame(th, SCALE, config=SceneConfig.clean(background=True), seed=1, mesh=mesh)
    assert np.array_equal(off, clean)
    switches = NoiseConfig(depth_noise=False, quantize=False, edge_dropout=False, flying_pixels=False)
    assert np.array_equal(apply_noise(clean, switches, seed=2), clean)
    noisy = render_frame(th, SCALE, config=SceneConfig(background=True), seed=1, mesh=mesh)
    assert not np.array_equal(noisy, clean)
    assert np.array_equal(noisy[noisy > 0], np.round(noisy[noisy > 0]))  # 1 mm quantisation


def test_noise_effects():
    D = np.zeros((60, 80), dtype=np.float32)
    D[:, :] = 600.0
    D[20:40, 20:50] = 400.0
    only_noise = NoiseConfig(quantize=False, edge_dropout=False, flying_pixels=False)
    n = apply_noise(D, only_noise, seed=0) - D
    cfg = NoiseConfig()
    assert np.std(n[D == 600]) == pytest.approx(cfg.sigma_a + cfg.sigma_b * 600**2, rel=0.1)
    assert np.std(n[25:35, 25:45]) == pytest.approx(cfg.sigma_a + cfg.sigma_b * 400**2, rel=0.25)
    drop = apply_noise(D, NoiseConfig(depth_noise=False, quantize=False, flying_pixels=False, edge_dropout_prob=1.0), seed=0)
    assert (drop[20, 25:45] == 0).all() and (drop[19, 25:45] == 0).all()  # both sides of the jump
    assert (drop[30, 30] == 400) and (drop[5, 5] == 600)  # away from edges untouched
    fly = apply_noise(D, NoiseConfig(depth_noise=False, quantize=False, edge_dropout=False, flying_prob=1.0), seed=0)
    e = fly[20, 25:45]
    assert ((e > 400) & (e < 600)).all()  # mixtures of foreground and background


def test_any_camera_object(hand):
    model, mesh = hand
    th = _poses(model, 1)[0]
    cam = SimpleNamespace(fx=120.71, fy=120.71, cx=80.0, cy=60.0, width=160, height=120)
    small = render_frame(th, SCALE, camera=cam, config=SceneConfig.clean(), mesh=mesh)
    big = render_frame(th, SCALE, config=SceneConfig.clean(), mesh=mesh)
    assert small.shape == (120, 160)
    # half the focal length and principal point: pixel (u, v) casts the same ray as (2u, 2v) at MSRA intrinsics
    same = np.abs(small - big[::2, ::2]) < 1e-3
    assert same.mean() > 0.999 and (small > 0).sum() > 500


@pytest.mark.parametrize("table", ["spheres.yaml", "spheres_visible.yaml"])
def test_sphere_table_fits_the_mesh(hand, table):
    """Both tables in configs/hand/ were refitted to this mesh (python -m torchhand.synth.fit_spheres; the
    visible-skin one with --views 40) and keep the rest-pose fit and the open hand collision-free."""
    from torchhand.synth.fit_spheres import adjacent_pairs, collision_depth, union_distance
    from torchhand.tracker import sphere_table_path

    _, mesh = hand
    model = HandModel(spheres=sphere_table_path(table), scale=SCALE)
    th = torch.zeros(1, 26)
    link_R, link_t, _ = model.local_kinematics(th)
    c = link_t[0, model.sphere_link] + (link_R[0, model.sphere_link] @ model.sphere_offset[:, :, None])[..., 0]
    V = mesh.pose(th[0], 1.0)[torch.as_tensor(~mesh.stub)]
    d = union_distance(V, c, model.radii_unit).abs().numpy()
    assert d.mean() < 1.5 and np.percentile(d, 95) < 4.5
    assert collision_depth(c, model.radii_unit, adjacent_pairs(model.sphere_names)).max() < 0.1


def test_visible_sphere_table_fits_what_the_camera_sees(hand):
    """configs/hand/spheres_visible.yaml (fit_spheres with rendered views) explains the visible skin of the
    subject-1 motion better than the rest-pose fit: the tracker's point term at the true pose.  Measured on
    20 poses, 400 points each: RMS 2.25 -> 1.76 mm, so a 0.3 mm margin."""
    from torchhand.model.hand import euler_xyz_to_matrix
    from torchhand.synth.fit_spheres import sphere_centers, union_distance, visible_points
    from torchhand.synth.motion import subject1_motion
    from torchhand.tracker import sphere_table_path

    _, mesh = hand
    poses = torch.as_tensor(subject1_motion()[:200:10], dtype=torch.float64)
    rms = {}
    for name in ("spheres.yaml", "spheres_visible.yaml"):
        m = HandModel(spheres=sphere_table_path(name)).double()
        rng = np.random.default_rng(5)
        d = []
        for th in poses:
            P = torch.as_tensor(visible_points(mesh, th, euler_xyz_to_matrix(th[None, 3:6])[0].numpy(), 400, rng))
            d.append(union_distance(P, sphere_centers(m, th[None], m.sphere_link, m.sphere_offset)[0], m.radii_unit))
        rms[name] = float(torch.cat(d).pow(2).mean().sqrt())
    assert rms["spheres_visible.yaml"] < rms["spheres.yaml"] - 0.3, rms
    with pytest.raises(FileNotFoundError, match="sphere table"):
        sphere_table_path("no_such_table.yaml")
