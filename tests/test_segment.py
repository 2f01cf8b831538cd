"""The wristband-free segmentation (sensing/segment.py) through ``observe``.

``tests/data/camera_scenes.npz``: three camera-like frames from ``torchhand.eval.segmentation.camera_scenes(3,
seed=7, object_fraction=1.0)`` (640x480, no wristband, a 600 mm arm, the body 100-400 mm behind, sensor
noise, a ball or a box nearer than the hand; depth in integer mm as the noise quantises it), with the
renderer's labels, stored because rendering them takes ~10 s.
"""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import DepthInputError, ObservationConfig, observe
from torchhand.sensing.segment import SegmentConfig, segment_hand

DATA = Path(__file__).parent / "data"
SR305_UNIT_MM = 0.124987


@pytest.fixture(scope="module")
def scenes():
    with np.load(DATA / "camera_scenes.npz") as z:
        n = len(z["depth"])
        hand = np.unpackbits(z["hand"])[: n * 480 * 640].reshape(n, 480, 640).astype(bool)
        return [(z["depth"][i].astype(np.float32), hand[i], z["labels"][i],
                 Camera(*z["camera"][i], 640, 480), str(z["near_object"][i])) for i in range(n)]


def test_the_hand_beats_a_nearer_object(scenes):
    """Pooled over three frames each with a ball or box 30-150 mm nearer than the hand.  Measured:
    precision 1.000 / 0.999 / 1.000 and recall 0.91 / 0.95 / 0.96 (pooled 1.000 / 0.935; over the
    240-frame set 0.956 / 0.928).  The bounds sit at the task's targets with ~0.04 of margin on these
    frames; choosing the object instead of the hand gives precision ~0."""
    tp = pred = true = 0
    for depth, hand, labels, cam, kind in scenes:
        assert kind in ("ball", "box") and (labels == 4).any()
        obs = observe(depth, cam)
        m = obs.mask.numpy()
        assert not (m & (labels == 4)).any(), "the near object is not the hand"
        tp, pred, true = tp + (m & hand).sum(), pred + m.sum(), true + hand.sum()
    assert tp / pred >= 0.95
    assert tp / true >= 0.85


def test_the_forearm_is_cut_at_the_wrist(scenes):
    """A 600 mm arm runs from the hand: the geometric cut keeps almost none of it, while the paper's
    nearest-component segmentation (gap mode, which needs a wristband) keeps its first 200 mm."""
    depth, hand, labels, cam, _ = scenes[0]
    forearm = labels == 2
    assert forearm.sum() > 0.5 * hand.sum()  # a long arm in view
    geo = observe(depth, cam).mask.numpy()
    gap = observe(depth, cam, ObservationConfig(segmentation="gap")).mask.numpy()
    assert (geo & forearm).sum() <= 0.05 * geo.sum()  # measured 0.0001
    assert (geo & hand).sum() >= 0.85 * hand.sum()  # measured 0.91
    assert (gap & forearm).sum() >= 0.1 * hand.sum()  # measured 0.22


@pytest.mark.parametrize("frame, reason", [
    (np.zeros((480, 640), np.float32), "no depth"),
    (np.full((480, 640), np.nan, np.float32), "no depth"),
    (np.full((480, 640), 600.0, np.float32), "hand"),  # a wall filling the view
])
def test_frames_without_a_hand_give_an_empty_observation(frame, reason):
    obs = observe(frame, Camera.sr305())
    assert obs.empty and reason in obs.reason
    assert isinstance(segment_hand(np.nan_to_num(frame), Camera.sr305()), str)


@pytest.mark.parametrize("frame, match", [
    (np.zeros((480, 640), bool), "dtype"),
    (np.zeros((240, 320), np.float32), "camera is 640x480"),
    ("depth.png", "numpy array"),
])
def test_bad_input_is_a_clear_error(frame, match):
    with pytest.raises(DepthInputError, match=match):
        observe(frame, Camera.sr305())


def test_bad_segmentation_mode_is_an_error():
    with pytest.raises(ValueError, match="geometric"):
        observe(np.zeros((480, 640), np.float32), Camera.sr305(), ObservationConfig(segmentation="nearest"))


@pytest.mark.parametrize("name", ["20210326-230536_30.png", "20210326-231615_100.png"])
def test_real_sr305_frames_give_a_hand_sized_mask(name):
    """Real frames, forearm and body in view (231615_100 also holds an object nearer than the hand).  An
    adult hand seen from the front covers ~10 000-17 000 mm^2 with its fingers (palm ~85 x 100 mm plus
    fingers); measured 11 800 and 13 700 mm^2.  A forearm left on adds ~60 mm^2 per mm of its length,
    the body ~10^5 mm^2."""
    raw = cv2.imread(str(DATA / "sr305" / name), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) * np.float32(SR305_UNIT_MM)
    cam = Camera.sr305()
    obs = observe(depth, cam)
    assert not obs.empty
    m = obs.mask.numpy()
    z = depth[m]
    area = float(((z / cam.fx) * (z / cam.fy)).sum())
    assert 8000 < area < 20000
    region = segment_hand(depth, cam)
    u, v = (int(round(c)) for c in region.palm_px)
    assert region.mask[v, u] and 25 < region.palm_radius_mm < 55  # half a palm's width
    assert region.cut is not None  # the forearm was in view and cut


def test_gap_mode_reproduces_the_papers_segmentation():
    """On MSRA-style wristband renders (``tests/data/wristband_renders.npz``: ``render_frame`` of
    subject-1 frames 0 and 60 at scale 1.1, ``SceneConfig()``, seed = frame; integer mm), gap mode gives
    the observation that the wristband-only ``observe`` gave before the geometric mode existed (mask,
    depth, samples, distance map; the digests were taken from that code on these frames)."""
    import hashlib

    expected = {0: (7307, "c01d6e71b00e0693"), 60: (3642, "2239d9f0b792b723")}
    with np.load(DATA / "wristband_renders.npz") as z:
        frames = dict(zip(z["frame"].tolist(), z["depth"].astype(np.float32)))
    for i, (count, digest) in expected.items():
        o = observe(frames[i], Camera.msra(), ObservationConfig(segmentation="gap"),
                    generator=torch.Generator().manual_seed(i))
        h = hashlib.sha256(o.mask.numpy().tobytes() + o.sampled.numpy().tobytes() + o.dist_mm.numpy().tobytes()
                           + o.depth.numpy().tobytes()).hexdigest()[:16]
        assert (int(o.mask.sum()), h) == (count, digest)


def test_the_trackers_wrist_plane_refines_but_cannot_erase_the_hand():
    """observe(cut=...) in geometric mode drops the plane's far side from the hand, unless that would
    remove more than ObservationConfig.max_cut_fraction (0.4) of it: a lost pose must not erase it."""
    raw = cv2.imread(str(DATA / "sr305" / "20210326-231615_100.png"), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) * np.float32(SR305_UNIT_MM)
    cam = Camera.sr305()
    base = observe(depth, cam).mask
    pts = observe(depth, cam).points  # (P, 3) the hand's points
    y80 = float(torch.quantile(pts[:, 1], 0.85))
    below = (np.array([0.0, 1.0, 0.0], np.float32), np.array([0.0, y80, 0.0], np.float32))
    refined = observe(depth, cam, cut=below).mask
    assert (refined & ~base).sum() == 0
    assert 0.05 < 1 - refined.sum() / base.sum() < 0.3  # the lowest ~15 % of the hand's points went
    everything = (np.array([0.0, 0.0, 1.0], np.float32), np.array([0.0, 0.0, 100.0], np.float32))
    assert torch.equal(observe(depth, cam, cut=everything).mask, base)


def test_fingers_cut_off_by_the_projector_shadow_stay_with_the_hand(tmp_path):
    """Subject-1 frames 9 and 10 as an SR305 sees them (camera scene, structured-light noise): fingers in
    front of the palm leave a band of missing depth (the projector's shadow, the dropouts along the
    step) that cuts them off from it.  Bridging missing depth up to 15 mm keeps them: recall >= 0.93,
    precision >= 0.97 against the renderer's hand mask (measured 0.96-0.99 / 1.00); without bridging
    one of the two frames loses over 15 % of the hand (measured recall 0.74-0.82)."""
    from torchhand.data import open_subject
    from torchhand.eval.segmentation import precision_recall
    from torchhand.synth.dataset import synthesize_subject

    synthesize_subject(tmp_path, frames="9:11", scale=1.1, scene="camera", progress=False)
    sub = open_subject(tmp_path, "Subject1")
    cam = Camera(**sub.camera_params)
    recall = {}
    for bridge in (0.0, SegmentConfig().bridge_mm):
        for i in range(len(sub)):
            truth = cv2.imread(str(tmp_path / "Subject1" / f"{i:06d}_handmask.png"), cv2.IMREAD_UNCHANGED) > 0
            r = segment_hand(sub.depth(i), cam, SegmentConfig(bridge_mm=bridge))
            tp, pred, true = precision_recall(r.mask, truth)
            recall[bridge, i] = tp / true
            if bridge > 0:
                assert tp / pred >= 0.97 and tp / true >= 0.93, (i, tp / pred, tp / true)
    assert min(recall[0.0, i] for i in range(len(sub))) < 0.85
