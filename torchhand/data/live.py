"""A live source in real time: the newest frame, never a queue.

A camera delivers frames at its own rate whether the tracker keeps up or not. :class:`NewestFrame` reads
the source on a thread of its own and keeps only the newest frame: each time the tracker is ready it gets
the newest frame not yet handed out (waiting for one if there is none), so a frame is at most one frame
period old when its step starts, and the frames replaced unseen are counted::

    live = NewestFrame(open_realsense())          # any iterator that blocks until the next frame
    for f in live:                                # LiveFrame: frame, dropped, arrived
        result = tracker.step(f.frame.depth, f.frame.camera)
    live.close()                                  # stops the reader (and the source) after its current frame

Recordings and folders are not live: they are tracked frame by frame without this.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any, NamedTuple

__all__ = ["LiveFrame", "NewestFrame"]


class LiveFrame(NamedTuple):
    """One frame handed out: what the source yielded, how many frames arrived after the previous one
    handed out and were replaced by newer ones unseen (``dropped``), and when the reader received it
    (``arrived``, ``time.perf_counter()`` seconds)."""

    frame: Any
    dropped: int
    arrived: float


class NewestFrame:
    """Iterate ``frames`` through a reader thread that keeps only the newest frame (module docstring).

    The reader starts with the iteration (frames from before the consumer was ready are not its to count).
    The source is iterated, and closed (a generator's ``close``: a RealSenseSource stops its pipeline), on
    the reader thread, so nothing of it runs on two threads at once. An error of the source is raised by
    the iteration once the frames received before it are handed out. ``received`` and ``dropped`` count
    every frame received and every one replaced unseen; iterate once.
    """

    def __init__(self, frames: Iterable, join_timeout_s: float = 10.0):
        self._source = frames
        self._join_timeout_s = join_timeout_s
        self._cond = threading.Condition()
        self._newest: tuple[Any, float] | None = None
        self._replaced = 0  # frames replaced since the last one handed out
        self._done = False
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self.received = 0
        self.dropped = 0
        # a daemon: a camera that stalls must not keep the process alive after the tracker has stopped
        self._thread = threading.Thread(target=self._read, name="torchhand-newest-frame", daemon=True)

    def _read(self) -> None:
        it = iter(self._source)
        try:
            for frame in it:
                arrived = time.perf_counter()
                with self._cond:
                    self.received += 1
                    if self._newest is not None:
                        self._replaced += 1
                        self.dropped += 1
                    self._newest = (frame, arrived)
                    self._cond.notify()
                if self._stop.is_set():
                    break
        except BaseException as e:  # handed to the consumer, which raises it
            self._error = e
        finally:
            close = getattr(it, "close", None)
            try:
                if close is not None:
                    close()
            finally:
                with self._cond:
                    self._done = True
                    self._cond.notify()

    def __iter__(self) -> Iterator[LiveFrame]:
        self._thread.start()
        while True:
            with self._cond:
                while self._newest is None and not self._done:
                    self._cond.wait()
                if self._newest is None:
                    if self._error is not None:
                        raise self._error
                    return
                (frame, arrived), dropped = self._newest, self._replaced
                self._newest, self._replaced = None, 0
            yield LiveFrame(frame, dropped, arrived)

    def close(self) -> None:
        """Stop reading (after the frame the source is waiting for) and close the source (idempotent)."""
        self._stop.set()
        if self._thread.ident is not None and self._thread is not threading.current_thread():
            self._thread.join(self._join_timeout_s)
        close = getattr(self._source, "close", None)
        if close is not None and not self._thread.is_alive():
            close()  # a RealSenseSource's close is idempotent; the reader has let go of it

    def __enter__(self) -> "NewestFrame":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
