"""Calibrate the skeleton to the MSRA-2014 subject-1 ground truth and write ``configs/hand/``.

The MSRA ground truth comes from a fitted kinematic model at scale 1.1 (bone lengths are constant over
frames), so we recover that model: a rigid palm (wrist + 4 MCPs, Procrustes mean), each finger's bone
lengths, and each finger's rest frame (twist and tilt of its flexion axis), fitted jointly with per-frame
joint angles.  Lengths are divided by the subject's scale 1.1 so that scale 1.0 is the dataset's unit hand.

Run: ``python -m torchhand.model.calibrate`` (rewrites configs/hand/hand.urdf and spheres.yaml in a source
checkout; ``--out-dir DIR`` writes them elsewhere).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..config import source_config_dir
from ..data.convention import msra_to_opencv
from .layout import DOF_NAMES, FINGERS
from .urdf import SkeletonParams, finger_rest_rotation, write_urdf

MSRA_SUBJECT1_SCALE = 1.1
ASSET = Path(__file__).resolve().parents[1] / "assets" / "msra14_subject1" / "joint_0_199.txt"
FINGER_JOINTS = {f: [1 + 4 * i + k for k in range(4)] for i, f in enumerate(FINGERS)}  # mcp, pip, dip, tip

# Anatomical ranges (degrees) after Lin, Wu & Huang, "Modeling the constraints of human hand motion"
# (HUMO 2000), Sec. 3.1: MCP flexion 0..90, MCP abduction -15..15, PIP 0..110, DIP 0..90; thumb ranges
# after Lee & Kunii / Lin et al.'s thumb table, widened where the MSRA ground truth needs it (see below).
LIN_LIMITS_DEG = {
    "mcp_flex": (-10.0, 90.0),  # a little hyperextension, seen in real open hands
    "mcp_abd": (-15.0, 15.0),
    "pip": (0.0, 110.0),
    "dip": (0.0, 90.0),
}
THUMB_LIMITS_DEG = {"mcp_flex": (-20.0, 70.0), "mcp_abd": (-30.0, 45.0), "pip": (-10.0, 90.0), "dip": (-15.0, 90.0)}
GLOBAL_LIMITS = [(-2000.0, 2000.0)] * 2 + [(0.0, 5000.0)] + [(-2 * math.pi, 2 * math.pi)] * 3


def load_subject1(path: Path = ASSET) -> np.ndarray:
    """(200, 21, 3) subject-1 joints in the OpenCV camera frame, mm."""
    return msra_to_opencv(np.loadtxt(path, skiprows=1).reshape(-1, 21, 3))


def _procrustes(src: np.ndarray, dst: np.ndarray):
    """Rotation R, translation t with R @ src_i + t ~ dst_i. src, dst: (K, 3)."""
    ms, md = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((dst - md).T @ (src - ms))
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1, 1, d]) @ vt
    return R, md - R @ ms


def palm_frames(J: np.ndarray):
    """Rigid palm template and per-frame palm poses.

    Returns template (5, 3) wrist + 4 MCPs in the palm frame, R (F, 3, 3), o (F, 3) palm -> camera.
    Palm frame: origin at the wrist, y toward the wrist (from the middle MCP), x toward the thumb side,
    z = x cross y, the back of the hand.
    """
    idx = [0, 1, 5, 9, 13]
    P = J[:, idx]
    tmpl = P[0] - P[0, 0]
    for _ in range(3):
        aligned = []
        for p in P:
            R, t = _procrustes(p, tmpl)
            aligned.append(p @ R.T + t)
        tmpl = np.mean(aligned, 0)
    wrist, index, middle, little = tmpl[0], tmpl[1], tmpl[2], tmpl[4]
    y = wrist - middle
    y /= np.linalg.norm(y)
    r = index - little
    x = r - (r @ y) * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    B = np.stack([x, y, z], 1)  # palm -> template frame
    tmpl = (tmpl - wrist) @ B
    Rs, os_ = [], []
    for p in P:
        R, t = _procrustes(tmpl, p)
        Rs.append(R)
        os_.append(t)
    return tmpl, np.stack(Rs), np.stack(os_)


def _axis_rot(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    K = torch.zeros(3, 3, dtype=angle.dtype)
    K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -axis[2], axis[1], axis[2], -axis[0], -axis[1], axis[0]
    s, c = angle.sin()[..., None, None], angle.cos()[..., None, None]
    return torch.eye(3, dtype=angle.dtype) + s * K + (1 - c) * (K @ K)


def _finger_fk(R0, base, mcp_off, bones, q):
    """One finger. q: (F, 4) abd, flex, pip, dip -> (F, 4, 3) mcp, pip, dip, tip in the palm frame."""
    ex, ez = torch.tensor([1.0, 0, 0], dtype=q.dtype), torch.tensor([0, 0, 1.0], dtype=q.dtype)
    R = R0 @ _axis_rot(ez, q[:, 0]) @ _axis_rot(ex, q[:, 1])
    p = base.expand(q.shape[0], 3)
    out = [p + R @ mcp_off]
    for k in range(3):
        if k > 0:
            R = R @ _axis_rot(ex, q[:, k + 1])
        p = p + R[:, :, 1] * (-bones[k])
        out.append(p)
    return torch.stack(out, 1)


def _fit_rigid_pivot(points: np.ndarray) -> np.ndarray:
    """Point C, fixed in the palm frame, whose distance to each of the given moving points is constant.

    points: (F, K, 3).  For the MSRA thumb, C is the carpometacarpal centre: thumb_mcp and thumb_pip keep
    their distances to it to < 0.01 mm, so the ground truth's thumb turns about C as one rigid segment.
    """
    from scipy.optimize import least_squares

    def res(c):
        d = np.linalg.norm(points - c, axis=-1)
        return (d - d.mean(0)).ravel()

    return least_squares(res, points[:, 0].mean(0) + np.array([0.0, 20.0, 0.0])).x


def fit_finger(Q: np.ndarray, base: np.ndarray, R_init: np.ndarray, thumb: bool, iters: int = 300):
    """Fit a finger's rest rotation correction and per-frame angles to its joints Q (F, 4, 3) (palm frame).

    The correction is twist about the finger axis and tilt about the flexion axis (the gauge of
    abduction is fixed by R_init).  The thumb also gets a free third angle and a free offset of its mcp
    point in the proximal link (the thumb's base joint is the CMC pivot, not its MSRA "mcp").
    Returns rest (3, 3), mcp offset (3,), bone lengths (3,), angles (F, 4) [abd, flex, pip, dip],
    residual (F, 4) mm.
    """
    Qt = torch.as_tensor(Q, dtype=torch.float64)
    base_t = torch.as_tensor(base, dtype=torch.float64)
    lengths = [np.linalg.norm(Q[:, 1] - base, axis=-1).mean()]
    lengths += [np.linalg.norm(Q[:, k + 1] - Q[:, k], axis=-1).mean() for k in (1, 2)]
    bones = torch.as_tensor(lengths, dtype=torch.float64)
    R_init_t = torch.as_tensor(R_init, dtype=torch.float64)
    corr = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    mcp_off = torch.zeros(3, dtype=torch.float64, requires_grad=thumb)
    q = torch.zeros(Q.shape[0], 4, dtype=torch.float64)
    q[:, 1] = 0.3
    q.requires_grad_(True)
    params = [corr, q] + ([mcp_off] if thumb else [])
    opt = torch.optim.LBFGS(params, max_iter=iters, line_search_fn="strong_wolfe", tolerance_change=1e-12)
    ex, ey, ez = torch.eye(3, dtype=torch.float64)

    def rest():
        R = R_init_t @ _axis_rot(ey, corr[0]) @ _axis_rot(ex, corr[1])
        return R @ _axis_rot(ez, corr[2]) if thumb else R

    def closure():
        opt.zero_grad()
        loss = ((_finger_fk(rest(), base_t, mcp_off, bones, q) - Qt) ** 2).sum()
        loss.backward()
        return loss

    for _ in range(4):
        opt.step(closure)
    with torch.no_grad():
        res = (_finger_fk(rest(), base_t, mcp_off, bones, q) - Qt).norm(dim=-1)
    return rest().detach().numpy(), mcp_off.detach().numpy(), bones.numpy(), q.detach().numpy(), res.numpy()


def calibrate(J: np.ndarray | None = None, scale: float = MSRA_SUBJECT1_SCALE, verbose: bool = True):
    """Fit the skeleton to MSRA joints J (F, 21, 3), OpenCV frame.  Returns (SkeletonParams, report)."""
    J = load_subject1() if J is None else J
    tmpl, R, o = palm_frames(J)
    local = np.einsum("fji,fkj->fki", R, J - o[:, None])  # R^T (J - o): palm frame
    dorsal = np.array([0.0, 0.0, 1.0])
    bases, mcps, rests, bones, limits = [], [], [], [], np.zeros((26, 2))
    limits[:6] = GLOBAL_LIMITS
    report = {}
    for i, finger in enumerate(FINGERS):
        Q = local[:, FINGER_JOINTS[finger]]
        thumb = finger == "thumb"
        if thumb:
            base = _fit_rigid_pivot(Q[:, :2])
            d = (Q[:, 1] - base).mean(0)
            n = np.cross(Q[:, 1] - base, Q[:, 3] - base).mean(0)
            # flexion axis along the mean plane normal, signed so that positive angles close the thumb
            R_init = finger_rest_rotation(d, np.cross(d, n))
        else:
            base = Q[:, 0].mean(0)
            R_init = finger_rest_rotation(base - tmpl[0], dorsal)
        Rf, mcp, bl, q, res = fit_finger(Q, base, R_init, thumb=thumb)
        if not thumb:
            # re-gauge abduction so that the finger's median spread in the data is 0 (neutral)
            med = np.median(q[:, 0])
            Rf = Rf @ _axis_rot(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor(med)).numpy()
            q[:, 0] -= med
        bases.append(base)
        mcps.append(mcp)
        rests.append(Rf)
        bones.append(bl)
        ranges = THUMB_LIMITS_DEG if finger == "thumb" else LIN_LIMITS_DEG
        order = ("mcp_abd", "mcp_flex", "pip", "dip")  # columns of q
        for k, name in enumerate(order):
            lo, hi = np.radians(ranges[name])
            margin = np.radians(3.0)
            j = DOF_NAMES.index(f"{finger}_{name}")
            p2, p98 = np.percentile(q[:, k], [2, 98])
            limits[j] = (min(lo, p2 - margin), max(hi, p98 + margin))
        report[finger] = {"residual_mm_mean": float(res.mean()), "residual_mm_max": float(res.max()),
                          "angle_range_deg": np.degrees([q.min(0), q.max(0)]).round(1).tolist()}
        if verbose:
            print(f"{finger:7s} residual mean {res.mean():.3f} max {res.max():.3f} mm (per joint "
                  f"{res.mean(0).round(2)}); bones {bl.round(2)}")
    params = SkeletonParams(
        base=np.stack(bases) / scale, mcp=np.stack(mcps) / scale, rest=np.stack(rests), bones=np.stack(bones) / scale, limits=limits
    )
    return params, report


def main(argv=None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default=None,
                    help="directory for hand.urdf and spheres.yaml (default: the source checkout's configs/hand)")
    args = ap.parse_args(argv)
    out_dir = Path(args.out_dir) if args.out_dir else source_config_dir() / "hand"
    out_dir.mkdir(parents=True, exist_ok=True)
    params, report = calibrate()
    header = (
        "torchhand 26-DOF hand skeleton, generated by `python -m torchhand.model.calibrate`.\n"
        "Units: millimetres and radians (pytorch-kinematics is unit-agnostic).\n"
        "Calibrated to the MSRA-2014 subject-1 ground truth (Qian et al., CVPR 2014), divided by that subject's scale 1.1.\n"
        "Finger joint limits: Lin, Wu, Huang, 'Modeling the constraints of human hand motion', HUMO 2000\n"
        "(MCP flexion 0..90 deg, abduction -15..15, PIP 0..110, DIP 0..90), widened to 3 deg past the 2nd-98th\n"
        "percentile range the MSRA ground truth uses where it exceeds them; MCP allows 10 deg hyperextension.\n"
        "Pose layout: see torchhand/model/layout.py; the joint names here are its DOF names."
    )
    out = out_dir / "hand.urdf"
    write_urdf(params, out, header)
    print(f"wrote {out}")
    from .spheres import default_sphere_table

    table = default_sphere_table(params)
    table.to_yaml(out_dir / "spheres.yaml", header=(
        "48 spheres (paper Sec. 2: 6 per finger, 8 on the thumb, 16 on the palm), generated by\n"
        "`python -m torchhand.model.calibrate` along the calibrated skeleton with anatomical radii.\n"
        "offset: sphere centre in its link's frame (mm, scale 1); radius: mm at scale 1."
    ))
    print(f"wrote {out_dir / 'spheres.yaml'}")


if __name__ == "__main__":
    main()
