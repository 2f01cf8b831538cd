"""Hand initialization from detected fingers (Qian et al. 2014, Sec. 4, Eq. 5).

Detected fingers are taken as straight (MCP abduction and flexion free, PIP = DIP = 0), undetected ones as
bent (a fixed curled pose, ignored by the cost).  With f detected fingers the unknowns are the 6 global
DOFs and 2 per finger, and the pose minimises

    E = sum_i ||t_i - t^_i||  +  w_dir sum_i angle(d_i, d^_i)  +  w_palm angle(l, l^)

over tips t, finger directions d and the palm orientation l.  ``l`` is the palm's normal (the
smallest principal axis of the hand points left after removing the finger segments): the palm's two
in-plane principal axes are not identifiable (on the sphere model their variances differ by <20%, and
whatever the detector leaves of the wrist and bent fingers moves them), so the in-plane rotation comes
from the fingers.  The angle weights turn radians into millimetres (the paper adds them unweighted).
The normal is compared without its sign: from its normal alone a palm seen from the front cannot be told
from one seen from the back; the fingers' order tells.

Finger identities are unknown.  The detected fingers, sorted by their angle around the palm centre in
the image, are mapped onto every ordered subset of the model's five fingers in the same cyclic order
(palm facing the camera) or the reverse one (back of the hand facing it), at every cyclic shift (at most
60 hypotheses, for three fingers).  A rigid fit of the model's open hand gives each one's start; the 8
of lowest Eq. 5 cost there (``max_solved``) are solved at once as one batch: a few Levenberg-Marquardt
iterations with iteratively reweighted least squares (weights 1 / |residual|, which minimises the sum
of norms of Eq. 5 rather than of squares) on the 16 free parameters, every step clamped into the joint
limits.  The lowest E wins.

Given a last pose (the tracker's, ``last=``), undetected fingers take its angles instead of the curl.
Not in the paper, whose initialization has no last pose; see TrackerConfig.init_from_last.

The kinematics of straight fingers is short (one rotation pair per finger), so it is evaluated here from
the model's own buffers instead of the full 48-sphere forward pass; a test holds the two together.

The solver is float64.  Its arrays are tiny (at most 60 hypotheses x 43 residuals x 16 unknowns), so
array code is bound by the per-operation overhead: 8.0 ms per frame in torch, 4.9 ms in numpy (30 frames
of the synthetic subject-1 sequence, one run, identical poses; torch.compile of the torch solver took
46 s to compile and ran slower than eager, 8.5 ms).  Solving only the 8 best starts instead of all: on
the 120 subject-1 frames with >= 2 trusted fingers, median 4.35 -> 2.87 ms per frame, the same winner in
82%, best-of-4 seed 6-joint error 25.4 -> 24.2 mm (one run, three repeats).  By default the palm frame,
the hypotheses' targets and rigid starts, their ranking, the Levenberg-Marquardt solve and the final
pose assembly run as numba-compiled loops (``_init_kernel``, ``InitConfig.backend``): on the 30-frame
clip 2.0 -> 0.55 ms alone and about 2.7 -> 0.9 ms in the tracker, the same float32 poses on every
frame.  The numpy functions here stay as the reference they are tested against.
"""
from __future__ import annotations

import functools
import itertools
import math
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
import torch

from ..model.hand import euler_xyz_to_matrix
from ..model.layout import FINGERS, NUM_DOF, finger_slice

# the 16 free parameters: 6 global, then (mcp_abd, mcp_flex) of each finger in FINGERS order
_FREE = torch.tensor(list(range(6)) + [finger_slice(f).start + k for f in FINGERS for k in (0, 1)])
_NF = len(FINGERS)


@dataclass
class InitConfig:
    """Settings of the finger-based initialization.

    w_dir, w_palm: mm per radian for the direction and palm-normal angles of Eq. 5.  20 mm/rad makes a
        10-degree direction error cost as much as a 3.5 mm tip error: both are about what the detector
        gets wrong on a clean finger (tips 2-4 mm, directions 2-8 degrees).
    w_prior: mm per squared radian pulling the free finger angles to 0 (straight, no abduction).  A
        single detected finger leaves 8 unknowns for 7 constraints; 5 mm/rad^2 (0.3 rad of abduction
        costs 0.45 mm) settles that without moving well-determined poses.
    iters: Levenberg-Marquardt iterations.  Measured on 24 open-hand frames (mean Eq. 5 cost of the
        winner / mean 6-joint error): 109 / 23.3 mm at the rigid start, 16.3 / 12.6 after 2, 14.5 / 12.5
        after 3, 14.0 / 10.9 after 4, 13.9 / 10.9 after 10.
    damping: initial Levenberg-Marquardt damping (relative to the normal matrix diagonal).
    irls_eps_mm, irls_eps_rad: floor of the IRLS residual norms (the sum of norms is not smooth at 0).
    curl: (mcp_flex, pip, dip) of undetected fingers as fractions of their upper limits: a loose fist.
    max_solved: refine only this many hypotheses, those of lowest Eq. 5 cost at the rigid start (None:
        all, up to 60): the solve's time grows with the batch, and the pruned ones rarely win (module
        docstring).
    finger_length_mm: length of the segment used to anchor each finger's direction in the rigid start.
    single_thread: run torch with one intra-op thread during the solve (restored after); see
        ``_single_thread``.  Turn off if other Python threads use torch at the same time.
    backend: "numba" runs the palm frame, the targets and rigid starts, their ranking, the
        Levenberg-Marquardt solve and the pose assembly as compiled loops (``_init_kernel``; the first
        call in a new environment compiles them, ~10-20 s, then they load from the on-disk cache);
        "numpy" is the reference solver, the same maths in array operations (a test holds the two
        together to 1e-9).
    """

    w_dir: float = 20.0
    w_palm: float = 20.0
    w_prior: float = 5.0
    iters: int = 4
    damping: float = 1e-2
    irls_eps_mm: float = 1.0
    irls_eps_rad: float = 0.02
    curl: tuple[float, float, float] = (0.6, 0.7, 0.5)
    max_solved: int | None = 8
    finger_length_mm: float = 40.0
    single_thread: bool = True
    backend: str = "numba"

    def __post_init__(self):
        if self.max_solved is not None and self.max_solved < 1:
            raise ValueError(f"max_solved must be None (all) or at least 1, got {self.max_solved}")
        if self.backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {self.backend!r}")


@dataclass
class InitHypotheses:
    """Every solved assignment, best first.

    thetas: (B, 26) poses.  costs: (B,) Eq. 5 values (mm).  assignments: B tuples, entry k the model
    finger index (FINGERS order) of detected finger k.  facing: B strings, 'palm' or 'back' (the start's
    side).  timings_ms: per-stage wall time.
    """

    thetas: torch.Tensor
    costs: torch.Tensor
    assignments: list[tuple[int, ...]]
    facing: list[str]
    timings_ms: dict = field(default_factory=dict)


class StraightFingerKinematics:
    """Tips, finger directions and palm normal of ``model`` with straight fingers (pip = dip = 0).

    Evaluated from the model's buffers: with pip = dip = 0 each finger is one rigid body rotated by its
    abduction and flexion at the MCP.  Call with q (B, 16) tensor = 6 global DOFs + (abd, flex) x 5 ->
    tips (B, 5, 3), directions (B, 5, 3) unit (MCP -> tip), palm normal (B, 3) unit (palm side), float64
    tensors.  ``forward`` is the solver's numpy form.
    """

    def __init__(self, model):
        f64 = lambda t: t.detach().to(torch.float64).numpy()
        self.scale = float(model.scale)
        self.base_R = f64(model.base_R)  # (5, 3, 3)
        self.base_t = f64(model.base_t)  # (5, 3)
        self.K = f64(model.axis_K[:, :2])  # (5, 2, 3, 3) abduction, flexion
        self.K2 = f64(model.axis_K2[:, :2])
        axes = np.stack([self.K[:, :, 2, 1], self.K[:, :, 0, 2], self.K[:, :, 1, 0]], -1)  # (5, 2, 3) unit
        self.k_abd = (self.base_R @ axes[:, 0, :, None])[..., 0]  # abduction axis in the hand frame
        self.k_flex = axes[:, 1, :, None]  # (5, 3, 1) flexion axis in the frame after abduction
        self.fixed = np.stack([self.base_t, self.k_abd], axis=-1)  # (5, 3, 2) base point, abduction axis
        self.tip_off = f64(model.bone_offsets.sum(1))  # (5, 3): pip + dip + tip offsets
        self.mcp_off = f64(model.mcp_offsets)  # (5, 3)
        self.local = np.stack([self.tip_off, self.tip_off - self.mcp_off], axis=-1)  # (5, 3, 2)
        self.eye = np.eye(3)
        with torch.no_grad():
            centers, joints = model(torch.zeros(1, NUM_DOF, dtype=model.limits.dtype))
        palm = f64(centers[0, :16])
        q = palm - palm.mean(0)
        _, vecs = np.linalg.eigh(q.T @ q)
        n = vecs[:, 0]
        self.normal = n if n[2] < 0 else -n  # the palm faces the camera (-z) at theta = 0
        self.rest_joints = f64(joints[0])  # (21, 3) open hand, hand frame = camera frame at theta = 0
        self.palm_centre = palm.mean(0)
        self.palm_radius = float(model.radii[:16].mean())
        rest = self.forward(np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 2 * _NF)))
        self.rest_tips, self.rest_dirs = rest[0][0], rest[1][0]  # (5, 3) each, open hand, hand frame
        # joint limits and column maps for _full_theta and the solver (float64, like the solver)
        lim = f64(model.limits)
        self.limits = lim[:, 0], lim[:, 1]
        self.free = _FREE.numpy()
        self.free_limits = lim[self.free[6:], 0], lim[self.free[6:], 1]
        starts = np.array([finger_slice(f).start for f in FINGERS])
        self.finger_cols = (starts[:, None] + np.arange(4)).reshape(-1)  # (20,) finger-major
        self.curl_cols = starts[None] + np.arange(1, 4)[:, None]  # (3, 5): flexion, pip, dip of each finger
        self._kernel_geometry = None

    @property
    def kernel_geometry(self) -> tuple:
        """These buffers as the compiled solver reads them (``_init_kernel.kinematics_arrays``)."""
        if self._kernel_geometry is None:
            from ._init_kernel import kinematics_arrays

            self._kernel_geometry = kinematics_arrays(self)
        return self._kernel_geometry

    def __call__(self, q: torch.Tensor):
        R = euler_xyz_to_matrix(q[:, 3:6].to(torch.float64)).numpy()
        q = q.detach().to(torch.float64).numpy()
        tips, dirs, normal, _ = self.forward(R, q[:, :3], q[:, 6:])
        return torch.from_numpy(tips), torch.from_numpy(dirs), torch.from_numpy(normal)

    def forward(self, R: np.ndarray, t: np.ndarray, ang: np.ndarray):
        """Global rotation R (B, 3, 3), wrist translation t (B, 3), (abd, flex) x 5 ang (B, 10) ->
        tips (B, 5, 3), dirs (B, 5, 3), normal (B, 3), aux = (MCP base points (B, 5, 3), abduction and
        flexion axes (B, 5, 2, 3), world frame), which the Jacobian needs.
        """
        B = R.shape[0]
        a = ang.reshape(B, _NF, 2)
        s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
        Rf = self.eye + s * self.K + (1 - c) * self.K2  # (B, 5, 2, 3, 3) abduction, flexion
        # hand-frame vectors as columns: tip and finger axis (turn with both joints), flexion axis (turns
        # with the abduction only), then the constant base point and abduction axis
        inner = np.concatenate([Rf[:, :, 1] @ self.local, np.broadcast_to(self.k_flex, (B, _NF, 3, 1))], axis=-1)
        hand = np.concatenate([self.base_R @ (Rf[:, :, 0] @ inner), np.broadcast_to(self.fixed, (B, _NF, 3, 2))],
                              axis=-1)
        world = R[:, None] @ hand  # (B, 5, 3, 5): one rotation for every vector
        base = self.scale * world[..., 3] + t[:, None]
        tips = self.scale * world[..., 0] + base
        dirs = world[..., 1] / np.linalg.norm(world[..., 1], axis=-1, keepdims=True)
        normal = R @ self.normal
        return tips, dirs, normal, (base, world[..., [4, 2]].swapaxes(-1, -2))


def _matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Inverse of ``euler_xyz_to_matrix``: R (B, 3, 3) = Rx(a) Ry(b) Rz(c) -> (B, 3)."""
    b = np.arcsin(np.clip(R[:, 0, 2], -1, 1))
    a = np.arctan2(-R[:, 1, 2], R[:, 2, 2])
    c = np.arctan2(-R[:, 0, 1], R[:, 0, 0])
    return np.stack([a, b, c], axis=-1)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotation taking src to dst (least squares). src, dst (B, P, 3) -> R (B, 3, 3)."""
    H = (src - src.mean(1, keepdims=True)).swapaxes(1, 2) @ (dst - dst.mean(1, keepdims=True))
    U, _, Vt = np.linalg.svd(H)
    V, Ut = Vt.swapaxes(1, 2), U.swapaxes(1, 2)
    D = np.ones((len(H), 3))
    D[:, 2] = np.sign(np.linalg.det(V @ Ut))
    return (V * D[:, None]) @ Ut


def _palm_frame(points: np.ndarray):
    """Centroid (3,) and unit normal (3,) (smallest principal axis, towards the camera) of points (M, 3)."""
    c = points.mean(0)
    q = points - c
    _, vecs = np.linalg.eigh(q.T @ q)
    n = vecs[:, 0]
    return c, (n if n @ c < 0 else -n)


def enumerate_assignments(tips: np.ndarray, centre: np.ndarray, cycle: list[int]):
    """Order-preserving maps of detected fingers onto model fingers.

    tips (f, 3) detected tips, centre (3,) palm centre, cycle: the model's fingers sorted by image angle
    round the palm with the palm facing the camera.  Returns a list of (assignment tuple, facing).
    """
    ang = np.arctan2(tips[:, 1] - centre[1], tips[:, 0] - centre[0])
    return list(_enumeration(tuple(int(i) for i in np.argsort(ang, kind="stable")), tuple(cycle)))


@functools.lru_cache(maxsize=1024)
def _enumeration(order: tuple[int, ...], cycle: tuple[int, ...]) -> tuple:
    """``enumerate_assignments`` given the detected fingers' angular order: a function of the order alone,
    cached (at most 5! orders x 5 finger counts per cycle; ~40 us a frame for up to 60 hypotheses)."""
    f = len(order)
    cycle = list(cycle)
    out, seen = [], set()
    for facing, cyc in (("palm", cycle), ("back", cycle[::-1])):
        for subset in itertools.combinations(range(_NF), f):  # positions along the cycle, kept in order
            fingers = [cyc[i] for i in subset]
            for shift in range(f):
                a = [0] * f
                for k, det in enumerate(order):
                    a[det] = fingers[(k + shift) % f]
                key = (tuple(a), facing)
                if key not in seen:
                    seen.add(key)
                    out.append(key)
    return tuple(out)


# skew(v).reshape(9) = v @ _SKEW_BASIS: one matmul instead of assembling nine components (17 -> 3 us)
_SKEW_BASIS = np.zeros((3, 9))
_SKEW_BASIS[[2, 1, 2, 0, 1, 0], [1, 2, 3, 5, 6, 7]] = [-1, 1, 1, -1, -1, 1]


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with skew(v) @ w = v x w."""
    return (v @ _SKEW_BASIS).reshape(*v.shape, 3)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (B, 3) -> rotation matrices (B, 3, 3) (Rodrigues)."""
    th = np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-12)
    K = _skew(w / th)
    th = th[..., None]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


class _Problem:
    """Batched Eq. 5 for B hypotheses; targets in model finger order: t_obs, d_obs (B, 5, 3), active (B, 5)
    bool (finger detected and assigned), n_obs (3,) observed palm normal.  numpy float64 throughout.

    The pose is (R, t, ang): rotation matrix, wrist translation and the 10 free finger angles; steps
    rotate R about world axes (R <- exp(dw) R), so the rotation columns of the Jacobian are plain cross
    products and there is no Euler singularity.
    """

    _ROWS_T = np.arange(15).reshape(_NF, 3, 1)  # tip rows of finger i, against its 2 columns
    _COLS_F = 6 + np.arange(10).reshape(_NF, 1, 2)
    _HALF = np.array([0.5] * 5 + [1.0])
    _TWO = np.array([2.0] * 5 + [1.0])

    def __init__(self, kin: StraightFingerKinematics, t_obs, d_obs, active, n_obs, cfg: InitConfig):
        self.kin = kin
        B = t_obs.shape[0]
        self.t_obs, self.d_obs, self.n_obs = t_obs, d_obs, np.ascontiguousarray(n_obs)
        a = active.astype(np.float64)  # (B, 5)
        self.skew_n_obs = _skew(n_obs)
        self.w_prior_rows = math.sqrt(cfg.w_prior) * np.repeat(a, 2, axis=1)  # (B, 10)
        self.eps = np.array([cfg.irls_eps_mm ** 2] * 5 + [cfg.irls_eps_rad ** 2] * 6)
        c = np.array([1.0] * 5 + [math.sqrt(cfg.w_dir)] * 5 + [math.sqrt(cfg.w_palm)])
        ones = np.ones((B, 1))
        self.c = c * np.concatenate([a, a, ones], 1)  # (B, 11) sqrt(weight) x active
        self.w_e = np.concatenate([a, cfg.w_dir * a, cfg.w_palm * ones], 1)  # (B, 11)
        self._J0 = None
        self.backend = cfg.backend

    def subset(self, keep: np.ndarray) -> "_Problem":
        """The problem of hypotheses ``keep`` only (their rows of every per-hypothesis array)."""
        sub = object.__new__(_Problem)
        sub.__dict__.update(self.__dict__)
        for name in ("t_obs", "d_obs", "w_prior_rows", "c", "w_e"):
            setattr(sub, name, getattr(self, name)[keep])
        sub._J0 = None
        return sub

    @property
    def J0(self) -> np.ndarray:
        """The constant part of the Jacobian (B, 43, 16): translation and prior rows (numpy solver only)."""
        if self._J0 is None:
            B = self.t_obs.shape[0]
            self._J0 = np.zeros((B, 43, 16))
            self._J0[:, :15, :3] = np.tile(np.eye(3), (_NF, 1))
            self._J0[:, 33 + np.arange(10), 6 + np.arange(10)] = self.w_prior_rows
        return self._J0

    def costs(self, R, t, ang) -> np.ndarray:
        """Eq. 5 (B,) alone; compiled (``_init_kernel``) unless ``numpy``."""
        if self.backend == "numpy":
            return self.evaluate(R, t, ang)[0]
        from . import _init_kernel as K

        return K.evaluate_batch(R, t, ang, self.t_obs, self.d_obs, self.n_obs, self.w_e, self.w_prior_rows,
                                self.kin.kernel_geometry)

    def evaluate(self, R, t, ang):
        """Pose (B, ...) -> (Eq. 5 (B,) mm, Eq. 5 + prior (B,), state for ``normal_equations``)."""
        tips, dirs, normal, aux = self.kin.forward(R, t, ang)
        rt, rd = tips - self.t_obs, dirs - self.d_obs
        rn = normal @ self.skew_n_obs  # normal x n_obs
        norms = np.linalg.norm(np.concatenate([rt, rd, rn[:, None]], 1), axis=-1)  # (B, 11): tips, chords, sin
        # tips stay mm; a chord c is the angle 2 asin(c / 2), a cross-product norm the angle asin(|x|)
        terms = np.concatenate([norms[:, :5], np.arcsin(np.minimum(norms[:, 5:] * self._HALF, 1.0)) * self._TWO], 1)
        e = (self.w_e * terms).sum(1)
        total = e + ((self.w_prior_rows * ang) ** 2).sum(1)
        return e, total, (R, t, ang, tips, dirs, normal, aux, rt, rd, rn, norms)

    def normal_equations(self, state):
        """IRLS-weighted Gauss-Newton system: (J^T J (B, 16, 16), J^T r (B, 16)).

        Rows are scaled by sqrt(c / |r|) (IRLS), so that at the current point the weighted squares sum
        to Eq. 5: Gauss-Newton on them minimises the sum of norms.
        """
        R, t, ang, tips, dirs, normal, (base, axes), rt, rd, rn, norms = state
        B = R.shape[0]
        w = (norms ** 2 + self.eps) ** -0.25 * self.c  # (B, 11)
        w_t, w_d, w_n = w[:, :5], w[:, 5:10], w[:, 10:]
        # rotation columns: d(v)/d(dw) = -skew(v) for every rotated vector v
        arms = np.concatenate([tips - t[:, None], dirs], 1)  # (B, 10, 3)
        Jrot = -_skew(arms) * w[:, :10, None, None]
        Jrot_n = (self.skew_n_obs @ _skew(normal)) * w_n[..., None]  # d(n x n_obs) = skew(n_obs) skew(n) dw
        # finger columns: rotation about the abduction / flexion axis
        lever = np.stack([tips - base, dirs], 2)  # (B, 5, 2, 3)
        # axis x lever = -skew(lever) @ axis, for both axes at once: (B, 5, [tip, dir], 3, [abd, flex])
        Jf = (_skew(lever) @ axes[:, :, None].swapaxes(-1, -2)) * -np.stack([w_t, w_d], 2)[..., None, None]
        J = self.J0.copy()
        J[:, :15, :3] *= np.repeat(w_t, 3, axis=1)[..., None]
        J[:, :30, 3:6] = Jrot.reshape(B, 30, 3)
        J[:, 30:33, 3:6] = Jrot_n
        J[:, self._ROWS_T, self._COLS_F] = Jf[:, :, 0]
        J[:, 15 + self._ROWS_T, self._COLS_F] = Jf[:, :, 1]
        r = np.concatenate([(rt * w_t[..., None]).reshape(B, 15), (rd * w_d[..., None]).reshape(B, 15), rn * w_n,
                            self.w_prior_rows * ang], 1)
        Jt = J.swapaxes(1, 2)
        return Jt @ J, (Jt @ r[..., None])[..., 0]


def init_hypotheses(model, obs, fingers, config: InitConfig | None = None, assignments=None,
                    palm_points: np.ndarray | None = None, last: torch.Tensor | None = None
                    ) -> InitHypotheses | None:
    """Solve Eq. 5 for the plausible finger assignments (the ``config.max_solved`` best starts), all at once.

    model: HandModel.  obs: the Observation the fingers came from.  fingers: a FingerDetection or a list
    of Finger.  assignments: optional list of assignment tuples (entry k = FINGERS index of detected
    finger k) to solve instead of the enumeration (e.g. the true one), all of them.  palm_points (M, 3): the hand
    without its fingers; default the detection's, or obs.points minus the fingers' pixels.  last: a
    pose (26,) (the tracker's last pose: see TrackerConfig.init_from_last) whose angles the undetected
    fingers take instead of the curl.
    Returns InitHypotheses sorted by cost, or None when no finger was detected.
    """
    cfg = config or InitConfig()
    if last is not None:
        last = torch.as_tensor(last).detach()
        if last.numel() != NUM_DOF:
            raise ValueError(f"last must be a pose of {NUM_DOF} numbers, got shape {tuple(last.shape)}")
        last = last.reshape(-1)
    if not len(fingers):
        return None
    with _single_thread(cfg.single_thread):
        return _solve(model, obs, fingers, cfg, assignments, palm_points, last)


def _solve(model, obs, fingers, cfg: InitConfig, assignments, palm_points, last) -> InitHypotheses | None:
    fl = list(fingers)
    t0 = time.perf_counter()
    kin = _kinematics(model)
    if palm_points is None:
        palm_points = getattr(fingers, "palm_points", None)
    if palm_points is None or len(palm_points) < 3:
        palm_points = _palm_points(obs, fl)
    if len(palm_points) < 3:
        return None
    if cfg.backend == "numba":
        from ._init_kernel import palm_frame

        centre, n_obs = palm_frame(np.ascontiguousarray(palm_points))
    else:
        centre, n_obs = _palm_frame(np.asarray(palm_points, dtype=np.float64))
    tips = np.stack([f.tip for f in fl]).astype(np.float64)
    dirs = np.stack([f.direction for f in fl]).astype(np.float64)
    if assignments is None:
        hyps = enumerate_assignments(tips, centre, kin.cycle)
    else:
        hyps = [(tuple(int(i) for i in a), facing) for a in assignments for facing in ("palm", "back")]
    B = len(hyps)
    A = np.array([h[0] for h in hyps], dtype=np.int64)  # (B, f)
    back = np.array([h[1] == "back" for h in hyps])
    if cfg.backend == "numba":  # the targets and the rigid starts in one compiled call
        from ._init_kernel import starts

        t_obs, d_obs, active, R, t = starts(A, back, tips, dirs, centre, n_obs, kin.rest_tips, kin.rest_dirs,
                                            kin.palm_centre, kin.palm_radius, kin.normal, kin.scale,
                                            float(cfg.finger_length_mm))
    else:
        t_obs = np.zeros((B, _NF, 3))
        d_obs = np.zeros((B, _NF, 3))
        active = np.zeros((B, _NF), dtype=bool)
        rows = np.arange(B)[:, None]
        t_obs[rows, A] = tips
        d_obs[rows, A] = dirs
        active[rows, A] = True
        R, t = _rigid_start(kin, A, back, tips, dirs, centre, n_obs, cfg)
    lo, hi = kin.free_limits
    ang = np.clip(np.zeros((B, 2 * _NF)), lo, hi)
    prob = _Problem(kin, t_obs, d_obs, active, n_obs, cfg)
    if assignments is None and cfg.max_solved is not None and B > cfg.max_solved:
        keep = np.argsort(prob.costs(R, t, ang), kind="stable")[: cfg.max_solved]
        hyps, active, R, t, ang = [hyps[i] for i in keep], active[keep], R[keep], t[keep], ang[keep]
        prob = prob.subset(keep)
    t1 = time.perf_counter()
    R, t, ang, e = _levenberg_marquardt(prob, R, t, ang, lo, hi, cfg)
    t2 = time.perf_counter()
    q = np.concatenate([t, _matrix_to_euler_xyz(R), ang], 1)
    theta = _full_theta(kin, q, active, cfg, last)
    order = np.argsort(e, kind="stable").tolist()
    return InitHypotheses(torch.from_numpy(theta[order]).float(), torch.from_numpy(e[order]).float(),
                          [hyps[i][0] for i in order], [hyps[i][1] for i in order],
                          {"start": (t1 - t0) * 1e3, "solve": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3})


def init_from_fingers(model, obs, fingers, config: InitConfig | None = None, assignments=None):
    """Best finger-based pose: (theta (26,) float32, cost float mm), or None without fingers.

    See ``init_hypotheses`` for the arguments.
    """
    h = init_hypotheses(model, obs, fingers, config, assignments)
    if h is None:
        return None
    return h.thetas[0], float(h.costs[0])


# --- pieces -----------------------------------------------------------------------------------------------
class _single_thread:
    """Run torch single-threaded inside the block.  The init's tensors are tiny: an intra-op thread
    hand-off buys nothing, and when the other core is busy every hand-off waits a scheduler quantum
    (measured: a (40, 43, 16) batched matmul 12 us alone, 7.8 ms with 2 threads on a loaded machine)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled

    def __enter__(self):
        self.n = torch.get_num_threads()
        if self.enabled and self.n != 1:
            torch.set_num_threads(1)

    def __exit__(self, *exc):
        if self.enabled and self.n != 1:
            torch.set_num_threads(self.n)


_KIN_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _kinematics(model) -> StraightFingerKinematics:
    """One StraightFingerKinematics per model and scale (its set-up runs the full model once)."""
    per_model = _KIN_CACHE.setdefault(model, {})
    kin = per_model.get(float(model.scale))
    if kin is None:
        kin = StraightFingerKinematics(model)
        c, tips = kin.palm_centre, kin.rest_joints[[4, 8, 12, 16, 20]]
        # palm facing the camera, the fingers' image angles round the palm centre give the cyclic order
        kin.cycle = np.argsort(np.arctan2(tips[:, 1] - c[1], tips[:, 0] - c[0])).tolist()
        per_model[float(model.scale)] = kin
    return kin


def _palm_points(obs, fingers) -> np.ndarray:
    """obs hand pixels minus every finger's pixels, back-projected: (M, 3)."""
    depth = obs.depth.numpy() if isinstance(obs.depth, torch.Tensor) else np.asarray(obs.depth)
    palm = depth > 0
    for f in fingers:
        if len(f.pixels):
            palm[f.pixels[:, 1], f.pixels[:, 0]] = False
    v, u = np.nonzero(palm)
    z = depth[v, u].astype(np.float64)
    cam = obs.camera
    return np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], axis=1)


def _rigid_targets(kin, A, back, tips, dirs, centre, n_obs, length: float) -> tuple[np.ndarray, np.ndarray]:
    """The point pairs the rigid start overlays: the open hand's assigned tips, finger anchors (``length``
    mm back along each finger) and palm centre and normal point, and their observed counterparts.

    A (B, f) assignments, back (B,) bool, tips/dirs (f, 3), centre/n_obs (3,) -> src, dst (B, 2f + 2, 3).
    """
    s, L = kin.scale, length
    mt, md = kin.rest_tips, kin.rest_dirs
    # the visible palm surface lies a sphere radius on the camera's side of the palm spheres' centres
    side = np.where(back, -1.0, 1.0)[:, None]  # palm side or back side faces the camera
    pc = s * kin.palm_centre + side * (s * kin.palm_radius) * kin.normal  # (B, 3)
    pn = pc + side * L * kin.normal
    src = np.concatenate([mt[A], mt[A] - L * md[A], pc[:, None], pn[:, None]], axis=1)  # (B, 2f + 2, 3)
    dst = np.broadcast_to(np.concatenate([tips, tips - L * dirs, centre[None], (centre + L * n_obs)[None]]),
                          src.shape)
    return src, dst


def _rigid_start(kin, A, back, tips, dirs, centre, n_obs, cfg: InitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Global pose of the open hand that best overlays the assigned tips, finger anchors and palm (the
    numpy solver's form; the compiled one is ``_init_kernel.starts``).

    A (B, f) assignments, back (B,) bool, tips/dirs (f, 3), centre/n_obs (3,) -> R (B, 3, 3), t (B, 3).
    """
    src, dst = _rigid_targets(kin, A, back, tips, dirs, centre, n_obs, cfg.finger_length_mm)
    R = _kabsch(src, dst)
    t = (dst - src @ R.swapaxes(1, 2)).mean(1)
    return R, t


def _levenberg_marquardt(prob: _Problem, R, t, ang, lo, hi, cfg: InitConfig):
    """Projected Levenberg-Marquardt with IRLS weights on all hypotheses at once.

    R (B, 3, 3), t (B, 3), ang (B, 10) -> the same, refined, and their Eq. 5 cost (B,).  One forward
    pass per iteration: the candidate's cost decides, per hypothesis, whether it replaces the current
    point; a rejected step is retried from the kept point with ten times the damping.
    """
    if prob.backend == "numba":
        from . import _init_kernel as K

        R, t, ang = (np.array(x, dtype=np.float64, order="C") for x in (R, t, ang))  # own copies: updated in place
        e = K.levenberg_marquardt(R, t, ang, lo, hi, prob.t_obs, prob.d_obs, prob.n_obs, prob.c, prob.w_e,
                                  prob.w_prior_rows, prob.eps, prob.kin.kernel_geometry, cfg.iters, cfg.damping)
        return R, t, ang, e
    B = R.shape[0]
    lam = np.full((B, 1), cfg.damping)
    e, best, state = prob.evaluate(R, t, ang)
    A, g = prob.normal_equations(state)
    diag_idx = np.arange(16)
    for it in range(cfg.iters):
        M = A.copy()
        # undetected fingers leave zero columns: the 1e-6 keeps the system regular
        M[:, diag_idx, diag_idx] += lam * A[:, diag_idx, diag_idx] + 1e-6 * lam
        delta = -np.linalg.solve(M, g[..., None])[..., 0]
        Rc = _exp_so3(delta[:, 3:6]) @ R
        tc = t + delta[:, :3]
        ac = np.minimum(np.maximum(ang + delta[:, 6:], lo), hi)
        ce, ctot, cstate = prob.evaluate(Rc, tc, ac)
        ok = ctot < best
        ok1, ok2 = ok[:, None], ok[:, None, None]
        R, t, ang = np.where(ok2, Rc, R), np.where(ok1, tc, t), np.where(ok1, ac, ang)
        best, e = np.where(ok, ctot, best), np.where(ok, ce, e)
        if it == cfg.iters - 1:
            break  # the last step's system would go unused
        Ac, gc = prob.normal_equations(cstate)
        A, g = np.where(ok2, Ac, A), np.where(ok1, gc, g)
        lam = np.clip(np.where(ok1, lam * 0.3, lam * 10.0), 1e-7, 1e7)
    return R, t, ang, e


def _full_theta(kin: StraightFingerKinematics, q: np.ndarray, active: np.ndarray, cfg: InitConfig,
                last: torch.Tensor | None = None) -> np.ndarray:
    """q (B, 16) + detected mask (B, 5) -> theta (B, 26), float64: straight detected fingers, undetected
    ones curled or, given ``last`` (26,), at its angles; clamped into the joint limits."""
    lo, hi = kin.limits
    if last is not None:
        other = last.detach().to(torch.float64).numpy()
    else:
        other = np.zeros(NUM_DOF)
        other[kin.curl_cols] = np.asarray(cfg.curl)[:, None] * hi[kin.curl_cols]
    if cfg.backend == "numba":
        from ._init_kernel import full_theta

        return full_theta(np.ascontiguousarray(q), active, kin.free, kin.finger_cols, other, lo, hi)
    theta = np.zeros((q.shape[0], NUM_DOF))
    theta[:, kin.free] = q
    keep = np.ones(theta.shape, dtype=bool)
    keep[:, kin.finger_cols] = np.repeat(active, 4, axis=1)
    return np.clip(np.where(keep, theta, other), lo, hi)
