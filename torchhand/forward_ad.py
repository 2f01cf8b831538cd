"""Forward-mode AD's one-time set-up, shared by the ICP step (``torch.func.jvp``) and the IK fit (``jacfwd``).

torch loads its forward-AD decompositions on the first jvp and scripts them with ``torch.jit.script``,
which torch 2.13 itself deprecates: 18 DeprecationWarnings from inside torch under ``python -W always``,
and under ``-W error`` the first jvp fails.  Nothing a caller can act on, so the load happens here,
once, with exactly that notice ignored.
"""
from __future__ import annotations

import warnings


def load_decompositions() -> None:
    """Load torch's forward-AD decompositions without their deprecation notices (a no-op once loaded)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=DeprecationWarning)
        from torch._decomp import decompositions_for_jvp  # noqa: F401
