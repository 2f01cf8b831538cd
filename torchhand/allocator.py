"""A faster malloc for tracking processes: gperftools' tcmalloc (or jemalloc), preloaded by re-executing.

Why: the compiled optimizer's C++ wrapper allocates every intermediate buffer of its scan body anew in
every iteration (~100 small buffers per ICP step, ~20,000 per frame; inductor's memory planner, which
would pool them, does not compile with the scan's subgraphs in torch 2.13), and PyTorch allocates CPU
tensors with ``posix_memalign``, which in glibc skips the thread cache and takes the slow path each
time.  tcmalloc serves them from its per-thread cache: the paper's compiled optimizer 40 -> 34 ms per
frame on this project's 2-core machine, the poses bitwise the same (benchmarks/README.md,
``benchmarks/bench_allocator.py``).  A process cannot swap its malloc once it runs, so the command line
re-executes itself once with ``LD_PRELOAD`` (as Intel's ``ipexrun`` launcher does); library users can
start Python the same way::

    LD_PRELOAD=$(python -m torchhand.allocator) python my_tracking_script.py

``TORCHHAND_MALLOC``: unset = the first of ``CANDIDATES`` the dynamic loader finds (none installed:
glibc's malloc, nothing changes); ``system`` = never preload; a path = preload that library.
On Debian/Ubuntu, ``apt install libtcmalloc-minimal4`` provides tcmalloc; it is not on PyPI.
"""
from __future__ import annotations

import ctypes.util
import os
import sys
from pathlib import Path

ENV = "TORCHHAND_MALLOC"
_REEXECUTED = "TORCHHAND_MALLOC_REEXECUTED"  # set in the re-executed process: never a second exec
# (ctypes.util name, the library file's name stem) in order of preference: tcmalloc measured fastest
# here (34 ms against jemalloc's 37-40 and glibc's 40 per optimizer frame)
CANDIDATES = (("tcmalloc_minimal", "libtcmalloc_minimal"), ("tcmalloc", "libtcmalloc"),
              ("jemalloc", "libjemalloc"))
_OFF = ("system", "glibc", "off", "none", "0")


def find_allocator() -> str | None:
    """The library to preload: a file name the dynamic loader resolves, a path, or None for glibc's."""
    choice = os.environ.get(ENV, "").strip()
    if choice.lower() in _OFF:
        return None
    if choice:
        if not Path(choice).is_file():
            raise ValueError(f"{ENV}={choice!r}: no such file (a malloc library to preload, or 'system')")
        return choice
    found = installed()
    return found[0][1] if found else None


def installed() -> list[tuple[str, str]]:
    """(stem, library file name) of every ``CANDIDATES`` allocator the dynamic loader finds, preferred first."""
    found = [(stem, ctypes.util.find_library(name)) for name, stem in CANDIDATES]
    return [(stem, lib) for stem, lib in found if lib]


def stem_of(path: str) -> str | None:
    """The ``CANDIDATES`` stem a library file is (``.../libtcmalloc_minimal.so.4`` -> ``libtcmalloc_minimal``), or None."""
    name = Path(path).name
    return next((stem for _, stem in CANDIDATES if name.startswith(stem + ".so")), None)


def mapped_allocator(maps: str) -> str | None:
    """The known allocator among the files of a /proc/<pid>/maps text (its stem, e.g. ``libtcmalloc_minimal``),
    or None."""
    stems = {stem_of(line.split()[-1]) for line in maps.splitlines() if "/" in line}
    return next((stem for _, stem in CANDIDATES if stem in stems), None)


def loaded_allocator() -> str:
    """The malloc this process runs on: a ``CANDIDATES`` stem, or ``"glibc"`` (also where /proc is absent)."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return "glibc"
    return mapped_allocator(maps) or "glibc"


def reexec_with_allocator() -> None:
    """Re-execute this process (same interpreter, options and arguments) with the allocator preloaded,
    unless it already runs on one, was re-executed already, or none is found (then it returns and the
    caller goes on with glibc's malloc).  Call it first thing in a command's ``main``."""
    if not sys.platform.startswith("linux") or os.environ.get(_REEXECUTED) or loaded_allocator() != "glibc":
        return
    lib = find_allocator()
    if lib is None:
        return
    env = dict(os.environ)
    env[_REEXECUTED] = "1"
    env["LD_PRELOAD"] = ":".join(p for p in (lib, env.get("LD_PRELOAD", "")) if p)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


if __name__ == "__main__":  # prints the library for LD_PRELOAD=$(python -m torchhand.allocator)
    lib = find_allocator()
    if lib is None:
        print("torchhand.allocator: no tcmalloc or jemalloc found (apt install libtcmalloc-minimal4)", file=sys.stderr)
        sys.exit(1)
    print(lib)
