import numpy as np
import pytest
import torch

from torchhand.baselines.sphere_render import render_spheres
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import DepthInputError, ObservationConfig, observe


@pytest.fixture(scope="module")
def hand_frame(model):
    cam = Camera.msra()
    theta = model.rest_pose((0.0, 10.0, 350.0))[None]
    centers, joints = model(theta)
    return cam, render_spheres(centers, model.radii, cam)[0], joints[0]


def test_project_backproject_roundtrip():
    cam = Camera.msra()
    p = torch.tensor([[10.0, -20.0, 300.0], [-50.0, 40.0, 420.0]])
    uv = cam.project(p)
    assert torch.allclose(cam.backproject(uv[:, 0], uv[:, 1], p[:, 2]), p, atol=1e-4)
    assert torch.allclose(cam.project(torch.tensor([0.0, 0.0, 500.0])), torch.tensor([160.0, 120.0]))
    assert Camera.parse("200,210,100,90", 320, 240) == Camera(200, 210, 100, 90, 320, 240)
    half = cam.scaled(0.5)
    assert (half.width, half.height, half.fx) == (160, 120, pytest.approx(120.71))


def test_observation_of_a_rendered_hand(hand_frame):
    cam, depth, joints = hand_frame
    obs = observe(depth, cam, generator=torch.Generator().manual_seed(1))
    assert not obs.empty
    assert obs.sampled.shape == (256, 3)
    # opening removes at most a thin rim of the rendered silhouette
    assert obs.num_points > 0.9 * int((depth > 0).sum())
    assert 330 < obs.mean_depth < 350  # the palm surface lies in front of the joints at 350 mm
    # sampled points come from the hand and lie near the joints' depth
    assert torch.all((obs.sampled[:, 2] > 250) & (obs.sampled[:, 2] < 360))
    # distance map: 0 on the hand, grows away from it in mm (1 px = mean_depth / f mm)
    assert torch.all(obs.dist_mm[obs.mask] == 0)
    u0, v0, u1, v1 = obs.crop
    assert obs.dist_mm[0, 0] > 20 and obs.dist_mm[-1, -1] > 20
    # inside the crop the map is the exact Euclidean distance (brute force on 50 random pixels)
    hand_px = torch.nonzero(obs.mask).float()
    g = torch.Generator().manual_seed(0)
    vs = torch.randint(v0, v1, (50,), generator=g)
    us = torch.randint(u0, u1, (50,), generator=g)
    brute = torch.cdist(torch.stack([vs, us], 1).float(), hand_px).min(1).values * obs.mean_depth / cam.fx
    assert torch.allclose(obs.dist_mm[vs, us], brute, atol=0.05)


def test_same_seed_same_samples(hand_frame):
    cam, depth, _ = hand_frame
    a = observe(depth, cam, generator=torch.Generator().manual_seed(3)).sampled
    b = observe(depth, cam, generator=torch.Generator().manual_seed(3)).sampled
    c = observe(depth, cam, generator=torch.Generator().manual_seed(4)).sampled
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_nearest_component_drops_the_forearm_and_background(hand_frame):
    """A forearm 25 mm behind the wrist across a wristband gap, and a wall, are not the hand."""
    cam, depth, _ = hand_frame
    d = depth.clone()
    hand = d > 0
    vs = torch.nonzero(hand)[:, 0]
    d[int(vs.max()) + 8:, 140:180] = 380.0  # forearm below the hand, separated by an 8-px gap
    d[(d == 0)] = torch.where(torch.rand_like(d) < 2, torch.tensor(900.0), torch.tensor(0.0))[(d == 0)]
    obs = observe(d, cam)
    assert torch.equal(obs.mask & ~hand, torch.zeros_like(hand))


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_backends_agree(hand_frame, backend):
    cam, depth, _ = hand_frame
    ref = observe(depth, cam, ObservationConfig(backend="kornia"))
    other = observe(depth, cam, ObservationConfig(backend=backend))
    assert (ref.mask ^ other.mask).sum() <= 0.01 * ref.mask.sum()
    assert (ref.dist_mm - other.dist_mm).abs().max() < 0.5


def test_missing_values_are_missing_depth(hand_frame):
    cam, depth, _ = hand_frame
    d = depth.numpy().copy()
    d[d == 0] = np.nan
    d[:5] = -3.0
    d[5:10] = np.inf
    obs = observe(d, cam)
    assert not obs.empty and torch.isfinite(obs.dist_mm).all()


@pytest.mark.parametrize(
    "frame, reason",
    [(np.zeros((240, 320), np.float32), "no depth"), (np.full((240, 320), np.nan), "no depth")],
)
def test_empty_frames_are_flagged(frame, reason):
    obs = observe(frame, Camera.msra())
    assert obs.empty and reason in obs.reason and obs.sampled.shape == (0, 3)


@pytest.mark.parametrize(
    "frame, match",
    [
        (np.zeros((120, 160), np.float32), "camera is 320x240"),
        (np.zeros((240, 320, 3), np.float32), "single"),
        (np.zeros((240, 320), bool), "dtype"),
        (np.zeros((240, 320), np.complex64), "dtype"),
        ([[1.0, 2.0]], "numpy array"),
    ],
)
def test_bad_input_is_a_clear_error(frame, match):
    with pytest.raises(DepthInputError, match=match):
        observe(frame, Camera.msra())


def test_compiled_frame_passes_equal_the_array_code_they_replace():
    """observe's four compiled passes (sensing/_kernels.py) against the code they replaced, bitwise: the
    exact distance transform against OpenCV's DIST_MASK_PRECISE with its squared distances snapped to
    integers, on random blobs, thin lines, single pixels and a full mask; the wrist cut and the
    full-frame extension of a crop's map against their numpy forms; the hand pixels' points against
    torch's nonzero and Camera.backproject."""
    import cv2

    from torchhand.sensing import _kernels

    rng = np.random.default_rng(0)
    masks = []
    for k in range(40):
        h, w = rng.integers(20, 160, 2)
        m = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1 + k % 5) > 0.5 + 0.02 * (k % 4)
        masks.append(m)
    one = np.zeros((50, 70), bool)
    one[7, 60] = True
    line = np.zeros((64, 64), bool)
    line[np.arange(64), (np.arange(64) * 3) // 4] = True
    masks += [one, line, np.ones((30, 40), bool)]
    for m in masks:
        if not m.any():
            continue
        cv = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        assert np.array_equal(_kernels.distance_to_mask(m), np.sqrt(np.rint(cv * cv)))

    cam = Camera.msra()
    d = (rng.random((cam.height, cam.width)) * 600).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = 0.0
    for normal, point in [((0.0, 0.8, 0.6), (10.0, 40.0, 400.0)), ((0.3, -0.9, 0.2), (0.0, 0.0, 300.0))]:
        n = np.asarray(normal, np.float32).astype(np.float64)
        p0 = np.asarray(point, np.float32).astype(np.float64)
        a = (np.arange(cam.width) - cam.cx) / cam.fx * n[0]
        b = (np.arange(cam.height) - cam.cy) / cam.fy * n[1] + n[2]
        want = np.where(d * (b[:, None] + a[None, :]) > float(p0 @ n), np.float32(0.0), d)
        got = _kernels.apply_cut(d.copy(), a, b, float(p0 @ n))
        assert np.array_equal(got, want) and 0.1 < (got == 0).mean() < 0.9

    for u0, v0, u1, v1 in [(40, 30, 190, 170), (0, 0, 120, 100), (200, 140, 320, 240)]:
        crop = (rng.random((v1 - v0, u1 - u0)) * 30).astype(np.float32)
        mm = 390.0 / cam.fx
        du = (np.arange(cam.width) - np.arange(cam.width).clip(u0, u1 - 1)).astype(np.float32)
        dv = (np.arange(cam.height) - np.arange(cam.height).clip(v0, v1 - 1)).astype(np.float32)
        edge = crop[np.arange(cam.height).clip(v0, v1 - 1) - v0][:, np.arange(cam.width).clip(u0, u1 - 1) - u0]
        want = (edge + np.sqrt(np.add.outer(dv * dv, du * du))) * np.float32(mm)
        got = _kernels.full_frame_distance(crop, u0, v0, u1, v1, cam.height, cam.width, mm)
        assert got.dtype == np.float32 and np.array_equal(got, want)

    # the hand pixels and their points, against the torch ops they replaced
    d = (rng.random((90, 110)) * 500).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0.0
    m = rng.random(d.shape) < 0.7
    dt, mt = torch.from_numpy(d), torch.from_numpy(m) & (torch.from_numpy(d) > 0)
    vv, uu = torch.nonzero(mt, as_tuple=True)
    want = cam.backproject(uu.float() + 37, vv.float() + 21, (dt * mt)[vv, uu])
    mask, depth, points, z = _kernels.hand_pixels(d, m, 37, 21, cam.cx, cam.cy, cam.fx, cam.fy)
    assert np.array_equal(mask, mt.numpy()) and np.array_equal(depth, (dt * mt).numpy())
    assert np.array_equal(points, want.numpy()) and np.array_equal(z, want[:, 2].numpy())


def test_compiled_segmentation_passes_equal_the_array_code_they_replace():
    """The segmentation's compiled passes against the numpy code they replaced, bitwise: the usable-depth
    copy for every compiled dtype (NaN, inf, negative values and -0.0 in the float frames; the numpy form
    for the others), the positive values, the depth band and its box at a bound that float32 rounds, and
    the nearest pixel of every connected component."""
    import cv2

    from torchhand.sensing import _kernels
    from torchhand.sensing.observation import _COMPILED_DTYPES, as_depth_array

    rng = np.random.default_rng(2)
    cam = Camera.msra()
    base = rng.random((cam.height, cam.width)) * 1200 - 100
    base[rng.random(base.shape) < 0.2] = 0.0
    for dt in _COMPILED_DTYPES + (np.dtype(np.float16), np.dtype(np.int64)):
        frame = base.astype(dt)
        if dt.kind == "f":
            frame.flat[:4] = [np.nan, np.inf, -np.inf, -0.0]
        want = frame.astype(np.float32, copy=True)
        with np.errstate(invalid="ignore"):
            want[~((want >= 0) & (want < np.inf))] = 0.0
        got = as_depth_array(frame, cam)
        assert got.dtype == np.float32 and np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
    d = as_depth_array(base.astype(np.float32), cam)
    assert np.array_equal(_kernels.positive_values(d), d[d > 0])
    for far in (300.1, float(np.float32(512.3)) + 1e-5, 5000.0, 1e-3):
        d.flat[77] = np.float32(far)  # above or below far itself: numpy compares in float32
        band, r0, r1, c0, c1 = _kernels.depth_band(d, np.float32(far))
        want = (d > 0) & (d <= far)
        assert np.array_equal(band.view(bool), want)
        if want.any():
            rows, cols = np.flatnonzero(want.any(1)), np.flatnonzero(want.any(0))
            assert (r0, r1, c0, c1) == (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        else:
            assert r0 == r1 == 0
    band, r0, r1, c0, c1 = _kernels.depth_band(d, np.float32(300.0))
    n, labels, _, _ = cv2.connectedComponentsWithStats(band[r0:r1, c0:c1], connectivity=8)
    sub = np.ascontiguousarray(d[r0:r1, c0:c1])
    got = _kernels.label_minima(labels, sub, n)
    assert n > 20 and all(got[i] == sub[labels == i].min() for i in range(n))
