"""`torchhand track --rerun out.rrd` (torchhand/viz/rerun_log.py), read back with rerun's own file reader
(rerun.chunk.RrdReader: rerun-sdk 0.47 has no rerun.dataframe module) and compared with the JSONL."""
import json
import shutil
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from torchhand.cli import main
from torchhand.data.depth_io import read_depth_sequence
from torchhand.model.hand import HandModel
from torchhand.sensing.camera import Camera
from torchhand.tracker import Tracker, TrackerConfig, sphere_table_path
from torchhand.viz.rerun_log import ENTITIES, SCALARS, RerunLog

DATA = Path(__file__).parent / "data" / "sr305"
SR305_UNIT_MM = 0.124987
SCALE = 1.15

try:
    from rerun.chunk import RrdReader
except ImportError as e:
    RrdReader = None
    _WHY = f"rerun-sdk cannot be imported ({e}): pip install 'torchhand[rerun]'"
needs_rerun = pytest.mark.skipif(RrdReader is None, reason=_WHY if RrdReader is None else "")


def _track_args(tmp_path, *extra):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("optim:\n  particles: 8\n  generations: 2\n  compile: false\n")
    return ["track", str(DATA), "--camera", "sr305", "--depth-unit", repr(SR305_UNIT_MM), "--scale", str(SCALE),
            "--config", str(cfg), "--threads", "1", "--out", str(tmp_path / "poses.jsonl"), *extra]


def _read(path):
    """{entity path: its rows on the frame timeline, by frame: [{"frame": f, component: [instances]}, ...]}
    and the static entities' names.  A row holds the components its chunk has (a Clear has no others)."""
    rows, static = defaultdict(list), set()
    for chunk in RrdReader(path).store().stream():  # store(): needs the footer that close() writes
        name = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            static.add(name)
            continue
        batch = chunk.to_record_batch()
        cols = [c for c in batch.schema.names if c == "frame" or ":" in c]  # not RowId, log_time
        values = {c: batch.column(c).to_pylist() for c in cols}
        rows[name] += [{c: values[c][k] for c in cols if values[c][k] is not None} for k in range(batch.num_rows)]
    return {n: sorted(r, key=lambda row: row["frame"]) for n, r in rows.items()}, static


def _frames(rows):
    return [r["frame"] for r in rows]


@needs_rerun
def test_track_writes_a_recording_matching_the_jsonl(tmp_path):
    rrd = tmp_path / "out.rrd"
    assert main(_track_args(tmp_path, "--rerun", str(rrd))) == 0
    lines = [json.loads(l) for l in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert len(lines) == 2
    rows, static = _read(rrd)

    assert {"world", ENTITIES["camera"]} <= static
    per_frame = set(ENTITIES.values()) - {ENTITIES["camera"]}
    assert per_frame | set(SCALARS.values()) <= set(rows)
    for name in per_frame | set(SCALARS.values()):  # one row per tracked frame, on the frame timeline
        assert _frames(rows[name]) == [0, 1], name

    depth = read_depth_sequence(DATA, depth_unit_mm=SR305_UNIT_MM)
    for f, row in enumerate(rows[ENTITIES["depth"]]):
        (fmt,), (buf,) = row["DepthImage:format"], row["DepthImage:buffer"]  # one image per row
        img = np.frombuffer(bytes(buf), np.uint16).reshape(fmt["height"], fmt["width"])
        assert np.array_equal(img, np.round(depth[f]).astype(np.uint16))  # the input frame, in mm
        assert row["DepthImage:meter"] == [1000.0]

    model = HandModel(spheres=sphere_table_path(TrackerConfig().spheres), scale=SCALE)  # the tracker's
    for f, row in enumerate(rows[ENTITIES["spheres"]]):
        centers, _ = model(torch.tensor(lines[f]["pose"], dtype=torch.float32)[None])
        got = np.array(row["Ellipsoids3D:centers"]) * 1e3  # metres in the file
        assert got.shape == (48, 3)
        # the JSONL's pose has 5 decimals: its spheres are within ~0.05 mm of the logged ones
        assert np.abs(got - centers[0].numpy()).max() < 0.05
        half = np.array(row["Ellipsoids3D:half_sizes"]) * 1e3
        assert np.allclose(half, model.radii.numpy()[:, None].repeat(3, 1), atol=1e-4)
    for f, row in enumerate(rows[ENTITIES["skeleton"]]):
        strips = [np.array(st) * 1e3 for st in row["LineStrips3D:strips"]]
        j = np.array(lines[f]["joints"])
        assert len(strips) == 5 and all(st.shape == (5, 3) for st in strips)
        assert np.abs(strips[1] - j[[0, 5, 6, 7, 8]]).max() < 2e-3  # middle finger: wrist, mcp, pip, dip, tip
        joints = np.array(rows[ENTITIES["joints"]][f]["Points3D:positions"]) * 1e3
        assert np.abs(joints - j).max() < 2e-3

    for f in range(2):
        assert len(rows[ENTITIES["sampled"]][f]["Points3D:positions"]) == 256  # the cost's sampled points
        pts = np.array(rows[ENTITIES["points"]][f]["Points3D:positions"])
        assert len(pts) > 1000 and 0.3 < np.median(pts[:, 2]) < 0.8  # the hand's pixels, metres from the camera

    for key, path in SCALARS.items():  # the time series carry the JSONL's numbers exactly
        for f, row in enumerate(rows[path]):
            want = lines[f]["terms"][key] if key in lines[f]["terms"] else lines[f][key]
            assert row["Scalars:scalars"] == [want], (path, f)
    assert [row["TextLog:text"] for row in rows[ENTITIES["status"]]] == [[l["status"]] for l in lines]


def test_missing_rerun_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    assert main(_track_args(tmp_path, "--rerun", str(tmp_path / "out.rrd"))) == 2
    assert 'pip install "torchhand[rerun]"' in capsys.readouterr().err
    assert not (tmp_path / "out.rrd").exists()


@needs_rerun
def test_ctrl_c_leaves_a_complete_recording(tmp_path, interrupted_track):
    """SIGINT to a running `torchhand track --rerun`: the file is finalized (RrdReader.store() needs its footer)
    and holds exactly the frames the JSONL holds."""
    frames = tmp_path / "frames"
    frames.mkdir()
    pngs = sorted(DATA.glob("*.png"))
    for i in range(30):  # many more than are tracked before the signal
        shutil.copy(pngs[i % 2], frames / f"{i:03d}.png")
    args = _track_args(tmp_path, "--rerun", str(tmp_path / "out.rrd"))
    args[1] = str(frames)
    out = tmp_path / "poses.jsonl"
    rc, err = interrupted_track(args, out)
    assert rc == 0, err
    n = len(out.read_text().splitlines())
    assert 2 <= n < 30 and f"{n} frames, stopped by Ctrl-C" in err
    rows, _ = _read(tmp_path / "out.rrd")
    for name in (ENTITIES["depth"], ENTITIES["spheres"], SCALARS["total"]):
        assert _frames(rows[name]) == list(range(n)), name


@needs_rerun
def test_a_frame_without_a_pose_clears_the_hand_and_close_finalizes(tmp_path):
    """The module API: a non-finite pose logs a Clear on the hand entities (the viewer would otherwise keep
    the previous frame's spheres); the file is readable once close() returns, with the log still alive."""
    cfg = TrackerConfig()
    cfg = replace(cfg, scale=SCALE, optim=replace(cfg.optim, particles=8, generations=2, compile=False))
    tracker = Tracker(cfg)
    depth = read_depth_sequence(DATA, depth_unit_mm=SR305_UNIT_MM)[0]
    cam = Camera.sr305()
    r = tracker.step(depth, cam)
    centers, _ = tracker.model(r.pose[None])
    nan = replace(r, pose=torch.full_like(r.pose, float("nan")), joints=torch.full_like(r.joints, float("nan")))
    log = RerunLog(tmp_path / "out.rrd", cam, tracker.model.sphere_names)
    log.frame(0, depth, r, centers[0], tracker.model.radii)
    log.frame(1, depth, nan, None, tracker.model.radii)
    log.close()
    rows, _ = _read(tmp_path / "out.rrd")
    for key in ("spheres", "skeleton", "joints"):
        tracked, lost = rows[ENTITIES[key]]
        assert (tracked["frame"], lost["frame"]) == (0, 1)
        assert "Clear:is_recursive" not in tracked and lost == {"frame": 1, "Clear:is_recursive": [False]}, key
    assert len(rows[ENTITIES["spheres"]][0]["Ellipsoids3D:centers"]) == 48
    assert _frames(rows[ENTITIES["sampled"]]) == [0, 1]  # the observation is still logged


@needs_rerun
def test_rerun_off_in_the_environment_is_an_error_not_a_missing_file(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("RERUN", "off")  # rerun's own switch: every logging call would be ignored
    assert main(_track_args(tmp_path, "--rerun", str(tmp_path / "out.rrd"))) == 2
    assert "RERUN=off" in capsys.readouterr().err
