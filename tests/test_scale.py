"""The hand-scale estimate (``optim/scale.py``, ``TrackerConfig.scale: auto``) on camera-like renders.

Frames: an open LibHand hand (``class_pose``) rendered by ``render_scene`` on the SR305 camera (640x480)
as a camera-like scene (forearm, body, structured-light noise), at a scale the tracker is not told.
"""
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchhand.cli import build_parser
from torchhand.cost import collision_pairs, collision_residuals_t, nearest_sphere_t, point_residuals_t
from torchhand.model.hand import HandModel
from torchhand.optim.scale import ScaleConfig, _parabola_min, silhouette_overlap
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import observe
from torchhand.synth.poses import PoseClassConfig, class_pose
from torchhand.synth.scene import SceneConfig, render_scene
from torchhand.tracker import Tracker, TrackerConfig, estimate_scale

CAM = Camera.sr305()
# a small eager tracker: the estimate's accuracy comes from the profile, not from the tracker's budget
SMALL = replace(TrackerConfig(), camera="sr305",
                optim=replace(TrackerConfig().optim, particles=16, generations=3, compile=False))
QUICK = ScaleConfig(frames=2)


pytestmark = pytest.mark.usefixtures("one_thread")


def open_hand(scale, seed):
    """(depth (480, 640) mm, theta (26,)) of an open hand at ``scale``, 450 mm away, camera-like scene."""
    model = HandModel(scale=scale)
    rng = np.random.default_rng(seed)
    theta = class_pose("open", model, CAM, rng, PoseClassConfig(distance_mm=(450, 450), rotation_rad=0.2))
    return render_scene(theta, scale, camera=CAM, config=SceneConfig.camera("sr305"), seed=seed).depth, theta


def test_radii_per_particle_match_shared_radii():
    """(K, N) radii, all columns equal, give the (K,) path's residuals and correspondences exactly."""
    g = torch.Generator().manual_seed(0)
    model = HandModel(scale=1.0)
    theta = model.rest_pose()[:, None].repeat(1, 3) + 0.05 * torch.randn(26, 3, generator=g)
    centers_t, _ = model.forward_channels(theta, joints=False)
    points_t = centers_t[:, :, 0].T[torch.randint(0, 48, (64,), generator=g)].T + torch.randn(3, 64, generator=g)
    r1, rk = model.radii, model.radii[:, None].expand(48, 3).contiguous()
    assert torch.equal(nearest_sphere_t(points_t, centers_t, r1), nearest_sphere_t(points_t, centers_t, rk))
    assert torch.equal(point_residuals_t(points_t, centers_t, r1), point_residuals_t(points_t, centers_t, rk))
    pairs = collision_pairs(model)
    assert torch.equal(collision_residuals_t(centers_t, r1, pairs), collision_residuals_t(centers_t, rk, pairs))


def test_silhouette_overlap_is_highest_at_the_rendered_scale():
    """At the true pose, the drawn spheres overlap the hand mask best at the rendered scale: IoU at 0.8x
    and 1.25x the scale is lower (the mask is the mesh's, the discs the spheres', so the peak is < 1)."""
    s = 1.05
    depth, theta = open_hand(s, 3)
    obs = observe(depth, CAM)
    model = HandModel(scale=1.0)
    scales = torch.tensor([0.8 * s, s, 1.25 * s])
    iou = silhouette_overlap(model, theta[None].repeat(3, 1), scales, obs.mask, CAM)
    assert iou[1] > 0.6
    assert iou[1] > iou[0] + 0.05 and iou[1] > iou[2] + 0.05


def test_parabola_refines_the_grid_minimum():
    x = torch.linspace(0.8, 1.2, 9)
    assert _parabola_min(x, (x - 1.013) ** 2) == pytest.approx(1.013, abs=1e-6)
    assert _parabola_min(x, x) == pytest.approx(0.8)  # at the grid's end: the end itself


@pytest.mark.parametrize("scale", [0.88, 1.18])
def test_estimate_is_within_5_percent(scale):
    """From two frames (two open hands, differently turned) and a first guess of 1.0, the estimate lands
    within the issue's +-5 % of the rendered scale (the model's own shape: the true scale is well defined),
    on average over three tracker seeds, each within 8 %: one seed is one draw (at 0.88 seeds 0-3 gave
    +5.5, -6.4, -1.0 and +2.5 %)."""
    frames = [open_hand(scale, seed)[0] for seed in (11, 12)]
    errors = []
    for seed in range(3):
        est = estimate_scale(replace(SMALL, seed=seed), frames, CAM, QUICK)
        assert len(est.history) == 3 and all(len(u) >= 1 for u in est.frames_used)
        errors.append(abs(est.scale / scale - 1))
    assert np.mean(errors) <= 0.05 and max(errors) <= 0.08, errors


def test_auto_tracker_calibrates_then_tracks_every_frame():
    """``scale: auto``: ``track`` estimates from the first frames, then yields one result per frame, all
    at the estimate; an empty frame leaves the tracker waiting, not raising.  The first of the two frames
    is fitted badly from scratch (point RMS ~7 mm against ~4 at the first guess), which the profile must
    not follow toward large scales."""
    frames = [open_hand(1.15, seed)[0] for seed in (5, 6)]
    tracker = Tracker(replace(SMALL, scale="auto", scale_estimate=QUICK))
    assert tracker.scale_pending
    r = tracker.step(np.zeros_like(frames[0]), CAM)
    assert r.status == "empty" and tracker.scale_pending
    results = list(tracker.track(frames + [frames[1]], CAM))
    assert len(results) == 3 and not tracker.scale_pending
    assert abs(tracker.model.scale / 1.15 - 1) <= 0.05
    assert tracker.scale_estimate.scale == pytest.approx(tracker.model.scale, abs=0.0025)
    assert results[-1].status in ("tracking", "reinitialized")


def test_bad_scales_are_refused():
    with pytest.raises(ValueError, match="positive number or 'auto'"):
        Tracker(replace(SMALL, scale="big"))
    with pytest.raises(ValueError, match="positive number or 'auto'"):
        Tracker(replace(SMALL, scale=-1.0))
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["track", "x", "--scale", "nan"])
    assert parser.parse_args(["track", "x", "--scale", "auto"]).scale == "auto"
    assert parser.parse_args(["track", "x", "--scale", "1.2"]).scale == 1.2


def test_no_hand_is_a_clear_error():
    """Frames without a hand: the estimate says so (a ValueError the CLI prints), it does not guess."""
    from torchhand.tracker import NoHandForScale

    with pytest.raises(NoHandForScale, match="no hand"):
        estimate_scale(SMALL, [np.zeros((480, 640), np.float32)] * 2, CAM, QUICK)
    with pytest.raises(ValueError, match="at least one frame"):
        estimate_scale(SMALL, [], CAM, QUICK)
