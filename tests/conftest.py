import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

torch.set_num_threads(2)


@pytest.fixture(autouse=True)
def _process_settings():
    """Every test leaves the thread count and torchhand.runtime's governor as it found them (a command run
    in-process, ``main([...])``, configures the process as the command line does)."""
    from torchhand import runtime

    threads, governor = torch.get_num_threads(), runtime._governor
    yield
    runtime._governor = governor
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def model():
    from torchhand.model.hand import HandModel

    return HandModel(scale=1.1)


@pytest.fixture(scope="session")
def motion():
    from torchhand.synth.motion import subject1_motion

    return torch.as_tensor(subject1_motion())


@pytest.fixture(scope="module")
def one_thread():
    """Single-threaded for the module: on the shared 2-core machine a second intra-op thread waits for the
    busy core (a 30 ms render then takes 200 ms), and one thread is what a serial run is compared at."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def interrupted_track():
    """``run(args, out, signals=(SIGINT,)) -> (returncode, stderr)``: ``torchhand <args>`` in a fresh process
    (one thread, the system allocator), sent ``signals`` one after the other once ``out`` (the JSONL) holds two
    lines; fails if no frame is tracked within 120 s or the process ends before the signal."""

    def run(args, out: Path, signals=(signal.SIGINT,)):
        env = dict(os.environ, TORCHHAND_MALLOC="system", OMP_NUM_THREADS="1",
                   PYTHONPATH=str(Path(__file__).parents[1]))
        proc = subprocess.Popen([sys.executable, "-m", "torchhand.cli", *args], env=env, stderr=subprocess.PIPE,
                                text=True)
        try:
            deadline = time.monotonic() + 120
            while not (out.exists() and out.read_text().count("\n") >= 2):
                assert proc.poll() is None, proc.stderr.read()
                assert time.monotonic() < deadline, "no frames tracked within 120 s"
                time.sleep(0.1)
            for sig in signals:
                proc.send_signal(sig)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        return proc.returncode, err

    return run
