"""torch's own deprecation notices, silenced once, where torchhand first makes torch load the code raising them.

torch 2.13 deprecates ``torch.jit.script`` and ``torch.jit.script_method`` yet still applies them in two of
its modules that torchhand loads: the forward-AD decompositions (on the first ``torch.func.jvp`` or
``jacfwd``: 18 notices) and ``torch.utils.mkldnn`` (which inductor's passes import when compiling: 14).
Under ``python -W always`` they fill every tracking command's output; under ``-W error`` the first jvp or
compile fails.  Nothing a caller can act on, so those modules are imported here with exactly these
notices ignored; every other warning, and these from any other source, stays as it is.
"""
from __future__ import annotations

import importlib
import warnings

_DEPRECATED = r"`torch\.jit\.script(_method)?` is deprecated"


def _import_quietly(module: str) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_DEPRECATED, category=DeprecationWarning)
        importlib.import_module(module)


def load_forward_ad() -> None:
    """Load torch's forward-AD decompositions (a no-op once loaded)."""
    _import_quietly("torch._decomp.decompositions_for_jvp")


def load_compiler() -> None:
    """Load the part of torch that inductor imports and that raises the notices (a no-op once loaded)."""
    _import_quietly("torch.utils.mkldnn")
