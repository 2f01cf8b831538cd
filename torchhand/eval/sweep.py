"""Independent evaluation runs (seeds x presets x subjects x scales), serially or as Ray tasks.

Each run is a :func:`torchhand.eval.tracking.run_tracking` call described by its keyword arguments.
``workers=1`` and no address runs them here, one after the other.  Otherwise every run is a Ray task
(``pip install torchhand[ray]``): a local Ray instance with ``workers`` CPUs, or the existing cluster at
``address`` (``ray://host:10001`` or ``auto``).  A task runs on one thread, so the numbers are those of a
serial run at ``--threads 1`` (besides the seed, only the thread count can change them: it can change how
a sum is split), and the results come back in the order of ``runs``.

Compiled presets: every worker process traces the frame once (dynamo's cache lives in the process) and
takes the compiled kernels from inductor's on-disk cache, so what one worker compiled the others load.
The cache is ``TORCHINDUCTOR_CACHE_DIR`` as the driver sees it (passed to the workers), else inductor's
default per-user directory under /tmp, which local workers share; on a cluster, point it at a shared
filesystem, or each node compiles once.  The data directory must be readable at the same path on every
node.
"""
from __future__ import annotations

import os
import tempfile
from getpass import getuser

from ..tracker import TrackerConfig


def run_all(runs: list[dict], workers: int = 1, address: str | None = None, progress: bool = True) -> list[dict]:
    """``[run_tracking(**r) for r in runs]``, serially or spread over Ray workers (module docstring).

    runs: keyword arguments of :func:`run_tracking` (``data_dir``, ``subject``, ``scale``, ``method``,
    ``finger_init``, ``frames``, ``config``).  workers: how many runs at once on a local Ray instance (>= 1);
    address: a Ray cluster to submit to instead (its CPUs decide how many run at once; ``workers`` is then
    unused).  Returns the results in the order of ``runs``; a run's error is raised as itself."""
    from .tracking import run_tracking

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    for r in runs:
        if r.get("config") is not None and not isinstance(r["config"], TrackerConfig):
            raise TypeError(f"a run's config must be a TrackerConfig or None, got {type(r['config']).__name__}")
    # absolute paths: a Ray worker does not run in the driver's working directory
    runs = [{**r, "data_dir": os.path.abspath(r["data_dir"])} for r in runs]
    if workers == 1 and address is None:
        return [run_tracking(**r, progress=progress) for r in runs]
    return _run_ray(runs, workers, address, progress)


def _run_ray(runs: list[dict], workers: int, address: str | None, progress: bool) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise ImportError("--workers/--ray-address need Ray: pip install 'torchhand[ray]'") from None
    cache = (os.environ.get("TORCHINDUCTOR_CACHE_DIR")
             or os.path.join(tempfile.gettempdir(), f"torchinductor_{getuser()}"))
    env = {"TORCHINDUCTOR_CACHE_DIR": cache, "OMP_NUM_THREADS": "1"}
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, runtime_env={"env_vars": env},
                     log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False, configure_logging=False)
    try:
        task = ray.remote(num_cpus=1)(_one_run)
        refs = [task.remote(r) for r in runs]
        if progress:
            from tqdm import tqdm

            where = f"the Ray cluster at {address}" if address else f"{workers} Ray workers"
            pending, bar = list(refs), tqdm(total=len(refs), desc=f"runs on {where}", unit="run")
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                bar.update(len(done))
            bar.close()
        try:
            return ray.get(refs)
        except ray.exceptions.RayTaskError as e:  # the run's own error (bad input), not Ray's wrapper
            if isinstance(e.cause, Exception):
                raise e.cause from None
            raise
    finally:
        if started:
            ray.shutdown()


def _one_run(kwargs: dict) -> dict:
    """One run in a Ray worker: one thread (the serial run's numbers at --threads 1), no progress bar."""
    import torch

    from .tracking import run_tracking

    torch.set_num_threads(1)
    return run_tracking(**kwargs, progress=False)
