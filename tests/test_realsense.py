"""RealSense recordings and the live camera (torchhand/data/realsense.py), through pyrealsense2 itself.

The recordings are made here from the real SR305 PNGs with a pyrealsense2 software device and its recorder,
then played back through the pipeline: no camera is needed, and nothing of pyrealsense2 is replaced."""
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from torchhand.cli import main
from torchhand.data.depth_io import clean_depth, read_depth_sequence
from torchhand.data.msra14 import DatasetError
from torchhand.data.realsense import RealSenseError, open_realsense
from torchhand.sensing.camera import Camera

DATA = Path(__file__).parent / "data"
PNGS = [DATA / "sr305" / "20210326-230536_30.png", DATA / "sr305" / "20210326-231615_100.png"]
SR305_UNIT_MM = 0.124987
# float32 spacing at 476 px is 3e-5 px: the recorder stores intrinsics as float32
F32_PX = 1e-4

try:
    import pyrealsense2 as rs
except ImportError as e:  # not installed, or the system's libusb-1.0 missing
    rs = None
    _WHY = f"pyrealsense2 cannot be imported ({e}): pip install 'torchhand[realsense]', apt install libusb-1.0-0"
needs_rs = pytest.mark.skipif(rs is None, reason=_WHY if rs is None else "")


def _raw(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """The two SR305 PNGs recorded by this pyrealsense2 (a .db3 from 2.56 on, else .bag)."""
    from torchhand.data.realsense import recording_suffix, write_recording

    path = tmp_path_factory.mktemp("rs") / f"sr305{recording_suffix()}"
    return write_recording(path, [_raw(p) for p in PNGS], Camera.sr305(), SR305_UNIT_MM)


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text("optim:\n  particles: 8\n  generations: 2\n  compile: false\n")
    return p


def test_missing_pyrealsense2_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import pyrealsense2` now raises ImportError
    with pytest.raises(RealSenseError, match=r"pip install 'torchhand\[realsense\]'"):
        open_realsense(tmp_path / "x.db3")


def test_camera_realsense_refuses_a_png_folder(tmp_path, capsys):
    assert main(["track", str(DATA / "sr305"), "--camera", "realsense", "--out", str(tmp_path / "p.jsonl")]) == 2
    assert "--camera realsense reads a connected camera (no INPUT) or a .bag / .db3 recording" in capsys.readouterr().err


@needs_rs
def test_live_without_a_camera_is_a_clear_error(tmp_path, capsys):
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(RealSenseError, match="no RealSense device found"):
        open_realsense()
    assert main(["track", "--camera", "realsense", "--out", str(tmp_path / "p.jsonl")]) == 2
    assert "no RealSense device found" in capsys.readouterr().err
    assert main(["track", "--out", str(tmp_path / "p.jsonl")]) == 2  # neither an input nor a camera
    assert "--camera realsense" in capsys.readouterr().err


@needs_rs
def test_bad_recordings_name_the_path(tmp_path):
    with pytest.raises(DatasetError, match="missing.db3: file not found"):
        open_realsense(tmp_path / "missing.db3")
    (tmp_path / "frames.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="frames.png: not a RealSense recording"):
        open_realsense(tmp_path / "frames.png")
    from torchhand.data.realsense import recording_suffix, write_recording

    other = ".bag" if recording_suffix() == ".db3" else ".db3"
    with pytest.raises(ValueError, match=f"x{other}: pyrealsense2 cannot record to this file"):
        write_recording(tmp_path / f"x{other}", [_raw(PNGS[0])], Camera.sr305(), SR305_UNIT_MM)
    with pytest.raises(ValueError, match="frame 0 must be uint16"):
        write_recording(tmp_path / f"x{recording_suffix()}", [_raw(PNGS[0]).astype(np.float32)], Camera.sr305(), 1.0)
    for name in ("junk.db3", "junk.bag"):
        (tmp_path / name).write_bytes(np.random.default_rng(0).bytes(4096))
        with pytest.raises(DatasetError, match=f"{name}: could not be opened as a RealSense recording"):
            open_realsense(tmp_path / name)


@needs_rs
def test_recording_round_trip(recording):
    """Counts bit-exact, intrinsics to float32, frames numbered and timed as recorded."""
    with open_realsense(recording) as src:
        frames = list(src)
    assert len(frames) == len(PNGS)
    assert [f.number for f in frames] == [1, 2]
    assert [f.timestamp_ms for f in frames] == pytest.approx([0.0, 1000 / 30], abs=1e-3)
    sr = Camera.sr305()
    cam = src.camera
    assert (cam.width, cam.height) == (640, 480)
    assert max(abs(cam.fx - sr.fx), abs(cam.fy - sr.fy), abs(cam.cx - sr.cx), abs(cam.cy - sr.cy)) < F32_PX
    # .db3 (librealsense >= 2.56) stores options as text with six decimals: 0.000124987 m -> 0.000125 m;
    # .bag stores the float32
    unit = 0.125 if recording.suffix == ".db3" else float(np.float32(SR305_UNIT_MM / 1000)) * 1000
    assert src.depth_unit_mm == pytest.approx(unit, rel=1e-6)
    for f, png in zip(frames, PNGS):
        raw = _raw(png)
        assert f.depth.dtype == np.float32 and f.depth.shape == raw.shape
        # the same counts: identical to the PNG read at the recording's unit, zeros where the PNG has none
        np.testing.assert_array_equal(f.depth, read_depth_sequence(png, depth_unit_mm=src.depth_unit_mm)[0])
        assert np.array_equal(f.depth > 0, raw > 0)
        # against the camera's exact unit: the 1.04e-4 relative rounding stays below one count (0.125 mm)
        diff = np.abs(f.depth - clean_depth(raw, SR305_UNIT_MM)).max()
        assert diff < SR305_UNIT_MM
        if recording.suffix == ".db3":
            assert diff == pytest.approx(raw.max() * (0.125 - SR305_UNIT_MM), rel=1e-3)
    # the camera's unit given explicitly: identical to the PNGs read with it
    with open_realsense(recording, depth_unit_mm=SR305_UNIT_MM) as src:
        for f, png in zip(src, PNGS):
            np.testing.assert_array_equal(f.depth, read_depth_sequence(png, depth_unit_mm=SR305_UNIT_MM)[0])


@needs_rs
def test_every_play_returns_every_frame(recording):
    """Non-real-time playback switched on after the pipeline starts loses the first frame in ~20 % (.db3)
    and ~90 % (.bag) of plays; 25 plays of each must all give frames 1, 2."""
    for path in (recording, DATA / "realsense" / "sr305_160x120.bag"):
        plays = []
        for _ in range(25):
            with open_realsense(path) as src:
                plays.append([f.number for f in src])
        assert plays == [[1, 2]] * 25, path


@needs_rs
def test_reads_a_bag_from_librealsense_2_55():
    """tests/data/realsense/sr305_160x120.bag, written by pyrealsense2 2.55 (ROS1): exact depth unit."""
    with open_realsense(DATA / "realsense" / "sr305_160x120.bag") as src:
        frames = list(src)
    assert src.depth_unit_mm == float(np.float32(SR305_UNIT_MM / 1000)) * 1000
    assert (src.camera.width, src.camera.height) == (160, 120)
    assert abs(src.camera.fx - Camera.sr305().scaled(0.25).fx) < F32_PX
    assert [f.number for f in frames] == [1, 2]
    for f, png in zip(frames, PNGS):
        np.testing.assert_array_equal(f.depth, clean_depth(_raw(png)[::4, ::4], src.depth_unit_mm))


@needs_rs
def test_tracking_a_recording_equals_tracking_its_pngs(recording, tiny_config, tmp_path):
    """`torchhand track recording` and `torchhand track pngs/` with the recording's intrinsics and unit,
    same config and seed: the same poses, to the JSONL's last digit."""
    import torch

    with open_realsense(recording) as src:
        cam, unit = src.camera, src.depth_unit_mm
    # one thread: on a loaded 2-core machine two threads per process cost 2-4x the time
    threads = torch.get_num_threads()
    common = ["--config", str(tiny_config), "--scale", "1.15", "--threads", "1"]
    spec = ",".join(repr(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    try:
        assert main(["track", str(recording), "--out", str(tmp_path / "rec.jsonl"), *common]) == 0
        assert main(["track", str(DATA / "sr305"), "--camera", spec, "--depth-unit", repr(unit),
                     "--out", str(tmp_path / "png.jsonl"), *common]) == 0
    finally:
        torch.set_num_threads(threads)
    rec = [json.loads(l) for l in (tmp_path / "rec.jsonl").read_text().splitlines()]
    png = [json.loads(l) for l in (tmp_path / "png.jsonl").read_text().splitlines()]
    assert len(rec) == len(png) == 2
    assert [r["source_frame"] for r in rec] == [1, 2]
    assert [r["timestamp_ms"] for r in rec] == pytest.approx([0.0, 33.333], abs=1e-3)
    for r, p in zip(rec, png):
        assert r["status"] == p["status"] and r["pose"] == p["pose"] and r["joints"] == p["joints"]
        assert r["point_rms_mm"] == p["point_rms_mm"]


@needs_rs
def test_ctrl_c_stops_cleanly_with_every_tracked_frame_written(tmp_path, tiny_config, interrupted_track):
    """SIGINT to a running `torchhand track`: exit 0, the frame in progress finished, every tracked frame in
    the JSONL (whole lines, numbered from 0), the summary's count equal to the lines."""
    from torchhand.data.realsense import recording_suffix, write_recording

    rec = write_recording(tmp_path / f"long{recording_suffix()}", [_raw(p) for p in PNGS] * 30, Camera.sr305(),
                          SR305_UNIT_MM)
    out = tmp_path / "poses.jsonl"
    rc, err = interrupted_track(["track", str(rec), "--config", str(tiny_config), "--scale", "1.15",
                                 "--out", str(out)], out)
    assert rc == 0, err
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert 2 <= len(lines) < 60
    assert [l["frame"] for l in lines] == list(range(len(lines)))
    assert [l["source_frame"] for l in lines] == list(range(1, len(lines) + 1))
    assert f"{len(lines)} frames, stopped by Ctrl-C" in err


@needs_rs
def test_real_time_tracks_the_newest_frame_and_counts_the_dropped(tmp_path, capsys):
    """A recording made at 100 frames/s in wall time and played at that pace (`--real-time`) is a live
    camera faster than the tracker: each frame tracked is the newest delivered, never a queued one; the
    frames between are dropped and counted, per line (within the device's frame-number gaps) and in the
    summary (received = tracked + dropped); arrival to result stays one frame period plus the step."""
    import re

    import torch

    from torchhand.data.realsense import recording_suffix, write_recording

    fps, count = 100, 200
    small = [_raw(p)[::4, ::4] for p in PNGS]
    rec = write_recording(tmp_path / f"live{recording_suffix()}", [small[i % 2] for i in range(count)],
                          Camera.sr305().scaled(0.25), SR305_UNIT_MM, fps=fps, paced=True)
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("optim:\n  step: lm\n  particles: 8\n  generations: 2\n  icp_steps: 1\n  clusters: 1\n"
                   "  compile: false\n")
    common = ["--config", str(cfg), "--scale", "1.15", "--threads", "1"]
    out = tmp_path / "poses.jsonl"
    threads = torch.get_num_threads()
    try:
        # a process's first step pays seconds of one-off costs, during which a live run only drops frames
        assert main(["track", str(DATA / "realsense" / "sr305_160x120.bag"), "--out", str(tmp_path / "w.jsonl"),
                     *common]) == 0
        capsys.readouterr()
        assert main(["track", str(rec), "--real-time", "--out", str(out), *common]) == 0
    finally:
        torch.set_num_threads(threads)
    err = capsys.readouterr().err
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    dropped = [l["dropped"] for l in lines]
    numbers = [l["source_frame"] for l in lines]
    total, received = (int(x) for x in re.search(r"(\d+) of (\d+) dropped", err).groups())
    period = 1000 / fps
    step = np.median([l["timings_ms"]["total"] for l in lines])
    assert step > 2 * period, "the premise: a tracker slower than the camera"
    # the last frame is handed out when the recording ends: nothing dropped after it
    assert len(lines) + sum(dropped) == len(lines) + total == received
    assert 5 <= len(lines) < count / 2 and total > len(lines)
    assert numbers == sorted(numbers) and numbers[-1] == count
    # frames dropped between two tracked ones were delivered: the device's numbers skip at least as many
    # (more when the pipeline's own one-frame queue replaced a frame the reader had not taken yet)
    gaps = [b - a - 1 for a, b in zip(numbers, numbers[1:])]
    assert all(d <= g for d, g in zip(dropped[1:], gaps))
    assert sum(gaps) - sum(dropped[1:]) <= 0.1 * sum(gaps)
    # the frame taken when the tracker is ready is at most one period old; the last one waits once the
    # recording has ended, so it is left out
    age = [l["latency_ms"] - l["timings_ms"]["total"] for l in lines[1:-1]]
    assert max(age) < period + 25 and np.median(age) < period + 5, age
    print(f"{len(lines)} tracked, {total} of {received} dropped; step median {step:.1f} ms, latency median "
          f"{np.median([l['latency_ms'] for l in lines[1:-1]]):.1f} ms, age median {np.median(age):.1f} max "
          f"{max(age):.1f} ms (period {period:.0f} ms)")
