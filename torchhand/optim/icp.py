"""Partial ICP steps (paper Sec. 3 after its ref. [16]): every step, every particle updates one randomly
chosen parameter by a 1-D Gauss-Newton step on the cost's residuals.

Forward-mode AD (``torch.func.jvp`` along the chosen parameter) gives the residuals r and their
derivative J = dr/dtheta_j in one pass; the 1-D Gauss-Newton step is -<r, J> / <J, J>.  The
nearest-sphere correspondences are recomputed inside every residual evaluation.  The step is capped
per parameter (mm for position, rad for angles) so a flat or kinked residual cannot blow it up, and
the move is clamped into the joint limits.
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
    tangent = (torch.arange(d, device=param.device)[:, None] == param[None]).to(theta_t.dtype)  # (D, N)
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


def gauss_newton_subset_step(residual_fn: Callable[[torch.Tensor], torch.Tensor], theta: torch.Tensor,
                             params: torch.Tensor, max_step: torch.Tensor, lower: torch.Tensor | None,
                             upper: torch.Tensor | None, damping: float = 1e-3):
    """Gauss-Newton on a random subset of s parameters per particle. params (N, s) distinct indices.

    The s directional derivatives come from one jvp on the particles repeated s times; the s x s
    normal equations are solved per particle with Levenberg damping.  Returns (theta', energy (N,)).
    """
    n, d = theta.shape
    s = params.shape[1]
    tangents = torch.nn.functional.one_hot(params, d).to(theta.dtype)  # (N, s, D)
    rep = theta[:, None].expand(n, s, d).reshape(n * s, d)
    r, jr = torch.func.jvp(residual_fn, (rep,), (tangents.reshape(n * s, d),))
    r = r.reshape(n, s, -1)[:, 0]
    J = jr.reshape(n, s, -1)  # (N, s, R)
    A = J @ J.transpose(1, 2)
    A = A + damping * torch.diag_embed(A.diagonal(dim1=1, dim2=2) + 1e-6)
    b = -(J @ r[:, :, None])
    delta = torch.linalg.solve(A, b)[..., 0]  # (N, s)
    cap = max_step[params]
    delta = torch.clamp(delta, -cap, cap)
    theta_new = theta + (delta[:, :, None] * tangents).sum(1)
    if lower is not None:  # None: the caller clamps
        theta_new = torch.maximum(torch.minimum(theta_new, upper), lower)
    return theta_new, (r * r).sum(-1)
