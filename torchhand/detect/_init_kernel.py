"""The initialization's numerics as compiled loops: the Levenberg-Marquardt solve
(``init_pose._levenberg_marquardt``), the Eq. 5 ranking of the starts, the palm frame, the hypotheses'
targets and rigid fits, and the final pose assembly (``init_pose._full_theta``).

Same algorithm and float64 maths as the numpy solver in ``init_pose`` (``_Problem``, which stays the
readable reference: a test holds the two together), one hypothesis at a time.  Why compiled: the numpy
solver's arrays are at most 8 x 43 x 16, so its time is the ~45 numpy calls per iteration (~1 us each
when the caches are warm, several times that in the tracker, where 40 ms of optimizer run between two
initializations).  Numba turns them into one call with no Python in the loop.

Arrays (float64, C-contiguous): R (B, 3, 3), t (B, 3), ang (B, 10) (abduction, flexion) x 5 fingers;
targets t_obs, d_obs (B, 5, 3) in model finger order, n_obs (3,); the per-residual weights of
``_Problem``: c (B, 11) sqrt(weight) x active, w_e (B, 11), w_prior (B, 10), eps (11,); the straight-finger
kinematics ``geom`` (see ``kinematics_arrays``).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_NF = 5


def kinematics_arrays(kin) -> tuple:
    """The StraightFingerKinematics buffers the kernel reads, as one tuple of contiguous float64 arrays."""
    c = np.ascontiguousarray
    return (float(kin.scale), c(kin.base_R), c(kin.K), c(kin.K2), c(kin.local), c(kin.k_flex[..., 0]),
            c(kin.base_t), c(kin.k_abd), c(kin.normal))


@njit(cache=True, fastmath=False)
def _matmul(A, B, out):
    """out = A @ B for small matrices, each entry summed in index order."""
    for a in range(out.shape[0]):
        for col in range(out.shape[1]):
            acc = 0.0
            for b in range(A.shape[1]):
                acc += A[a, b] * B[b, col]
            out[a, col] = acc


@njit(cache=True, fastmath=False)
def _forward(R, t, ang, geom, tips, dirs, base, axes, normal):
    """One hypothesis: R (3, 3), t (3,), ang (10,) -> fills tips, dirs, base (5, 3), axes (5, 2, 3) (abduction,
    flexion axis, world frame) and normal (3,).  ``StraightFingerKinematics.forward`` for B = 1."""
    scale, base_R, K, K2, local, k_flex, base_t, k_abd, n_model = geom
    rot = np.empty((2, 3, 3))
    hand = np.empty((3, 5))  # columns: tip offset, finger axis, flexion axis, base point, abduction axis
    inner = np.empty((3, 3))
    tmp = np.empty((3, 3))
    world = np.empty((3, 5))
    for i in range(_NF):
        for j in range(2):
            s, co = math.sin(ang[2 * i + j]), math.cos(ang[2 * i + j])
            for a in range(3):
                for b in range(3):
                    rot[j, a, b] = (1.0 if a == b else 0.0) + s * K[i, j, a, b] + (1.0 - co) * K2[i, j, a, b]
        _matmul(rot[1], local[i], inner[:, :2])  # inner = [Rflex @ local (tip, axis), k_flex]
        inner[:, 2] = k_flex[i]
        _matmul(rot[0], inner, tmp)
        _matmul(base_R[i], tmp, hand[:, :3])  # hand = [base_R @ Rabd @ inner, base_t, k_abd]
        hand[:, 3] = base_t[i]
        hand[:, 4] = k_abd[i]
        _matmul(R, hand, world)
        nd = 0.0
        for a in range(3):
            base[i, a] = scale * world[a, 3] + t[a]
            tips[i, a] = scale * world[a, 0] + base[i, a]
            dirs[i, a] = world[a, 1]
            axes[i, 0, a] = world[a, 4]
            axes[i, 1, a] = world[a, 2]
            nd += world[a, 1] * world[a, 1]
        nd = math.sqrt(nd)
        for a in range(3):
            dirs[i, a] /= nd
    for a in range(3):
        normal[a] = R[a, 0] * n_model[0] + R[a, 1] * n_model[1] + R[a, 2] * n_model[2]


@njit(cache=True, fastmath=False)
def _cross(u, v, out):
    out[0] = u[1] * v[2] - u[2] * v[1]
    out[1] = u[2] * v[0] - u[0] * v[2]
    out[2] = u[0] * v[1] - u[1] * v[0]


@njit(cache=True, fastmath=False)
def _evaluate(t_obs, d_obs, n_obs, w_e, w_prior, ang, tips, dirs, normal, norms):
    """Eq. 5 and Eq. 5 + prior of one hypothesis from its forward pass; fills norms (11,) (tips, chords,
    sine of the palm angle), which the normal equations reuse."""
    rn = np.empty(3)
    _cross(normal, n_obs, rn)
    e = 0.0
    for i in range(_NF):
        st, sd = 0.0, 0.0
        for a in range(3):
            st += (tips[i, a] - t_obs[i, a]) ** 2
            sd += (dirs[i, a] - d_obs[i, a]) ** 2
        norms[i] = math.sqrt(st)
        norms[_NF + i] = math.sqrt(sd)
    norms[10] = math.sqrt(rn[0] ** 2 + rn[1] ** 2 + rn[2] ** 2)
    for i in range(_NF):
        e += w_e[i] * norms[i]
        e += w_e[_NF + i] * (2.0 * math.asin(min(norms[_NF + i] * 0.5, 1.0)))  # chord -> angle
    e += w_e[10] * math.asin(min(norms[10], 1.0))  # |n x n_obs| -> angle
    total = e
    for j in range(2 * _NF):
        total += (w_prior[j] * ang[j]) ** 2
    return e, total


@njit(cache=True, fastmath=False)
def _normal_equations(t, ang, t_obs, d_obs, n_obs, c, eps, w_prior, tips, dirs, base, axes, normal, norms, A, g):
    """IRLS-weighted Gauss-Newton system of one hypothesis: fills A (16, 16) = J^T J and g (16,) = J^T r.
    Rows and columns as ``_Problem.normal_equations``: 15 tip rows, 15 direction rows, 3 palm-normal
    rows, 10 prior rows; columns 3 translation, 3 rotation (about world axes), 10 finger angles."""
    J = np.zeros((43, 16))
    r = np.empty(43)
    w = np.empty(11)
    for k in range(11):
        w[k] = (norms[k] ** 2 + eps[k]) ** -0.25 * c[k]
    v = np.empty(3)
    out = np.empty(3)
    for i in range(_NF):
        for part in range(2):  # tip, then direction
            wk = w[part * _NF + i]
            row = part * 15 + 3 * i
            for a in range(3):
                if part == 0:
                    v[a] = tips[i, a] - t[a]  # rotation arm
                    r[row + a] = (tips[i, a] - t_obs[i, a]) * wk
                    J[row + a, a] = wk
                else:
                    v[a] = dirs[i, a]
                    r[row + a] = (dirs[i, a] - d_obs[i, a]) * wk
            # d(v)/d(dw) = -skew(v): column b of -skew(v) is v x e_b
            J[row + 0, 4], J[row + 0, 5] = v[2] * wk, -v[1] * wk
            J[row + 1, 3], J[row + 1, 5] = -v[2] * wk, v[0] * wk
            J[row + 2, 3], J[row + 2, 4] = v[1] * wk, -v[0] * wk
            # finger columns: axis x lever (lever: tip - MCP base, or the direction)
            for a in range(3):
                v[a] = tips[i, a] - base[i, a] if part == 0 else dirs[i, a]
            for j in range(2):
                _cross(axes[i, j], v, out)
                for a in range(3):
                    J[row + a, 6 + 2 * i + j] = out[a] * wk
    rn = np.empty(3)
    _cross(normal, n_obs, rn)
    wn = w[10]
    # d(n x n_obs)/d(dw) = skew(n_obs) skew(n): entry (a, b) = n_obs x (n x e_b) component a
    e_b = np.zeros(3)
    nxe = np.empty(3)
    for b in range(3):
        e_b[:] = 0.0
        e_b[b] = 1.0
        _cross(normal, e_b, nxe)
        _cross(n_obs, nxe, out)
        for a in range(3):
            J[30 + a, 3 + b] = out[a] * wn
    for a in range(3):
        r[30 + a] = rn[a] * wn
    for j in range(2 * _NF):
        J[33 + j, 6 + j] = w_prior[j]
        r[33 + j] = w_prior[j] * ang[j]
    # J^T J and J^T r over each column's nonzero rows only (~10 of 43; the solve of 8 starts 0.17 -> 0.15
    # ms): the skipped terms are exact zeros (J is finite), and adding a zero to the running sum, which
    # starts at +0.0 and so is never -0.0, leaves it unchanged, so every entry is bitwise the dense loop's
    rows = np.empty((16, 43), np.int64)
    count = np.zeros(16, np.int64)
    for k in range(43):
        for p in range(16):
            if J[k, p] != 0.0:
                rows[p, count[p]] = k
                count[p] += 1
    for p in range(16):
        acc = 0.0
        for m in range(count[p]):
            acc += J[rows[p, m], p] * r[rows[p, m]]
        g[p] = acc
        for q in range(p, 16):
            acc = 0.0
            for m in range(count[p]):
                acc += J[rows[p, m], p] * J[rows[p, m], q]
            A[p, q] = acc
            A[q, p] = acc


@njit(cache=True, fastmath=False)
def _solve_spd(M, b, x):
    """x = M^-1 b for a symmetric positive definite M (16, 16), by Cholesky (M is overwritten)."""
    n = M.shape[0]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        d = math.sqrt(s)
        M[j, j] = d
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s -= M[i, k] * M[j, k]
            M[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= M[i, k] * x[k]
        x[i] = s / M[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= M[k, i] * x[k]
        x[i] = s / M[i, i]


@njit(cache=True, fastmath=False)
def _exp_so3_left(w, R, out):
    """out = exp(skew(w)) @ R (Rodrigues), w (3,)."""
    th = max(math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2), 1e-12)
    x, y, z = w[0] / th, w[1] / th, w[2] / th
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c1 = math.sin(th), 1.0 - math.cos(th)
    KK = np.empty((3, 3))
    _matmul(K, K, KK)
    E = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            E[a, b] = (1.0 if a == b else 0.0) + s * K[a, b] + c1 * KK[a, b]
    _matmul(E, R, out)


@njit(cache=True, fastmath=False, nogil=True)
def evaluate_batch(R, t, ang, t_obs, d_obs, n_obs, w_e, w_prior, geom):
    """Eq. 5 (B,) of every hypothesis (``_Problem.evaluate``'s first output)."""
    B = R.shape[0]
    e = np.empty(B)
    tips, dirs, base = np.empty((_NF, 3)), np.empty((_NF, 3)), np.empty((_NF, 3))
    axes, normal, norms = np.empty((_NF, 2, 3)), np.empty(3), np.empty(11)
    for h in range(B):
        _forward(R[h], t[h], ang[h], geom, tips, dirs, base, axes, normal)
        e[h] = _evaluate(t_obs[h], d_obs[h], n_obs, w_e[h], w_prior[h], ang[h], tips, dirs, normal, norms)[0]
    return e


@njit(cache=True, fastmath=False, nogil=True)
def levenberg_marquardt(R, t, ang, lo, hi, t_obs, d_obs, n_obs, c, w_e, w_prior, eps, geom, iters, damping):
    """``init_pose._levenberg_marquardt`` on every hypothesis; R, t, ang are updated in place.  Returns
    the Eq. 5 cost (B,) of the final poses."""
    B = R.shape[0]
    e_out = np.empty(B)
    tips, dirs, base = np.empty((_NF, 3)), np.empty((_NF, 3)), np.empty((_NF, 3))
    axes, normal, norms = np.empty((_NF, 2, 3)), np.empty(3), np.empty(11)
    A, g, M, delta = np.empty((16, 16)), np.empty(16), np.empty((16, 16)), np.empty(16)
    Rc, tc, ac = np.empty((3, 3)), np.empty(3), np.empty(2 * _NF)
    for h in range(B):
        lam = damping
        _forward(R[h], t[h], ang[h], geom, tips, dirs, base, axes, normal)
        e, best = _evaluate(t_obs[h], d_obs[h], n_obs, w_e[h], w_prior[h], ang[h], tips, dirs, normal, norms)
        _normal_equations(t[h], ang[h], t_obs[h], d_obs[h], n_obs, c[h], eps, w_prior[h], tips, dirs, base, axes,
                          normal, norms, A, g)
        for it in range(iters):
            for p in range(16):
                for q in range(16):
                    M[p, q] = A[p, q]
                # undetected fingers leave zero columns: the 1e-6 keeps the system regular
                M[p, p] += lam * A[p, p] + 1e-6 * lam
            _solve_spd(M, g, delta)
            for p in range(16):
                delta[p] = -delta[p]
            _exp_so3_left(delta[3:6], R[h], Rc)
            for a in range(3):
                tc[a] = t[h, a] + delta[a]
            for j in range(2 * _NF):
                ac[j] = min(max(ang[h, j] + delta[6 + j], lo[j]), hi[j])
            _forward(Rc, tc, ac, geom, tips, dirs, base, axes, normal)
            ce, ctot = _evaluate(t_obs[h], d_obs[h], n_obs, w_e[h], w_prior[h], ac, tips, dirs, normal, norms)
            ok = ctot < best
            if ok:
                R[h, :, :] = Rc
                t[h, :] = tc
                ang[h, :] = ac
                best, e = ctot, ce
            if it == iters - 1:
                break  # the last step's system would go unused
            if ok:
                _normal_equations(t[h], ang[h], t_obs[h], d_obs[h], n_obs, c[h], eps, w_prior[h], tips, dirs,
                                  base, axes, normal, norms, A, g)
            lam = min(max(lam * 0.3 if ok else lam * 10.0, 1e-7), 1e7)
        e_out[h] = e
    return e_out


@njit(cache=True, fastmath=False, nogil=True)
def palm_frame(points):
    """``init_pose._palm_frame``: centroid (3,) and unit normal (3,) (smallest principal axis, towards the
    camera) of points (M, 3), any float dtype, in one pass over them instead of four array passes."""
    n = points.shape[0]
    c = np.zeros(3)
    for i in range(n):
        for a in range(3):
            c[a] += points[i, a]
    c /= n
    S = np.zeros((3, 3))
    q = np.empty(3)
    for i in range(n):
        for a in range(3):
            q[a] = points[i, a] - c[a]
        for a in range(3):
            for b in range(a, 3):
                S[a, b] += q[a] * q[b]
    for a in range(3):
        for b in range(a):
            S[a, b] = S[b, a]
    _, vecs = np.linalg.eigh(S)
    normal = np.ascontiguousarray(vecs[:, 0])
    if normal @ c >= 0:
        normal = -normal
    return c, normal


@njit(cache=True, fastmath=False, nogil=True)
def starts(A, back, tips, dirs, centre, n_obs, rest_tips, rest_dirs, palm_centre, palm_radius, normal, scale,
           length):
    """Every hypothesis' targets and rigid start (``init_pose._solve`` and ``_rigid_targets``), in one call.

    A (B, f) int64 assignments (entry k = model finger of detected finger k), back (B,) bool, tips, dirs
    (f, 3), centre, n_obs (3,); the straight open hand: rest_tips, rest_dirs (5, 3), palm_centre, normal
    (3,), palm_radius, scale; length: the direction anchors' distance (mm).  Returns t_obs, d_obs (B, 5, 3)
    (zero where unassigned), active (B, 5) bool, R (B, 3, 3), t (B, 3).  Each entry is computed with the
    numpy form's operations in its order (its src / dst broadcasts), so the fit sees the same numbers.
    """
    B, f = A.shape
    t_obs = np.zeros((B, _NF, 3))
    d_obs = np.zeros((B, _NF, 3))
    active = np.zeros((B, _NF), np.bool_)
    P = 2 * f + 2
    src = np.empty((B, P, 3))
    dst = np.empty((B, P, 3))
    sp = np.empty(3)
    for a in range(3):
        sp[a] = scale * palm_centre[a]
    sr = scale * palm_radius
    for h in range(B):
        side = -1.0 if back[h] else 1.0
        for k in range(f):
            m = A[h, k]
            active[h, m] = True
            for a in range(3):
                t_obs[h, m, a] = tips[k, a]
                d_obs[h, m, a] = dirs[k, a]
                src[h, k, a] = rest_tips[m, a]
                src[h, f + k, a] = rest_tips[m, a] - length * rest_dirs[m, a]
        for a in range(3):
            pc = sp[a] + (side * sr) * normal[a]
            src[h, 2 * f, a] = pc
            src[h, 2 * f + 1, a] = pc + (side * length) * normal[a]
        for k in range(f):
            for a in range(3):
                dst[h, k, a] = tips[k, a]
                dst[h, f + k, a] = tips[k, a] - length * dirs[k, a]
        for a in range(3):
            dst[h, 2 * f, a] = centre[a]
            dst[h, 2 * f + 1, a] = centre[a] + length * n_obs[a]
    R, t = rigid_fit(src, dst)
    return t_obs, d_obs, active, R, t


@njit(cache=True, fastmath=False, nogil=True)
def rigid_fit(src, dst):
    """Least-squares rigid motion taking src to dst, per hypothesis: src, dst (B, P, 3) -> R (B, 3, 3), t (B, 3)
    with dst ~ src @ R^T + t.  The numpy solver's Kabsch SVD (``init_pose._kabsch``) here as Horn's
    quaternion form (the same optimal rotation, never a reflection): the unit quaternion is the top
    eigenvector of a symmetric 4 x 4 matrix of the cross-covariance.  Why: a 3 x 3 SVD through numba's
    LAPACK binding costs as much per call as numpy's batched one for all hypotheses (183 vs 169 us for
    40); the 4 x 4 symmetric eigensolver is cheaper."""
    B, P = src.shape[0], src.shape[1]
    R = np.empty((B, 3, 3))
    t = np.empty((B, 3))
    H = np.empty((3, 3))
    N = np.empty((4, 4))
    ms, md = np.empty(3), np.empty(3)
    for h in range(B):
        for a in range(3):
            s0, d0 = 0.0, 0.0
            for p in range(P):
                s0 += src[h, p, a]
                d0 += dst[h, p, a]
            ms[a], md[a] = s0 / P, d0 / P
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for p in range(P):
                    acc += (src[h, p, a] - ms[a]) * (dst[h, p, b] - md[b])
                H[a, b] = acc
        sxx, sxy, sxz = H[0, 0], H[0, 1], H[0, 2]
        syx, syy, syz = H[1, 0], H[1, 1], H[1, 2]
        szx, szy, szz = H[2, 0], H[2, 1], H[2, 2]
        N[0, 0], N[0, 1], N[0, 2], N[0, 3] = sxx + syy + szz, syz - szy, szx - sxz, sxy - syx
        N[1, 1], N[1, 2], N[1, 3] = sxx - syy - szz, sxy + syx, szx + sxz
        N[2, 2], N[2, 3] = -sxx + syy - szz, syz + szy
        N[3, 3] = -sxx - syy + szz
        for a in range(4):
            for b in range(a):
                N[a, b] = N[b, a]
        _, vecs = np.linalg.eigh(N)
        w, x, y, z = vecs[0, 3], vecs[1, 3], vecs[2, 3], vecs[3, 3]
        Rh = R[h]
        Rh[0, 0], Rh[0, 1], Rh[0, 2] = w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)
        Rh[1, 0], Rh[1, 1], Rh[1, 2] = 2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)
        Rh[2, 0], Rh[2, 1], Rh[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        for a in range(3):
            acc = 0.0
            for p in range(P):
                acc += dst[h, p, a] - (src[h, p, 0] * Rh[a, 0] + src[h, p, 1] * Rh[a, 1] + src[h, p, 2] * Rh[a, 2])
            t[h, a] = acc / P
    return R, t


@njit(cache=True, fastmath=False, nogil=True)
def full_theta(q, active, free, finger_cols, other, lo, hi):
    """``init_pose._full_theta`` after its defaults: q (B, 16) the solved DOFs, active (B, 5) bool, free
    (16,) their columns, finger_cols (20,) the finger-major columns of the 5 x 4 finger angles, other
    (26,) the undetected fingers' angles -> theta (B, 26), clamped into [lo, hi] (np.clip's order: max,
    then min)."""
    B = q.shape[0]
    n = other.shape[0]
    theta = np.empty((B, n))
    for h in range(B):
        row = np.zeros(n)
        for j in range(free.shape[0]):
            row[free[j]] = q[h, j]
        for i in range(finger_cols.shape[0]):
            if not active[h, i // 4]:
                row[finger_cols[i]] = other[finger_cols[i]]
        for j in range(n):
            theta[h, j] = min(max(row[j], lo[j]), hi[j])
    return theta
