"""The wheel: built from this checkout, installed without ``-e`` outside it, torchhand works without the clone.

The wheel is built offline (``--no-build-isolation``: setuptools from this environment) from a copy of
what the build reads, installed with ``pip install --target`` into a temporary directory and run with
``PYTHONPATH`` set to it from a directory outside the repository, so that neither the clone nor an
editable install can stand in for it (``torchhand.__file__`` is checked).  torch and the other
dependencies come from this environment.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "torchhand" / "configs"
# a probe pose with every finger bent: the installed model's spheres must equal the clone's to float32
# rounding (the same URDF and table read the same way), not merely have the right shape
_POSE = [10.0, -20.0, 400.0, 0.3, -0.2, 0.1] + [0.2, 0.05, 0.3, 0.2] * 5


def _run(args, cwd, env, timeout=1800):
    # the timeout only guards against a hang: on this 2-core machine shared by several jobs the eager demo
    # (~15 s of CPU) has taken over 5 minutes of wall time
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{args} exited {done.returncode}\nstdout:\n{done.stdout}\nstderr:\n{done.stderr}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the built wheel, an environment that imports the installed copy, a working directory outside the
    repository, pip's build output)."""
    tmp = tmp_path_factory.mktemp("wheel")
    # a copy of what the build reads: building in the checkout would leave build/ there, whose stale
    # files a later build packs again (setuptools does not clean it)
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "torchhand", src / "torchhand", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TORCHHAND_CONFIG_DIR")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    pip = [sys.executable, "-m", "pip"]
    built = _run(pip + ["wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(tmp / "dist"), str(src)],
                 tmp, env)
    wheel = next((tmp / "dist").glob("torchhand-*.whl"))
    site = tmp / "site"
    _run(pip + ["install", "--no-deps", "--no-index", "--target", str(site), str(wheel)], tmp, env)
    work = tmp / "work"
    work.mkdir()
    env["PYTHONPATH"] = str(site)
    return wheel, env, work, built.stdout + built.stderr


def test_wheel_builds_without_warnings_and_holds_the_configs(installed):
    wheel, _, _, log = installed
    assert "deprecat" not in log.lower() and "warning:" not in log.replace("byte-compiling is disabled", ""), log
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"torchhand/{p.relative_to(ROOT / 'torchhand').as_posix()}" for p in CONFIGS.rglob("*") if p.is_file()}
    assert {"torchhand/configs/paper.yaml", "torchhand/configs/hand/hand.urdf", "torchhand/configs/hand/spheres.yaml"} <= shipped
    assert shipped <= names, sorted(shipped - names)
    assert not any(n.startswith(("benchmarks/", "tests/", "configs/")) for n in names)


def test_installed_package_loads_presets_and_model(installed):
    _, env, work, _ = installed
    probe = f"""
import json, torch
import torchhand as th
from torchhand.config import config_dir, source_config_dir
from torchhand.tracker import TrackerConfig, sphere_table_path
presets = sorted(p.name for p in config_dir().glob("*.yaml"))
loaded = {{n: TrackerConfig.load(n).optim.method for n in presets}}
m = th.HandModel()
centers, joints = m(torch.tensor([{_POSE}]))
try:
    source_config_dir()
    writer = "no error"
except FileNotFoundError as e:
    writer = str(e)
print(json.dumps({{"file": th.__file__, "config_dir": str(config_dir()), "presets": presets, "loaded": loaded,
                  "urdf": str(m.urdf_path), "visible": str(sphere_table_path("spheres_visible.yaml")),
                  "radii": m.radii.tolist(), "centers": centers[0].tolist(), "joints": joints[0].tolist(),
                  "writer": writer}}))
"""
    out = json.loads(_run([sys.executable, "-c", probe], work, env).stdout.strip().splitlines()[-1])
    site = env["PYTHONPATH"]
    for key in ("file", "config_dir", "urdf", "visible"):
        assert out[key].startswith(site), (key, out[key])
    assert out["presets"] == sorted(p.name for p in CONFIGS.glob("*.yaml"))
    assert {"paper.yaml", "fast.yaml", "realtime.yaml", "accurate.yaml"} <= set(out["loaded"])
    assert "installed" in out["writer"], out["writer"]  # the config writers refuse to rewrite the installed files

    from torchhand import HandModel

    ref = HandModel()
    c, j = ref(torch.tensor([_POSE]))
    assert len(out["radii"]) == 48 and len(out["joints"]) == 21
    torch.testing.assert_close(torch.tensor(out["radii"]), ref.radii, rtol=0, atol=1e-6)
    torch.testing.assert_close(torch.tensor(out["centers"]), c[0], rtol=0, atol=1e-4)
    torch.testing.assert_close(torch.tensor(out["joints"]), j[0], rtol=0, atol=1e-4)


def test_installed_demo_runs_eagerly(installed):
    """The console script's demo, 3 frames, eager: exit 0, the error line, and its result JSON.  A preset
    by path with 2 generations a frame instead of 20 (an eager generation costs ~1 s of CPU; the command's
    path, render, track, plot, write, is the same), on one thread (two spin-wait on a busy machine)."""
    _, env, work, _ = installed
    (work / "two_generations.yaml").write_text("optim:\n  generations: 2\n")
    script = Path(env["PYTHONPATH"]) / "bin" / "torchhand"
    done = _run([str(script), "demo", "--frames", "3", "--no-compile", "--config", "two_generations.yaml",
                 "--threads", "1", "--out", "demo"], work, env)
    assert "mean error" in done.stdout and " mm " in done.stdout, done.stdout
    assert "Warning" not in done.stderr, done.stderr
    r = json.loads((work / "demo" / "result.json").read_text())
    errors = r["per_frame_error_mm"]
    assert len(errors) == 3 and all(math.isfinite(e) for e in errors), errors
    # frame 0 starts from the ground truth, and three frames of slow motion cannot lose the hand: a
    # lost tracker is off by centimetres, the paper's mean error is 8.6 mm
    assert max(errors) < 30.0, errors
    assert (work / "demo" / "errors.png").stat().st_size > 0


def test_installed_bench_smoke(installed):
    """``torchhand bench --smoke --no-compile`` from the installed package, its fresh memory process too."""
    _, env, work, _ = installed
    done = _run([sys.executable, "-m", "torchhand.cli", "bench", "--smoke", "--no-compile", "--threads", "1",
                 "--no-progress", "--json", "bench.json"], work, env)
    assert "SMOKE RUN" in done.stdout and "end-to-end FPS" in done.stdout, done.stdout
    o = json.loads((work / "bench.json").read_text())
    assert o["smoke"] and o["frames"] == 2 and o["scaling_mode"] == "eager"
    assert o["fps_eager"] > 0 and math.isfinite(o["error_eager_mm"])
    assert o["memory_fresh_process"]["rss_frames"] == 2 and o["memory_fresh_process"]["peak_rss_mb"] > 0
    assert set(o["baselines_ms_per_frame"]) == {"icp-pso", "icp", "pso"}


def test_config_dirs_in_the_clone(monkeypatch, tmp_path):
    """In a source checkout the package's configs are the files git tracks (``configs/`` links there) and
    the writers' target; ``TORCHHAND_CONFIG_DIR`` replaces both, and a wrong one is named in the error."""
    from torchhand.config import config_dir, source_config_dir

    monkeypatch.delenv("TORCHHAND_CONFIG_DIR", raising=False)
    assert config_dir().resolve() == source_config_dir().resolve() == CONFIGS.resolve()
    assert (ROOT / "configs").resolve() == CONFIGS.resolve()
    monkeypatch.setenv("TORCHHAND_CONFIG_DIR", str(tmp_path))
    assert config_dir() == source_config_dir() == tmp_path
    monkeypatch.setenv("TORCHHAND_CONFIG_DIR", str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="TORCHHAND_CONFIG_DIR"):
        config_dir()
