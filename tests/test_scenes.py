"""Camera-like synthetic scenes: arm joined to the hand, body, table, near object, 640x480 cameras."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchhand.sensing.camera import Camera
from torchhand.synth.mesh import LibHandMesh
from torchhand.synth.props import render_body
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


def test_forearm_never_ends_in_the_open(mesh, ref):
    """Without a body the arm runs to the image border or out of the 1.5 m range, in any direction."""
    g = torch.Generator().manual_seed(0)
    cfg = SceneConfig.camera("sr305", body=False, noise=None)
    for k in range(3):
        th = _pose(ref)  # k = 0: this pose's arm points away from the camera and stays inside the image
        if k:
            th[3:6] = (torch.rand(3, generator=g) - 0.5) * 2.0  # arm in a random direction
        fr = render_scene(th, SCALE, config=cfg, seed=0, mesh=mesh)
        arm = fr.labels == FOREARM
        border = np.zeros_like(arm)
        border[[0, -1], :] = border[:, [0, -1]] = True
        assert (arm & border).any() or fr.clean[arm].max() > 1400.0


def test_camera_scene_body_behind_hand(camera_frame):
    fr = camera_frame
    pl = fr.props["body"]
    assert 100.0 <= pl.gap <= 400.0
    body = fr.labels == BODY
    assert body.mean() > 0.1  # covers much of the image
    hand_d = fr.clean[fr.labels == HAND]
    # the torso on the hand's centroid ray sits gap behind the hand's farthest vertex, which is behind
    # every visible hand pixel by less than the hand's thickness (~45 mm at scale 1.1)
    hit = render_body(SceneConfig().body, pl, pl.ray[None])[0]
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
        hit = render_body(cfg.body, pl, pl.ray[None])[0]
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
    # without a forearm the object is still labelled an object
    fr = render_scene(_pose(ref), SCALE, config=SceneConfig.camera("primesense", near_object=True, noise=None,
                                                                   forearm=False), seed=5, mesh=mesh)
    assert (fr.labels == OBJECT).sum() > 200 and not (fr.labels == FOREARM).any()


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


# ------------------------------------------------------------------------------------------------ noise


def test_disparity_quantisation_step_grows_with_depth_squared():
    """Flat planes at 500 and 1000 mm through the primesense model: the spacing of the output depth
    levels is disparity_step * d^2 / fb (2.9 mm at 1 m for f*b = 580 x 75) and 4x larger at twice the depth."""
    from torchhand.synth.noise import NoiseConfig, apply_noise

    cfg = NoiseConfig(**{**NoiseConfig.preset("primesense").__dict__, "depth_noise": False, "quantize": False,
                         "edge_dropout": False, "flying_pixels": False, "holes": False, "projector_shadow": False})
    steps = {}
    for d0 in (500.0, 1000.0):
        ramp = np.linspace(d0 - 20, d0 + 20, 4000, dtype=np.float32)[None]  # a slanted plane
        out = apply_noise(ramp, cfg, seed=0)
        levels = np.unique(out)
        steps[d0] = np.median(np.diff(levels))
        assert steps[d0] == pytest.approx(float(cfg.depth_step(d0)), rel=0.02)
    assert steps[1000.0] / steps[500.0] == pytest.approx(4.0, rel=0.03)
    assert steps[1000.0] == pytest.approx(0.125 * 1000.0**2 / (580 * 75), rel=0.02)


def test_projector_shadow_width():
    """A near bar at 500 mm over a plane at 800 mm: the plane loses fb (1/500 - 1/800) pixels on the
    side away from the projector, none on the other."""
    from torchhand.synth.noise import projector_shadow

    fb = 476.0 * 95.0
    d = np.full((4, 400), 800.0)
    d[:, 150:200] = 500.0
    width = fb * (1 / 500 - 1 / 800)  # 27.1 px
    for side in (-1, 1):
        sh = projector_shadow(d, fb, side)
        cols = np.flatnonzero(sh[0])
        assert not sh[:, 150:200].any()
        if side < 0:  # projector on the left: the shadow is right of the bar
            assert cols.min() == 200 and abs(len(cols) - width) <= 1
        else:
            assert cols.max() == 149 and abs(len(cols) - width) <= 1


def test_noise_statistics_match_parameters():
    """Gaussian noise sigma = sigma_b d^2 on a plane; edge dropout near its probability along a silhouette;
    hole count near its density."""
    from torchhand.synth.noise import NoiseConfig, apply_noise
    from torchhand.synth.sensor_stats import enclosed_holes, noise_sigma

    base = dict(enabled=True, quantize=False, edge_dropout=False, flying_pixels=False, holes=False)
    plane = np.full((240, 320), 700.0, dtype=np.float32)
    out = apply_noise(plane, NoiseConfig(**base, sigma_a=0.0, sigma_b=4e-7), seed=1)
    assert out[out > 0].std() == pytest.approx(4e-7 * 700**2, rel=0.03)  # 76800 samples: 0.3 % sampling error
    assert noise_sigma(out)[700][0] == pytest.approx(4e-7 * 700**2, rel=0.05)
    # a disc against empty space: the 1-pixel outline loses edge_dropout_prob of its pixels
    disc = np.zeros((240, 320), np.float32)
    cv2.circle(disc, (160, 120), 90, 600.0, -1)
    cfg = NoiseConfig(**{**base, "depth_noise": False, "edge_dropout": True}, edge_dropout_prob=0.3)
    out = apply_noise(disc, cfg, seed=2)
    outline = (disc > 0) & (cv2.erode((disc > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) == 0)
    frac = (out[outline] == 0).mean()
    assert frac == pytest.approx(0.3, abs=3 * np.sqrt(0.3 * 0.7 / outline.sum()))
    cfg = NoiseConfig(**{**base, "depth_noise": False, "holes": True}, hole_density=5.0, hole_radius=(0.0, 0.4))
    out = apply_noise(plane, cfg, seed=3)
    n = len(enclosed_holes(out)["areas"])
    expected = 5.0 * plane.size / 1e4  # 38.4; single pixels (radius 0), Poisson count
    assert abs(n - expected) < 4 * np.sqrt(expected)


def test_sr305_preset_statistics_near_the_real_frames():
    """The measuring code gives the calibrated numbers on the two bundled SR305 frames."""
    from torchhand.synth.sensor_stats import read_sr305, summarise

    st = summarise(read_sr305(DATA / "sr305"))
    assert 0.10 < st["noise_sigma_mm"][600] < 0.22  # all 19 frames: 0.16 mm
    assert st["gap_median_near_left_big_jump"] > st["gap_median_near_right_big_jump"]  # the projector's shadow
    assert st["value_gap_units_500_700"] == 1.0  # every 0.125 mm count occurs


# ------------------------------------------------------------------------------------------ dataset io


def test_camera_json_round_trip_and_masks(tmp_path):
    from torchhand.data.depth_io import read_depth_sequence
    from torchhand.data.msra14 import DatasetError, open_subject, read_camera, write_camera, write_subject

    cam = Camera.primesense()
    write_camera(tmp_path, cam)
    assert Camera(**read_camera(tmp_path)) == cam
    rng = np.random.default_rng(0)
    depths = [rng.uniform(0, 900, (480, 640)).astype(np.float32) for _ in range(2)]
    masks = [d > 500 for d in depths]
    joints = rng.normal(size=(2, 21, 3))
    write_subject(tmp_path, "Subject7", zip(depths, masks), joints, camera=cam)
    sub = open_subject(tmp_path, "Subject7")
    assert Camera(**sub.camera_params) == cam and sub.has_hand_masks
    for i in range(2):
        assert np.array_equal(sub.depth(i), depths[i]) and np.array_equal(sub.hand_mask(i), masks[i])
    seq = read_depth_sequence(tmp_path / "Subject7")
    assert np.array_equal(seq[1], depths[1])
    (tmp_path / "Subject7" / "camera.json").write_text('{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 640}')
    with pytest.raises(DatasetError, match="camera.json"):
        open_subject(tmp_path, "Subject7")
    with pytest.raises(DatasetError, match="bool"):
        write_subject(tmp_path, "Subject8", [(depths[0], depths[0])], joints[:1], camera=cam)


def test_synth_cli_camera_scene_writes_camera_and_masks(tmp_path):
    from torchhand.cli import main
    from torchhand.data.msra14 import open_subject

    assert main(["synth", "msra14", str(tmp_path), "--scene", "camera", "--camera", "primesense", "--frames",
                 "0:2", "--hand-depth", "600"]) == 0
    sub = open_subject(tmp_path)
    assert Camera(**sub.camera_params) == Camera.primesense()
    assert abs(sub.joints[:, 0, 2].mean() - 600) < 1.0  # moved along the rays to the asked depth
    d, m = sub.depth(0), sub.hand_mask(0)
    assert m.sum() > 2000 and (d[m] > 0).all()
    # the masked pixels lie on the hand: their median depth within the ground-truth joints' depth range
    # widened by the hand's half thickness
    z = sub.joints[0, :, 2]
    assert z.min() - 30 < np.median(d[m]) < z.max() + 30
    from torchhand.cli import input_camera

    assert input_camera(tmp_path / "Subject1", None, 640, 480) == Camera.primesense()  # track reads camera.json
    assert input_camera(tmp_path / "Subject1", "sr305", 640, 480) == Camera.sr305()  # unless told otherwise
    assert input_camera(tmp_path, None, 320, 240) == Camera.msra()


# ----------------------------------------------------------------------------------------- hand shapes


def test_shaped_joints_follow_bone_factors(mesh):
    from torchhand.synth.shape import HandShape, bone_length_table, shaped_model

    shape = HandShape.sample(7)
    assert shape == HandShape.sample(7) and shape != HandShape.sample(8)  # reproducible from the seed
    bl = np.asarray(shape.bone_length)
    assert (np.abs(bl - 1) <= 0.10).all() and (np.abs(np.asarray(shape.finger_thickness) - 1) <= 0.15).all()
    assert bl.std() > 0.02  # really varied
    sm = shaped_model(mesh.model, shape)
    ratio = bone_length_table(sm) / bone_length_table(mesh.model)
    assert np.abs(ratio - bl).max() < 1e-4
    # and in any pose, at any scale: the joints written as ground truth are the shaped skeleton's
    th = torch.as_tensor(np.load(DATA / "wristband_scene_ref.npz")["theta"])[None].float()
    J = sm.joints(th, 1.1)[0].double().numpy()
    f = J[1:].reshape(5, 4, 3)
    f0 = mesh.model.joints(th, 1.1)[0].double().numpy()[1:].reshape(5, 4, 3)
    r = np.linalg.norm(np.diff(f, axis=1), axis=-1) / np.linalg.norm(np.diff(f0, axis=1), axis=-1)
    assert np.abs(r - bl).max() < 1e-4
    # the shaped mesh's own (LibHand) joints sit on the shaped skeleton as the plain mesh's sit on the
    # plain one (the retargeting residual, < 1 mm)
    err = np.linalg.norm(mesh.pose_joints(th, 1.1, shape=shape)[0].numpy() - J, axis=-1)
    assert err.max() < 1.0


def test_shaped_mesh_thickness(mesh):
    """A finger thickened by t: its skin's distance from the bone axis grows by t (at the middle of the
    proximal phalanx, away from the blended joints)."""
    from torchhand.synth.shape import HandShape

    t = 1.15
    shape = HandShape(finger_thickness=(t, 1.0, 1.0, 1.0, 1.0))
    rest0 = mesh.rest_vertices
    rest1 = mesh.shaped_rest_vertices(shape)
    col = list(mesh._links.tolist()).index(2)  # the LibHand bone on link 2: the index finger's middle phalanx
    b = int(mesh._bones[col])
    sel = (mesh.dominant_bone == b) & (mesh._weights[:, col].numpy() > 0.9)
    assert sel.sum() > 50
    th0 = torch.as_tensor(mesh.retarget.theta0[None]).to(mesh.model.limits.dtype)
    J = mesh.model.local_kinematics(th0)[2][0].double().numpy()  # the bind pose's joints, palm frame
    axis = J[3] - J[2]  # index pip -> dip in the bind pose
    axis /= np.linalg.norm(axis)

    def radial(v):
        p = v - J[2]
        return np.linalg.norm(p - (p @ axis)[:, None] * axis, axis=1)

    assert np.median(radial(rest1[sel]) / radial(rest0[sel])) == pytest.approx(t, abs=0.02)
    # other fingers untouched
    other = mesh.dominant_bone == int(mesh._bones[list(mesh._links.tolist()).index(11)])  # the thumb's
    assert np.abs(rest1[other] - rest0[other]).max() < 1e-4


def test_camera_preset_with_shape_seed(mesh, ref):
    cfg = SceneConfig.camera("sr305", noise=None, shape_seed=4)
    assert cfg.shape is not None and cfg.shape == SceneConfig.camera(shape_seed=4).shape
    fr = render_scene(_pose(ref), SCALE, config=cfg, seed=0, mesh=mesh)
    plain = render_scene(_pose(ref), SCALE, config=SceneConfig.camera("sr305", noise=None), seed=0, mesh=mesh)
    assert (fr.labels == HAND).sum() > 2000
    assert ((fr.labels == HAND) != (plain.labels == HAND)).sum() > 200  # a visibly different hand


def test_scene_config_from_yaml_dict():
    """The camera preset round-trips through a plain dict (what a YAML file holds)."""
    from dataclasses import asdict

    from torchhand.config import from_dict

    cfg = SceneConfig.camera("primesense", table=True, noise="time-of-flight", shape_seed=2)
    back = from_dict(SceneConfig, asdict(cfg))
    assert back.table.enabled and back.noise == cfg.noise and back.camera_name == "primesense"
    assert back.shape == asdict(cfg.shape)  # left a dict by from_dict; render_scene turns it into a HandShape
    from torchhand.synth.scene import HandShape

    assert HandShape(**back.shape) == cfg.shape
    with pytest.raises(ValueError, match="unknown"):
        from_dict(SceneConfig, {"bodyy": {}})
    with pytest.raises(ValueError, match="noise preset"):
        SceneConfig.camera(noise="lidar")
