"""The 26-DOF, 48-sphere hand model: kinematic tree from the URDF, batched forward kinematics.

``HandModel(theta) -> (centers, joints)`` is the fast path: the five fingers are evaluated in
parallel with elementwise rotation algebra (no per-finger Python loop).  ``HandModel.forward_reference``
runs pytorch-kinematics' own FK on the same URDF; a test holds the two together.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytorch_kinematics as pk
import torch
import yaml
from torch import nn

from ..config import config_path
from .layout import DOF_NAMES, FINGERS, LINK_NAMES, NUM_DOF, NUM_JOINTS, NUM_SPHERES

def _skew(axis: torch.Tensor) -> torch.Tensor:
    """(..., 3) unit axes -> (..., 3, 3) cross-product matrices."""
    x, y, z = axis.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*axis.shape[:-1], 3, 3)


def euler_xyz_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Intrinsic X-Y-Z Euler angles (the URDF's rx, ry, rz chain): R = Rx(a) Ry(b) Rz(c).

    angles: (N, 3) -> (N, 3, 3).  Written elementwise so that torch.compile fuses it.
    """
    a, b, c = angles.unbind(-1)
    ca, sa, cb, sb, cc, sc = a.cos(), a.sin(), b.cos(), b.sin(), c.cos(), c.sin()
    r = [
        cb * cc, -cb * sc, sb,
        ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
        sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb,
    ]
    return torch.stack(r, dim=-1).reshape(*angles.shape[:-1], 3, 3)


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3x3 products with the matrix indices leading: a, b (3, 3, ...) -> a @ b (3, 3, ...).

    Written as a broadcast multiply and a 3-term sum, which torch.compile unrolls into pointwise code,
    and with the batch dimensions *trailing*, so that the particles are the innermost, vectorised
    dimension of every fused loop (with (N, ..., 3, 3) the generated loops run 3-wide masked vectors
    and re-evaluate sin/cos per matrix entry)."""
    return (a[:, :, None] * b[None]).sum(1)


def _mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """a (3, 3, ...) times v (3, ...) -> (3, ...), like ``_mm``."""
    return (a * v[None]).sum(1)


class LinkConstants(NamedTuple):
    """Buffers of the per-link FK (``local_kinematics``): base_R (5, 3, 3), base_t (5, 3), axis_K / axis_K2
    (5, 4, 3, 3) cross-product matrices of the finger joint axes and their squares, bone_offsets (5, 3, 3),
    mcp_offsets (5, 3)."""

    base_R: torch.Tensor
    base_t: torch.Tensor
    axis_K: torch.Tensor
    axis_K2: torch.Tensor
    bone_offsets: torch.Tensor
    mcp_offsets: torch.Tensor


class FKConstants(NamedTuple):
    """Constants of the fast camera-frame FK (``fk_channels``), derived from the model's buffers by
    ``fast_fk_constants``.  Outputs are the 48 sphere centres then the 21 joints (69 points); "part" 0-4
    is a finger, 5 the palm.

    base (4, 4, 6, 1): each part's base frame, homogeneous, matrix indices leading (the palm's is I);
    base_K, base_K2 (4, 4, 6, 1): the base frame times the cross-product matrix of the finger's abduction
    axis and times its square, zero-padded to 4 x 4 (the palm's are zero: it does not abduct), so that the
    abducted frame base @ R_abd is base + sin(abd) base_K + (1 - cos(abd)) base_K2 by Rodrigues;
    part (69,) long: the part carrying each point;
    P, Q (3 links, 4, 69, 1), C (4, 69, 1), homogeneous (the fourth coordinate's row is 0 in P and Q, 1 in
    C): in the abducted finger frame a point is C + sum_i cos(phi_i) P_i + sin(phi_i) Q_i, phi = (flex,
    flex + pip, flex + pip + dip) (flexion, pip and dip turn about one axis), P_i = v_i - e (e . v_i),
    Q_i = e x v_i, C = sum_i e (e . v_i) by Rodrigues, v_i the bone (i < link) or the point's offset
    (i = link) in link i; palm points: C = offset, P = Q = 0.
    rot_bases (3 axes, 3, 3, 4, 1), t_column (1, 4, 1), rot_angles (9,) long: fixed
    matrices and indices of ``fk_channels`` (``_rotation_bases``; the pose parameters of the three global
    rotations, then of each part's abduction, the palm taking finger 0's), here so that the compiled
    optimizer packs them with the rest instead of taking each as one more input of every ICP step.
    phi_sum (3 links, 3 joints, 1, 1): phi_l = sum_i phi_sum[l, i] (flex, pip, dip)_i, lower-triangular
    ones; flex_part (69,) long: the finger whose cos/sin each point reads (``part``, the palm's 5 -> 0: its
    P and Q are zero, so any finite angle does).
    """

    base: torch.Tensor
    base_K: torch.Tensor
    base_K2: torch.Tensor
    part: torch.Tensor
    P: torch.Tensor
    Q: torch.Tensor
    C: torch.Tensor
    rot_bases: torch.Tensor
    t_column: torch.Tensor
    rot_angles: torch.Tensor
    phi_sum: torch.Tensor
    flex_part: torch.Tensor


def fast_fk_constants(links: LinkConstants, sphere_link: torch.Tensor, sphere_offset: torch.Tensor) -> FKConstants:
    """Derive ``FKConstants`` (in the buffers' dtype) from the per-link buffers and the sphere table."""
    dt = links.base_R.dtype
    K = links.axis_K
    axes = torch.stack([K[..., 2, 1], K[..., 0, 2], K[..., 1, 0]], -1)  # (5, 4, 3) unit joint axes
    e = axes[:, 1]  # flexion axis per finger
    if not torch.compiler.is_compiling() and (axes[:, 2:] - e[:, None]).abs().max() > 1e-6:
        raise ValueError("the fast FK path assumes the pip and dip axes equal the mcp flexion axis")
    # the 69 points: spheres on links (palm = link 0, finger f link l = 1 + 3f + l), then joints
    link = sphere_link.clone()
    f_sph = torch.where(link > 0, (link - 1) // 3, 5)
    l_sph = torch.where(link > 0, (link - 1) % 3, -1)
    f_j = torch.arange(5).repeat_interleave(4)
    l_j = torch.tensor([0, 1, 2, 2]).repeat(5)  # mcp on the proximal link, pip/dip at link origins, tip
    zero = torch.zeros(5, 3, dtype=dt)
    o_j = torch.stack([links.mcp_offsets, zero, zero, links.bone_offsets[:, 2]], 1).reshape(20, 3)
    part = torch.cat([f_sph, torch.full((1,), 5), f_j])  # (69,): wrist joint on the palm
    lk = torch.cat([l_sph, torch.full((1,), -1), l_j])
    off = torch.cat([sphere_offset.to(dt), torch.zeros(1, 3, dtype=dt), o_j])  # (69, 3)
    fi = part.clamp(max=4)  # the finger of each point, the palm's taking finger 0 (its P, Q are zero)
    i = torch.arange(3)[None, :, None]  # link slot
    V = torch.where(i < lk[:, None, None], links.bone_offsets[fi], 0) + torch.where(i == lk[:, None, None], off[:, None], 0)
    ep = e[fi][:, None, :].expand_as(V)  # (69, 3, 3)
    along = (V * ep).sum(-1, keepdim=True) * ep
    P = V - along
    Q = torch.linalg.cross(ep, V, dim=-1)
    C = along.sum(1) + torch.where((part == 5)[:, None], off, 0)  # (69, 3)
    # homogeneous: a fourth coordinate 1 + sum(cos * 0 + sin * 0) = 1 exactly
    P, Q = (torch.cat([M, M.new_zeros(*M.shape[:2], 1)], 2) for M in (P, Q))
    C = torch.cat([C, C.new_ones(C.shape[0], 1)], 1)
    base = torch.eye(4, dtype=dt).repeat(6, 1, 1)  # (6 parts, 4, 4)
    base[:5, :3, :3] = links.base_R
    base[:5, :3, 3] = links.base_t
    abd = torch.zeros(2, 6, 4, 4, dtype=dt)
    abd[0, :5, :3, :3] = K[:, 0]
    abd[1, :5, :3, :3] = links.axis_K2[:, 0]
    lead = lambda M: M.permute(1, 2, 0)[..., None].contiguous()  # (a, b, c) -> (b, c, a, 1): matrix indices lead
    return FKConstants(
        lead(base), lead(base @ abd[0]), lead(base @ abd[1]), part, lead(P), lead(Q),
        C.T[..., None].contiguous(), _rotation_bases(dt),
        torch.tensor([0, 0, 0, 1], dtype=dt)[None, :, None],
        # the palm (part 5) takes finger 0's abduction angle, times its zero bases
        torch.tensor([3, 4, 5, *(6 + 4 * f for f in (0, 1, 2, 3, 4, 0))]),
        torch.ones(3, 3, dtype=dt).tril()[..., None, None], fi,
    )


def _rotation_bases(dt) -> torch.Tensor:
    """(3 axes, 3 terms, 3, 4, 1): the rotation by angle x about axis i is B[i, 0] + cos(x) B[i, 1] +
    sin(x) B[i, 2] (its first three columns; the fourth is zero, for a homogeneous transform)."""
    B = torch.zeros(3, 3, 3, 4, 1, dtype=dt)
    for ax, (i, j) in enumerate([(1, 2), (2, 0), (0, 1)]):  # the plane each axis turns
        B[ax, 0, ax, ax] = 1
        B[ax, 1, i, i] = B[ax, 1, j, j] = 1
        B[ax, 2, i, j], B[ax, 2, j, i] = -1, 1
    return B


def _functorch_wrapped(t: torch.Tensor) -> bool:
    test = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return bool(test is not None and test(t))


def fk_channels(theta_t: torch.Tensor, k: FKConstants, scale: float, joints: bool = True):
    """Camera-frame FK, a pure function of tensors, particles last (the hot path's layout).

    theta_t (26, N) -> centers (3, 48, N), joints (3, 21, N) (None if not ``joints``), mm.  Every
    coordinate array is contiguous over particles, the innermost vectorised dimension of the compiled
    loops.  Per particle: the global transform, one 3x4 frame per part (base, abduction, global rotation,
    scale and translation folded together; part 5 the palm), then every point as its part's frame applied
    to a fixed combination of cos/sin of its cumulative flexion angles (``FKConstants``): no per-link
    matrix chain, a handful of fused loops compiled.
    """
    n = theta_t.shape[1]
    # the global transform G = [scale R | t] (3, 4, N) and the parts' frames (3, 4, 6, N) as sums of
    # products with constant matrices, with no cat (every part of a cat is a view the C++ wrapper creates
    # in every ICP step: 44 -> 14 views per step).  The constants' zeros and ones only add exact zeros, so
    # G is bitwise that of the explicit formulas (``euler_xyz_to_matrix``); the parts' frames are too, but
    # for base @ K (below).
    # cos and sin of the global rotations and the abductions go into one small buffer first: taken in
    # place, the compiled loops re-evaluated them for every matrix entry they feed (9 and 16 times).  This
    # cat's two parts are views the wrapper creates per call, but it buys more than they cost (bitwise the
    # same values)
    ang = theta_t.index_select(0, k.rot_angles)  # (9, N): the 3 global rotations, then the 6 parts' abductions
    rot_trig = torch.cat([ang.cos(), ang.sin()])
    cos, sin = rot_trig[:9], rot_trig[9:]
    B = k.rot_bases
    Rx, Ry = (B[i, 0, :, :3] + cos[i] * B[i, 1, :, :3] + sin[i] * B[i, 2, :, :3] for i in (0, 1))  # (3, 3, N)
    Rz = B[2, 0] + cos[2] * B[2, 1] + sin[2] * B[2, 2]  # (3, 4, N), a zero fourth column
    G = _mm(_mm(Rx, Ry), Rz) * scale + theta_t[:3, None, :] * k.t_column
    q = theta_t[6:].reshape(5, 4, n)
    # the abducted frames base @ R_abd (4, 4, 6, N) as one 3-term sum with the constants' products instead
    # of a 4 x 4 product per part and particle in every ICP step (primal and tangent).  Not bitwise: base @ K
    # is rounded once, in the constants
    bR = k.base + sin[3:] * k.base_K + (1 - cos[3:]) * k.base_K2
    A = _mm(G[:, :, None], bR)  # (3, 4, 6, N): part 5 is the palm, G itself
    # phi (3, 5, N) = (flex, flex + pip, flex + pip + dip), summed in that order, as a product with constant
    # zeros and ones instead of a stack (each stacked part is a view the C++ wrapper creates in every ICP
    # step, primal and tangent): the same values (adding 0 * q changes nothing)
    L = k.phi_sum
    phi = L[:, 0] * q[:, 1] + L[:, 1] * q[:, 2] + L[:, 2] * q[:, 3]
    # cos and sin go into one small buffer before the per-point gather: gathered directly, the compiled
    # loop re-evaluated them for every point and coordinate (~2500 vector sin/cos per call).  Palm points
    # read finger 0's (``flex_part``) times their zero P and Q, so this buffer needs no zero block for them
    trig = torch.cat([phi.cos(), phi.sin()])  # (6, 5, N)
    # the points are the 48 centres, then the 21 joints (M = 69, or 48 without them): the ICP step needs
    # no joints, and computed only to be dropped, its per-point loops (primal and tangent) ran over 69
    pts = slice(None) if joints else slice(NUM_SPHERES)
    part, flex_part = k.part[pts], k.flex_part[pts]
    cp, sp = trig[:3, flex_part], trig[3:, flex_part]  # (3 links, M, N)
    # (4, M, N), finger frame, homogeneous: the constants' fourth row makes it 1, so there is no cat here
    # (every cat's parts are views the C++ wrapper creates in every ICP step)
    w = k.C[:, pts] + (cp[:, None] * k.P[:, :, pts] + sp[:, None] * k.Q[:, :, pts]).sum(0)
    # one 4-term sum per coordinate, the frame's translation column times w's 1 the last term: its
    # forward-mode tangent is one sum too, so compiled, the point term gathers the tangent of the chosen
    # centre from one buffer instead of adding the translation's tangent, gathered through the point's
    # part, to the rest's
    out = _mv(A[:, :, part], w)  # (3, M, N)
    return out[:, :NUM_SPHERES], (out[:, NUM_SPHERES:] if joints else None)


def local_kinematics_t(theta_t: torch.Tensor, k: LinkConstants):
    """Hand-frame FK at scale 1 without the global transform, particles last.

    theta_t: (26, N) -> link_R (3, 3, 16, N), link_t (3, 16, N), joints (3, 21, N).  The five fingers run
    in parallel; joint rotations by Rodrigues' formula I + sin(q) K + (1 - cos(q)) K^2 about each joint's
    fixed axis, all products elementwise (``_mm``) so that torch.compile fuses the chain.
    """
    n = theta_t.shape[1]
    q = theta_t[6:].reshape(5, 4, n)
    s, c = q.sin(), q.cos()
    eye = torch.eye(3, dtype=theta_t.dtype, device=theta_t.device)
    K = k.axis_K.permute(2, 3, 0, 1)[..., None]  # (3, 3, 5, 4, 1)
    K2 = k.axis_K2.permute(2, 3, 0, 1)[..., None]
    R = eye[:, :, None, None, None] + s * K + (1 - c) * K2  # (3, 3, 5, 4, N): abd, flex, pip, dip
    R_prox = _mm(_mm(k.base_R.permute(1, 2, 0)[..., None], R[:, :, :, 0]), R[:, :, :, 1])  # (3, 3, 5, N)
    R_mid = _mm(R_prox, R[:, :, :, 2])
    R_dist = _mm(R_mid, R[:, :, :, 3])
    bones = k.bone_offsets.permute(2, 0, 1)[..., None]  # (3, 5, 3, 1)
    p_base = k.base_t.T[..., None].expand(3, 5, n)
    p_mcp = p_base + _mv(R_prox, k.mcp_offsets.T[..., None])
    p_pip = p_base + _mv(R_prox, bones[:, :, 0])
    p_dip = p_pip + _mv(R_mid, bones[:, :, 1])
    p_tip = p_dip + _mv(R_dist, bones[:, :, 2])
    fingers = torch.stack([p_mcp, p_pip, p_dip, p_tip], dim=2)  # (3, 5, 4, N)
    joints = torch.cat([theta_t.new_zeros(3, 1, n), fingers.reshape(3, 20, n)], dim=1)
    link_R = torch.cat([eye[:, :, None, None].expand(3, 3, 1, n),
                        torch.stack([R_prox, R_mid, R_dist], 3).reshape(3, 3, 15, n)], 2)
    link_t = torch.cat([theta_t.new_zeros(3, 1, n), torch.stack([p_base, p_pip, p_dip], 2).reshape(3, 15, n)], 1)
    return link_R, link_t, joints


def local_kinematics(theta: torch.Tensor, k: LinkConstants):
    """``local_kinematics_t`` with particles first: theta (N, 26) -> link_R (N, 16, 3, 3), link_t (N, 16, 3),
    joints (N, 21, 3)."""
    link_R, link_t, joints = local_kinematics_t(theta.T, k)
    return link_R.permute(3, 2, 0, 1), link_t.permute(2, 1, 0), joints.permute(2, 1, 0)


@dataclass
class SphereTable:
    """48 spheres, each rigidly attached to a link. link: (48,) index into LINK_NAMES; offset: (48, 3) mm in
    the link frame at scale 1; radius: (48,) mm at scale 1; names: 48 labels."""

    link: np.ndarray
    offset: np.ndarray
    radius: np.ndarray
    names: list[str]

    @classmethod
    def from_yaml(cls, path: str | Path) -> "SphereTable":
        rows = yaml.safe_load(Path(path).read_text())["spheres"]
        if len(rows) != NUM_SPHERES:
            raise ValueError(f"{path}: expected {NUM_SPHERES} spheres, found {len(rows)}")
        unknown = {r["link"] for r in rows} - set(LINK_NAMES)
        if unknown:
            raise ValueError(f"{path}: unknown links {sorted(unknown)}; valid: {LINK_NAMES}")
        return cls(
            link=np.array([LINK_NAMES.index(r["link"]) for r in rows]),
            offset=np.array([r["offset"] for r in rows], dtype=np.float64),
            radius=np.array([r["radius"] for r in rows], dtype=np.float64),
            names=[r["name"] for r in rows],
        )

    def to_yaml(self, path: str | Path, header: str = "") -> None:
        rows = [
            {"name": n, "link": LINK_NAMES[l], "offset": [round(float(v), 3) for v in o], "radius": round(float(r), 3)}
            for n, l, o, r in zip(self.names, self.link, self.offset, self.radius)
        ]
        text = "".join(f"# {line}\n" for line in header.strip().splitlines()) if header else ""
        text += yaml.safe_dump({"spheres": rows}, sort_keys=False, default_flow_style=None)
        Path(path).write_text(text)


class HandModel(nn.Module):
    """Sphere hand model with batched forward kinematics.

    Args:
        urdf: kinematic tree (default ``configs/hand/hand.urdf``).
        spheres: sphere table YAML (default ``configs/hand/spheres.yaml``).
        scale: global scale of the hand (MSRA-2014 subjects: 1.1, 1.0, 0.9, 0.95, 1.1, 1.0).

    Call: ``centers, joints = model(theta)`` with theta (N, 26) -> centers (N, 48, 3), joints (N, 21, 3),
    mm in the camera frame.  ``model.radii`` (48,) are already scaled.
    """

    def __init__(self, urdf: str | Path | None = None, spheres: str | Path | None = None, scale: float = 1.0):
        super().__init__()
        self.urdf_path = Path(urdf) if urdf else config_path("hand/hand.urdf")
        self.spheres_path = Path(spheres) if spheres else config_path("hand/spheres.yaml")
        self.chain = pk.build_chain_from_urdf(self.urdf_path.read_text())
        names = self.chain.get_joint_parameter_names()
        if tuple(names) != DOF_NAMES:
            raise ValueError(f"{self.urdf_path}: joint order {names} does not match the pose layout {DOF_NAMES}")
        self.scale = float(scale)
        lo, hi = self.chain.get_joint_limits()
        self.register_buffer("limits", torch.tensor([lo, hi], dtype=torch.float32).T.contiguous())  # (26, 2)
        self._load_fingers()
        table = SphereTable.from_yaml(self.spheres_path)
        self.sphere_names = table.names
        self.register_buffer("sphere_link", torch.as_tensor(table.link, dtype=torch.long))
        self.register_buffer("sphere_offset", torch.as_tensor(table.offset, dtype=torch.float32))
        self.register_buffer("radii_unit", torch.as_tensor(table.radius, dtype=torch.float32))

    # --- construction -------------------------------------------------------------------------------
    def _load_fingers(self) -> None:
        """Read per-finger base transforms, joint axes and bone offsets from the pk chain."""
        base_R, base_t, axes, bones, mcp_off = [], [], [], [], []
        for finger in FINGERS:
            j_abd = self.chain.find_joint(f"{finger}_mcp_abd")
            m = j_abd.offset.get_matrix()[0].double()
            base_R.append(m[:3, :3])
            base_t.append(m[:3, 3])
            ax, bn = [j_abd.axis], []
            for name in ("mcp_flex", "pip", "dip", "tip"):
                j = self.chain.find_joint(f"{finger}_{name}")
                m = j.offset.get_matrix()[0].double()
                if not torch.allclose(m[:3, :3], torch.eye(3, dtype=m.dtype), atol=1e-9):
                    raise ValueError(f"{finger}_{name}: the fast FK path assumes un-rotated joint origins past the base")
                if name != "tip":
                    ax.append(j.axis)
                if name != "mcp_flex":
                    bn.append(m[:3, 3])
                elif m[:3, 3].abs().max() > 1e-9:
                    raise ValueError(f"{finger}_mcp_flex must share its origin with {finger}_mcp_abd")
            mcp_off.append(self.chain.find_joint(f"{finger}_mcp_point").offset.get_matrix()[0, :3, 3].double())
            axes.append(torch.stack([a.double() / a.double().norm() for a in ax]))
            bones.append(torch.stack(bn))
        axes = torch.stack(axes)  # (5, 4, 3)
        self.register_buffer("base_R", torch.stack(base_R).float())  # (5, 3, 3)
        self.register_buffer("base_t", torch.stack(base_t).float())  # (5, 3)
        self.register_buffer("bone_offsets", torch.stack(bones).float())  # (5, 3, 3): pip, dip, tip offsets
        self.register_buffer("mcp_offsets", torch.stack(mcp_off).float())  # (5, 3): output mcp in proximal
        K = _skew(axes)
        self.register_buffer("axis_K", K.float())  # (5, 4, 3, 3)
        self.register_buffer("axis_K2", (K @ K).float())

    # --- public API ---------------------------------------------------------------------------------
    @property
    def radii(self) -> torch.Tensor:
        """(48,) sphere radii at the model's scale, mm."""
        return self.radii_unit * self.scale

    def with_scale(self, scale: float) -> "HandModel":
        """The same model at another global scale (shares every buffer)."""
        other = object.__new__(HandModel)
        other.__dict__ = {**self.__dict__}
        other.scale = float(scale)
        return other

    def clamp(self, theta: torch.Tensor) -> torch.Tensor:
        """Clamp every DOF into its joint limit. theta: (..., 26)."""
        return torch.maximum(torch.minimum(theta, self.limits[:, 1]), self.limits[:, 0])

    def rest_pose(self, translation=(0.0, 0.0, 350.0), dtype=torch.float32) -> torch.Tensor:
        """(26,) open hand, palm toward the camera, fingers pointing up in the image, at ``translation``."""
        theta = torch.zeros(NUM_DOF, dtype=dtype)
        theta[:3] = torch.as_tensor(translation, dtype=dtype)
        return self.clamp(theta.to(self.limits)).to(dtype)

    def link_constants(self) -> LinkConstants:
        """The per-link FK buffers as a tuple of tensors."""
        return LinkConstants(self.base_R, self.base_t, self.axis_K, self.axis_K2, self.bone_offsets, self.mcp_offsets)

    def fk_constants(self) -> FKConstants:
        """Constants of the fast FK path in the buffers' current dtype/device (cached; for pure compiled
        functions that must not close over the module)."""
        if torch.compiler.is_compiling():  # traced into the graph (a few tiny ops); no cache lookups there
            return fast_fk_constants(self.link_constants(), self.sphere_link, self.sphere_offset)
        bufs = (*self.link_constants(), self.sphere_link, self.sphere_offset)
        key = tuple((b.data_ptr(), b.dtype, b.device, b._version) for b in bufs)
        cache = self.__dict__.get("_fk_cache")
        if cache is None or cache[0] != key:
            consts = fast_fk_constants(self.link_constants(), self.sphere_link, self.sphere_offset)
            if _functorch_wrapped(consts.P):
                # computed inside torch.func.jvp (the particles-first Cost path): the transform wraps even
                # these, and a cached wrapper outlives its transform (copy.deepcopy of the model then fails)
                return consts
            cache = (key, consts)
            self.__dict__["_fk_cache"] = cache
        return cache[1]

    def local_kinematics(self, theta: torch.Tensor):
        """Hand-frame FK at scale 1, no global transform.

        theta: (N, 26) -> link_R (N, 16, 3, 3), link_t (N, 16, 3), joints (N, 21, 3).
        """
        return local_kinematics(theta, self.link_constants())

    def forward_channels(self, theta_t: torch.Tensor, scale: float | None = None, joints: bool = True):
        """The fast path's native layout, particles last: theta_t (26, N) -> centers (3, 48, N),
        joints (3, 21, N) (None if not ``joints``), mm, camera frame (see ``fk_channels``)."""
        if theta_t.ndim != 2 or theta_t.shape[0] != NUM_DOF:
            raise ValueError(f"theta_t must have shape ({NUM_DOF}, N), got {tuple(theta_t.shape)}")
        return fk_channels(theta_t, self.fk_constants(), self.scale if scale is None else scale, joints)

    def forward(self, theta: torch.Tensor, scale: float | None = None):
        """theta: (N, 26) -> centers (N, 48, 3), joints (N, 21, 3), mm, camera frame."""
        if theta.ndim != 2 or theta.shape[-1] != NUM_DOF:
            raise ValueError(f"theta must have shape (N, {NUM_DOF}), got {tuple(theta.shape)}")
        c, j = fk_channels(theta.T, self.fk_constants(), self.scale if scale is None else scale)
        return c.permute(2, 1, 0).contiguous(), j.permute(2, 1, 0).contiguous()

    def joints(self, theta: torch.Tensor, scale: float | None = None) -> torch.Tensor:
        """theta: (N, 26) -> joints (N, 21, 3)."""
        return self.forward(theta, scale)[1]

    def forward_reference(self, theta: torch.Tensor, scale: float | None = None):
        """pytorch-kinematics FK of the URDF, same outputs as ``forward`` (slow; for tests and checks)."""
        s = self.scale if scale is None else scale
        if self.chain.dtype != theta.dtype:
            self.chain = self.chain.to(dtype=theta.dtype)
        frames = self.chain.forward_kinematics(theta)
        mats = {k: v.get_matrix() for k, v in frames.items()}
        link_m = torch.stack([mats[name] for name in LINK_NAMES], dim=1)  # (N, 16, 4, 4)
        off = self.sphere_offset.to(theta.dtype)
        m = link_m[:, self.sphere_link]
        centers = m[..., :3, 3] + (m[..., :3, :3] @ off[:, :, None])[..., 0]
        names = ["palm"] + [f"{f}_{p}" for f in FINGERS for p in ("mcp", "middle", "distal", "tip")]
        joints = torch.stack([mats[n][:, :3, 3] for n in names], dim=1)
        t = theta[:, None, :3]
        return t + s * (centers - t), t + s * (joints - t)

    def extra_repr(self) -> str:
        return f"dof={NUM_DOF}, spheres={NUM_SPHERES}, joints={NUM_JOINTS}, scale={self.scale}, urdf={self.urdf_path}"
