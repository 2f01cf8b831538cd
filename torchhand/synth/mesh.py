"""The LibHand polygon hand mesh, skinned onto our 26-DOF model (linear blend skinning).

The LibHand 3D Hand Model by Marin Šarić is licensed under CC BY 3.0 (see
``torchhand/assets/libhand/README.md`` for the attribution and the changes made).

``mesh = LibHandMesh.load()`` retargets the mesh to the current hand model (``retarget.py``);
``mesh.pose(theta, scale)`` returns the posed vertices in the camera frame (mm):

    v' = sum_k w_k M_k(theta) [v; 1],   M_k = link_world(theta) @ A_k,
    link_world(theta) = [s Rg R_link | t + s Rg t_link]  (our forward kinematics, s = global scale).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from ..model.hand import HandModel, euler_xyz_to_matrix
from ..model.layout import FINGERS, JOINT_NAMES, NUM_DOF
from .asset import ASSET_FILE
from .retarget import Retarget, build_retarget, finger_bone, libhand_joints


def load_asset(path: str | Path = ASSET_FILE) -> dict:
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


class LibHandMesh:
    """LibHand mesh bound to a :class:`HandModel`.

    Attributes (numpy unless noted):
        faces: (F, 3) int64 skin triangles, counter-clockwise seen from outside (open at the forearm cut).
        closed_faces: (F + 413, 3) skin plus LibHand's cap over the forearm cut (a closed surface).
        stub: (V,) bool, vertices of the forearm stub (dominant bone ``carpals``).
        rest_vertices: (V, 3) the vertices in our palm frame at scale 1 (LibHand's bind pose, retargeted).
        retarget: the :class:`Retarget` (theta0, per-bone offsets, fit residuals).
    """

    def __init__(self, asset: dict, model: HandModel, retarget: Retarget | None = None):
        self.asset = asset
        self.model = model
        self.retarget = retarget or build_retarget(model, asset)
        self.bone_names = [str(n) for n in asset["bone_names"]]
        V = asset["vertices"].astype(np.float64)
        self.num_vertices = len(V)
        self.faces = asset["faces"].astype(np.int64)
        self.closed_faces = np.concatenate([self.faces, asset["cap_faces"].astype(np.int64)])
        bi, bw = asset["bone_indices"].astype(np.int64), asset["bone_weights"].astype(np.float64)
        self.dominant_bone = bi[:, 0]
        self.stub = self.dominant_bone == self.bone_names.index("carpals")
        dense = np.zeros((len(V), len(self.bone_names)))
        np.add.at(dense, (np.repeat(np.arange(len(V)), bi.shape[1]), bi.ravel()), bw.ravel())
        used = np.flatnonzero(dense.any(0))  # bones that carry weight (drops the root)
        self._bones = used
        self._weights = torch.as_tensor(dense[:, used], dtype=torch.float32)  # (V, B)
        self._vh = torch.as_tensor(np.concatenate([V, np.ones((len(V), 1))], 1), dtype=torch.float32)  # (V, 4)
        self._links = torch.as_tensor(self.retarget.bone_link[used], dtype=torch.long)  # (B,)
        self._offsets = torch.as_tensor(self.retarget.offsets[used], dtype=torch.float64)  # (B, 3, 4)
        with torch.no_grad():
            self.rest_vertices = self._skin_local(torch.as_tensor(self.retarget.theta0[None])).double()[0].numpy()

    # --- construction ----------------------------------------------------------------------------
    @classmethod
    def load(cls, model: HandModel | None = None, path: str | Path | None = None) -> "LibHandMesh":
        """The shipped mesh retargeted to ``model`` (default: ``HandModel()`` from configs/hand)."""
        if model is None and path is None:
            return _default_mesh()
        return cls(load_asset(path or ASSET_FILE), model or HandModel())

    # --- skinning --------------------------------------------------------------------------------
    def bone_transforms(self, theta: torch.Tensor, scale: float = 1.0, local: bool = False,
                        shape: "HandShape | None" = None) -> torch.Tensor:
        """theta (N, 26) -> M (N, B, 3, 4), LibHand model coordinates -> camera frame (mm); with
        ``local=True`` the unit-hand palm frame (no global pose, scale 1).  ``shape``: a
        :class:`~torchhand.synth.shape.HandShape` (bone lengths and thickness, see ``shape.py``)."""
        from .shape import shaped_model

        theta = theta.to(torch.float64)
        shaped = shape is not None and not shape.is_identity
        model = shaped_model(self.model, shape) if shaped else self.model
        link_R, link_t, _ = model.local_kinematics(theta.to(self.model.limits.dtype))
        link_R, link_t = link_R.double()[:, self._links], link_t.double()[:, self._links]  # (N, B, 3, 3), (N, B, 3)
        if not local:
            Rg = euler_xyz_to_matrix(theta[:, 3:6]) * scale  # (N, 3, 3)
            link_t = theta[:, None, :3] + (Rg[:, None] @ link_t[..., None])[..., 0]
            link_R = Rg[:, None] @ link_R
        L, off_t = self._offsets[..., :3], self._offsets[..., 3:]
        if shaped:  # stretch / thicken each bone in its link frame, between the link and its bind offset
            S = shape.link_maps(self.model)[self._links]  # (B, 3, 3)
            L, off_t = S @ L, S @ off_t
        R = link_R @ L
        t = (link_R @ off_t)[..., 0] + link_t
        return torch.cat([R, t[..., None]], -1)

    def _skin(self, M: torch.Tensor) -> torch.Tensor:
        """Blend the bone matrices per vertex (one GEMM, W (V, B) @ M (B, 12)), then apply. -> (N, V, 3)"""
        n, b = M.shape[:2]
        blended = (self._weights @ M.to(torch.float32).reshape(n, b, 12)).reshape(n, -1, 3, 4)  # (N, V, 3, 4)
        v = self._vh[:, :3]
        return (blended[..., :3] * v[None, :, None, :]).sum(-1) + blended[..., 3]

    def _skin_local(self, theta: torch.Tensor) -> torch.Tensor:
        return self._skin(self.bone_transforms(theta, local=True))

    def pose(self, theta, scale: float | None = None, shape=None) -> torch.Tensor:
        """Posed vertices, mm, camera frame.  theta (26,) -> (V, 3); (N, 26) -> (N, V, 3).  float32.

        ``scale`` defaults to the model's global scale; ``shape``: an optional HandShape."""
        theta = torch.as_tensor(theta)
        single = theta.ndim == 1
        th = theta.reshape(-1, NUM_DOF)
        s = self.model.scale if scale is None else float(scale)
        with torch.no_grad():
            v = self._skin(self.bone_transforms(th, s, shape=shape))
        return v[0] if single else v

    def shaped_rest_vertices(self, shape=None) -> np.ndarray:
        """(V, 3) the bind pose in the unit-hand palm frame with ``shape`` applied (cached per shape)."""
        if shape is None or shape.is_identity:
            return self.rest_vertices
        cache = self.__dict__.setdefault("_rest_cache", {})
        if shape not in cache:
            with torch.no_grad():
                M = self.bone_transforms(torch.as_tensor(self.retarget.theta0[None]), local=True, shape=shape)
                cache[shape] = self._skin(M).double()[0].numpy()
        return cache[shape]

    def pose_joints(self, theta, scale: float | None = None, shape=None) -> torch.Tensor:
        """LibHand's own joints carried by the skinning transforms, (N, 21, 3) or (21, 3), our order.

        Each joint is moved by the bone it is the head of (wrist: metacarpals; tips: the distal bone),
        so comparing them to ``model.joints(theta)`` checks the retargeting."""
        theta = torch.as_tensor(theta)
        single = theta.ndim == 1
        th = theta.reshape(-1, NUM_DOF)
        s = self.model.scale if scale is None else float(scale)
        mm = float(self.asset["mm_per_unit"])
        J = torch.as_tensor(libhand_joints(self.asset) / mm)  # BU
        owner = [self.bone_names.index("metacarpals")]
        for finger in FINGERS:
            b = [self.bone_names.index(finger_bone(finger, k)) for k in range(3)]
            owner += [b[0], b[1], b[2], b[2]]
        col = {int(b): i for i, b in enumerate(self._bones)}
        with torch.no_grad():
            M = self.bone_transforms(th, s, shape=shape)[:, [col[b] for b in owner]]  # (N, 21, 3, 4)
            out = (M[..., :3] @ J[None, :, :, None])[..., 0] + M[..., 3]
        return (out[0] if single else out).float()


@functools.lru_cache(maxsize=1)
def _default_mesh() -> LibHandMesh:
    return LibHandMesh(load_asset(ASSET_FILE), HandModel())


__all__ = ["LibHandMesh", "load_asset", "JOINT_NAMES"]


# --- geometry helpers (numpy, float64) ----------------------------------------------------------------
def winding_number(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Generalised winding number of a triangle surface at each point (Jacobson et al. 2013): ~1 inside a
    closed, outward-oriented surface, ~0 outside.  points (P, 3), vertices (V, 3), faces (F, 3) -> (P,)."""
    P = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    out = np.zeros(len(P))
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        a = V[f[:, 0]][None] - P[:, None]
        b = V[f[:, 1]][None] - P[:, None]
        c = V[f[:, 2]][None] - P[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", a, c) * lb \
            + np.einsum("pfi,pfi->pf", b, c) * la
        out += 2.0 * np.arctan2(det, den).sum(1)
    return out / (4.0 * np.pi)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points to p on triangles (a, b, c), all (..., 3) broadcastable (Ericson, RTCD 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        res = a + ab * v[..., None] + ac * w[..., None]  # interior
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    res = np.where(edge_bc[..., None], b + (c - b) * t_bc[..., None], res)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    res = np.where(edge_ac[..., None], a + ac * t_ac[..., None], res)
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    res = np.where(edge_ab[..., None], a + ab * t_ab[..., None], res)
    res = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, res)
    res = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, res)
    res = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, res)
    return res


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Exact unsigned distance from each point (P, 3) to a triangle surface. -> (P,)"""
    P = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    best = np.full(len(P), np.inf)
    for s in range(0, len(faces), chunk):
        f = faces[s:s + chunk]
        q = closest_point_on_triangles(P[:, None], V[f[:, 0]][None], V[f[:, 1]][None], V[f[:, 2]][None])
        best = np.minimum(best, np.linalg.norm(q - P[:, None], axis=-1).min(1))
    return best
