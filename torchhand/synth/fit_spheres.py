"""Refit the 48-sphere table to the retargeted LibHand mesh (the paper fitted its spheres to its polygon model).

Run: ``python -m torchhand.synth.fit_spheres`` (writes ``configs/hand/spheres.yaml``, the rest-pose fit
``paper.yaml`` and ``fast.yaml`` use, to within 0.13 mm of the shipped file; ``--dry-run`` only reports) or
``python -m torchhand.synth.fit_spheres --views 40 --out configs/hand/spheres_visible.yaml`` (``accurate.yaml``'s table,
also fitted to visible skin, below).  Every sphere keeps its name, link and order (6 per finger, 8 on the thumb, 16 on the palm); its
offset in the link frame and its radius are optimised (Adam) over the mesh posed in two rest poses, our
open hand (theta = 0) and LibHand's bind pose (``theta0``, half curled), both in the palm frame at scale 1:

    E = mean_v w(v) d(v)^2 + lam_in * mean_i relu(r_i + sd(c_i))^2 + lam_reg * mean_i |o_i - o_i^init|^2

- d(v) = min_i (|v - c_i| - r_i): signed distance of mesh vertex v to the surface of the sphere union
  (forearm-stub vertices excluded); w = 2 where d < 0 (a sphere pokes through the skin), else 1;
- sd(c): signed distance of a centre to the skin (point-to-plane through the nearest vertex, with the
  face-area-weighted vertex normal; negative inside), so relu(r + sd) keeps each sphere inside the mesh;
- lam_col * mean relu(r_i + r_j - |c_i - c_j|)^2 over adjacent-finger pairs in both rest poses, so the
  tracker's collision term (Eq. 4) is zero at rest;
- a weak pull to the initial offsets keeps spheres spread along their links, and every radius stays within
  [0.6, 1.6] x its initial value (at least 3 mm), so no sphere vanishes inside its neighbours;
- ``views`` (0 unless asked for): + lam_vis * mean over rendered views of mean_p d(p)^2, the points a depth camera
  sees of the mesh in random articulations (``sample_poses``, its own seed), palm toward or away from the
  camera, drawn as the tracker samples pixels.  This is the tracker's own point term (Eq. 2) at the true
  pose: the rest-pose vertex fit left the thumb and the palm ~3 mm off the visible skin in articulated
  poses (the skinned mesh bends where rigid sphere chains cannot), and the tracker settled ~5 mm from the
  truth to explain them (``eval msra14 --protocol one-frame``'s error started at the truth measures it).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from ..config import source_config_dir
from ..model.hand import HandModel, SphereTable
from ..model.layout import ADJACENT_FINGERS, NUM_DOF
from .mesh import LibHandMesh


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # area-weighted
    out = np.zeros_like(V)
    for k in range(3):
        np.add.at(out, F[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def union_distance(points: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Signed distance of points (P, 3) to the surface of the union of spheres (S, 3), (S,): (P,)."""
    return (torch.cdist(points, centers) - radii).min(1).values


def rest_poses(mesh: LibHandMesh) -> torch.Tensor:
    """(2, 26): open hand (theta = 0) and LibHand's bind pose, both without global pose."""
    th = torch.zeros(2, NUM_DOF, dtype=torch.float64)
    th[1, 6:] = torch.as_tensor(mesh.retarget.theta0[6:])
    return th


def articulated_poses(model: HandModel, n: int, seed: int = 1) -> torch.Tensor:
    """(n, 26) random articulations (``sample_poses``, seeded, no global pose): where the skinned mesh
    and the rigid sphere chains part ways (the thumb's base, the palm's flexing), which rest poses miss."""
    from .motion import sample_poses

    th = sample_poses(model, n, torch.Generator().manual_seed(seed)).double()
    th[:, :6] = 0
    return th


def visible_points(mesh: LibHandMesh, theta: torch.Tensor, R: np.ndarray, n: int, rng: np.random.Generator,
                   distance_mm: float = 350.0) -> np.ndarray:
    """What a depth camera sees of the mesh articulated by ``theta`` (26,) (global part ignored) and turned
    by R (3, 3) palm frame -> camera, ``distance_mm`` away: up to ``n`` back-projected pixels, drawn
    uniformly as the tracker samples them, in the palm frame (scale 1), forearm-stub pixels dropped.
    -> (K, 3)."""
    from scipy.spatial import cKDTree

    from .render import backproject, render_depth

    V = mesh._skin_local(theta[None]).double()[0].numpy()
    t = np.array([0.0, 0.0, distance_mm])
    depth = render_depth(V @ R.T + t, mesh.closed_faces)
    P = backproject(depth)[depth > 0]
    P = rng.permutation(P)[: 4 * n]
    local = (P - t) @ R
    _, nearest = cKDTree(V).query(local)
    return local[~mesh.stub[nearest]][:n]


def view_rotations(n: int, rng: np.random.Generator, std: float = 0.35) -> np.ndarray:
    """(n, 3, 3) palm frame -> camera: palm toward the camera (even k) or away from it (odd k), turned by
    N(0, std) rad about each axis."""
    from scipy.spatial.transform import Rotation

    flip = Rotation.from_euler("y", np.pi)
    out = []
    for k in range(n):
        r = Rotation.from_rotvec(rng.normal(0.0, std, 3))
        out.append((r * flip if k % 2 else r).as_matrix())
    return np.stack(out) if out else np.zeros((0, 3, 3))


def sphere_centers(model: HandModel, theta: torch.Tensor, link: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    link_R, link_t, _ = model.local_kinematics(theta)
    return link_t[:, link] + (link_R[:, link] @ offset[:, :, None])[..., 0]


def initial_table(model: HandModel) -> SphereTable:
    """The calibrate.py default table (spheres along the skeleton, anatomical radii) for ``model``'s skeleton,
    so that a refit starts from the same place whatever ``configs/hand/spheres.yaml`` holds now."""
    from ..model.spheres import default_sphere_table
    from ..model.urdf import SkeletonParams

    bones = -model.bone_offsets[..., 1].double().numpy()  # (5, 3) lengths along -y
    params = SkeletonParams(base=model.base_t.double().numpy(), mcp=model.mcp_offsets.double().numpy(),
                            rest=model.base_R.double().numpy(), bones=bones, limits=model.limits.double().numpy())
    return default_sphere_table(params)


def adjacent_pairs(names: list[str]) -> torch.Tensor:
    """(P, 2) sphere index pairs on adjacent fingers (the paper's collision term, Eq. 4)."""
    owner = [n.split("_")[0] for n in names]
    adj = {frozenset(p) for p in ADJACENT_FINGERS}
    return torch.tensor([(i, j) for i in range(len(names)) for j in range(i + 1, len(names))
                         if frozenset((owner[i], owner[j])) in adj], dtype=torch.long)


def collision_depth(centers: torch.Tensor, radii: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """(P,) overlap r_i + r_j - |c_i - c_j|, clipped at 0."""
    d = (centers[pairs[:, 0]] - centers[pairs[:, 1]]).norm(dim=-1)
    return torch.relu(radii[pairs[:, 0]] + radii[pairs[:, 1]] - d)


def fit(model: HandModel | None = None, iters: int = 600, lam_in: float = 1.0, lam_reg: float = 0.002,
        lam_col: float = 1.0, verbose: bool = True, views: int = 0, lam_vis: float = 1.0, view_points: int = 400):
    """Returns (fitted SphereTable, before, after): per rest pose (mean, 95th percentile |vertex to union
    surface|, max adjacent-finger overlap) mm, then (the views' visible-point RMS, nan without views)."""
    torch.manual_seed(0)
    model = model or HandModel()
    m64 = HandModel(model.urdf_path, model.spheres_path).double()
    mesh = LibHandMesh.load(m64)
    table = initial_table(m64)
    thetas = rest_poses(mesh)
    keep = ~mesh.stub
    poses = []
    for th in thetas:
        V = mesh._skin(mesh.bone_transforms(th[None], local=True)).double()[0].numpy()
        N = vertex_normals(V, mesh.closed_faces)
        poses.append((torch.as_tensor(V[keep]), torch.as_tensor(N[keep])))
    rng = np.random.default_rng(0)
    view_th = articulated_poses(m64, views, seed=3) if views else torch.zeros(0, NUM_DOF, dtype=torch.float64)
    view_pts = [torch.as_tensor(visible_points(mesh, th, R, view_points, rng))
                for th, R in zip(view_th, view_rotations(views, rng))]
    link = torch.as_tensor(table.link, dtype=torch.long)
    off0 = torch.as_tensor(table.offset, dtype=torch.float64)
    offset = off0.clone().requires_grad_(True)
    log_r = torch.as_tensor(np.log(table.radius), dtype=torch.float64).clone().requires_grad_(True)

    pairs = adjacent_pairs(table.names)

    def evaluate(offset, radii):
        stats = []
        with torch.no_grad():
            for th, (V, _) in zip(thetas, poses):
                c = sphere_centers(m64, th[None], link, offset)[0]
                d = union_distance(V, c, radii).abs().numpy()
                col = float(collision_depth(c, radii, pairs).max())
                stats.append((float(d.mean()), float(np.percentile(d, 95)), col))
            vis = [union_distance(P, sphere_centers(m64, th[None], link, offset)[0], radii) ** 2
                   for th, P in zip(view_th, view_pts)]
            stats.append(float(torch.cat(vis).mean().sqrt()) if vis else float("nan"))
        return stats

    before = evaluate(off0, torch.as_tensor(table.radius))
    r0 = torch.as_tensor(table.radius, dtype=torch.float64)
    r_lo, r_hi = (r0 * 0.6).clamp_min(3.0).log(), (r0 * 1.6).log()  # no sphere vanishes or swallows a part
    opt = torch.optim.Adam([offset, log_r], lr=0.1)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for it in range(iters):
        opt.zero_grad()
        r = log_r.exp()
        loss = lam_reg * ((offset - off0) ** 2).sum(1).mean()
        for p, (th, (V, N)) in enumerate(zip(thetas, poses)):
            c = sphere_centers(m64, th[None], link, offset)[0]
            if p < 2:  # neither rest pose may pay the collision term (adjacent fingers touch in the bind pose)
                loss = loss + lam_col * (collision_depth(c, r, pairs) ** 2).mean()
            d = union_distance(V, c, r)
            w = torch.where(d < 0, 2.0, 1.0)
            loss = loss + (w * d ** 2).mean()
            nn = torch.cdist(c.detach(), V).argmin(1)
            sd = ((c - V[nn]) * N[nn]).sum(1)
            loss = loss + lam_in * (torch.relu(r + sd) ** 2).mean()
        for th, P in zip(view_th, view_pts):  # what the tracker's point term sees (Eq. 2)
            c = sphere_centers(m64, th[None], link, offset)[0]
            loss = loss + lam_vis / len(view_pts) * (union_distance(P, c, r) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            log_r.copy_(torch.maximum(torch.minimum(log_r, r_hi), r_lo))
        if verbose and it % 100 == 0:
            print(f"iter {it:4d} loss {loss.item():.3f}")
    radii = log_r.detach().exp()
    after = evaluate(offset.detach(), radii)
    fitted = SphereTable(link=table.link, offset=offset.detach().numpy(), radius=radii.numpy(), names=table.names)
    return fitted, before, after


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="report only, do not write configs/hand/spheres.yaml")
    ap.add_argument("--iters", type=int, default=600)
    ap.add_argument("--views", type=int, default=0,
                    help="rendered views whose visible points are fitted too (spheres_visible.yaml: 40)")
    ap.add_argument("--lam-vis", type=float, default=1.0)
    ap.add_argument("--out", default=None, help="output YAML (default configs/hand/spheres.yaml)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    fitted, before, after = fit(iters=args.iters, views=args.views, lam_vis=args.lam_vis)
    names = ("open hand (theta = 0)", "LibHand bind pose (theta0)")
    lines = []
    for n, b, a in zip(names, before, after):
        lines.append(f"{n}: mean {b[0]:.2f} -> {a[0]:.2f} mm, 95th percentile {b[1]:.2f} -> {a[1]:.2f} mm, "
                     f"max adjacent-finger overlap {b[2]:.2f} -> {a[2]:.2f} mm")
    if args.views:
        lines.append(f"visible points of the {args.views} views: RMS {before[-1]:.2f} -> {after[-1]:.2f} mm")
    print("\n".join(lines))
    if not args.dry_run:
        header = (
            "48 spheres (paper Sec. 2: 6 per finger, 8 on the thumb, 16 on the palm), refitted to the LibHand\n"
            "polygon mesh retargeted onto configs/hand/hand.urdf by `python -m torchhand.synth.fit_spheres`\n"
            "(Adam, 600 steps, starting from the calibrate.py defaults; names, links and order unchanged):\n"
            "offsets (link frame) and radii minimise the squared distance of mesh vertices (forearm stub\n"
            "excluded) to the sphere-union surface (double weight where a sphere pokes through the skin), plus\n"
            "a penalty keeping each sphere inside the skin and one keeping adjacent fingers' spheres apart in\n"
            "both rest poses; radii within [0.6, 1.6] x their defaults.  Fitted over two rest poses, the open\n"
            f"hand (theta = 0) and LibHand's bind pose, and over the visible points of {args.views} rendered views\n"
            "of random articulations (the tracker's point term).  |vertex to union surface| before -> after:\n"
            + "\n".join(lines) + "\n"
            "offset: sphere centre in its link's frame (mm, scale 1); radius: mm at scale 1.\n"
            "The LibHand 3D Hand Model by Marin Saric is licensed under CC BY 3.0 (torchhand/assets/libhand)."
        )
        out = args.out or source_config_dir() / "hand" / "spheres.yaml"
        fitted.to_yaml(out, header=header)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
