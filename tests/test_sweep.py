"""Evaluation runs as Ray tasks (eval/sweep.py) against the same runs made serially, on a real local Ray."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
import yaml

from torchhand.cli import main
from torchhand.data.msra14 import DatasetError
from torchhand.eval.sweep import run_all
from torchhand.eval.tracking import run_tracking_seeds
from torchhand.tracker import TrackerConfig


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    assert main(["synth", "msra14", str(d), "--frames", "0:4", "--seed", "1"]) == 0
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"optim": {"particles": 8, "generations": 3, "compile": False}}))
    return d, cfg


def test_two_ray_workers_give_the_serial_numbers(clip, tmp_path, monkeypatch, one_thread):
    """Three seeds on two local Ray workers: every run's per-frame errors and the merged JSON equal the
    serial run at one thread (the workers run on one thread), bit for bit; only the FPS may differ."""
    pytest.importorskip("ray", reason="the ray extra is not installed (make ray)")
    data, cfg = clip
    monkeypatch.chdir(data.parent)  # a relative data path: the workers do not share the driver's cwd
    out = tmp_path / "ray.json"
    assert main(["eval", "msra14", data.name, "--config", str(cfg), "--seeds", "0:3", "--workers", "2", "--threads", "1",
                 "--json", str(out)]) == 0
    par = json.loads(out.read_text())
    ser = run_tracking_seeds(data, [0, 1, 2], config=TrackerConfig.load(cfg), progress=False)
    assert par["seeds"] == [0, 1, 2] and [r["num_threads"] for r in par["runs"]] == [1, 1, 1]
    for a, b in zip(par["runs"], ser["runs"]):
        assert a["per_frame_error_mm"] == b["per_frame_error_mm"] and a["status"] == b["status"]
    ser = json.loads(json.dumps(ser))  # the JSON's own types (tuples as lists)
    assert {k: v for k, v in par.items() if k not in ("fps", "runs")} == \
        {k: v for k, v in ser.items() if k not in ("fps", "runs")}
    # seeds differ: the three runs are not one run three times
    assert len({tuple(r["per_frame_error_mm"]) for r in par["runs"]}) == 3
    assert np.isfinite(par["mean_error_mm"]) and par["mean_error_mm"] < 10.0


@pytest.fixture
def ray_head():
    """A real Ray cluster of one head node (``ray start --head``, 2 CPUs) on a free port; its address.
    Its temp dir is short: Ray's Unix sockets live there (a path limit of 107 bytes)."""
    pytest.importorskip("ray", reason="the ray extra is not installed (make ray)")
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray = os.path.join(os.path.dirname(sys.executable), "ray")
    # --block in its own session, stopped by signalling that session: `ray stop` would stop every Ray
    # instance of the machine's user, a sweep of theirs included
    head = subprocess.Popen([ray, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
                             "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats",
                             "--temp-dir", temp], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:  # the head's GCS accepts connections
            assert head.poll() is None, f"ray start --head exited with {head.returncode}"
            assert time.monotonic() < deadline, "the Ray head did not start within 120 s"
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
        shutil.rmtree(temp, ignore_errors=True)


def test_an_existing_ray_cluster_runs_the_table(clip, ray_head, tmp_path, one_thread):
    """--ray-address: the Table 2 rows of one method submitted to a running cluster equal the serial rows,
    and a run's own error (a missing subject) comes back as that error, not a Ray traceback."""
    data, cfg = clip
    out = tmp_path / "t2.json"
    assert main(["eval", "table2", str(data), "--methods", "icp", "--config", str(cfg), "--ray-address", ray_head,
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    from torchhand.eval.table2 import run_table2

    ser = run_table2(data, methods=["icp"], config=TrackerConfig.load(cfg), progress=False)
    assert list(rows) == ["icp", "icp*"] == list(ser)
    for k in rows:
        assert rows[k]["per_frame_error_mm"] == ser[k]["per_frame_error_mm"]
    with pytest.raises(DatasetError, match="Subject9: subject folder not found"):
        run_all([dict(data_dir=data, subject="Subject9", config=TrackerConfig.load(cfg))], address=ray_head,
                progress=False)


def test_sweep_errors_are_clear(clip, capsys, monkeypatch):
    data, cfg = clip
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run_all([dict(data_dir=data)], workers=0)
    with pytest.raises(TypeError, match="TrackerConfig"):
        run_all([dict(data_dir=data, config={"seed": 1})])
    assert main(["eval", "msra14", str(data), "--workers", "2"]) == 2
    assert "give --seeds" in capsys.readouterr().err
    assert main(["eval", "msra14", str(data), "--seeds", "3:3"]) == 2
    assert "empty range" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(ImportError, match=r"torchhand\[ray\]"):
        run_all([dict(data_dir=data, config=TrackerConfig.load(cfg))], workers=2)
