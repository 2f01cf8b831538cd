"""A tracking process's settings, opt-in: the thread count and the allocator.

Importing torchhand or using its API changes no process-wide setting; the commands (``torchhand track``,
``eval``, ``demo``, ``bench``) call ``configure`` first thing, and a program of your own may do the same::

    import torchhand
    torchhand.runtime.configure()          # or configure(threads=2), or TORCHHAND_THREADS=2 in the environment

What it does (docs/performance.md has the measurements):

- threads: the ``threads`` argument, else ``TORCHHAND_THREADS``, else ``OMP_NUM_THREADS``, else adaptive: a
  ``ThreadGovernor`` runs every core while the other processes leave them idle and one core fewer per
  core they keep busy (an OpenMP team that shares its cores with a busy process loses half to three
  quarters of its speed; one thread fewer keeps its speed);
- allocation: re-executes the process once on tcmalloc where installed, else on glibc's malloc tuned, with
  torchhand's tensor cache (``torchhand.allocator``; ``TORCHHAND_MALLOC=system`` turns it off).

OpenMP's wait policy stays OpenMP's default (a thread spins a while, then sleeps): ``OMP_WAIT_POLICY=PASSIVE``
holds up better beside a busy process but tracks slower alone in most rounds (a median 14.5 against 15.6
FPS over six); the adaptive thread count keeps both.
``OMP_WAIT_POLICY`` in the environment is honoured (OpenMP reads it when the process starts).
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
    adaptive: bool = False

    def describe(self) -> str:
        n = f"{self.threads} thread{'s' * (self.threads != 1)}" + (" (adaptive: fewer while other processes "
                                                                  "keep cores busy)" if self.adaptive else "")
        return f"{n}, OpenMP wait {self.wait_policy}, {self.allocation}"


def auto_threads() -> int:
    """The cores the process may run on: the adaptive thread count's ceiling."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores)


class ThreadGovernor:
    """Adapts the thread count to the machine's load: every core while the other processes leave the cores
    idle, one core fewer per core they keep busy (at least one).  Why: with an OpenMP team of two on two
    cores, one busy process beside it stalls every parallel region's barrier on the thread the scheduler
    took off its core (``torchhand bench --contention``: a quarter to a half of the FPS alone), while a
    single thread beside it keeps its speed.

    ``tick()`` runs in the tracking thread before a frame (``Tracker.step`` calls ``runtime.tick``): at most
    every ``interval_s`` (a window longer than four intervals, a pause between frames, only starts a new
    one) it reads the CPU time the machine spent busy (``/proc/stat``) minus this process's
    own (``/proc/self/stat``) over the interval, in cores, and sets the thread count (OpenMP's thread count
    is a per-thread setting, so it is set in the thread that runs the frames).  ``busy_on`` / ``busy_off``
    are the threshold with hysteresis: another process counts as a busy core above 0.6 of one and stops
    counting below 0.3.  Linux only (elsewhere the count stays as it is)."""

    def __init__(self, cores: int, interval_s: float = 0.5, busy_on: float = 0.6, busy_off: float = 0.3):
        self.cores, self.interval_s, self.busy_on, self.busy_off = cores, interval_s, busy_on, busy_off
        self.threads = cores
        self.busy = 0.0  # the other processes' busy cores over the last interval
        self.switches = 0
        self._last = self._sample()

    @staticmethod
    def _sample():
        import time

        try:
            with open("/proc/stat") as f:
                cpu = [int(x) for x in f.readline().split()[1:]]
            with open("/proc/self/stat") as f:
                own = f.read().rsplit(")", 1)[1].split()
        except (OSError, ValueError, IndexError):
            return None
        busy = sum(cpu) - cpu[3] - (cpu[4] if len(cpu) > 4 else 0)  # all but idle and iowait
        return time.monotonic(), busy, int(own[11]) + int(own[12])  # utime + stime, clock ticks

    def tick(self) -> int:
        """The thread count for the next frame (set in the calling thread when it changes)."""
        import time

        if self._last is None or time.monotonic() - self._last[0] < self.interval_s:
            return self.threads
        now = self._sample()
        if now is None:
            return self.threads
        hz = os.sysconf("SC_CLK_TCK")
        wall = now[0] - self._last[0]
        last, self._last = self._last, now
        if wall > 4 * self.interval_s:  # no frame for a while: that window says nothing about the load now
            return self.threads
        self.busy = max(0.0, ((now[1] - last[1]) - (now[2] - last[2])) / hz / wall)
        taken = int(self.busy + 1 - self.busy_on)  # cores counted busy on the way up (busy >= 0.6 is one)
        kept = int(self.busy + 1 - self.busy_off)  # and on the way down (one stays counted above 0.3)
        current = self.cores - self.threads
        wanted = taken if taken > current else kept if kept < current else current
        n = max(1, self.cores - wanted)
        if n != self.threads:
            import torch

            torch.set_num_threads(n)
            self.threads = n
            self.switches += 1
        return n


_governor: ThreadGovernor | None = None


def tick() -> None:
    """``Tracker.step``'s hook: adapts the thread count when ``configure(threads="adaptive")`` installed a
    ``ThreadGovernor`` in this process, else does nothing."""
    if _governor is not None:
        _governor.tick()


def thread_counts() -> tuple[int, ...]:
    """Every thread count the governor may choose (empty without one): a compiled tracker compiles for
    each on its first frame, since torch.compile's code is specialised to the thread count."""
    return tuple(range(1, _governor.cores + 1)) if _governor is not None else ()


ADAPTIVE = "adaptive"


def parse_threads(text: str, where: str = "threads", adaptive: bool = True) -> int | str:
    """A thread setting from text (a command-line option, an environment variable): a positive integer,
    or "adaptive" where ``adaptive``; ValueError naming ``where`` otherwise."""
    text = text.strip()
    if adaptive and text == ADAPTIVE:
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{where}={text!r}: expected a positive integer" + (f" or {ADAPTIVE!r}" * adaptive))
    return n


def _threads(threads) -> int | str:
    """The thread setting, a positive integer or "adaptive": the argument, else ``TORCHHAND_THREADS``, else
    ``OMP_NUM_THREADS`` (a count the user fixed for OpenMP, as a Ray worker's is), else "adaptive"."""
    for var in (ENV_THREADS, "OMP_NUM_THREADS"):
        if threads is None and os.environ.get(var, "").strip():
            return parse_threads(os.environ[var], var, adaptive=var == ENV_THREADS)
    if threads is None:
        return ADAPTIVE
    if threads == ADAPTIVE:
        return threads
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads={threads!r}: expected a positive integer or {ADAPTIVE!r}")
    return threads


def configure(threads: int | str | None = None, allocation: bool = True) -> Runtime:
    """Set this process up for tracking (see the module's docstring); call it before the first frame.
    ``threads``: a count, or "adaptive" (a ``ThreadGovernor`` from ``auto_threads()`` cores down, as the
    load asks).  With ``allocation`` the process may re-execute itself (same interpreter and arguments):
    call it first thing in a program's ``main``."""
    global _governor
    setting = _threads(threads)  # a bad TORCHHAND_THREADS fails before any re-execution
    if allocation:
        from .allocator import speed_up_allocation

        alloc = speed_up_allocation()
    else:
        from .allocator import allocation as current

        alloc = current()
    import torch

    _governor = ThreadGovernor(auto_threads()) if setting == ADAPTIVE else None
    n = _governor.threads if _governor is not None else setting
    torch.set_num_threads(n)
    return Runtime(threads=n, wait_policy=os.environ.get("OMP_WAIT_POLICY", "default").lower(), allocation=alloc,
                   adaptive=_governor is not None)
