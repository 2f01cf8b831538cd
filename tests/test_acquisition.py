"""Acquisition from scratch on 640x480 camera-like renders, finger detection's working resolution, the
pose classes, and the fit-quality fields of ``torchhand track``.

Frames: the LibHand mesh posed by ``class_pose`` and rendered by ``render_scene`` on the SR305 camera
(640x480) with the wristband gap, the forearm and sensor noise, seeded.
"""
import json
import math
import types
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchhand.detect.fingers import FingerConfig, block_size, detect_fingers
from torchhand.eval.acquisition import acquire_frame, match_tips
from torchhand.eval.fit_quality import model_silhouette, point_rms_mm, silhouette_iou
from torchhand.model.hand import HandModel
from torchhand.model.layout import FINGERS, TIP_JOINTS
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import ObservationConfig, observe
from torchhand.synth.poses import POSE_CLASSES, PoseClassConfig, class_pose, extended_fingers, sample_pose_classes
from torchhand.synth.scene import SceneConfig, render_scene

CAM = Camera.sr305()
SR305 = Path(__file__).parent / "data" / "sr305"
SR305_UNIT_MM = 0.124987


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def unit_model():
    return HandModel(scale=1.0)


def frame(model, name, distance, seed, rotation=0.2):
    """(depth (480, 640) mm, joints (21, 3)) of one ``name`` pose at ``distance`` mm."""
    rng = np.random.default_rng(seed)
    theta = class_pose(name, model, CAM, rng, PoseClassConfig(distance_mm=(distance, distance), rotation_rad=rotation))
    depth = render_scene(theta, 1.0, camera=CAM, config=SceneConfig(), seed=seed).depth
    with torch.no_grad():
        return depth, model.joints(theta[None])[0]


def test_working_resolution_follows_the_hands_pixel_size():
    """k = round(W f / (z finger_px)): the reference finger is ~5 px wide at every distance and camera."""
    cfg = FingerConfig()
    obs = lambda cam, z: types.SimpleNamespace(camera=cam, mean_depth=z)  # noqa: E731
    # the paper's 320x240 frames at the distances the thresholds were measured at keep its halving
    assert all(block_size(obs(Camera.msra(), z), cfg) == 2 for z in (300, 375, 450))
    assert block_size(obs(CAM, 350), cfg) == 4 and block_size(obs(CAM, 650), cfg) == 2
    for z in np.linspace(300, 1200, 37):
        k = block_size(obs(CAM, z), cfg)
        width_px = cfg.finger_width_mm * CAM.fx / (z * k)
        # rounding W f / (z 5) to k leaves the width within 5 (k +- 0.5) / k (k = 1 only caps it)
        assert width_px <= 5.0 * (k + 0.5) / k + 1e-9 and (k == 1 or width_px >= 5.0 * (k - 0.5) / k - 1e-9)
    assert block_size(obs(CAM, 350), replace(cfg, downsample=3)) == 3
    with pytest.raises(ValueError):
        block_size(obs(CAM, 0.0), cfg)
    with pytest.raises(ValueError):
        block_size(obs(CAM, 350), replace(cfg, downsample=0))


@pytest.mark.parametrize("distance", [350.0, 650.0])
def test_open_hand_fingers_at_640x480(unit_model, distance):
    """An open hand at 350 mm (k = 4) and 650 mm (k = 2).  Measured: the four fingers found, tips
    1-4 mm from the true ones, and the thumb (out in the palm plane); the limits leave room for the
    thumb, which lies over the palm in some views (thumb recall 0.4-0.6 on random open hands)."""
    depth, joints = frame(unit_model, "open", distance, seed=3)
    obs = observe(depth, CAM)
    assert block_size(obs) == (4 if distance < 500 else 2)
    det = detect_fingers(obs, FingerConfig.from_model(unit_model))
    tips = joints[list(TIP_JOINTS)].double().numpy()
    matched = match_tips([f.tip for f in det], tips, 15.0)
    assert all(m >= 0 for m in matched), "every detection is a true fingertip"
    assert {FINGERS.index(f) for f in ("index", "middle", "ring", "little")} <= set(matched)
    errors = [np.linalg.norm(tips[m] - f.tip) for f, m in zip(det, matched)]
    assert np.median(errors) < 6.0


def test_pose_classes_are_seeded_within_limits_and_in_view(unit_model):
    thetas, labels = sample_pose_classes(unit_model, CAM, 4, seed=7)
    again, _ = sample_pose_classes(unit_model, CAM, 4, seed=7)
    assert torch.equal(thetas, again) and labels == list(POSE_CLASSES) * 4
    assert torch.equal(unit_model.clamp(thetas), thetas)
    with torch.no_grad():
        j = unit_model.joints(thetas)
    uv = CAM.project(j)
    assert bool((uv[..., 0] >= 19).all() and (uv[..., 0] <= CAM.width - 20).all())
    assert bool((uv[..., 1] >= 19).all() and (uv[..., 1] <= CAM.height - 20).all())
    z = j[..., 2].mean(-1)
    assert bool((z > 299).all() and (z < 701).all())
    # the classes differ where they should: extended fingers straight, curled ones bent past 1 rad
    for th, name in zip(thetas, labels):
        for f in FINGERS[:4]:
            pip = float(th[6 + 4 * FINGERS.index(f) + 2])
            assert (pip < 0.2) if f in extended_fingers(name) else (pip > 0.5)
    with pytest.raises(ValueError):
        extended_fingers("wave")


@pytest.fixture(scope="module")
def small_tracker():
    """The eager optimizer with 8 particles and 4 generations: the finger-based seeds start within ~10-25 mm
    of the truth on these frames and a short local refinement finishes the job (the paper's 20
    generations are there for tracking fast motion); eager, because compiling would cost a minute."""
    from torchhand.tracker import Tracker, TrackerConfig

    cfg = TrackerConfig.load("paper.yaml")
    cfg = replace(cfg, camera="sr305", optim=replace(cfg.optim, compile=False, particles=8, generations=4))
    return Tracker(cfg)


@pytest.mark.parametrize("name,distance,seed", [("open", 400.0, 1), ("open", 600.0, 2), ("pinch", 450.0, 0)])
def test_acquisition_from_scratch(small_tracker, name, distance, seed):
    """No prior pose: detection + Eq. 5 + the optimizer, up to 3 steps on the frame, reach <= 20 mm."""
    depth, joints = frame(small_tracker.model, name, distance, seed)
    errors, statuses, first = acquire_frame(small_tracker, depth, CAM, joints, 3, 20.0)
    assert statuses[0] == "reinitialized" and len(first.fingers) >= 3
    assert errors[-1] <= 20.0, errors


# --- fit quality --------------------------------------------------------------------------------------------
def test_silhouette_of_one_sphere_is_its_projected_disc():
    """A sphere of radius r on the optical axis at depth z projects to a disc of radius f r / sqrt(z^2 - r^2)."""
    cam = Camera(500.0, 500.0, 99.5, 99.5, 200, 200)
    c, r = torch.tensor([[0.0, 0.0, 400.0]]), torch.tensor([20.0])
    sil = model_silhouette(c, r, cam)
    rad = 500.0 * 20.0 / math.sqrt(400.0 ** 2 - 20.0 ** 2)
    assert abs(sil.sum() - math.pi * rad ** 2) < 2 * math.pi * rad  # within a one-pixel rim
    assert silhouette_iou(sil, sil) == 1.0 and silhouette_iou(sil, ~sil) == 0.0
    assert model_silhouette(torch.tensor([[0.0, 0.0, -50.0]]), r, cam).sum() == 0  # behind the camera


def nearest_surface_rms(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> float:
    """Reference: RMS over points of min over spheres of | |p - c| - r |, float64 numpy, a loop per point."""
    d = [min(abs(np.sqrt(((p - c) ** 2).sum()) - r) for c, r in zip(centers, radii)) for p in points]
    return float(np.sqrt(np.mean(np.square(d))))


def test_point_rms_is_the_nearest_sphere_surface_distance():
    g = np.random.default_rng(0)
    pts, c, r = g.normal(size=(50, 3)) * 30, g.normal(size=(6, 3)) * 20, g.uniform(5, 15, 6)
    got = point_rms_mm(torch.tensor(pts, dtype=torch.float32), torch.tensor(c, dtype=torch.float32),
                       torch.tensor(r, dtype=torch.float32))
    assert abs(got - nearest_surface_rms(pts, c, r)) < 1e-4  # float32 inputs
    assert math.isnan(point_rms_mm(torch.zeros(0, 3), torch.tensor(c), torch.tensor(r)))
    with pytest.raises(ValueError):
        point_rms_mm(torch.zeros(5, 2), torch.tensor(c), torch.tensor(r))


def test_track_reset_every_writes_fit_quality(tmp_path):
    """``torchhand track --reset-every 1`` on the two bundled SR305 frames: every frame starts from no pose
    (its sampled points are those of a fresh tracker's first frame, so point_rms_mm can be recomputed here
    from the written pose), and the new fields are present and in range."""
    from torchhand.cli import main

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("camera: sr305\noptim:\n  particles: 4\n  generations: 2\n  compile: false\n")
    out = tmp_path / "poses.jsonl"
    rc = main(["track", str(SR305), "--camera", "sr305", "--depth-unit", str(SR305_UNIT_MM), "--reset-every", "1",
               "--config", str(cfg), "--out", str(out), "--threads", "1"])
    assert rc == 0
    from torchhand.tracker import TrackerConfig, frame_seed, sphere_table_path

    # the reference model is the tracker's own: the preset's sphere table at the written scale
    tracker_cfg = TrackerConfig.load(str(cfg))
    model = HandModel(spheres=sphere_table_path(tracker_cfg.spheres), scale=1.0)
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert len(lines) == 2
    files = sorted(SR305.glob("*.png"))
    posed = 0
    for line, path in zip(lines, files):
        assert line["scale"] == 1.0 and isinstance(line["fingers"], list)
        if line["point_rms_mm"] is None:  # no pose on this frame: then neither field has a value
            assert line["silhouette_iou"] is None and line["status"] == "lost"
            continue
        posed += 1
        assert math.isfinite(line["point_rms_mm"]) and 0.0 <= line["silhouette_iou"] <= 1.0
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) * SR305_UNIT_MM
        # a fresh tracker's first frame draws from frame_seed(seed 0, frame 0)
        obs = observe(raw, CAM, ObservationConfig(), torch.Generator().manual_seed(frame_seed(0, 0)))
        with torch.no_grad():
            centers = model(torch.tensor([line["pose"]]))[0][0].double().numpy()
        ref = nearest_surface_rms(obs.sampled.double().numpy(), centers, model.radii.double().numpy())
        assert abs(line["point_rms_mm"] - ref) < 0.01  # the written pose is rounded to 1e-5
    assert posed >= 1


def test_reference_finger_at_the_users_scale_finds_the_sr305_fingers():
    """On the bundled open-hand SR305 frame (five fingers spread, looked at) the user's fingers measure
    1.2-1.33 W of the scale-1 reference finger, beyond the detector's width range: four are found; with
    the reference finger scaled by 1.15 (the user's hand) all five are.  The tracker still detects with
    the scale-1 reference (scaling it there lost the recovery after a lost frame on the synthetic clip)."""
    from dataclasses import replace

    from torchhand.detect.fingers import FingerConfig

    raw = cv2.imread(str(SR305 / "20210326-230536_30.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * SR305_UNIT_MM
    obs = observe(raw, CAM)
    base = FingerConfig()
    found = {k: len(detect_fingers(obs, replace(base, finger_length_mm=base.finger_length_mm * k,
                                                 finger_width_mm=base.finger_width_mm * k)))
             for k in (1.0, 1.15)}
    assert found == {1.0: 4, 1.15: 5}
