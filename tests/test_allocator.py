"""Faster allocation (torchhand/allocator.py): which malloc to preload, when the process re-executes, a real
re-execution, and torchhand's tensor cache (its reuse, limits, build errors and that it changes no
result)."""
from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from torchhand import allocator
from torchhand.cli import main

MAPS = """\
55d0c0a00000-55d0c0a01000 r--p 00000000 08:01 1234 /usr/bin/python3.11
7f1c2a000000-7f1c2a021000 r-xp 00000000 08:01 4321 /usr/lib/x86_64-linux-gnu/libc.so.6
7f1c2b000000-7f1c2b040000 rw-p 00000000 00:00 0
7f1c2c000000-7f1c2c030000 r-xp 00000000 08:01 999 [vdso]
"""


def test_the_environment_variable_decides(monkeypatch, tmp_path):
    monkeypatch.setenv(allocator.ENV, "system")
    assert allocator.find_allocator() is None
    lib = tmp_path / "libmine.so"
    lib.write_bytes(b"")
    monkeypatch.setenv(allocator.ENV, str(lib))
    assert allocator.find_allocator() == str(lib)
    monkeypatch.setenv(allocator.ENV, str(tmp_path / "missing.so"))
    with pytest.raises(ValueError, match="no such file"):
        allocator.find_allocator()


@pytest.mark.parametrize("installed, expected", [
    ({"tcmalloc_minimal": "libtcmalloc_minimal.so.4", "jemalloc": "libjemalloc.so.2"}, "libtcmalloc_minimal.so.4"),
    ({"jemalloc": "libjemalloc.so.2"}, "libjemalloc.so.2"),
    ({}, None),
])
def test_tcmalloc_is_preferred(monkeypatch, installed, expected):
    monkeypatch.delenv(allocator.ENV, raising=False)
    monkeypatch.setattr(allocator.ctypes.util, "find_library", lambda name: installed.get(name))
    assert allocator.find_allocator() == expected


def test_the_mapped_allocator_is_read_from_the_maps():
    assert allocator.mapped_allocator(MAPS) is None
    tc = MAPS + "7f1c2d000000-7f1c2d100000 r-xp 0 08:01 5 /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4.5.10\n"
    assert allocator.mapped_allocator(tc) == "libtcmalloc_minimal"
    je = MAPS + "7f1c2d000000-7f1c2d100000 r-xp 0 08:01 5 /opt/lib/libjemalloc.so.2\n"
    assert allocator.mapped_allocator(je) == "libjemalloc"


class _Exec(Exception):
    pass


def _record_exec(monkeypatch):
    calls = []

    def execve(path, argv, env):
        calls.append((path, argv, env))
        raise _Exec

    monkeypatch.setattr(allocator.os, "execve", execve)
    return calls


def test_reexecution_preloads_and_keeps_the_command(monkeypatch):
    calls = _record_exec(monkeypatch)
    monkeypatch.delenv(allocator._REEXECUTED, raising=False)
    monkeypatch.setenv("LD_PRELOAD", "libother.so")
    monkeypatch.setattr(allocator, "loaded_allocator", lambda: "glibc")
    monkeypatch.setattr(allocator, "find_allocator", lambda: "libfast.so.4")
    with pytest.raises(_Exec):
        allocator.reexec_with_allocator()
    (path, argv, env), = calls
    assert path == sys.executable and argv == [sys.executable, *sys.orig_argv[1:]]
    assert env["LD_PRELOAD"] == "libfast.so.4:libother.so" and env[allocator._REEXECUTED] == "1"


@pytest.mark.parametrize("case", ["re-executed already", "on tcmalloc already", "nothing installed, system",
                                  "nothing installed, cache", "malloc tunables of the user's"])
def test_no_reexecution(monkeypatch, case):
    calls = _record_exec(monkeypatch)
    monkeypatch.delenv(allocator._REEXECUTED, raising=False)
    monkeypatch.delenv(allocator.ENV, raising=False)
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    monkeypatch.setattr(allocator, "loaded_allocator", lambda: "glibc")
    monkeypatch.setattr(allocator, "find_allocator", lambda: "libfast.so.4")
    if case == "re-executed already":
        monkeypatch.setenv(allocator._REEXECUTED, "1")
    elif case == "on tcmalloc already":
        monkeypatch.setattr(allocator, "loaded_allocator", lambda: "libtcmalloc_minimal")
    else:
        monkeypatch.setattr(allocator, "find_allocator", lambda: None)
        if case == "malloc tunables of the user's":
            monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.tcache_count=16")
        else:
            monkeypatch.setenv(allocator.ENV, case.removeprefix("nothing installed, "))
    allocator.reexec_with_allocator()
    assert calls == []


@pytest.mark.parametrize("mode", ["", "tuned"])
def test_without_tcmalloc_the_process_reexecutes_on_glibc_tuned(monkeypatch, mode):
    """Nothing to preload (or TORCHHAND_MALLOC=tuned): glibc's tunables added to the user's own."""
    calls = _record_exec(monkeypatch)
    monkeypatch.delenv(allocator._REEXECUTED, raising=False)
    monkeypatch.setenv(allocator.ENV, mode)
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.pthread.rseq=0")
    monkeypatch.setattr(allocator, "loaded_allocator", lambda: "glibc")
    monkeypatch.setattr(allocator.ctypes.util, "find_library", lambda name: None if mode == "" else "libfast.so.4")
    with pytest.raises(_Exec):
        allocator.reexec_with_allocator()
    (path, argv, env), = calls
    assert env["GLIBC_TUNABLES"] == "glibc.pthread.rseq=0:" + allocator.GLIBC_TUNING
    assert "LD_PRELOAD" not in env or "libfast" not in env["LD_PRELOAD"]
    assert env[allocator._REEXECUTED] == "1" and argv == [sys.executable, *sys.orig_argv[1:]]


def test_only_tracking_commands_reexecute(monkeypatch):
    calls = []

    def reexec():
        calls.append(list(sys.argv))
        raise _Exec

    monkeypatch.setattr(allocator, "reexec_with_allocator", reexec)
    monkeypatch.setattr(sys, "argv", ["torchhand", "track", "frames.npy"])
    with pytest.raises(_Exec):
        main()
    monkeypatch.setattr(sys, "argv", ["torchhand", "synth"])  # not a tracking command: argparse's usage error
    with pytest.raises(SystemExit):
        main()
    monkeypatch.setattr(sys, "argv", ["torchhand", "track", "--help"])
    with pytest.raises(SystemExit):
        main()
    # called with argv (tests, notebooks): never re-executes; no INPUT and no --camera realsense: an error
    assert main(["track"]) == 2
    assert calls == [["torchhand", "track", "frames.npy"]]


_PROBE = ("from torchhand.allocator import loaded_allocator, reexec_with_allocator; "
          "reexec_with_allocator(); print(loaded_allocator())")


def _probe(code: str = _PROBE, **env) -> str:
    base = {k: v for k, v in os.environ.items()
            if k not in ("LD_PRELOAD", "GLIBC_TUNABLES", allocator.ENV, allocator._REEXECUTED)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**base, **env},
                         check=True)
    return out.stdout.strip().splitlines()[-1]


def test_a_real_process_reexecutes_on_the_installed_allocator():
    assert _probe(**{allocator.ENV: "system"}) == "glibc"
    lib = allocator.find_allocator() if not os.environ.get(allocator.ENV) else None
    if lib is None:
        pytest.skip("no tcmalloc or jemalloc installed here (apt install libtcmalloc-minimal4)")
    assert _probe() == allocator.stem_of(lib)


def test_a_real_process_on_glibc_gets_the_tensor_cache():
    """TORCHHAND_MALLOC=cache: no preload even where tcmalloc is installed; the tensor cache built (or
    found) and installed, and a freed block serving the next tensor of its size."""
    code = ("import torch; from torchhand.allocator import speed_up_allocation; a = speed_up_allocation(); "
            "x = torch.empty(1000); p = x.data_ptr(); del x; print(a, torch.empty(1000).data_ptr() == p)")
    assert _probe(code, **{allocator.ENV: "cache"}) == "glibc + tensor cache True"
    assert _probe(code, **{allocator.ENV: "system"}).startswith("glibc ")  # then: glibc, no reuse promised
    assert _probe(code, **{allocator.ENV: "tuned"}) == "glibc tuned + tensor cache True"


# A process's own malloc, through ctypes.  100 chunks of 1000 bytes freed in order come back in the
# reverse order only if the thread cache held all of them (glibc keeps 7 per size and merges the rest with
# their freed neighbours, which then come back in the forward order; 1000 bytes is under the thread
# cache's largest size).  Counted as the successive pairs of the second round that are successive in the
# reverse order (99 at most: 99 tuned, 6 untuned here), so that a chunk the interpreter takes in between
# costs a pair, not the test.  A 2 MB block freed and allocated again is still mapped (bit 2 of the
# chunk's size word, IS_MMAPPED) only if the mmap threshold stayed fixed: glibc's moving one rises past
# 2 MB on the free.
_MALLOC_PROBE = """
import ctypes
from torchhand.allocator import reexec_with_allocator, allocation
reexec_with_allocator()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
ps = [libc.malloc(1000) for _ in range(100)]
for p in ps:
    libc.free(p)
pos = {p: i for i, p in enumerate(ps[::-1])}
qs = [libc.malloc(1000) for _ in range(100)]
lifo = sum(pos.get(b, -1) == pos.get(a, -9) + 1 for a, b in zip(qs, qs[1:])) > 80
libc.free(libc.malloc(2 << 20))
big = libc.malloc(2 << 20)
mapped = bool(ctypes.c_size_t.from_address(big - 8).value & 2)
print(allocation(), lifo, mapped)
"""


def test_glibc_tuned_holds_more_small_chunks_and_a_fixed_mmap_threshold():
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc's tunables")
    assert _probe(_MALLOC_PROBE, **{allocator.ENV: "system"}) == "glibc False False"
    assert _probe(_MALLOC_PROBE, **{allocator.ENV: "tuned"}) == "glibc tuned True True"
    printed = subprocess.run([sys.executable, "-m", "torchhand.allocator", "--tunables"], capture_output=True,
                             text=True, check=True).stdout.strip()  # for GLIBC_TUNABLES=$(...) python script.py
    assert _probe(_MALLOC_PROBE, GLIBC_TUNABLES=printed, **{allocator.ENV: "system"}) == "glibc tuned True True"


# torchhand's tensor cache -----------------------------------------------------------------------------------

@pytest.fixture
def tensor_cache():
    allocator.use_tensor_cache()
    yield allocator
    allocator.use_tensor_cache()  # the default limits back for the next test
    allocator.stop_tensor_cache()
    allocator.empty_tensor_cache()


def _delta(before: dict) -> dict:
    now = allocator.tensor_cache_stats()
    return {k: now[k] - before[k] for k in ("hits", "misses")}


def test_a_freed_block_serves_the_next_tensor_of_its_size(tensor_cache):
    import torch

    assert tensor_cache.tensor_cache_active() and tensor_cache.allocation().endswith("+ tensor cache")
    s0 = tensor_cache.tensor_cache_stats()
    x = torch.empty(1000)
    p = x.data_ptr()
    assert p % 64 == 0  # c10's alignment, kept under the cache's header
    del x
    y = torch.full((1000,), 2.0)  # the same 4000 bytes: the same block, with its new contents
    assert _delta(s0) == {"hits": 1, "misses": 1} and y.data_ptr() == p
    z = torch.empty(1001)  # another size: a new block
    assert _delta(s0) == {"hits": 1, "misses": 2} and z.data_ptr() % 64 == 0
    assert torch.equal(y, torch.full((1000,), 2.0))
    tensor_cache.stop_tensor_cache()
    assert not tensor_cache.tensor_cache_active()
    s1 = tensor_cache.tensor_cache_stats()
    del y
    w = torch.empty(1000)  # c10's allocator again: the cache is not asked (y's block went back to it)
    assert _delta(s1) == {"hits": 0, "misses": 0} and w.data_ptr() != p
    assert tensor_cache.tensor_cache_stats()["cached_bytes"] >= 4000
    tensor_cache.empty_tensor_cache()
    assert tensor_cache.tensor_cache_stats()["cached_bytes"] == 0


def test_the_cache_keeps_no_more_than_its_limits(tensor_cache):
    import torch

    tensor_cache.use_tensor_cache(limit_mb=0.06, max_block_mb=0.05)  # 62,914 and 52,428 bytes
    tensor_cache.empty_tensor_cache()
    big = torch.empty(20000)  # 80,000 bytes: larger than a block may be, freed to the system
    del big
    assert tensor_cache.tensor_cache_stats()["cached_bytes"] == 0
    a, b = torch.empty(10000), torch.empty(10000)  # 40,000 bytes each: only one fits under the limit
    del a, b
    assert tensor_cache.tensor_cache_stats()["cached_bytes"] == 40000
    for bad in (-1, float("nan"), float("inf"), "64"):
        with pytest.raises(ValueError, match="finite number"):
            tensor_cache.use_tensor_cache(limit_mb=bad)


def test_the_tensor_cache_changes_no_result(tensor_cache, model, motion):
    """The same optimizer call with and without the cache, eager and compiled (the compiled wrapper takes
    all its buffers from the allocator): bitwise the same poses, because reuse only changes where a
    tensor lives.  The compiled configuration is one of tests/test_optim.py's, which then reuses the graph."""
    import torch

    from torchhand import Camera, OptimConfig, Optimizer, init_particles, observe
    from torchhand.cost import ObservationTensors
    from torchhand.synth import SceneConfig, render_frame
    from torchhand.tracker import wrist_cut_plane

    theta = motion[150]
    depth = render_frame(theta, scale=1.1, config=SceneConfig(), seed=150)
    obs = ObservationTensors.from_observation(observe(depth, Camera.msra(), generator=torch.Generator().manual_seed(150),
                                                      cut=wrist_cut_plane(model, theta, 15.0)))
    init = init_particles(model, theta, 8, torch.Generator().manual_seed(0))
    for compiled in (False, True):
        opt = Optimizer(model, OptimConfig(method="icp-pso", generations=2, particles=8, icp_steps=3, compile=compiled))
        tensor_cache.use_tensor_cache()
        s0 = tensor_cache.tensor_cache_stats()
        runs = [opt(obs, init, torch.Generator().manual_seed(1)) for _ in range(2)]  # the second on reused blocks
        tensor_cache.stop_tensor_cache()
        runs.append(opt(obs, init, torch.Generator().manual_seed(1)))
        assert _delta(s0)["hits"] > 0
        for r in runs[:2]:
            assert torch.equal(r.best, runs[2].best) and torch.equal(r.best_cost, runs[2].best_cost)


def test_build_errors_say_what_is_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHHAND_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(RuntimeError, match="needs a C[+][+] compiler"):
        allocator.build_tensor_cache()
    monkeypatch.setenv("CXX", "false")  # a compiler that fails
    with pytest.raises(RuntimeError, match="building torchhand's tensor cache failed"):
        allocator.build_tensor_cache()
    assert list(tmp_path.iterdir()) == []  # no half-built library left to be loaded later


def test_commands_on_glibc_get_the_tensor_cache(monkeypatch, capsys):
    monkeypatch.setattr(allocator, "reexec_with_allocator", lambda: None)
    monkeypatch.setattr(allocator, "loaded_allocator", lambda: "glibc")
    try:
        monkeypatch.setenv(allocator.ENV, "system")
        assert allocator.speed_up_allocation() == "glibc" and not allocator.tensor_cache_active()
        monkeypatch.delenv(allocator.ENV)
        assert allocator.speed_up_allocation().endswith("+ tensor cache") and allocator.tensor_cache_active()
        allocator.stop_tensor_cache()

        def fail(**kw):
            raise RuntimeError("no compiler here")

        monkeypatch.setattr(allocator, "use_tensor_cache", fail)
        assert allocator.speed_up_allocation() == "glibc"  # goes on, and says so
        assert "going on without the tensor cache: no compiler here" in capsys.readouterr().err
    finally:
        allocator.stop_tensor_cache()


def test_a_fork_while_another_thread_holds_the_cache_does_not_deadlock_the_child(tensor_cache):
    """A thread holds the cache's lock (as an allocation does, for a moment) while the main thread forks:
    fork waits for it (pthread_atfork), so the child's copy is unlocked and the child can allocate.
    Without the handlers the child blocks on its first tensor; it is given 20 s (it needs ~0.1)."""
    import threading
    import time

    import torch

    holder = threading.Thread(target=allocator._lib.torchhand_tensor_cache_hold_lock, args=(300,))
    holder.start()
    time.sleep(0.05)  # the holder is inside its 300 ms
    pid = os.fork()
    if pid == 0:  # the child: allocate through the cache, then leave without Python's shutdown
        os._exit(0 if torch.empty(1234).numel() == 1234 else 1)
    holder.join()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            assert os.waitstatus_to_exitcode(status) == 0
            return
        time.sleep(0.05)
    os.kill(pid, 9)
    os.waitpid(pid, 0)
    pytest.fail("the forked child deadlocked on the tensor cache's lock")
