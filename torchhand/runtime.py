"""A tracking process's settings, opt-in: the thread count and the allocator.

Importing torchhand or using its API changes no process-wide setting; the commands (``torchhand track``,
``eval``, ``demo``, ``bench``) call ``configure`` first thing, and a program of your own may do the same::

    import torchhand
    torchhand.runtime.configure()          # or configure(threads=2), or TORCHHAND_THREADS=2

What it does (docs/performance.md has the measurements):

- threads: ``TORCHHAND_THREADS`` or the ``threads`` argument, else ``auto_threads()``;
- allocation: re-executes the process once on tcmalloc where installed, else on glibc's malloc tuned, with
  torchhand's tensor cache (``torchhand.allocator``; ``TORCHHAND_MALLOC=system`` turns it off).

OpenMP's wait policy is left as OpenMP's default (a thread spins a while, then sleeps; libgomp throttles
the spinning when a team has more threads than CPUs); ``OMP_WAIT_POLICY`` in the environment is honoured.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

ENV_THREADS = "TORCHHAND_THREADS"


@dataclass(frozen=True)
class Runtime:
    """What ``configure`` set: intra-op threads, OpenMP's wait policy as the process started with it, and
    the allocation (``torchhand.allocator.allocation()``)."""

    threads: int
    wait_policy: str
    allocation: str

    def describe(self) -> str:
        return f"{self.threads} thread{'s' * (self.threads != 1)}, OpenMP wait {self.wait_policy}, {self.allocation}"


def auto_threads(cores: int | None = None) -> int:
    """The thread count when none is given: every core the process may run on."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores)


def _threads(threads: int | None) -> int:
    if threads is None and os.environ.get(ENV_THREADS, "").strip():
        text = os.environ[ENV_THREADS].strip()
        try:
            threads = int(text)
        except ValueError:
            raise ValueError(f"{ENV_THREADS}={text!r}: expected a positive integer") from None
        if threads < 1:
            raise ValueError(f"{ENV_THREADS}={text!r}: expected a positive integer")
    if threads is None:
        return auto_threads()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    return threads


def configure(threads: int | None = None, allocation: bool = True) -> Runtime:
    """Set this process up for tracking (see the module's docstring); call it before the first frame.
    With ``allocation`` the process may re-execute itself (same interpreter and arguments): call it first
    thing in a program's ``main``."""
    n = _threads(threads)  # a bad TORCHHAND_THREADS fails before any re-execution
    if allocation:
        from .allocator import speed_up_allocation

        alloc = speed_up_allocation()
    else:
        from .allocator import allocation as current

        alloc = current()
    import torch

    torch.set_num_threads(n)
    return Runtime(threads=n, wait_policy=os.environ.get("OMP_WAIT_POLICY", "default").lower(), allocation=alloc)
