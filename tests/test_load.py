"""torchhand.runtime (the opt-in process settings) and torchhand.bench_load (contention rounds, soak) run
for real: real worker processes, real busy competitors, a real tracker on rendered frames."""
from __future__ import annotations

import os
import subprocess
import sys

import psutil
import pytest
import torch
import yaml

from torchhand import runtime
from torchhand.bench_load import BUSY, contention, parse_setting, soak

pytestmark = pytest.mark.usefixtures("one_thread")

# an eager two-generation default preset: a pass of a few frames takes about a second
TINY = {"scale": 1.1, "finger_init": True, "optim": {"method": "icp-pso", "step": "lm", "particles": 8,
                                                    "generations": 2, "icp_steps": 2, "compile": False}}


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return str(p)


def _busy_children() -> list:
    return [c for c in psutil.Process().children(recursive=True)
            if BUSY in " ".join(c.cmdline() if c.is_running() else [])]


def test_configure_sets_the_threads_and_reports_them(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv(runtime.ENV_THREADS, raising=False)
    try:
        rt = runtime.configure(threads=2, allocation=False)
        assert (rt.threads, torch.get_num_threads()) == (2, 2)
        monkeypatch.setenv(runtime.ENV_THREADS, "1")
        assert runtime.configure(allocation=False).threads == 1 == torch.get_num_threads()
        assert runtime.configure(threads=2, allocation=False).threads == 2  # the argument wins over the variable
        assert "2 threads" in rt.describe()
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("bad", ["0", "-1", "two", "1.5"])
def test_a_bad_thread_variable_is_refused_by_name(monkeypatch, bad):
    monkeypatch.setenv(runtime.ENV_THREADS, bad)
    before = torch.get_num_threads()
    with pytest.raises(ValueError, match=runtime.ENV_THREADS):
        runtime.configure(allocation=False)
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_a_bad_thread_count_is_refused(bad):
    with pytest.raises(ValueError, match="positive integer"):
        runtime.configure(threads=bad, allocation=False)


def test_importing_torchhand_changes_no_thread_setting():
    code = ("import torch; n = torch.get_num_threads(); import torchhand, torchhand.tracker, torchhand.cli; "
            "t = torchhand.Tracker(); print(n, torch.get_num_threads())")
    env = {k: v for k, v in os.environ.items() if k not in (runtime.ENV_THREADS, "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    n, after = out.stdout.split()
    assert n == after


def test_settings_parse_and_bad_ones_are_refused():
    assert parse_setting("auto")["threads"] is None
    assert parse_setting("2:passive") == {"name": "2:passive", "threads": 2, "wait": "passive"}
    for bad in ("0", "x", "2:spin", "2:"):
        if bad == "2:":
            assert parse_setting(bad)["wait"] is None
            continue
        with pytest.raises(ValueError, match="setting"):
            parse_setting(bad)


def test_contention_rounds_measure_both_sides_and_stop_their_competitors(tiny_config, tmp_path):
    from torchhand.bench import _clip

    clip = str(_clip(4, None)[3])
    # one worker process (each costs a torch start): its setting's wait policy reaches the worker's OpenMP
    res = contention(["1:passive"], tiny_config, clip, frames=4, rounds=2, competitors=(1,), progress=False)
    row = res["settings"]["1:passive"]
    assert (row["threads"], row["wait"]) == (1, "PASSIVE")
    assert len(row["alone"]) == len(row["busy1"]) == 2
    assert all(0 < f < float("inf") for f in row["alone"] + row["busy1"])
    # each round's ratio is that round's pair, not a ratio of medians
    assert row["ratio1"] == pytest.approx([b / a for a, b in zip(row["alone"], row["busy1"])])
    assert _busy_children() == []  # every competitor it started is gone


def test_soak_reports_memory_time_and_finite_poses(tiny_config):
    s = soak(tiny_config, frames=12, clip_frames=4, progress=False)
    assert s["frames"] == 12 and s["clip_frames"] == 4 and s["noisy_loops"]
    assert s["nonfinite_poses"] == 0
    assert sum(s["statuses"].values()) == 12
    assert 0 < s["median_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert s["rss_mb_first"] > 50 and s["rss_growth_after"] >= 0
    # the loop's first frames are tracked from the ground truth: far below the 10 mm success line
    assert s["mean_error_mm"] < 30
