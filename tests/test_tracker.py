from dataclasses import replace

import numpy as np
import pytest
import torch

from torchhand.eval.metrics import joint_error
from torchhand.optim.icp_pso import OptimConfig
from torchhand.sensing.observation import ObservationConfig
from torchhand.synth import SceneConfig, render_frame
from torchhand.tracker import STATUSES, Tracker, TrackerConfig

# A reduced budget keeps the test fast; the protocol is the same as the paper's tracker.
# the clips are MSRA-style wristband renders: the paper's gap segmentation, as the MSRA presets use
GAP = ObservationConfig(segmentation="gap")
SMALL = dict(scale=1.1, spheres=None, init_from_last=False, observation=GAP, optim=OptimConfig(particles=16, generations=8))
# the robustness test tracks 16 frames of fast motion: half the paper's generations
MEDIUM = dict(scale=1.1, spheres=None, init_from_last=False, observation=GAP,
              optim=OptimConfig(particles=32, generations=10))


@pytest.fixture(scope="module")
def clip(motion):
    idx = list(range(40, 54))
    frames = [render_frame(motion[i], scale=1.1, config=SceneConfig(), seed=i) for i in idx]
    return motion[idx], frames


def test_tracks_a_clip_and_recovers_from_blank_and_noise(model, clip):
    """A blank frame and a frame of noise inserted into the motion: the tracker says 'empty'/'lost'
    for them, keeps its pose, and is back under 15 mm within 5 frames."""
    poses, frames = clip
    rng = np.random.default_rng(0)
    seq = frames[:5] + [np.zeros((240, 320), np.float32), rng.uniform(100, 1500, (240, 320)).astype(np.float32)] + frames[5:]
    truth = model.joints(torch.cat([poses[:5], poses[4:5], poses[4:5], poses[5:]]))
    tracker = Tracker(TrackerConfig(**MEDIUM))
    tracker.reset(poses[0])
    errs, statuses = [], []
    for depth, gt in zip(seq, truth):
        r = tracker.step(depth)
        assert r.status in STATUSES
        statuses.append(r.status)
        errs.append(float(joint_error(r.joints[None], gt[None])[0]))
    assert statuses[5] == "empty"
    assert statuses[6] in ("lost", "empty")
    # before the gap: tracked (paper budget on this clip: 2.6-11.3 mm; this budget: <= 19 mm measured)
    assert np.mean(errs[:5]) < 15.0
    after = errs[7:12]  # the five frames after the noise frame
    assert min(after) < 15.0


def test_pipelined_track_is_ordered_deterministic_and_tracks(model, clip):
    """Tracker.track(pipelined=True): one result per frame in input order (a blank frame stays 'empty'
    at its place), the same poses on a second run (frame t+1 is prepared from the state after t-1, not
    from whatever the worker has finished), tracking as good as step's on this clip, torch's thread
    count restored afterwards."""
    poses, frames = clip
    seq = frames[:4] + [np.zeros((240, 320), np.float32)] + frames[4:6]
    truth = model.joints(torch.cat([poses[:4], poses[3:4], poses[4:6]]))
    threads = torch.get_num_threads()
    runs = []
    for _ in range(2):
        tracker = Tracker(TrackerConfig(**SMALL))
        tracker.reset(poses[0])
        runs.append(list(tracker.track(seq, pipelined=True)))
    assert torch.get_num_threads() == threads
    a, b = runs
    assert [r.status for r in a] == [r.status for r in b]
    assert all(torch.equal(x.pose, y.pose) for x, y in zip(a, b))
    assert a[4].status == "empty" and all(r.status in ("tracking", "reinitialized") for r in a[:4] + a[5:])
    errs = [float(joint_error(r.joints[None], gt[None])[0]) for r, gt in zip(a, truth)]
    # this budget with step(): <= 19 mm measured on the clip (test above); the first frames stay close
    assert np.mean(errs[:4]) < 15.0
    assert tracker.pose is not None and torch.equal(tracker.pose, a[-1].pose)


def test_state_restore_continues_bit_for_bit(clip):
    """A tracker restored from another's ``state()`` after frame k gives that tracker's results from frame
    k+1 on, bit for bit, the state passed through JSON: each frame draws from a generator of its own
    (``frame_seed(seed, frames since the reset)``), so pose, previous pose, lost, the frame count and the
    scale are all that one frame hands the next."""
    import json

    from torchhand.tracker import TrackerState

    poses, frames = clip
    cfg = TrackerConfig(**{**SMALL, "optim": OptimConfig(particles=8, generations=2, icp_steps=2)})
    a = Tracker(cfg)
    a.reset(poses[0])
    results, states = [], []
    for depth in frames[:6]:
        results.append(a.step(depth))
        states.append(json.loads(json.dumps(a.state().to_json())))
    assert states[2]["frames"] == 3 and len(states[2]["pose"]) == 26
    b = Tracker(cfg)
    b.restore(TrackerState.from_json(states[2]))
    for depth, want in zip(frames[3:6], results[3:6]):
        got = b.step(depth)
        assert got.status == want.status and torch.equal(got.pose, want.pose)
    assert b.state() == a.state()
    # without the state (a fresh tracker from frame 3's pose) the draws and so the poses differ
    c = Tracker(cfg)
    c.reset(a.model.clamp(torch.tensor(states[2]["pose"])))
    assert not torch.equal(c.step(frames[3]).pose, results[3].pose)


@pytest.mark.parametrize("frame", [
    np.full((240, 320), np.nan, np.float32),
    np.zeros((120, 160), np.float32),
    np.zeros((240, 320, 3), np.float32),
    np.zeros((240, 320), bool),
])
def test_garbage_never_raises(model, frame, motion):
    tracker = Tracker(TrackerConfig(**SMALL))
    tracker.reset(motion[0])
    r = tracker.step(frame)
    assert r.status == "empty"
    assert torch.equal(r.pose, tracker.model.clamp(motion[0]))


def test_first_frame_from_fingers_without_a_pose(motion):
    """No pose given: the finger-based initialization starts tracking (an open hand)."""
    theta = motion[0]
    depth = render_frame(theta, scale=1.1, config=SceneConfig(), seed=0)
    tracker = Tracker(TrackerConfig(**SMALL))
    r = tracker.step(depth)
    assert r.status in ("reinitialized", "lost")
    assert torch.isfinite(r.pose).all()


def test_reset_validates():
    tracker = Tracker(TrackerConfig(**SMALL))
    with pytest.raises(ValueError):
        tracker.reset(torch.zeros(25))
    with pytest.raises(ValueError):
        tracker.reset(torch.full((26,), float("nan")))


def test_presets_load():
    paper = TrackerConfig.load("paper.yaml")
    assert (paper.optim.particles, paper.optim.generations, paper.optim.icp_steps, paper.optim.clusters) == (32, 20, 10, 4)
    assert paper.observation.num_samples == 256 and paper.init_fraction == 0.25
    assert not paper.init_from_last and paper.spheres is None  # the paper's initialization and model
    # accurate.yaml: docs/results.md's numbers for it hold for exactly these choices
    acc = TrackerConfig.load("accurate.yaml")
    assert (acc.optim.subset_size, acc.optim.elitist, acc.init_from_last, acc.spheres) == (3, True, True,
                                                                                           "spheres_visible.yaml")
    # realtime.yaml: the paper's settings but for the two that buy its speed
    rt = TrackerConfig.load("realtime.yaml")
    assert (rt.optim.generations, rt.optim.refresh_every) == (14, 10)
    assert replace(rt, optim=replace(rt.optim, generations=20, refresh_every=1)) == paper
    # default.yaml is what TrackerConfig() holds: the LM step, with accurate.yaml's other three changes
    default = TrackerConfig.load("default.yaml")
    assert default == TrackerConfig()
    assert (default.optim.step, default.optim.elitist, default.init_from_last, default.spheres) == (
        "lm", True, True, "spheres_visible.yaml")
    assert paper.optim.step == "partial" and paper.optim == OptimConfig(particles=32, compile=True)
    with pytest.raises(ValueError, match="unknown setting"):
        TrackerConfig.load({"optim": {"particle": 3}})
    # a sphere table named by file in configs/hand/: the tracker's model carries it
    vis = TrackerConfig.load({"spheres": "spheres_visible.yaml"})
    t = Tracker(vis)
    assert t.model.spheres_path.name == "spheres_visible.yaml" == vis.spheres
    assert not torch.equal(t.model.radii_unit, Tracker(paper).model.radii_unit)
    with pytest.raises(FileNotFoundError, match="sphere table"):
        Tracker(TrackerConfig.load({"spheres": "missing.yaml"}))


def test_seeds_take_undetected_fingers_from_the_last_pose(clip):
    """init_from_last: the finger-based seeds keep their global pose and detected fingers, and the
    fingers detection missed take the last pose's angles instead of the curl."""
    from torchhand.model.layout import FINGERS, finger_slice

    poses, frames = clip
    seeds = {}
    for flag in (False, True):
        tracker = Tracker(TrackerConfig(**{**SMALL, "init_from_last": flag}))
        tracker.reset(poses[6])
        # clip frame 7 (motion frame 47): three fingers found of five
        prep = tracker._prepare(frames[7], None, tracker.pose, False, torch.Generator().manual_seed(0))
        assert prep.seeds is not None
        seeds[flag] = prep.seeds
    last = tracker.pose
    assert torch.equal(seeds[True][:, :6], seeds[False][:, :6])
    taken = 0
    for s0, s1 in zip(seeds[False], seeds[True]):
        for f in FINGERS:
            sl = finger_slice(f)
            if torch.equal(s1[sl], last[sl]) and not torch.equal(s0[sl], last[sl]):
                taken += 1
            else:
                assert torch.equal(s1[sl], s0[sl])  # a detected finger: the same solve
    assert taken >= len(seeds[True])  # at least one missed finger per seed


def test_wrist_cut_plane_is_the_palms_y_axis_past_the_wrist(motion):
    """The plane's float arithmetic against the rotation matrix it writes out: the normal is R's second
    column, the point the wrist moved along it by offset x scale, in float64 from the same float32 pose.
    Tolerances: the float32 rounding of the outputs, values <= 1 (normal, half an ulp 6e-8) and coordinates
    of a few hundred mm (point, half an ulp 3e-5 mm)."""
    from torchhand.model.hand import HandModel, euler_xyz_to_matrix
    from torchhand.tracker import wrist_cut_plane

    model = HandModel(scale=1.1)
    poses = torch.as_tensor(motion[::10], dtype=torch.float64)
    poses[:, 3:6] += torch.empty(len(poses), 3, dtype=torch.float64).uniform_(-3, 3, generator=torch.Generator().manual_seed(0))
    for pose in poses.float():
        normal, point = wrist_cut_plane(model, pose, 15.0)
        pose = pose.double()
        axis = euler_xyz_to_matrix(pose[None, 3:6])[0][:, 1]
        assert normal.dtype == point.dtype == np.float32 and normal.shape == point.shape == (3,)
        np.testing.assert_allclose(normal, axis.numpy(), atol=1e-7)
        np.testing.assert_allclose(point, (pose[:3] + axis * 15.0 * 1.1).numpy(), atol=1e-4)
