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


class _Scripted(runtime.ThreadGovernor):
    """The governor's control law on given loads: each sample adds ``load`` busy cores of other processes
    over one second (the own process's time is subtracted, so it is left at zero)."""

    def __init__(self, cores, loads):
        self.loads, self.t, self.busy_ticks = list(loads), 0.0, 0
        super().__init__(cores, interval_s=0.3)

    def _sample(self):
        hz = os.sysconf("SC_CLK_TCK")
        if self.t:
            self.busy_ticks += round(self.loads.pop(0) * hz)
        self.t += 1.0
        return self.t, self.busy_ticks, 0


def test_the_governor_gives_a_core_per_busy_core_with_hysteresis():
    before = torch.get_num_threads()
    try:
        g = _Scripted(2, [0.0, 0.5, 0.7, 0.4, 0.2, 1.9, 1.0, 0.0])
        got = [g.tick() for _ in range(8)]
        # 0.5 is below the 0.6 that takes a core; 0.4 above the 0.3 that gives it back; at least one thread
        assert got == [2, 2, 1, 1, 2, 1, 1, 2]
        assert torch.get_num_threads() == 2 and g.switches == 4
        g = _Scripted(4, [1.0, 2.2, 1.5, 0.2])
        assert [g.tick() for _ in range(4)] == [3, 2, 2, 4]
    finally:
        torch.set_num_threads(before)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_the_governor_sees_a_real_busy_process():
    import time

    before = torch.get_num_threads()
    g = runtime.ThreadGovernor(2, interval_s=0.4)
    busy = subprocess.Popen([sys.executable, "-c", BUSY])
    try:
        time.sleep(0.5)
        g.tick()
        time.sleep(0.5)
        assert g.tick() == 1 and g.busy > 0.6
    finally:
        busy.kill()
        busy.wait()
        torch.set_num_threads(before)


def test_the_first_frame_warms_every_thread_count_and_changes_no_result(motion, tiny_config, monkeypatch):
    """With a governor installed the first step also runs the frame at the other thread counts (compiling
    them) and puts the tracker's state back: the frames after it equal a tracker's without the governor."""
    from dataclasses import replace

    from torchhand import Tracker, TrackerConfig
    from torchhand.synth import render_frame

    cfg = TrackerConfig.load(tiny_config)
    frames = [render_frame(torch.as_tensor(motion[i]).float(), scale=1.1, seed=i) for i in range(3)]
    start = torch.as_tensor(motion[0]).float()

    def run(governor):
        monkeypatch.setattr(runtime, "_governor", governor)
        tr = Tracker(replace(cfg))
        tr.reset(start)
        out = [tr.step(d).pose for d in frames]
        return out, tr.frames

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        calls = []
        orig = Tracker._optimize
        monkeypatch.setattr(Tracker, "_optimize", lambda self, prep: calls.append(torch.get_num_threads()) or orig(self, prep))
        plain, n_plain = run(None)
        assert calls == [2, 2, 2]
        calls.clear()
        governed, n_gov = run(runtime.ThreadGovernor(2, interval_s=1e9))  # no load sample during the test
        assert calls == [1, 2, 2, 2]  # the warm-up at one thread, then the three frames at two
    finally:
        torch.set_num_threads(before)
    assert n_plain == n_gov == 3
    for a, b in zip(plain, governed):
        assert torch.equal(a, b)
