"""Partial ICP steps (paper Sec. 3 after its ref. [16]): every step, every particle updates one randomly
chosen parameter by a 1-D Gauss-Newton step on the cost's residuals.

Forward-mode AD (``torch.func.jvp`` along the chosen parameter) gives the residuals r and their
derivative J = dr/dtheta_j in one pass; the 1-D Gauss-Newton step is -<r, J> / <J, J>.  The
nearest-sphere correspondences are recomputed inside every residual evaluation.  The step is capped
per parameter (mm for position, rad for angles) so a flat or kinked residual cannot blow it up, and
the move is clamped into the joint limits.

The subset variant (``gauss_newton_subset_step_t``, the issue's "small random subset") moves s random
parameters per step by a damped s x s Gauss-Newton solve.
"""
from __future__ import annotations

from typing import Callable

import torch


def _pairs(out):
    return out if isinstance(out, (tuple, list)) else (out,)


def gauss_newton_step_t(residual_fn: Callable, theta_t: torch.Tensor, param: torch.Tensor, max_step: torch.Tensor,
                        lower: torch.Tensor, upper: torch.Tensor):
    """``gauss_newton_step`` in the hot path's layout, particles last.

    theta_t (D, N); param (N,); max_step (D,); lower, upper (D, 1).  ``residual_fn(theta_t)`` returns one
    (R, N) tensor or a tuple of them (the cost's three terms, reduced separately instead of concatenated).
    Returns (theta_t' (D, N), energy (N,) at the input theta).
    """
    d = theta_t.shape[0]
    dof = torch.arange(d, device=param.device, dtype=param.dtype)  # param's dtype: an int32 compare compiles cheaper
    tangent = (dof[:, None] == param[None]).to(theta_t.dtype)  # (D, N)
    r, jr = torch.func.jvp(residual_fn, (theta_t,), (tangent,))
    r, jr = _pairs(r), _pairs(jr)
    g = sum((a * b).sum(0) for a, b in zip(r, jr))
    h = sum((b * b).sum(0) for b in jr)
    e = sum((a * a).sum(0) for a in r)
    cap = max_step[param]
    delta = torch.clamp(-g / (h + 1e-9), -cap, cap)
    theta_new = theta_t + delta * tangent
    return torch.maximum(torch.minimum(theta_new, upper), lower), e


def gauss_newton_step(residual_fn: Callable[[torch.Tensor], torch.Tensor], theta: torch.Tensor,
                      param: torch.Tensor, max_step: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor):
    """One partial step. theta (N, D); param (N,) chosen parameter per particle; max_step (D,).

    Returns (theta' (N, D), energy (N,) at the *input* theta).
    """
    tangent = torch.nn.functional.one_hot(param, theta.shape[-1]).to(theta.dtype)
    r, jr = torch.func.jvp(residual_fn, (theta,), (tangent,))
    g = (r * jr).sum(-1)
    h = (jr * jr).sum(-1)
    cap = max_step[param]
    delta = torch.clamp(-g / (h + 1e-9), -cap, cap)
    theta_new = theta + delta[:, None] * tangent
    theta_new = torch.maximum(torch.minimum(theta_new, upper), lower)
    return theta_new, (r * r).sum(-1)


def _cholesky_solve_small(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve A x = b for many small SPD systems, unrolled. A (s, s, N), b (s, N) -> x (s, N).

    Written out elementwise (s is 2-6) because inductor fails to compile ``torch.linalg.solve`` inside
    the optimizer's scan (torch 2.13), and because N independent s x s solves are a few vector ops."""
    s = A.shape[0]
    L = [[None] * s for _ in range(s)]
    for i in range(s):
        for j in range(i + 1):
            acc = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), torch.zeros_like(A[i, j]))
            L[i][j] = acc.clamp_min(1e-12).sqrt() if i == j else acc / L[j][j]
    y = []
    for i in range(s):
        y.append((b[i] - sum((L[i][k] * y[k] for k in range(i)), torch.zeros_like(b[i]))) / L[i][i])
    x = [None] * s
    for i in reversed(range(s)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, s)), torch.zeros_like(b[i]))) / L[i][i]
    return torch.stack(x)


def gauss_newton_subset_step_t(residual_fn: Callable, nearest_fn: Callable, theta_t: torch.Tensor,
                               params: torch.Tensor, max_step: torch.Tensor, lower: torch.Tensor,
                               upper: torch.Tensor, damping: float = 1e-3):
    """Gauss-Newton on a random subset of s parameters per particle, particles last.

    theta_t (D, N); params (N, s) distinct indices; lower, upper (D, 1).  ``nearest_fn(theta_t)`` gives
    the correspondences (S, N) once; ``residual_fn(theta_t, idx)`` the residual terms with them fixed.
    The s directional derivatives come from one jvp on the particles repeated s times with the same
    correspondences, so the nearest-sphere table (the step's dominant cost) is built once, not s times.
    The s x s normal equations get Levenberg damping.  Returns (theta_t' (D, N), energy (N,) at the input).
    """
    d, n = theta_t.shape
    s = params.shape[1]
    idx = nearest_fn(theta_t)  # (S, N)
    rep = theta_t[:, None, :].expand(d, s, n).reshape(d, s * n)
    idx_rep = idx[:, None, :].expand(idx.shape[0], s, n).reshape(idx.shape[0], s * n)
    pt = params.T  # (s, N)
    dof = torch.arange(d, device=params.device, dtype=params.dtype)
    tangent = (dof[:, None, None] == pt[None]).to(theta_t.dtype)  # (D, s, N)
    r, jr = torch.func.jvp(lambda t: residual_fn(t, idx_rep), (rep,), (tangent.reshape(d, s * n),))
    r, jr = _pairs(r), _pairs(jr)
    r = [a.reshape(a.shape[0], s, n)[:, 0] for a in r]  # (R, N): every copy has the same residuals
    J = [b.reshape(b.shape[0], s, n) for b in jr]  # (R, s, N)
    A = sum((b[:, :, None] * b[:, None]).sum(0) for b in J)  # (s, s, N)
    g = sum((b * a[:, None]).sum(0) for a, b in zip(r, J))  # (s, N)
    e = sum((a * a).sum(0) for a in r)
    eye = torch.eye(s, dtype=A.dtype, device=A.device)[:, :, None]
    A = A + eye * (damping * A.diagonal(dim1=0, dim2=1).T[None] + 1e-6)
    delta = _cholesky_solve_small(A, -g)  # (s, N)
    cap = max_step[pt]
    delta = torch.clamp(delta, -cap, cap)
    theta_new = theta_t + (delta[None] * tangent).sum(1)
    return torch.maximum(torch.minimum(theta_new, upper), lower), e


def full_jacobian_t(residual_fn: Callable, theta_t: torch.Tensor):
    """Residuals and their Jacobian on all D parameters by forward-mode AD, particles last.

    theta_t (D, N); ``residual_fn(theta_t)`` returns one (R, N) tensor or a tuple of them, a function of
    each particle's column alone (fixed correspondences).  The D directional derivatives are one ``jvp``
    on the particles repeated D times along the identity: columns j * N + n hold particle n moved along
    parameter j.  Returns (residuals [(R, N)], Jacobians [(R, D, N)]), one per residual tensor.
    """
    d, n = theta_t.shape
    rep = theta_t[:, None, :].expand(d, d, n).reshape(d, d * n).contiguous()
    eye = torch.eye(d, dtype=theta_t.dtype, device=theta_t.device)
    tangent = eye[:, :, None].expand(d, d, n).reshape(d, d * n).contiguous()
    r, jr = torch.func.jvp(residual_fn, (rep,), (tangent,))
    r, jr = _pairs(r), _pairs(jr)
    return [a.reshape(a.shape[0], d, n)[:, 0] for a in r], [b.reshape(b.shape[0], d, n) for b in jr]


def normal_equations_t(r, J):
    """Gauss-Newton's normal equations of residual terms r [(R, N)] and Jacobians J [(R, D, N)]:
    (A = J^T J (N, D, D), g = J^T r (N, D), E = r^T r (N,))."""
    A = sum(torch.einsum("rin,rjn->nij", b, b) for b in J)
    g = sum(torch.einsum("rin,rn->ni", b, a) for a, b in zip(r, J))
    e = sum((a * a).sum(0) for a in r)
    return A, g, e


def lm_delta(A: torch.Tensor, g: torch.Tensor, lam: torch.Tensor, max_step: torch.Tensor,
             floor: float = 1e-3) -> torch.Tensor:
    """The Levenberg-Marquardt step of normal equations A (N, D, D), g (N, D) with damping lam (N,):
    (A + lam * (diag(A) + floor)) delta = -g, Marquardt's scaling (each parameter damped by its own
    curvature, so mm and radians need no common unit; ``floor`` keeps a parameter no residual sees
    solvable).  Each parameter's move is then clamped to max_step (D,): shrinking the whole step instead
    (its direction kept) let one saturated parameter stall the others (8 perturbed starts of one frame,
    6 steps: 19.5 mm mean joint error against 13.9 clamped).  Returns delta (N, D)."""
    diag = A.diagonal(dim1=-2, dim2=-1)
    damped = A + torch.diag_embed(lam[:, None] * (diag + floor))
    L, _ = torch.linalg.cholesky_ex(damped)
    delta = torch.cholesky_solve(-g[..., None], L)[..., 0]
    return torch.maximum(torch.minimum(delta, max_step), -max_step)
