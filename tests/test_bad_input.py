"""Bad input everywhere: property tests (hypothesis) over the file readers, ``Tracker.step`` and ``Camera``.

Readers: a generated file -- well-formed, truncated, extended, one byte changed, garbage, another format,
empty, a directory, missing, or below a plain file -- is either read into a valid depth image ((H, W) float32
mm, finite, >= 0, at least one pixel) or refused with DatasetError naming the file.  Where the generated file
is well-formed the values read must be the ones written (NaN/inf/negative as 0): no silently wrong numbers.

Tracker.step: a generated frame (any shape and dtype, NaN/inf/negative/huge values, holes, a hand at the
border, one valid pixel, zeros) gives one of STATUSES with the poses step documents, and the next good
frame still tracks.  Something that is not an array at all raises TypeError.  Camera: invalid intrinsics
raise ValueError naming the field.

The runs are derandomized (the same examples on every run, so CI cannot flake) and sized to take a few
seconds per test on the 2-core machine: ``pytest tests/test_bad_input.py --hypothesis-show-statistics``.
"""
import io
import json
import math
import re
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from torchhand.data import DatasetError, open_dataset, read_depth, read_depth_bin, read_depth_sequence, read_joints
from torchhand.data.hands17 import read_hands17_annotation, write_hands17
from torchhand.data.icvl import read_icvl_labels, write_icvl
from torchhand.data.msra14 import open_subject, read_camera, write_subject
from torchhand.data.msra15 import read_msra15_bin, write_msra15
from torchhand.data.nyu import read_nyu_depth, write_nyu
from torchhand.eval.metrics import joint_error
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import ObservationConfig
from torchhand.synth import SceneConfig, render_frame
from torchhand.tracker import STATUSES, Tracker, TrackerConfig

pytestmark = pytest.mark.usefixtures("one_thread")

# derandomize: a fixed sequence of examples (CI never meets an input a local run did not); no example
# database, so nothing is written into the work tree; no deadline, the tracker's steps vary with the load.
BASE = settings(derandomize=True, database=None, deadline=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FILES = settings(BASE, max_examples=150)


# ----------------------------------------------------------------------------------------------- helpers


def assert_depth(d) -> None:
    """What every reader promises: a non-empty (H, W) float32 image in mm, finite, 0 = no depth."""
    assert isinstance(d, np.ndarray) and d.ndim == 2 and d.dtype == np.float32 and d.size > 0, \
        (type(d), getattr(d, "shape", None), getattr(d, "dtype", None))
    assert np.isfinite(d).all() and (d >= 0).all()


def read_or_refuse(read, path):
    """``read()``'s result, checked with assert_depth, or None when it raised DatasetError naming ``path``.
    Any other exception fails the test: that is the crash deep in numpy or OpenCV this file hunts."""
    try:
        out = read()
    except DatasetError as e:
        assert str(path) in str(e), f"the error does not name {path}: {e}"
        event("refused")
        return None
    assert_depth(out)
    event("read")
    return out


def read_frames_or_refuse(path):
    """read_depth_sequence(path)'s frames stacked, each checked with assert_depth, or None as in
    read_or_refuse."""
    try:
        frames = list(read_depth_sequence(path))
    except DatasetError as e:
        assert str(path) in str(e), f"the error does not name {path}: {e}"
        return None
    for f in frames:
        assert_depth(f)
    return np.stack(frames)


def cleaned(raw) -> np.ndarray:
    """The documented reading of raw values: float32 mm, NaN / inf / negative (and float32 overflow) -> 0."""
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.asarray(raw).astype(np.float32)
    d[~(np.isfinite(d) & (d >= 0))] = 0.0
    return d


def _npy_bytes(arr, allow_pickle=False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _png_bytes(img) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


# well-formed files of every format, each the wrong content for most readers
OTHER_FORMATS = {
    "npy": _npy_bytes(np.full((3, 4), 500.0, np.float32)),
    "png16": _png_bytes(np.full((3, 4), 500, np.uint16)),
    "png8rgb": _png_bytes(np.full((3, 4, 3), 7, np.uint8)),
    "bin": np.full((3, 4), 500.0, "<f4").tobytes(),
    "text": b"3\n1 2 3\n",
    "json": b'{"fx": 1}',
}
with io.BytesIO() as _b:
    np.savez(_b, depth=np.ones((3, 4), np.float32))
    OTHER_FORMATS["npz"] = _b.getvalue()

# weighted toward the well-formed file, whose values are checked exactly
MUTATIONS = ("as_is",) * 5 + ("truncate", "extend", "flip", "garbage", "empty", "other")
PLACES = ("file",) * 9 + ("dir", "missing", "under_file")


def mutate(data, raw: bytes) -> tuple[str, bytes]:
    """One mutation of a file's bytes, drawn: (its name, the bytes)."""
    kind = data.draw(st.sampled_from(MUTATIONS), label="mutation")
    if kind == "truncate" and raw:
        return kind, raw[: data.draw(st.integers(0, len(raw) - 1), label="keep bytes")]
    if kind == "extend":
        return kind, raw + data.draw(st.binary(min_size=1, max_size=16), label="extra bytes")
    if kind == "flip" and raw:
        # the header decides most, so half the changes fall in the first 64 bytes
        i = data.draw(st.integers(0, min(len(raw), 64) - 1) | st.integers(0, len(raw) - 1), label="byte")
        return kind, raw[:i] + bytes([data.draw(st.integers(0, 255), label="value")]) + raw[i + 1:]
    if kind == "garbage":
        return kind, data.draw(st.binary(max_size=80), label="garbage")
    if kind == "empty":
        return kind, b""
    if kind == "other":
        return kind, OTHER_FORMATS[data.draw(st.sampled_from(sorted(OTHER_FORMATS)), label="other format")]
    return "as_is", raw


def place(data, folder: Path, name: str, raw: bytes) -> tuple[Path, bool]:
    """Put ``raw`` at ``folder/name`` as drawn -- a file, a directory instead, nothing, or below a plain file;
    returns (the path a reader is given, whether it is a regular file holding ``raw``)."""
    where = data.draw(st.sampled_from(PLACES), label="place")
    path = folder / name
    if where == "file":
        path.write_bytes(raw)
    elif where == "dir":
        path.mkdir()
    elif where == "under_file":
        (folder / "plain").write_bytes(b"x")
        path = folder / "plain" / name
    return path, where == "file"


def bad_file(data, folder: Path, name: str, raw: bytes) -> tuple[Path, bool]:
    """A mutated, placed copy of ``raw``: (path, whether it is exactly ``raw`` in a regular file)."""
    kind, content = mutate(data, raw)
    path, is_file = place(data, folder, name, content)
    return path, is_file and kind == "as_is"


# every array a depth file could hold, and some it should not: the dtypes numpy.save writes without pickling
DEPTH_DTYPES = ("|u1", "<u2", ">u2", "<i2", "<i4", "<i8", "<u8", "<f2", "<f4", ">f4", "<f8")
OTHER_DTYPES = ("|b1", "<c8", "<U2", "|S2", "<M8[s]")


def any_array(data) -> np.ndarray:
    """Mostly depth-like (a real dtype, 2-D), the rest of any dtype and 0-3 dimensions, empty ones too."""
    dtype = np.dtype(data.draw(st.sampled_from(DEPTH_DTYPES * 3 + OTHER_DTYPES), label="dtype"))
    shape = data.draw(hnp.array_shapes(min_dims=2, max_dims=2, max_side=5)
                      | hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5), label="shape")
    return data.draw(hnp.arrays(dtype, shape), label="array")


def is_depth_dtype(dtype) -> bool:
    return dtype.kind in "uif"


# ----------------------------------------------------------------------------------- .npy / .npz / .png


@FILES
@given(st.data())
def test_npy_file_is_read_exactly_or_refused_naming_it(data):
    """read_depth and read_depth_sequence on a generated .npy (any dtype, 0-3 dimensions, empty, pickled,
    mutated, misplaced): exactly the array's cleaned values, or DatasetError naming the file."""
    pickled = data.draw(st.booleans(), label="object array")
    arr = np.array([[1.0, None]], dtype=object) if pickled else any_array(data)
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "depth.npy", _npy_bytes(arr, allow_pickle=pickled))
        one = read_or_refuse(lambda: read_depth(path), path)
        frames = read_frames_or_refuse(path)
        if not exact:
            return
        ok = is_depth_dtype(arr.dtype) and arr.size > 0
        assert (one is not None) == (ok and arr.ndim == 2)
        if one is not None:
            assert np.array_equal(one, cleaned(arr))
        # read_depth_sequence: (F, H, W) or one (H, W) frame; a stack's frames come back one by one
        assert (frames is not None) == (ok and arr.ndim in (2, 3))
        if frames is not None:
            assert np.array_equal(frames, cleaned(arr.reshape((-1,) + arr.shape[-2:])))


@FILES
@given(st.data())
def test_npz_file_is_read_exactly_or_refused_naming_it(data):
    """read_depth on a generated .npz: 0-3 arrays, with or without key=, compressed or not, mutated."""
    names = data.draw(st.lists(st.sampled_from(["depth", "a", "b"]), unique=True, max_size=3), label="names")
    arrays = {n: any_array(data) for n in names}
    key = data.draw(st.none() | st.sampled_from(names + ["missing"]), label="key")
    buf = io.BytesIO()
    (np.savez_compressed if data.draw(st.booleans(), label="compressed") else np.savez)(buf, **arrays)
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "depth.npz", buf.getvalue())
        out = read_or_refuse(lambda: read_depth(path, key=key), path)
        if not exact:
            return
        chosen = arrays.get(key) if key is not None else (next(iter(arrays.values())) if len(arrays) == 1 else None)
        ok = chosen is not None and is_depth_dtype(chosen.dtype) and chosen.ndim == 2 and chosen.size > 0
        assert (out is not None) == ok
        if ok:
            assert np.array_equal(out, cleaned(chosen))


def png_image(data) -> np.ndarray:
    dtype = data.draw(st.sampled_from([np.uint16, np.uint8]), label="png dtype")
    channels = data.draw(st.sampled_from([1, 3, 4]), label="channels")
    h, w = data.draw(st.integers(1, 8), label="height"), data.draw(st.integers(1, 8), label="width")
    return data.draw(hnp.arrays(dtype, (h, w) if channels == 1 else (h, w, channels)), label="pixels")


@FILES
@given(st.data())
def test_png_depth_is_read_exactly_or_refused_naming_it(data):
    """read_depth on a generated .png (16- or 8-bit, 1, 3 or 4 channels, mutated, misplaced): a 16-bit
    single-channel PNG gives its values times depth_unit_mm, anything else DatasetError naming the file."""
    img = png_image(data)
    unit = data.draw(st.sampled_from([None, 1.0, 0.124987]), label="depth_unit_mm")
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "depth.png", _png_bytes(img))
        out = read_or_refuse(lambda: read_depth(path, depth_unit_mm=unit), path)
        if exact:
            ok = img.dtype == np.uint16 and img.ndim == 2
            assert (out is not None) == ok
            if ok:
                assert np.array_equal(out, img.astype(np.float32) * np.float32(unit or 1.0))


@FILES
@given(st.data())
def test_nyu_png_is_read_exactly_or_refused_naming_it(data):
    """read_nyu_depth: an 8-bit 3-channel PNG gives G * 256 + B, anything else DatasetError naming it."""
    img = png_image(data)
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "depth_1_0000001.png", _png_bytes(img))
        out = read_or_refuse(lambda: read_nyu_depth(path), path)
        if exact:
            ok = img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
            assert (out is not None) == ok
            if ok:
                assert np.array_equal(out, img[..., 1].astype(np.float32) * 256 + img[..., 0])


# ----------------------------------------------------------------------------------------- MSRA .bin files

FLOAT32 = st.floats(width=32)  # every float32, NaN, +-inf, negative, subnormal, 3.4e38 included


@FILES
@given(st.data())
def test_msra14_bin_is_read_exactly_or_refused_naming_it(data):
    """read_depth_bin and read_depth(.bin) on generated float32 frames (NaN, inf, negative, huge), read at
    the right or a wrong size, mutated, misplaced: the cleaned values, or DatasetError naming the file."""
    h, w = data.draw(st.integers(1, 6), label="height"), data.draw(st.integers(1, 6), label="width")
    frame = data.draw(hnp.arrays("<f4", (h, w), elements=FLOAT32), label="frame")
    size = data.draw(st.sampled_from([(w, h), (w, h), (w + 1, h), (w, h + 1)]), label="bin_size")
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "000000_depth.bin", frame.tobytes())
        raw = read_or_refuse(lambda: read_depth_bin(path, *size), path)
        out = read_or_refuse(lambda: read_depth(path, bin_size=size), path)
        if exact:
            assert (raw is not None) == (out is not None) == (size == (w, h))
            if out is not None:
                assert np.array_equal(out, cleaned(frame)) and np.array_equal(raw, out)


@FILES
@given(st.data())
def test_msra15_bin_is_read_exactly_or_refused_naming_it(data):
    """read_msra15_bin on generated files: a header (image size, crop) right or wrong, the crop's float32
    values (NaN, inf, negative, huge), mutated, misplaced."""
    W, H = data.draw(st.integers(1, 6), label="width"), data.draw(st.integers(1, 6), label="height")
    left, right = sorted(data.draw(st.lists(st.integers(0, W), min_size=2, max_size=2), label="left, right"))
    top, bottom = sorted(data.draw(st.lists(st.integers(0, H), min_size=2, max_size=2), label="top, bottom"))
    header = [W, H, left, top, right, bottom]
    if data.draw(st.booleans(), label="bad header value"):
        header[data.draw(st.integers(0, 5), label="field")] = data.draw(st.integers(-2**31, 2**31 - 1), label="to")
    crop = data.draw(hnp.arrays("<f4", (bottom - top, right - left), elements=FLOAT32), label="crop")
    raw = np.array(header, "<i4").tobytes() + crop.tobytes()
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "000000_depth.bin", raw)
        out = read_or_refuse(lambda: read_msra15_bin(path, W, H), path)
        if exact:
            w, h, u0, v0, u1, v1 = header  # a changed header can still describe a valid file of these bytes
            ok = (w, h) == (W, H) and 0 <= u0 <= u1 <= W and 0 <= v0 <= v1 <= H and (u1 - u0) * (v1 - v0) == crop.size
            assert (out is not None) == ok
            if ok:
                want = np.zeros((H, W), np.float32)
                want[v0:v1, u0:u1] = cleaned(crop).reshape(v1 - v0, u1 - u0)
                assert np.array_equal(out, want)


def json_value(data):
    return data.draw(st.one_of(st.integers(-5, 700), st.floats(allow_nan=True, allow_infinity=True),
                               st.sampled_from([0, -1, 320.0, 240.5, True, None, "320", [320]])), label="value")


@FILES
@given(st.data())
def test_camera_json_is_read_or_refused_naming_it(data):
    """read_camera on a generated camera.json (values of any JSON type, NaN, negative, a key missing or
    extra, not JSON, not UTF-8, a directory): intrinsics a Camera accepts, or DatasetError naming it."""
    cam = dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240)
    for k in data.draw(st.lists(st.sampled_from(sorted(cam)), unique=True, max_size=2), label="changed"):
        cam[k] = json_value(data)
    if data.draw(st.booleans(), label="drop or add a key"):
        if data.draw(st.booleans(), label="drop"):
            cam.pop(data.draw(st.sampled_from(sorted(cam)), label="dropped"))
        else:
            cam["skew"] = 0.0
    text = json.dumps(cam).encode()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path, exact = bad_file(data, folder, "camera.json", text)
        try:
            got = read_camera(path.parent)
        except DatasetError as e:
            assert str(path) in str(e), e
            got = None
        if got is not None:
            Camera(**got)  # what a folder's camera.json says must be a camera
        if exact:
            def number(v):
                return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            ok = set(cam) == {"fx", "fy", "cx", "cy", "width", "height"} and all(
                number(cam[k]) for k in cam) and cam["fx"] > 0 and cam["fy"] > 0 and all(
                cam[k] > 0 and float(cam[k]).is_integer() for k in ("width", "height"))
            assert (got is not None) == ok, (cam, got)
            if ok:
                assert got == cam


# --------------------------------------------------------------------------------------- joint/label text

NUMBER_TOKENS = st.one_of(st.floats(allow_nan=False, allow_infinity=False).map(repr),
                          st.integers(-10**6, 10**6).map(str))
BAD_TOKENS = st.sampled_from(["nan", "inf", "-inf", "1e999", "abc", "1,5", "0x10", "--1"])


def table_line(data, n_values: int, name: bool) -> tuple[str, list[str], bool]:
    """One whitespace-separated line of ``n_values`` numbers (after an image name when ``name``), maybe one
    value too many or too few or a non-number or non-finite token: (the line, its numbers, well-formed?)."""
    n = n_values + data.draw(st.sampled_from([0, 0, 0, 0, -1, 1]), label="values off by")
    # the values from a seeded generator (drawing 63 floats one by one through hypothesis is slow), one of
    # them an extreme finite float or an integer drawn by hypothesis
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1), label="seed"))
    tokens = [repr(float(v)) for v in rng.standard_normal(n) * 10.0 ** rng.integers(-3, 6, n)]
    if tokens:
        tokens[data.draw(st.integers(0, n - 1), label="at")] = data.draw(NUMBER_TOKENS, label="number")
    ok = n == n_values
    if tokens and data.draw(st.integers(0, 4), label="bad token?") == 0:
        tokens[data.draw(st.integers(0, len(tokens) - 1), label="bad at")] = data.draw(BAD_TOKENS, label="bad")
        ok = False
    sep = data.draw(st.sampled_from([" ", "\t", "  "]), label="separator")
    return sep.join((["seq/image_0001.png"] if name else []) + tokens), tokens, ok


def write_table(data, lines: list[str], head: list[str]) -> bytes:
    eol = data.draw(st.sampled_from(["\n", "\r\n"]), label="line end")
    text = eol.join([*head, *lines]) + eol * data.draw(st.integers(0, 2), label="blank lines")
    raw = text.encode("ascii")
    if data.draw(st.integers(0, 9), label="non-ascii?") == 0:
        raw = raw[: len(raw) // 2] + "\u00e9".encode() + raw[len(raw) // 2:]
    return raw


@FILES
@given(st.data())
def test_msra_joint_txt_is_read_exactly_or_refused_naming_it(data):
    """read_joints on a generated joint.txt: a frame count that matches or not, lines of 63 numbers or of
    62 / 64, non-numbers, NaN / inf, CRLF, trailing blank lines, a non-ASCII byte, mutated, misplaced."""
    rows = [table_line(data, 63, False) for _ in range(data.draw(st.integers(0, 3), label="rows"))]
    count = len(rows) + data.draw(st.sampled_from([0, 0, 0, 1, -1]), label="count off by")
    head = data.draw(st.sampled_from([str(count), str(count), f"{count}.0", "frames", ""]), label="count line")
    raw = write_table(data, [line for line, _, _ in rows], [head])
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "joint.txt", raw)
        try:
            got = read_joints(path)
        except DatasetError as e:
            assert str(path) in str(e), e
            got = None
        if got is not None:
            assert got.dtype == np.float64 and got.ndim == 3 and got.shape[1:] == (21, 3) and np.isfinite(got).all()
        if exact:
            ok = raw.isascii() and head == str(len(rows)) and all(k for _, _, k in rows)
            assert (got is not None) == ok
            if ok:
                want = np.array([[float(t) for t in r] for _, r, _ in rows]).reshape(-1, 21, 3) * [1, -1, -1]
                assert np.array_equal(got, want)


@FILES
@given(st.data(), st.sampled_from(["icvl", "hands17"]))
def test_label_files_are_read_exactly_or_refused_naming_them(data, which):
    """read_icvl_labels (name + 16 x u, v, d) and read_hands17_annotation (name + 21 x x, y, z) on generated
    text: the values, or DatasetError naming the file (no frames at all is an error too)."""
    n_values = 48 if which == "icvl" else 63
    rows = [table_line(data, n_values, True) for _ in range(data.draw(st.integers(0, 3), label="rows"))]
    raw = write_table(data, [line for line, _, _ in rows], [])
    read = read_icvl_labels if which == "icvl" else read_hands17_annotation
    with tempfile.TemporaryDirectory() as tmp:
        path, exact = bad_file(data, Path(tmp), "labels.txt", raw)
        try:
            names, got = read(path)
        except DatasetError as e:
            assert str(path) in str(e), e
            got = None
        if got is not None:
            assert got.shape[1:] == (n_values // 3, 3) and len(names) == len(got) and np.isfinite(got).all()
        if exact:
            ok = raw.isascii() and len(rows) > 0 and all(k for _, _, k in rows)
            assert (got is not None) == ok
            if ok:
                assert np.array_equal(got.reshape(len(rows), -1), [[float(t) for t in r] for _, r, _ in rows])


# ----------------------------------------------------------------------------------------- whole datasets

HAND = np.zeros((240, 320), np.float32)
HAND[100:140, 150:180] = 512.0  # any depth the writers store exactly (integer mm)


def _joints(n, k):
    rng = np.random.default_rng(0)
    return rng.uniform(-50, 50, (n, k, 3)) + [0, 0, 500]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """One pristine two-frame dataset per reader, written by its own writer: {name: (folder, depth (H, W))}."""
    root = tmp_path_factory.mktemp("datasets")
    big = np.zeros((480, 640), np.float32)
    big[200:260, 300:340] = 512.0
    small = HAND[:30, 140:180]  # msra14 with a camera.json: its own size
    write_nyu(root / "nyu", [big, big], _joints(2, 36))
    write_icvl(root / "icvl", [HAND, HAND], _joints(2, 16))
    write_hands17(root / "hands17", [big, big], _joints(2, 21))
    write_msra15(root / "msra15", [HAND, HAND], _joints(2, 21))
    write_subject(root / "msra14", "Subject1", [(small, small > 0)] * 2, _joints(2, 21),
                  camera=dict(fx=241.42, fy=241.42, cx=20.0, cy=15.0, width=40, height=30))
    return {"nyu": (root / "nyu", big), "icvl": (root / "icvl", HAND), "hands17": (root / "hands17", big),
            "msra15": (root / "msra15", HAND), "msra14": (root / "msra14" / "Subject1", small)}


@settings(BASE, max_examples=120)
@given(st.data(), st.sampled_from(["nyu", "icvl", "hands17", "msra15", "msra14"]))
def test_datasets_open_and_read_or_refuse_naming_the_file(datasets, data, which):
    """open_dataset on a pristine dataset with one of its files (the joint or label file, a depth image,
    camera.json, a hand mask) mutated, replaced by a directory or deleted: every frame it gives is a valid
    depth image, the written one when nothing was changed, or DatasetError names the changed file (or, when
    the reader cannot tell which file should be there, its folder and the file's name)."""
    src, depth = datasets[which]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / src.name
        shutil.copytree(src, folder)
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        target = data.draw(st.sampled_from(files), label="file")
        raw = target.read_bytes()
        target.unlink()
        _, exact = bad_file(data, target.parent, target.name, raw)
        try:
            seq = open_dataset(which, folder)
            frames = [seq.depth(i) for i in range(len(seq))]
            if which == "msra14":
                sub = open_subject(folder)
                masks = [sub.hand_mask(i) for i in range(len(sub))]
        except DatasetError as e:
            assert str(target) in str(e) or (str(target.parent) in str(e) and target.name in str(e)), e
            assert not exact, e
            return
        for d in frames:
            assert_depth(d)
        assert np.isfinite(seq.joints).all() and len(frames) == len(seq.joints) > 0
        if exact:
            assert all(np.array_equal(d, depth) for d in frames)
            if which == "msra14":
                assert all(np.array_equal(m, depth > 0) for m in masks)


# ------------------------------------------------------------------------------------------- Tracker.step


def cheap_config(**changes) -> TrackerConfig:
    """The default preset (LM steps) on a small eager budget: 16 particles x 3 generations x 2 steps, ~0.2 s
    a frame on one thread; MSRA-style wristband renders, so the paper's gap segmentation."""
    cfg = TrackerConfig()
    return replace(cfg, scale=1.1, observation=ObservationConfig(segmentation="gap"),
                   optim=replace(cfg.optim, compile=False, particles=16, generations=3, icp_steps=2), **changes)


@pytest.fixture(scope="module")
def clip(motion):
    """(truth poses (2, 26), frames (2, 240, 320) float32 mm) of subject 1's frames 41 and 42."""
    idx = [41, 42]
    return motion[idx], [render_frame(motion[i], scale=1.1, config=SceneConfig(), seed=i) for i in idx]


@pytest.fixture(scope="module")
def tracker():
    return Tracker(cheap_config())


SPECIAL = st.sampled_from([np.nan, np.inf, -np.inf, -1.0, -500.0, 0.0, 1e-30, 0.5, 400.0, 65535.0, 1e30, 3.4e38,
                           1e300])
FRAME_DTYPES = ("float32", "float64", "float16", "uint16", "int16", "int32", "int64", "uint8", "bool", "complex64")


def shifted(img, dv: int, du: int) -> np.ndarray:
    out = np.zeros_like(img)
    h, w = img.shape
    out[max(dv, 0):h + min(dv, 0), max(du, 0):w + min(du, 0)] = img[max(-dv, 0):h - max(dv, 0),
                                                                    max(-du, 0):w - max(du, 0)]
    return out


FRAME_KINDS = ("zeros", "constant", "noise", "single_pixel", "holes", "border", "scaled", "hand")


def draw_frame(data, hand: np.ndarray, kind: str):
    """A frame of ``kind`` for Tracker.step, of a drawn dtype, shape and container, and whether the next good
    frame is expected to track after it: True for frames that show no hand and for the true hand with
    holes; False where the frame shows a hand somewhere else (at the border, mirrored, its depth wrapped by
    a cast), which the tracker may legitimately follow."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1), label="seed"))
    h, w = hand.shape
    fair = True
    with np.errstate(over="ignore", invalid="ignore"):
        if kind == "zeros":
            f = np.zeros((h, w))
        elif kind == "constant":
            f = np.full((h, w), data.draw(SPECIAL, label="value"))
        elif kind == "noise":
            lo, hi = data.draw(st.sampled_from([(-1e3, 1e3), (100.0, 1500.0), (0.0, 1e30)]), label="range")
            f = rng.uniform(lo, hi, (h, w))
        elif kind == "single_pixel":
            f = np.zeros((h, w))
            f[data.draw(st.integers(0, h - 1), label="v"), data.draw(st.integers(0, w - 1), label="u")] = \
                data.draw(SPECIAL, label="value")
        elif kind == "holes":
            f = hand.astype(np.float64)
            f[rng.random((h, w)) < data.draw(st.sampled_from([0.01, 0.2, 0.9]), label="fraction")] = \
                data.draw(SPECIAL, label="value")
        elif kind == "border":  # the hand's box pushed over a drawn side of the image
            v, u = np.nonzero(hand)
            dv, du = data.draw(st.sampled_from([(-v.min() - 5, 0), (h - v.max() + 5, 0), (0, -u.min() - 5),
                                                (0, w - u.max() + 5)]), label="side")
            f, fair = shifted(hand, dv, du).astype(np.float64), False
        elif kind == "scaled":
            f = hand * data.draw(st.sampled_from([1e-3, -1.0, 1e3, 1e30]), label="factor")
        else:
            f = hand.astype(np.float64)
        dtype = data.draw(st.sampled_from(FRAME_DTYPES), label="dtype")
        f = f.astype(dtype)
    if dtype == "uint8" and kind in ("holes", "hand"):  # the hand's depth wrapped modulo 256 mm
        fair = False
    shape = data.draw(st.sampled_from(["same"] * 6 + ["transpose", "crop", "lead_axis", "trail_axis", "rgb",
                                                       "flat", "scalar", "empty", "reversed", "fortran"]),
                      label="shape")
    f = {"same": lambda a: a, "transpose": lambda a: a.T, "crop": lambda a: a[: h // 2, : w // 3],
         "lead_axis": lambda a: a[None], "trail_axis": lambda a: a[..., None],
         "rgb": lambda a: np.repeat(a[..., None], 3, -1), "flat": lambda a: a.ravel(),
         "scalar": lambda a: np.asarray(a[h // 2, w // 2]), "empty": lambda a: a[:0],
         "reversed": lambda a: a[::-1, ::-1],
         "fortran": np.asfortranarray}[shape](f)
    if shape == "reversed":  # the hand mirrored is somewhere else
        fair = fair and kind not in ("holes", "hand", "border")
    if data.draw(st.booleans(), label="torch"):
        f = torch.from_numpy(np.ascontiguousarray(f))
        if data.draw(st.booleans(), label="bfloat16") and f.is_floating_point():
            f = f.to(torch.bfloat16)
    return f, fair


def check_result(r, before: torch.Tensor, tracker: Tracker) -> None:
    """step's documented result: tracking / reinitialized -> the new pose, finite, kept by the tracker;
    lost -> the rejected fit (finite) while the tracker keeps ``before``; empty -> ``before`` itself."""
    assert r.status in STATUSES
    assert r.pose.shape == (26,) and r.joints.shape == (21, 3)
    if r.status == "empty":
        assert torch.equal(r.pose, before) and torch.equal(tracker.pose, before)
        return
    assert torch.isfinite(r.pose).all() and torch.isfinite(r.joints).all() and math.isfinite(r.cost)
    if r.status == "lost":
        assert torch.equal(tracker.pose, before)
    else:
        assert torch.equal(tracker.pose, r.pose)


@pytest.mark.parametrize("kind", FRAME_KINDS)  # every kind, whatever the draws
@settings(BASE, max_examples=5)
@given(data=st.data())
def test_step_on_any_frame_then_a_good_frame_tracks(tracker, clip, kind, data):
    """From the true pose of frame 41: a generated frame, then frame 42.  The generated frame's result is
    as documented (check_result); frame 42 is tracked, within 15 mm of its truth when the frame before
    showed no hand or the true hand (whole or with holes).  15 mm is the 'tracked' line of
    tests/test_tracker.py; this budget reaches 42 from 41's truth to 4.1 mm, 4.6 mm after an empty frame and
    7.8 mm after frame 41 itself, so a bad frame that moved the pose (or broke the tracker) fails it."""
    poses, (f41, f42) = clip
    frame, fair = draw_frame(data, data.draw(st.sampled_from([f41, f42]), label="hand frame"), kind)
    tracker.reset(poses[0])
    before = tracker.pose.clone()
    r = tracker.step(frame)
    event(f"generated frame: {r.status}")
    check_result(r, before, tracker)
    if not fair:
        return
    r = tracker.step(f42)
    assert r.status in ("tracking", "reinitialized"), r.status
    err = float(joint_error(r.joints[None], tracker.model.joints(poses[1][None]))[0])
    event(f"good frame after it: error {5 * math.floor(err / 5)}-{5 * math.floor(err / 5) + 5} mm")
    assert err < 15.0, err


@settings(BASE, max_examples=100)
@given(st.one_of(st.none(), st.text(max_size=8), st.lists(st.text(max_size=3), max_size=3),
                 st.dictionaries(st.text(max_size=3), st.integers(), max_size=2), st.integers(), st.floats(),
                 st.binary(max_size=8), st.lists(st.lists(st.floats(), min_size=1, max_size=3), max_size=2),
                 st.just(object())))
def test_step_on_something_that_is_not_an_array_raises_type_error(tracker, frame):
    """None, a file name, a list, a dict, a number, bytes: TypeError (a caller's bug), not an 'empty' frame."""
    tracker.reset(None)
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        tracker.step(frame)
    with pytest.raises(TypeError, match="numpy array or torch tensor"):  # the pipelined loop checks it too
        list(tracker.track([frame], pipelined=True))


# ------------------------------------------------------------------------------------------------- Camera

INTRINSIC = st.one_of(st.floats(), st.integers(-10, 1000), st.sampled_from([0.0, -0.0, True, None, "320"]))
FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


def first_bad_field(cam: dict):
    """The first field (in declaration order) a Camera must refuse, or None."""
    def real(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    for k in FIELDS:
        v = cam[k]
        if k in ("fx", "fy") and not (real(v) and v > 0):
            return k
        if k in ("cx", "cy") and not real(v):
            return k
        if k in ("width", "height") and not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0):
            return k
    return None


@settings(BASE, max_examples=300)
@given(st.fixed_dictionaries({k: INTRINSIC for k in FIELDS}), st.sets(st.sampled_from(FIELDS), max_size=6))
def test_camera_refuses_invalid_intrinsics_naming_the_field(values, keep):
    """Zero, negative, NaN, inf, None, bool or text intrinsics: ValueError naming the (first) bad field;
    anything else, a principal point outside the image included (a crop of a larger image), constructs."""
    cam = {**Camera.msra().to_dict(), **{k: v for k, v in values.items() if k not in keep}}
    bad = first_bad_field(cam)
    if bad is None:
        assert Camera(**cam).to_dict() == cam
        return
    with pytest.raises(ValueError) as e:
        Camera(**cam)
    assert re.search(rf"\b{bad}\b", str(e.value)), (bad, str(e.value))


@settings(BASE, max_examples=12)
@given(st.data())
def test_step_with_an_odd_but_valid_camera(tracker, clip, data):
    """Frame 41's hand seen through a valid camera of other intrinsics, the principal point anywhere
    (outside the image too), or a blob in a small frame of the camera's size: a documented result, never
    a crash or a NaN pose."""
    small = data.draw(st.booleans(), label="small frame")
    w, h = (data.draw(st.integers(8, 64), label="width"), data.draw(st.integers(8, 64), label="height")) \
        if small else (320, 240)
    cam = Camera(data.draw(st.floats(50, 2000), label="fx"), data.draw(st.floats(50, 2000), label="fy"),
                 data.draw(st.floats(-3 * w, 4 * w), label="cx"), data.draw(st.floats(-3 * h, 4 * h), label="cy"),
                 w, h)
    if small:
        frame = np.zeros((h, w), np.float32)
        frame[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = data.draw(st.sampled_from([300.0, 600.0]), label="blob")
    else:
        frame = clip[1][0]
    tracker.reset(clip[0][0])
    before = tracker.pose.clone()
    r = tracker.step(frame, cam)
    event(f"status: {r.status}")
    check_result(r, before, tracker)
