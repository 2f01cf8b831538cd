"""Intel RealSense depth, live from a connected camera or played from a recording (``.bag``, ``.db3``).

Both go through pyrealsense2's own pipeline (optional extra: ``pip install 'torchhand[realsense]'``, which
needs the system library libusb-1.0). Frames come out like :mod:`torchhand.data.depth_io`'s: float32 depth
in **millimetres**, ``(H, W)``, **0 = no depth**, converted by :func:`~torchhand.data.depth_io.clean_depth`.
The intrinsics come from the depth stream's profile and the depth unit from the depth sensor (metres per
count, turned into mm per count), unless the caller overrides them.

Recordings: librealsense up to 2.55 writes ROS1 ``.bag`` files, from 2.56 ROS2 ``.db3``; 2.59 reads both.
The ``.db3`` writer stores sensor options as text with six decimals, so a depth unit of 0.000124987 m
(an SR305's) plays back as 0.000125 m: the raw counts are exact, the millimetres 1.04e-4 larger
(0.12 mm at 1.15 m, under one 0.125 mm count). Pass ``depth_unit_mm`` to use the camera's exact unit.

A recording plays at full speed (``set_real_time(False)``, set before the pipeline starts: every frame,
none dropped, as fast as they are read), or with ``real_time=True`` at its recorded pace, as the camera
delivered it. A live camera (or a real-time play) runs at its own rate whatever the reader does: wrap it
in :class:`torchhand.data.live.NewestFrame` to always track the newest frame (``torchhand track`` does).
"""
from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..sensing.camera import Camera
from .depth_io import clean_depth
from .msra14 import DatasetError

__all__ = ["RECORDING_SUFFIXES", "RealSenseError", "RealSenseFrame", "RealSenseSource", "open_realsense",
           "is_recording", "recording_suffix", "write_recording"]

#: file types of RealSense recordings (ROS1 bag, ROS2 sqlite bag)
RECORDING_SUFFIXES = (".bag", ".db3")

_INSTALL_HINT = "pip install 'torchhand[realsense]' (and the system library libusb-1.0-0)"


class RealSenseError(RuntimeError):
    """pyrealsense2 missing, no camera connected, or the camera stopped delivering frames."""


class RealSenseFrame(NamedTuple):
    """One depth frame: ``depth`` (H, W) float32 mm (0 = no depth), the ``camera`` intrinsics, the device's
    ``number`` for the frame and its ``timestamp_ms``."""

    depth: np.ndarray
    camera: Camera
    number: int
    timestamp_ms: float


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # not installed, or libusb-1.0 missing on the system
        raise RealSenseError(f"pyrealsense2 could not be imported ({e}): {_INSTALL_HINT}") from None
    return rs


def recording_suffix() -> str:
    """The suffix of the recordings this pyrealsense2 writes: ``.db3`` from 2.56, ``.bag`` before."""
    rs = _rs()
    # older packages keep the version on the compiled module only
    text = getattr(rs, "__version__", None) or rs.pyrealsense2.__version__
    version = tuple(int(p) for p in text.split(".")[:2])
    return ".db3" if version >= (2, 56) else ".bag"


def is_recording(path) -> bool:
    """Whether ``path`` names a RealSense recording by its suffix (``.bag``, ``.db3``)."""
    return Path(path).suffix.lower() in RECORDING_SUFFIXES


def _camera_of(profile, source) -> Camera:
    intr = profile.as_video_stream_profile().get_intrinsics()
    if any(abs(c) > 0 for c in intr.coeffs):
        # the depth streams of RealSense cameras are rectified (zero coefficients); a pinhole model ignores any
        warnings.warn(f"{source}: depth stream distortion {intr.model} {list(intr.coeffs)} is ignored "
                      "(torchhand's camera is a pinhole)", stacklevel=3)
    return Camera(float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy), int(intr.width), int(intr.height))


class RealSenseSource:
    """A RealSense depth stream, opened by :func:`open_realsense`; iterate it for :class:`RealSenseFrame`.

    ``camera`` (the depth stream's intrinsics) and ``depth_unit_mm`` are known once it is open. A recording
    ends after its last frame; a live stream runs until :meth:`close` (or leaving the ``with`` block, or
    breaking out of the loop). Either is iterated once: the pipeline stops when the loop ends. ``live``
    tells which; ``real_time`` whether frames come at the camera's pace (live, or a recording played with
    ``real_time=True``) rather than as fast as they are read; ``source`` is the recording's path or the
    device's name and serial number.
    """

    def __init__(self, path=None, depth_unit_mm: float | None = None, timeout_s: float = 5.0,
                 real_time: bool = False):
        rs = _rs()
        self.live = path is None
        self.real_time = self.live or bool(real_time)
        self._timeout_ms = int(timeout_s * 1000)
        cfg = rs.config()
        if self.live:
            devices = rs.context().query_devices()
            if len(devices) == 0:
                raise RealSenseError("no RealSense device found (is the camera plugged in, on USB 3, and not "
                                     "in use by another program?)")
            dev = devices[0]
            self.source = f"{dev.get_info(rs.camera_info.name)} {dev.get_info(rs.camera_info.serial_number)}"
            cfg.enable_device(dev.get_info(rs.camera_info.serial_number))
        else:
            path = Path(path)
            if not path.exists():
                raise DatasetError(f"{path}: file not found")
            if not path.is_file():
                raise DatasetError(f"{path}: is not a file")
            if not is_recording(path):
                raise DatasetError(f"{path}: not a RealSense recording (expected {' or '.join(RECORDING_SUFFIXES)})")
            self.source = str(path)
            cfg.enable_device_from_file(str(path), repeat_playback=False)
        cfg.enable_stream(rs.stream.depth, rs.format.z16, 0)  # 0: any frame rate
        self._pipe = rs.pipeline()
        try:
            if not self.real_time:
                # before start: switched after it, playback has already begun in real time and loses the
                # first frame in about one play in five (.db3) or nine in ten (.bag); resolve() hands out the
                # playback device that start() then uses
                cfg.resolve(rs.pipeline_wrapper(self._pipe)).get_device().as_playback().set_real_time(False)
            profile = self._pipe.start(cfg)
        except RuntimeError as e:
            if self.live:
                raise RealSenseError(f"{self.source}: could not start a Z16 depth stream ({e})") from None
            raise DatasetError(f"{self.source}: could not be opened as a RealSense recording with a Z16 depth "
                               f"stream ({e})") from None
        self._running = True
        device = profile.get_device()
        self._playback = None
        if not self.live:
            self._playback = device.as_playback()
            if self._playback.is_real_time() and not self.real_time:
                self._playback.set_real_time(False)
        self.camera = _camera_of(profile.get_stream(rs.stream.depth), self.source)
        if depth_unit_mm is None:
            depth_unit_mm = device.first_depth_sensor().get_depth_scale() * 1000.0
        if not (math.isfinite(depth_unit_mm) and depth_unit_mm > 0):
            self.close()
            raise DatasetError(f"{self.source}: depth unit must be a positive number of mm, got {depth_unit_mm!r}")
        self.depth_unit_mm = float(depth_unit_mm)
        self._stopped = rs.playback_status.stopped

    def _next(self):
        """The next frameset, or None at the end of a recording."""
        waited = 0
        poll = 20 if self._playback is not None else self._timeout_ms
        while True:
            ok, frames = self._pipe.try_wait_for_frames(poll)
            if ok:
                return frames
            # a recording that has played its last frame reports "stopped"; anything else is a stall
            if self._playback is not None and self._playback.current_status() == self._stopped:
                return None
            waited += poll
            if waited >= self._timeout_ms:
                raise RealSenseError(f"{self.source}: no depth frame for {self._timeout_ms / 1000:.1f} s")

    def __iter__(self) -> Iterator[RealSenseFrame]:
        try:
            while self._running:
                frames = self._next()
                if frames is None:
                    return
                f = frames.get_depth_frame()
                raw = np.asanyarray(f.get_data())
                if raw.shape != (self.camera.height, self.camera.width):
                    raise RealSenseError(f"{self.source}: frame {f.get_frame_number()} is {raw.shape[1]}x"
                                         f"{raw.shape[0]}, the stream {self.camera.width}x{self.camera.height}")
                # clean_depth copies, so the frame's buffer goes back to librealsense right away
                yield RealSenseFrame(clean_depth(raw, self.depth_unit_mm), self.camera, int(f.get_frame_number()),
                                     float(f.get_timestamp()))
        finally:
            self.close()

    def close(self) -> None:
        """Stop the pipeline (idempotent)."""
        if self._running:
            self._running = False
            self._pipe.stop()

    def __enter__(self) -> "RealSenseSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        kind = "live" if self.live else "recording"
        return f"RealSenseSource({self.source!r}, {kind}, {self.camera}, {self.depth_unit_mm:.6g} mm/count)"


def open_realsense(path=None, depth_unit_mm: float | None = None, timeout_s: float = 5.0,
                   real_time: bool = False) -> RealSenseSource:
    """Open the first connected RealSense camera (``path=None``) or play a ``.bag`` / ``.db3`` recording.

    Args:
        path: the recording; None = live from the first connected device.
        depth_unit_mm: mm per raw count; None = the depth sensor's (recorded) depth scale x 1000.
        timeout_s: how long to wait for a frame before raising :class:`RealSenseError`.
        real_time: play a recording at its recorded pace (as a live camera delivers frames, dropped by a
            reader that falls behind) instead of every frame as fast as it is read.

    Raises :class:`RealSenseError` when pyrealsense2 is missing ("pip install 'torchhand[realsense]'") or no
    device is connected ("no RealSense device found"), :class:`DatasetError` (path in the message) for a
    missing, non-recording or unreadable file.
    """
    return RealSenseSource(path, depth_unit_mm, timeout_s, real_time)


def write_recording(path, frames: Sequence[np.ndarray], camera: Camera, depth_unit_mm: float,
                    fps: int = 30, paced: bool = False) -> Path:
    """Record raw depth frames as a RealSense recording, through a pyrealsense2 software device.

    ``frames``: uint16 ``(H, W)`` counts (e.g. a camera's 16-bit PNGs), ``camera``: their intrinsics (size
    ``H x W``), ``depth_unit_mm``: mm per count. Frames get the numbers 1, 2, ... and timestamps 1000/fps ms
    apart. ``paced``: hand them to the recorder 1/fps apart in wall time, as a camera would: the recorder
    stores when each frame arrived and a real-time play (``open_realsense(path, real_time=True)``) follows
    that, so it replays a live camera at ``fps`` (unpaced, the frames arrive together and a real-time play
    delivers them in one burst). ``path`` must end in :func:`recording_suffix` (``.db3`` from librealsense
    2.56, ``.bag`` before).
    """
    rs = _rs()
    path = Path(path)
    if not frames:
        raise ValueError(f"{path}: no frames to record")
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint16 or f.shape != (camera.height, camera.width):
            raise ValueError(f"{path}: frame {i} must be uint16 ({camera.height}, {camera.width}), "
                             f"got {f.dtype} {f.shape}")
    if not (math.isfinite(depth_unit_mm) and depth_unit_mm > 0):
        raise ValueError(f"depth_unit_mm must be a positive number, got {depth_unit_mm!r}")
    intr = rs.intrinsics()
    intr.width, intr.height = camera.width, camera.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = camera.fx, camera.fy, camera.cx, camera.cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = rs.stream.depth, 0, 0
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = camera.width, camera.height, fps, 2, rs.format.z16
    stream.intrinsics = intr
    device = rs.software_device()
    sensor = device.add_sensor("Depth")
    profile = sensor.add_video_stream(stream)
    # the depth-units option makes the software sensor a depth sensor, whose depth scale playback reports
    sensor.add_read_only_option(rs.option.depth_units, depth_unit_mm / 1000.0)
    try:
        recorder = rs.recorder(str(path), device)
    except RuntimeError as e:
        raise ValueError(f"{path}: pyrealsense2 cannot record to this file ({e})") from None
    sensor.open(profile)
    sensor.start(lambda frame: None)
    vprofile = profile.as_video_stream_profile()
    start = time.perf_counter()
    for i, f in enumerate(frames):
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(f)
        frame.bpp, frame.stride = 2, 2 * camera.width
        frame.timestamp, frame.domain = i * 1000.0 / fps, rs.timestamp_domain.hardware_clock
        frame.frame_number = i + 1
        frame.depth_units = depth_unit_mm / 1000.0
        frame.profile = vprofile
        sensor.on_video_frame(frame)
        if paced:
            time.sleep(max(0.0, start + (i + 1) / fps - time.perf_counter()))
    sensor.stop()
    sensor.close()
    del recorder  # the file is complete once the recorder is gone
    return path
