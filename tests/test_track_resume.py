"""`torchhand track` keeps every tracked frame through SIGINT, SIGTERM and a crash, and `--resume` continues
such a run to the lines an uninterrupted run writes (torchhand/cli.py; Tracker.state / restore).

The input is a folder of 16-bit PNGs made from the two bundled SR305 frames, shifted a little each frame;
the tracker is eager with one generation of four particles, so a frame takes ~0.1 s."""
import json
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchhand.cli import TIMING_FIELDS, main

SR305 = Path(__file__).parent / "data" / "sr305"
FRAMES = 24


def _untimed(line: dict) -> dict:
    return {k: v for k, v in line.items() if k not in TIMING_FIELDS}


def _lines(path) -> list[dict]:
    return [json.loads(s) for s in Path(path).read_text().splitlines()]


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    pngs = sorted(SR305.glob("*.png"))
    for i in range(FRAMES):
        raw = cv2.imread(str(pngs[i % 2]), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(d / f"{i:03d}.png"), np.roll(raw, 3 * (i // 2), axis=1))  # the hand moves right
    return d


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "fast.yaml"
    p.write_text("optim:\n  step: lm\n  particles: 4\n  generations: 1\n  icp_steps: 1\n  clusters: 1\n"
                 "  compile: false\n")
    return p


def _args(frames_dir, config, out, *extra):
    return ["track", str(frames_dir), "--camera", "sr305", "--depth-unit", "0.124987", "--scale", "1.15",
            "--config", str(config), "--threads", "1", "--out", str(out), *extra]


def _main(args):
    threads = torch.get_num_threads()  # --threads 1 sets the process's count
    try:
        return main(args)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, frames_dir, config):
    """The uninterrupted run's lines."""
    out = tmp_path_factory.mktemp("ref") / "poses.jsonl"
    assert _main(_args(frames_dir, config, out)) == 0
    lines = _lines(out)
    assert [l["frame"] for l in lines] == list(range(FRAMES))
    # the run is not trivial: the state's pose is exact float32, and the hand is found in some frames
    assert len({l["status"] for l in lines}) >= 2, [l["status"] for l in lines]
    assert any(l["state"]["pose"] is not None for l in lines)
    return lines


def _assert_equal_runs(got: list[dict], want: list[dict]):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert _untimed(g) == _untimed(w), g["frame"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_keeps_every_frame_and_resume_completes_the_run(sig, tmp_path, frames_dir, config, reference,
                                                                 interrupted_track):
    """SIGINT or SIGTERM to a running `torchhand track`: exit 0, the frame in progress finished, every tracked
    frame in the JSONL as the uninterrupted run wrote it; `--resume` appends the rest: the same lines."""
    out = tmp_path / "poses.jsonl"
    rc, err = interrupted_track(_args(frames_dir, config, out), out, signals=(sig,))
    assert rc == 0, err
    lines = _lines(out)
    n = len(lines)
    assert 2 <= n < FRAMES
    reason = "Ctrl-C" if sig == signal.SIGINT else "SIGTERM"
    assert f"{n} frames, stopped by {reason}" in err
    _assert_equal_runs(lines, reference[:n])  # a process of its own: the same poses, bit for bit
    assert _main(_args(frames_dir, config, out, "--resume")) == 0
    _assert_equal_runs(_lines(out), reference)


def test_a_second_signal_stops_at_once(tmp_path, frames_dir, config, reference, interrupted_track):
    """SIGINT then SIGTERM: the second interrupts the frame in progress: exit 128 + 15, whole lines only."""
    out = tmp_path / "poses.jsonl"
    rc, err = interrupted_track(_args(frames_dir, config, out), out, signals=(signal.SIGINT, signal.SIGTERM))
    assert rc == 128 + signal.SIGTERM, err
    assert "interrupted by a second SIGTERM" in err
    assert out.read_bytes().endswith(b"\n")
    lines = _lines(out)
    _assert_equal_runs(lines, reference[:len(lines)])


def test_a_crash_leaves_valid_lines_and_resume_completes_them(tmp_path, frames_dir, config, reference, capsys):
    """A frame that cannot be read stops the run with an error: the frames before it are all in the JSONL,
    valid; with the file repaired, `--resume` completes the run to the uninterrupted one's lines."""
    d = tmp_path / "frames"
    shutil.copytree(frames_dir, d)
    broken = d / "009.png"
    broken.write_bytes(b"not a png")
    out = tmp_path / "poses.jsonl"
    assert _main(_args(d, config, out)) == 2
    assert "009.png" in capsys.readouterr().err
    lines = _lines(out)
    assert [l["frame"] for l in lines] == list(range(9))
    shutil.copy(frames_dir / broken.name, broken)
    assert _main(_args(d, config, out, "--resume")) == 0
    got = _lines(out)
    assert got[0]["run"]["input"] == str(d.resolve())
    got[0]["run"]["input"] = reference[0]["run"]["input"]  # the same frames from another folder
    _assert_equal_runs(got, reference)


def test_resume_drops_a_line_cut_short(tmp_path, frames_dir, config, reference, capsys):
    """A kill in mid-write can leave a last line without its end: --resume drops it and tracks that
    frame again, the restored tracker giving the uninterrupted run's lines from there on."""
    out = tmp_path / "poses.jsonl"
    text = "".join(json.dumps(l) + "\n" for l in reference[:7])
    out.write_text(text + json.dumps(reference[7])[:100])
    assert _main(_args(frames_dir, config, out, "--resume")) == 0
    assert "after its frame 6 (its last line, cut short, dropped)" in capsys.readouterr().err
    _assert_equal_runs(_lines(out), reference)


def test_resume_refuses_another_run_and_leaves_the_file(tmp_path, frames_dir, config, reference, capsys):
    out = tmp_path / "poses.jsonl"
    text = "".join(json.dumps(l) + "\n" for l in reference[:5])
    out.write_text(text)
    other = tmp_path / "other.yaml"
    other.write_text(config.read_text() + "seed: 3\n")
    for args, what in ((["--scale", "1.2"], "config.scale"), (["--config", str(other)], "config.seed"),
                       (["--reset-every", "4"], "reset_every"), (["--camera", "primesense"], "camera")):
        assert _main(_args(frames_dir, config, out, "--resume", *args)) == 2
        err = capsys.readouterr().err
        assert f"was written by another run ({what} differ)" in err, err
        assert out.read_text() == text
    # not a track output at all
    out.write_text('{"frame": 0}\n')
    assert _main(_args(frames_dir, config, out, "--resume")) == 2
    assert "line 1 is not frame 0 of a `torchhand track` output" in capsys.readouterr().err
    # --resume needs a file to append to
    assert _main(_args(frames_dir, config, "-", "--resume")) == 2


def test_resume_of_a_complete_run_and_of_none(tmp_path, frames_dir, config, reference, capsys):
    """A finished OUT is left as it is; no OUT (or an empty one) is a run from the start."""
    out = tmp_path / "poses.jsonl"
    text = "".join(json.dumps(l) + "\n" for l in reference)
    out.write_text(text)
    assert _main(_args(frames_dir, config, out, "--resume")) == 0
    assert f"already holds every frame ({FRAMES})" in capsys.readouterr().err
    assert out.read_text() == text
    fresh = tmp_path / "fresh.jsonl"
    fresh.write_text('{"frame": 0, "stat')  # only a line cut short
    assert _main(_args(frames_dir, config, fresh, "--resume")) == 0
    _assert_equal_runs(_lines(fresh), reference)


def test_resume_keeps_an_estimated_scale(tmp_path, frames_dir, config, capsys):
    """--scale auto: the scale estimated from the first frames is in each line's state; --resume restores
    it (no second estimate) and the lines equal the uninterrupted run's."""
    full = tmp_path / "full.jsonl"
    args = _args(frames_dir, config, full)
    args[args.index("--scale") + 1] = "auto"
    assert _main(args) == 0
    assert "estimating the hand scale" in capsys.readouterr().err
    want = _lines(full)[:10]
    scale = want[0]["state"]["scale"]
    assert scale != 1.0 and all(l["state"]["scale"] == l["scale"] == scale for l in want)
    part = tmp_path / "part.jsonl"
    part.write_text("".join(json.dumps(l) + "\n" for l in want[:4]))
    args[args.index("--out") + 1] = str(part)
    assert _main(args + ["--resume"]) == 0
    assert "estimating the hand scale" not in capsys.readouterr().err
    _assert_equal_runs(_lines(part)[:10], want)
