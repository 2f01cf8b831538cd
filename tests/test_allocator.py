"""The malloc preload (torchhand/allocator.py): which library, when the process re-executes, and a real
re-execution when this machine has tcmalloc or jemalloc installed."""
from __future__ import annotations

import os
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


@pytest.mark.parametrize("case", ["re-executed already", "on tcmalloc already", "nothing installed"])
def test_no_reexecution(monkeypatch, case):
    calls = _record_exec(monkeypatch)
    monkeypatch.delenv(allocator._REEXECUTED, raising=False)
    monkeypatch.setattr(allocator, "loaded_allocator", lambda: "glibc")
    monkeypatch.setattr(allocator, "find_allocator", lambda: "libfast.so.4")
    if case == "re-executed already":
        monkeypatch.setenv(allocator._REEXECUTED, "1")
    elif case == "on tcmalloc already":
        monkeypatch.setattr(allocator, "loaded_allocator", lambda: "libtcmalloc_minimal")
    else:
        monkeypatch.setattr(allocator, "find_allocator", lambda: None)
    allocator.reexec_with_allocator()
    assert calls == []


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
    with pytest.raises(SystemExit):  # called with argv (tests, notebooks): never re-executes
        main(["track"])
    assert calls == [["torchhand", "track", "frames.npy"]]


_PROBE = ("from torchhand.allocator import loaded_allocator, reexec_with_allocator; "
          "reexec_with_allocator(); print(loaded_allocator())")


def _probe(**env) -> str:
    base = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", allocator.ENV, allocator._REEXECUTED)}
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env={**base, **env},
                         check=True)
    return out.stdout.strip().splitlines()[-1]


def test_a_real_process_reexecutes_on_the_installed_allocator():
    assert _probe(**{allocator.ENV: "system"}) == "glibc"
    lib = allocator.find_allocator() if not os.environ.get(allocator.ENV) else None
    if lib is None:
        pytest.skip("no tcmalloc or jemalloc installed here (apt install libtcmalloc-minimal4)")
    assert _probe() == allocator.stem_of(lib)
