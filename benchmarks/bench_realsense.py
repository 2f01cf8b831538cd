"""A RealSense recording made from SR305 PNGs, played back through pyrealsense2: what comes back, how fast.

    python benchmarks/bench_realsense.py [--pngs 'DIR/20210326-230536_*.png'] [--track 3] [--repeat 25]

Records the PNGs (in natural order) with a pyrealsense2 software device at the SR305's intrinsics and depth
unit, reads the recording back (frames, depth against the PNGs in counts and in mm, intrinsics, depth unit),
tracks the first ``--track`` frames of both with the same eager config and seed (poses compared twice: the
PNGs at the recording's unit and intrinsics, and at the camera's own), and times reading only, frames per
second, on the PNGs recorded ``--repeat`` times over (the median of 3 plays).
"""
from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def _track(frames, camera, n):
    import torch

    from torchhand.tracker import Tracker, TrackerConfig

    cfg = TrackerConfig.load("default.yaml")
    cfg = replace(cfg, scale=1.15, optim=replace(cfg.optim, compile=False, particles=8, generations=3))
    tracker = Tracker(cfg)
    return torch.stack([tracker.step(d, camera).pose for d in frames[:n]])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pngs", default="/work/shared/data/sr305/20210326-230536_*.png")
    p.add_argument("--track", type=int, default=3)
    p.add_argument("--repeat", type=int, default=25)
    a = p.parse_args(argv)

    import cv2
    import numpy as np
    import pyrealsense2 as rs

    from torchhand.bench import _cpu
    from torchhand.data.depth_io import clean_depth, natural_key
    from torchhand.data.realsense import open_realsense, recording_suffix, write_recording
    from torchhand.sensing.camera import Camera

    unit = 0.124987
    paths = sorted(glob.glob(a.pngs), key=lambda s: natural_key(Path(s).name))
    if not paths:
        raise SystemExit(f"{a.pngs}: no PNGs")
    raw = [cv2.imread(s, cv2.IMREAD_UNCHANGED) for s in paths]
    sr = Camera.sr305()
    print(f"{_cpu()}, {os.cpu_count()} cores, pyrealsense2 {rs.__version__}, load {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        rec = write_recording(Path(tmp) / f"rec{recording_suffix()}", raw, sr, unit)
        with open_realsense(rec) as src:
            frames = list(src)
        cam, got_unit = src.camera, src.depth_unit_mm
        counts = max(int(np.abs(np.rint(f.depth / np.float32(got_unit)).astype(np.int64) - r).max())
                     for f, r in zip(frames, raw))
        same = all(np.array_equal(f.depth, clean_depth(r, got_unit)) for f, r in zip(frames, raw))
        mm = max(float(np.abs(f.depth - clean_depth(r, unit)).max()) for f, r in zip(frames, raw))
        intr = max(abs(cam.fx - sr.fx), abs(cam.fy - sr.fy), abs(cam.cx - sr.cx), abs(cam.cy - sr.cy))
        print(f"{rec.suffix}: {len(frames)} of {len(raw)} frames back; counts differ by at most {counts}, depth at "
              f"the recording's unit identical: {same}; the recording's unit {got_unit!r} mm (the camera's {unit}),"
              f" depth against the camera's unit at most {mm:.4f} mm; intrinsics within {intr:.2e} px")
        n = min(a.track, len(frames))
        from_rec = _track([f.depth for f in frames], cam, n)
        at_rec = _track([clean_depth(r, got_unit) for r in raw], cam, n)
        at_cam = _track([clean_depth(r, unit) for r in raw], sr, n)
        with open_realsense(rec, depth_unit_mm=unit) as src:
            given = _track([f.depth for f in src], cam, n)
        at_unit = _track([clean_depth(r, unit) for r in raw], cam, n)

        def diff(x, y):
            d = (x - y).abs()
            return f"translation {float(d[:, :3].max()):.3g} mm, angles {float(d[:, 3:].max()):.3g} rad"

        print(f"tracking {n} frames, max |pose difference|: the recording vs the PNGs at its unit and intrinsics "
              f"{diff(from_rec, at_rec)}; at the camera's unit and Camera.sr305() {diff(from_rec, at_cam)}; the "
              f"recording read at the camera's unit vs the PNGs at it (the recording's intrinsics) "
              f"{diff(given, at_unit)}; and with Camera.sr305() {diff(given, at_cam)}")

        long = write_recording(Path(tmp) / f"long{recording_suffix()}", raw * a.repeat, sr, unit)
        rates = []
        for _ in range(3):
            t0 = time.perf_counter()
            with open_realsense(long) as src:
                k = sum(1 for _ in src)
            rates.append(k / (time.perf_counter() - t0))
        print(f"reading {k} frames ({long.stat().st_size / 2**20:.1f} MB), open to last frame: "
              f"{statistics.median(rates):.0f} frames/s (median of 3: {', '.join(f'{r:.0f}' for r in rates)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
