"""Camera-like synthetic scenes: arm joined to the hand, body, table, near object, 640x480 cameras."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchhand.sensing.camera import Camera
from torchhand.synth.mesh import LibHandMesh
from torchhand.synth.props import ray_ellipsoid
from torchhand.synth.scene import BODY, FOREARM, HAND, OBJECT, TABLE, SceneConfig, render_scene

DATA = Path(__file__).parent / "data"
SCALE = 1.1


@pytest.fixture(scope="module")
def mesh():
    return LibHandMesh.load()


@pytest.fixture(scope="module")
def ref():
    return np.load(DATA / "wristband_scene_ref.npz")


def _pose(ref, xyz=(60.0, -40.0, 550.0)):
    th = torch.as_tensor(ref["theta"]).clone()
    th[:3] = torch.tensor(xyz)
    return th


def test_wristband_scene_unchanged(mesh, ref):
    """Today's default scene (wristband, forearm, MSRA camera) renders as it did when the camera scenes
    were added: the same pixels hold depth and the depths agree to float32 rounding."""
    th = torch.as_tensor(ref["theta"])
    fr = render_scene(th, SCALE, config=SceneConfig(), seed=0, mesh=mesh)
    bg = render_scene(th, SCALE, config=SceneConfig.clean(background=True), seed=0, mesh=mesh)
    for new, old in ((fr.depth, ref["depth"]), (bg.clean, ref["clean"])):
        assert np.array_equal(new > 0, old > 0)
        assert np.abs(new - old).max() < 1e-3


@pytest.fixture(scope="module")
def camera_frame(mesh, ref):
    cfg = SceneConfig.camera("sr305", body=True, noise=None)
    return render_scene(_pose(ref), SCALE, config=cfg, seed=3, mesh=mesh)


def test_camera_scene_arm_joins_hand_and_reaches_border(camera_frame):
    fr = camera_frame
    assert fr.depth.shape == (480, 640)
    hand, arm = fr.labels == HAND, fr.labels == FOREARM
    assert hand.sum() > 3000 and arm.sum() > 3000
    # no gap: hand pixels have forearm pixels among their 8 neighbours (a wristband would leave none)
    touch = hand & cv2.dilate(arm.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert touch.sum() >= 10
    # the forearm is one piece with the hand and runs to the image border or into the body
    n, comp = cv2.connectedComponents((hand | arm).astype(np.uint8), connectivity=8)
    assert len(np.unique(comp[hand])) == 1 and np.unique(comp[hand]) == np.unique(comp[arm])[:1]
    border = np.zeros_like(arm)
    border[[0, -1], :] = border[:, [0, -1]] = True
    body = fr.labels == BODY
    ends_in_body = (arm & cv2.dilate(body.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).sum()
    assert (arm & border).any() or ends_in_body > 0


def test_camera_scene_body_behind_hand(camera_frame):
    fr = camera_frame
    pl = fr.props["body"]
    assert 100.0 <= pl.gap <= 400.0
    body = fr.labels == BODY
    assert body.mean() > 0.1  # covers much of the image
    hand_d = fr.clean[fr.labels == HAND]
    # the torso on the hand's centroid ray sits gap behind the hand's farthest vertex, which is behind
    # every visible hand pixel by less than the hand's thickness (~45 mm at scale 1.1)
    hit = ray_ellipsoid(pl.ray[None], pl.torso_centre, SceneConfig().body.torso_radii)[0]
    assert pl.gap <= hit - hand_d.max() <= pl.gap + 45.0
    # body pixels around the hand are 100-400 mm (plus the torso's curvature) behind it
    ring = cv2.dilate((fr.labels == HAND).astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool) & body
    gaps = fr.clean[ring] - np.median(hand_d)
    assert ring.sum() > 100 and np.percentile(gaps, 5) > 80 and np.percentile(gaps, 95) < 500


def test_body_gap_range_is_respected(mesh, ref):
    """Over seeds the drawn gap covers its range and the ray cast agrees with it to 1e-6 mm."""
    cfg = SceneConfig.camera("sr305", noise=None)
    V = mesh.pose(_pose(ref).float(), SCALE).double().numpy()
    from torchhand.synth.props import place_body

    gaps = []
    for seed in range(40):
        pl = place_body(cfg.body, V, np.random.default_rng(seed))
        hit = ray_ellipsoid(pl.ray[None], pl.torso_centre, cfg.body.torso_radii)[0]
        assert hit == pytest.approx(V[:, 2].max() + pl.gap, abs=1e-6)
        gaps.append(pl.gap)
    assert 100 <= min(gaps) < 150 and 350 < max(gaps) <= 400


def test_near_object_is_nearer_and_apart(mesh, ref):
    cfg = SceneConfig.camera("primesense", near_object=True, noise=None)
    alone = render_scene(_pose(ref), SCALE, config=SceneConfig.camera("primesense", noise=None), seed=5, mesh=mesh)
    found = 0
    for seed in range(5, 9):
        fr = render_scene(_pose(ref), SCALE, config=cfg, seed=seed, mesh=mesh)
        ob = fr.labels == OBJECT
        if fr.props["object"] is None:
            continue
        found += 1
        assert ob.sum() > 200
        assert fr.clean[ob].max() < fr.clean[fr.labels == HAND].min()  # nearer than every hand pixel
        assert not (ob & (alone.labels == HAND)).any()  # never over the hand
        assert ((fr.labels == HAND) == (alone.labels == HAND)).mean() > 0.999 or seed != 5
    assert found >= 3


def test_table_below_hand(mesh, ref):
    fr = render_scene(_pose(ref), SCALE, config=SceneConfig.camera("sr305", table=True, noise=None), seed=1,
                      mesh=mesh)
    tab = fr.labels == TABLE
    assert tab.sum() > 5000
    cam = Camera.sr305()
    v = np.nonzero(tab)[0]
    pts_y = (v - cam.cy) / cam.fy * fr.clean[tab]
    assert np.allclose(pts_y, fr.props["table"].y, atol=0.05)  # a plane of constant camera y
    hv = np.nonzero(fr.labels == HAND)[0]
    hy = (hv - cam.cy) / cam.fy * fr.clean[fr.labels == HAND]
    assert fr.props["table"].y > hy.max() + 79.0  # below the hand by at least the smallest drop


def test_primesense_camera():
    c = Camera.parse("primesense")
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (640, 480, 588.0, 588.0, 320.0, 240.0)
    assert Camera(**c.to_dict()) == c
    with pytest.raises(ValueError, match="primesense"):
        Camera.parse("kinect2")
