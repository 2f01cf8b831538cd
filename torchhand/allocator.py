"""Faster allocation for tracking processes: gperftools' tcmalloc (or jemalloc), preloaded by re-executing,
or, on glibc's malloc, glibc tuned by re-executing and torchhand's tensor cache.

Why: the compiled optimizer's C++ wrapper allocates every intermediate buffer of its scan body anew in
every iteration (~50 small buffers and ~90 more tensor handles per ICP step, ~13,000 buffers per frame;
inductor's memory planner, which would pool them, does not compile with the scan's subgraphs in torch
2.13), and PyTorch allocates CPU tensors with ``posix_memalign``, which in glibc skips the thread cache
and takes the slow path each time.  None of the measures below changes a pose; from fastest to slowest
(``benchmarks/bench_allocator.py``, docs/performance.md): tcmalloc, glibc tuned with the tensor cache, the
tensor cache alone, plain glibc.

- tcmalloc serves them from its per-thread cache.  A process cannot swap its malloc once it
  runs, so the command line re-executes itself once with ``LD_PRELOAD`` (as Intel's ``ipexrun`` launcher
  does); library users can start Python the same way::

      LD_PRELOAD=$(python -m torchhand.allocator) python my_tracking_script.py

  On Debian/Ubuntu, ``apt install libtcmalloc-minimal4`` provides tcmalloc; it is not on PyPI.
- Without it, nothing to install, two measures on glibc's malloc:

  - the tensor cache (``use_tensor_cache``; ``native/tensor_cache.cpp``, compiled once in about a second
    by the C++ compiler torch.compile needs anyway) replaces PyTorch's CPU allocator in the running
    process by one that keeps freed blocks by size and hands them out again.  From the API::

        import torchhand as th
        th.use_tensor_cache()

  - glibc tuned (``GLIBC_TUNING``): a larger per-thread cache of small chunks, for the ~140 tensor objects
    (TensorImpl, StorageImpl, handles) the wrapper creates and frees per ICP step, which the cache does
    not see.  glibc reads its tunables at start only, so this too needs the re-execution, or for library
    users the command line that starts Python::

        GLIBC_TUNABLES=$(python -m torchhand.allocator --tunables) python my_tracking_script.py

  The commands do both when they run on glibc.

``TORCHHAND_MALLOC``: unset = the first of ``CANDIDATES`` the dynamic loader finds, else glibc tuned with
the tensor cache; ``tuned`` = that, even where tcmalloc is installed; ``cache`` = glibc as it is with the
tensor cache (no re-execution); ``system`` = glibc, nothing changed; a path = preload that library.
"""
from __future__ import annotations

import ctypes.util
import os
import platform
import sys
from pathlib import Path

ENV = "TORCHHAND_MALLOC"
_REEXECUTED = "TORCHHAND_MALLOC_REEXECUTED"  # set in the re-executed process: never a second exec
# (ctypes.util name, the library file's name stem) in order of preference: tcmalloc is the fastest of the
# three for the compiled optimizer's many small allocations (benchmarks/bench_allocator.py)
CANDIDATES = (("tcmalloc_minimal", "libtcmalloc_minimal"), ("tcmalloc", "libtcmalloc"),
              ("jemalloc", "libjemalloc"))
_OFF = ("system", "glibc", "off", "none", "0")
_CACHE = "cache"  # TORCHHAND_MALLOC=cache: no re-execution, the tensor cache
_TUNED = "tuned"  # TORCHHAND_MALLOC=tuned: glibc tuned and the tensor cache, even where tcmalloc is installed
# glibc's tunables for the commands' re-execution on glibc (they are read once, at start):
# - tcache_count: glibc keeps at most 7 freed chunks per size in a thread's cache; the compiled wrapper frees
#   ~140 tensor objects per ICP step, and the rest go through glibc's slow path; 256 is where a profile
#   stops finding them (a larger count gains nothing);
# - mmap_threshold, fixed, which also turns off glibc's moving threshold: after a large block is freed that
#   threshold rises (up to 32 MB) and later large blocks come from the heap, where 256 cached small chunks
#   per size keep it from shrinking: an eager 128-particle PSO frame grew a process by 2.3 GB with
#   tcache_count alone, by 56 MB with both (57 MB untuned).  1 MB rather than glibc's starting 128 KB:
#   with 128 KB every larger block (17 MB) is mapped and unmapped each time.
# They stay in the environment, so the process's children (inductor's compiler calls, a user's subprocesses)
# start tuned too.
GLIBC_TUNING = "glibc.malloc.tcache_count=256:glibc.malloc.mmap_threshold=1048576"


def find_allocator() -> str | None:
    """The library to preload: a file name the dynamic loader resolves, a path, or None for glibc's."""
    choice = os.environ.get(ENV, "").strip()
    if choice.lower() in (*_OFF, _CACHE, _TUNED):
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


def glibc_tuned() -> bool:
    """Whether this process started with ``GLIBC_TUNING`` in its ``GLIBC_TUNABLES``."""
    given = os.environ.get("GLIBC_TUNABLES", "").split(":")
    return all(t in given for t in GLIBC_TUNING.split(":"))


def _reexec_env() -> dict[str, str] | None:
    """The environment to re-execute with, or None to go on as is: the allocator preloaded when one is
    found, else (on glibc, unless ``TORCHHAND_MALLOC`` is ``system`` or ``cache``, or ``GLIBC_TUNABLES``
    sets a malloc tunable of its own) glibc tuned."""
    if not sys.platform.startswith("linux") or os.environ.get(_REEXECUTED) or loaded_allocator() != "glibc":
        return None
    env = dict(os.environ)
    env[_REEXECUTED] = "1"
    lib = find_allocator()
    if lib is not None:
        env["LD_PRELOAD"] = ":".join(p for p in (lib, env.get("LD_PRELOAD", "")) if p)
        return env
    mode = os.environ.get(ENV, "").strip().lower()
    tunables = env.get("GLIBC_TUNABLES", "")
    if mode not in ("", _TUNED) or "glibc.malloc." in tunables or platform.libc_ver()[0] != "glibc":
        return None
    env["GLIBC_TUNABLES"] = ":".join(p for p in (tunables, GLIBC_TUNING) if p)
    return env


def reexec_with_allocator() -> None:
    """Re-execute this process (same interpreter, options and arguments) with the allocator preloaded, or
    on glibc tuned (``_reexec_env``), unless it already runs on a preloaded allocator or was re-executed
    already (then it returns and the caller goes on as it is).  Call it first thing in a command's
    ``main``."""
    env = _reexec_env()
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


# torchhand's tensor cache ---------------------------------------------------------------------------------

_SOURCE = Path(__file__).with_name("native") / "tensor_cache.cpp"
_lib: ctypes.CDLL | None = None


def _build_dir() -> Path:
    """``$TORCHHAND_CACHE_DIR``, else ``$XDG_CACHE_HOME/torchhand``, else ``~/.cache/torchhand``."""
    if os.environ.get("TORCHHAND_CACHE_DIR"):
        return Path(os.environ["TORCHHAND_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchhand"


def build_tensor_cache() -> Path:
    """The tensor cache's shared library, compiled on first use and kept in ``_build_dir()`` under a name
    keyed by the source, torch's version and the compiler (``$CXX``, else ``c++``).

    One compiler call on a source that includes only c10's headers (~1 s) rather than
    ``torch.utils.cpp_extension.load``, which needs ninja on the PATH and builds a Python module."""
    import hashlib
    import subprocess

    import torch

    if not sys.platform.startswith("linux"):
        raise RuntimeError("torchhand's tensor cache is built for Linux only (its link line is GNU ld's)")
    cxx = os.environ.get("CXX", "c++")
    key = hashlib.sha256(_SOURCE.read_bytes() + f"{torch.__version__} {cxx}".encode()).hexdigest()[:16]
    out = _build_dir() / f"tensor_cache-{key}.so"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")  # then renamed: concurrent builds never see half a file
    root = Path(torch.__file__).parent
    cmd = [cxx, "-O2", "-std=c++17", "-shared", "-fPIC",
           f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}", f"-I{root / 'include'}",
           str(_SOURCE), f"-L{root / 'lib'}", "-lc10", f"-Wl,-rpath,{root / 'lib'}", "-o", str(tmp)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError:
        raise RuntimeError(f"torchhand's tensor cache needs a C++ compiler: {cxx!r} not found (set CXX, or "
                           "install g++; torch.compile needs one too)") from None
    if res.returncode:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"building torchhand's tensor cache failed:\n{' '.join(cmd)}\n{res.stderr[-2000:]}")
    os.replace(tmp, out)
    return out


def _library() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        import torch  # noqa: F401  (c10 from torch's own directory, before the library links to it)

        lib = ctypes.CDLL(str(build_tensor_cache()))
        lib.torchhand_tensor_cache_install.argtypes = [ctypes.c_size_t, ctypes.c_size_t]
        lib.torchhand_tensor_cache_installed.restype = ctypes.c_int
        lib.torchhand_tensor_cache_stats.argtypes = [ctypes.POINTER(ctypes.c_int64)]
        _lib = lib
    return _lib


def use_tensor_cache(limit_mb: float = 64.0, max_block_mb: float = 0.0625) -> None:
    """Make torchhand's tensor cache PyTorch's CPU allocator in this process (again: new limits).

    Every CPU tensor allocated from now on comes from it; a freed block of at most ``max_block_mb`` is kept
    for the next allocation of exactly its size while the cache holds at most ``limit_mb``, others go back
    to the system.  Tensors allocated before keep their own allocator.  Not seen by ``torch.profiler``'s
    memory profiling.  Raises RuntimeError when it cannot be built (no C++ compiler, not Linux).

    Why 64 KB blocks: the compiled optimizer's buffers are smaller (at most (3, 69, 32) floats, 26 KB), and
    every cached block pins its place in glibc's heap: an eager 128-particle PSO frame, whose temporaries
    are megabytes, grows the process by 66 MB with 64 KB blocks, 120 MB with 4 MB ones (3 MB uncached);
    the optimizer is as fast either way."""
    for name, v in (("limit_mb", limit_mb), ("max_block_mb", max_block_mb)):
        if not (isinstance(v, (int, float)) and 0 <= v < float("inf")):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    _library().torchhand_tensor_cache_install(int(limit_mb * 2**20), int(max_block_mb * 2**20))


def stop_tensor_cache() -> None:
    """Give PyTorch's default CPU allocator back its place (cached blocks stay until ``empty_tensor_cache``)."""
    if _lib is not None:
        _lib.torchhand_tensor_cache_uninstall()


def empty_tensor_cache() -> None:
    """Free every block the cache holds (blocks in use return to it, or to the system, when freed)."""
    if _lib is not None:
        _lib.torchhand_tensor_cache_empty()


def tensor_cache_active() -> bool:
    """Whether the tensor cache is PyTorch's CPU allocator now."""
    return _lib is not None and bool(_lib.torchhand_tensor_cache_installed())


def tensor_cache_stats() -> dict[str, int]:
    """``hits`` and ``misses`` (allocations served from the cache or not, since it was first installed),
    ``cached_bytes`` and ``peak_cached_bytes``; all zero when it was never installed."""
    if _lib is None:
        return {"hits": 0, "misses": 0, "cached_bytes": 0, "peak_cached_bytes": 0}
    out = (ctypes.c_int64 * 4)()
    _lib.torchhand_tensor_cache_stats(out)
    return dict(zip(("hits", "misses", "cached_bytes", "peak_cached_bytes"), out))


def allocation() -> str:
    """What this process allocates with: e.g. ``libtcmalloc_minimal``, ``glibc tuned + tensor cache``,
    ``glibc + tensor cache``, ``glibc``."""
    name = loaded_allocator()
    if name == "glibc" and glibc_tuned():
        name = "glibc tuned"
    return name + (" + tensor cache" if tensor_cache_active() else "")


def speed_up_allocation() -> str:
    """For a command's ``main``, first thing: re-execute on tcmalloc or jemalloc when one is installed, else
    on glibc tuned (``reexec_with_allocator``, which then does not return); a process on glibc gets the
    tensor cache unless ``TORCHHAND_MALLOC=system`` (a failed build is reported on stderr, and the process
    goes on without it).  Returns ``allocation()``."""
    reexec_with_allocator()
    if loaded_allocator() == "glibc" and os.environ.get(ENV, "").strip().lower() not in _OFF:
        try:
            use_tensor_cache()
        except (RuntimeError, OSError) as e:  # OSError: the build directory not writable (TORCHHAND_CACHE_DIR)
            print(f"torchhand: going on without the tensor cache: {e}", file=sys.stderr)
    return allocation()


if __name__ == "__main__":  # LD_PRELOAD=$(python -m torchhand.allocator), GLIBC_TUNABLES=$(... --tunables)
    if sys.argv[1:] == ["--tunables"]:
        print(GLIBC_TUNING)
        sys.exit(0)
    lib = find_allocator()
    if lib is None:
        print("torchhand.allocator: no tcmalloc or jemalloc found (apt install libtcmalloc-minimal4)", file=sys.stderr)
        sys.exit(1)
    print(lib)
