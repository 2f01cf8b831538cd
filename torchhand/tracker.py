"""The per-frame loop: depth -> observation -> finger detection -> particles -> optimizer -> pose.

    tracker = Tracker(TrackerConfig())               # the default preset (configs/default.yaml)
    tracker.reset(pose)                              # or let finger detection initialise
    tracker.calibrate_scale(first_frames)            # TrackerConfig(scale="auto"): the user's hand size
    result = tracker.step(depth)                     # FrameResult: pose, joints, cost, status, timings
    for result in tracker.track(frames, pipelined=True): ...   # next frame prepared during the optimizer
    saved = tracker.state(); ...; tracker.restore(saved)   # TrackerState: pose, previous, lost, frames, scale

A frame without a hand, or garbage (NaN, all zeros, wrong size), never raises from ``step``: the
result says ``empty`` (no hand) or ``lost`` (a hand the tracker cannot explain), the last pose is kept,
and detection re-initialises the tracker when the hand is back.  Only something that is not an
array at all (None, a file name, a list) raises: TypeError.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
import torch

from .baselines.forth import ForthConfig, ForthOptimizer
from .config import load_config
from .cost import CostConfig, ObservationTensors
from .detect.fingers import FingerConfig, detect_fingers
from .detect.init_pose import InitConfig, init_hypotheses
from .model.hand import HandModel
from .sensing.camera import Camera
from .sensing.observation import DepthInputError, Observation, ObservationConfig, observe
from .optim.icp_pso import OptimConfig, Optimizer
from .optim.particles import init_particles
from .optim.scale import ScaleConfig, ScaleEstimate, profile_scale
from . import runtime

STATUSES = ("tracking", "reinitialized", "lost", "empty")


class NoHandForScale(ValueError):
    """The frames given to the scale estimate show no hand the tracker can fit."""


def frame_seed(seed: int, index: int) -> int:
    """The seed of the random generator of a tracker's frame ``index`` (counted from its last reset):
    a hash of (seed, index), so a frame's draws depend on no earlier frame and the tracker's state
    between frames is only what ``TrackerState`` holds.  32 bits: torch's CPU generator keeps no more
    of a seed."""
    return int(np.random.SeedSequence([seed % 2**64, index]).generate_state(1)[0])


@dataclass(frozen=True)
class TrackerState:
    """What a tracker carries from one frame to the next (``Tracker.state()`` / ``Tracker.restore``).

    pose, previous: 26 floats each (the float32 values exactly, as Python floats) or None;
    lost: whether the last frame lost the hand; frames: frames stepped since the last reset (the next
    frame's random seed, ``frame_seed``); scale: the model's global scale (an estimated one included).
    Plain numbers, so JSON carries it exactly (``to_json`` / ``from_json``)."""

    pose: tuple | None
    previous: tuple | None
    lost: bool
    frames: int
    scale: float

    def to_json(self) -> dict:
        return {"pose": None if self.pose is None else list(self.pose),
                "previous": None if self.previous is None else list(self.previous),
                "lost": self.lost, "frames": self.frames, "scale": self.scale}

    @classmethod
    def from_json(cls, d: dict) -> "TrackerState":
        vec = lambda v: None if v is None else tuple(float(x) for x in v)  # noqa: E731
        state = cls(vec(d["pose"]), vec(d["previous"]), bool(d["lost"]), int(d["frames"]), float(d["scale"]))
        for name in ("pose", "previous"):
            v = getattr(state, name)
            if v is not None and (len(v) != 26 or not all(math.isfinite(x) for x in v)):
                raise ValueError(f"tracker state: {name} must be 26 finite numbers or null")
        if state.frames < 0 or not (math.isfinite(state.scale) and state.scale > 0):
            raise ValueError(f"tracker state: frames must be >= 0 and scale positive, got {state.frames}, "
                             f"{state.scale}")
        return state


# the default preset's optimizer (configs/default.yaml; tests/test_tracker.py holds the two equal)
DEFAULT_OPTIM = OptimConfig(step="lm", particles=32, generations=5, icp_steps=2, clusters=4, elitist=True, compile=True)


def wrist_cut_plane(model: HandModel, pose: torch.Tensor, offset_mm: float):
    """(normal, point) float32 (3,) of the plane ``offset_mm`` (scale 1) past the wrist of ``pose`` (26,),
    normal toward the forearm, for ``observe(cut=...)``: what a wristband does, placed from a known pose.

    The normal is the palm's y axis (from the fingers toward the wrist), the second column of
    ``euler_xyz_to_matrix``'s R = Rx(a) Ry(b) Rz(c), written out in Python floats: once per frame,
    inside the preprocessing stage, the ~30 small torch calls of the matrix took 65 us, this 4.5 us."""
    tx, ty, tz, a, b, c = torch.as_tensor(pose)[:6].tolist()
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    axis = (-cb * sc, ca * cc - sa * sb * sc, sa * cc + ca * sb * sc)
    k = offset_mm * model.scale
    return (np.array(axis, np.float32),
            np.array([tx + axis[0] * k, ty + axis[1] * k, tz + axis[2] * k], np.float32))


def sphere_table_path(name: str | None):
    """A sphere-table YAML: None (the default table), a path, or a file name in ``configs/hand/``."""
    from .config import config_dir, find_config

    if name is None:
        return None
    path = find_config(name, "hand")
    if path is None:
        raise FileNotFoundError(f"sphere table {name!r}: neither a file nor in {config_dir() / 'hand'}")
    return path


@dataclass
class TrackerConfig:
    """Everything the tracker needs.  The defaults are ``configs/default.yaml``'s (the best measured
    preset: Levenberg-Marquardt ICP steps, ``docs/optimizer.md``); ``configs/paper.yaml`` holds the paper's.

    finger_init: seed ``init_fraction`` of the particles from finger-based initialization when the
        detection is trusted (paper: 1/4).  trust_min_fingers / trust_min_confidence: detection is
        trusted with at least this many fingers of at least this confidence.
    max_init_hypotheses: how many of the best finger-identity assignments seed particles.
    init_from_last: the finger-based seeds' undetected fingers take the last pose's angles instead of
        the paper's curl (not in the paper, whose initialization has no last pose).  On the subject-1
        motion undetected fingers are mostly not curled (fingers held together merge, or hide behind the
        palm): with the true finger identities the curled tips were 73 mm off.  ``accurate.yaml`` uses it.
    lost_point_rms_mm: a result whose point residuals (RMS over the sampled points, mm) exceed this
        is "lost": the model does not explain the data (a good fit on our synthetic data is ~2-4 mm).
    wrist_cut_mm: drop depth beyond a plane this far (scale 1) past the last pose's wrist, toward the
        forearm; None disables (then only the wristband gap separates the forearm).
    scale: global hand scale (MSRA subject 1: 1.1), or "auto": estimated from the first frames
        (``scale_estimate``, ``optim/scale.py``) by ``calibrate_scale``, which ``track`` calls on the
        first ``scale_estimate.frames`` frames and ``step`` on its first frame.
    camera: "msra", "sr305" or "fx,fy,cx,cy".
    spheres: the sphere table, a YAML path or a file name in ``configs/hand/``; None is
        ``configs/hand/spheres.yaml``.  ``spheres_visible.yaml`` is also fitted to what a depth camera
        sees of the articulated LibHand mesh (``accurate.yaml`` uses it; ``python -m
        torchhand.synth.fit_spheres``).
    baseline: None for the paper's optimizer (``optim``), "forth" for the FORTH render-and-compare PSO
        (``forth``: Oikonomidis et al. 2011, as the paper's Table 2 compares).
    motion_prediction: 0 (the paper) centres the particles on the last pose; a > 0 centres them on
        ``last + a * (last - previous)`` (constant-velocity extrapolation, not in the paper), keeping the
        last pose itself as one unperturbed particle.
    seed: the tracker's random seed (same seed, same input -> same poses); frame k after a reset draws
        from a generator seeded with ``frame_seed(seed, k)``.
    """

    scale: float | str = 1.0
    scale_estimate: ScaleConfig = field(default_factory=ScaleConfig)
    camera: str = "msra"
    spheres: str | None = "spheres_visible.yaml"
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    optim: OptimConfig = field(default_factory=lambda: replace(DEFAULT_OPTIM))
    fingers: FingerConfig = field(default_factory=FingerConfig)
    init: InitConfig = field(default_factory=InitConfig)
    forth: ForthConfig = field(default_factory=ForthConfig)
    baseline: str | None = None
    finger_init: bool = True
    init_fraction: float = 0.25
    trust_min_fingers: int = 2
    trust_min_confidence: float = 0.5
    max_init_hypotheses: int = 4
    init_from_last: bool = True
    lost_point_rms_mm: float = 9.0
    wrist_cut_mm: float | None = 15.0
    motion_prediction: float = 0.0
    seed: int = 0

    @classmethod
    def load(cls, source=None) -> "TrackerConfig":
        """From a YAML path (e.g. ``configs/paper.yaml``), a dict, or the defaults."""
        return load_config(cls, source)


@dataclass
class FrameResult:
    """One tracked frame. pose (26,), joints (21, 3) mm camera frame (MSRA order); cost terms as floats;
    timings_ms per stage; status one of STATUSES; fingers: the detections (may be empty)."""

    pose: torch.Tensor
    joints: torch.Tensor
    cost: float
    terms: dict
    status: str
    timings_ms: dict
    fingers: list = field(default_factory=list)
    observation: Observation | None = None

    def to_json(self, frame: int) -> dict:
        return {"frame": frame, "status": self.status, "pose": [round(float(x), 5) for x in self.pose],
                "joints": [[round(float(c), 3) for c in j] for j in self.joints], "cost": self.cost,
                "terms": self.terms, "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()}}


class _Prepared(NamedTuple):
    """A frame ready for the optimizer: observation, detected fingers, finger-based seeds (M, 26) or None,
    stage timings so far (ms), its start time (perf_counter) and the frame's random generator (the
    sampling drew from it, the optimizer draws on)."""

    obs: Observation
    fingers: list
    seeds: torch.Tensor | None
    timings: dict
    t0: float
    generator: torch.Generator


def _check_frame(depth, camera) -> None:
    """A caller's mistake, not a frame without a hand: TypeError when ``depth`` is no array at all."""
    if not isinstance(depth, (np.ndarray, torch.Tensor)):
        raise TypeError(f"depth must be a numpy array or torch tensor, got {type(depth).__name__}")
    if camera is not None and not isinstance(camera, Camera):
        raise TypeError(f"camera must be a Camera or None, got {type(camera).__name__}")


class Tracker:
    """Model-based hand tracker (paper Sec. 3-4)."""

    def __init__(self, config: TrackerConfig | None = None, model: HandModel | None = None):
        """``model`` defaults to ``HandModel(spheres=config.spheres, scale=config.scale)`` (a given model
        keeps its scale unless ``config.scale`` is "auto"); a 'fx,fy,cx,cy' camera string assumes 320x240
        frames, pass ``camera=`` to ``step`` for other sizes."""
        self.config = config or TrackerConfig()
        scale = self.config.scale
        #: the scale estimate once ``calibrate_scale`` ran; None while a "scale: auto" tracker waits for frames
        self.scale_estimate: ScaleEstimate | None = None
        self.scale_pending = scale == "auto"
        if self.scale_pending:
            scale = self.config.scale_estimate.initial
        elif isinstance(scale, str) or not (math.isfinite(float(scale)) and float(scale) > 0):
            raise ValueError(f"scale must be a positive number or 'auto', got {scale!r}")
        # a given model keeps its own scale unless the scale is to be estimated
        self.model = (model.with_scale(float(scale)) if self.scale_pending else model) if model is not None else \
            HandModel(spheres=sphere_table_path(self.config.spheres), scale=float(scale))
        self.camera = Camera.parse(self.config.camera, 320, 240)
        if self.config.baseline not in (None, "forth"):
            raise ValueError(f"baseline must be None or 'forth', got {self.config.baseline!r}")
        self._build_optimizer()
        self.pose: torch.Tensor | None = None
        self.previous: torch.Tensor | None = None  # the pose before ``pose`` (motion prediction)
        self.lost = True
        self.frames = 0  # frames stepped since the last reset: the next frame's seed is frame_seed(seed, frames)

    def _build_optimizer(self) -> None:
        self._warm = False  # a new optimizer (a new scale) compiles anew: _warm_up before its first frame
        self.optimizer = ForthOptimizer(self.model, self.config.forth) if self.config.baseline == "forth" \
            else Optimizer(self.model, self.config.optim, self.config.cost)

    def set_scale(self, scale: float) -> None:
        """Track at global hand scale ``scale`` from now on (the model and optimizer are rebuilt; a
        compiled optimizer compiles once for a new scale, so it is rounded to 0.005).  Forgets the pose."""
        scale = round(float(scale) / 0.005) * 0.005
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number, got {scale!r}")
        self._use_scale(scale)
        self.reset(None)

    def _use_scale(self, scale: float) -> None:
        self.model = self.model.with_scale(scale)
        self._build_optimizer()
        self.scale_pending = False

    def state(self) -> TrackerState:
        """The state after the last frame: with the config, all that the next frame's result depends on."""
        vec = lambda t: None if t is None else tuple(t.tolist())  # noqa: E731  (float32 -> exact floats)
        return TrackerState(vec(self.pose), vec(self.previous), bool(self.lost), int(self.frames),
                            float(self.model.scale))

    def restore(self, state: TrackerState) -> None:
        """Continue from ``state`` (``state()`` of a tracker with the same config): the next frame's result
        is bit for bit the one that tracker would have given.  The scale is taken as it is (no estimate,
        no rounding); a compiled optimizer compiles once for a scale it has not seen."""
        if state.scale != self.model.scale or self.scale_pending:
            self._use_scale(state.scale)
        vec = lambda v: None if v is None else torch.tensor(v, dtype=torch.float32)  # noqa: E731
        self.pose, self.previous = vec(state.pose), vec(state.previous)
        self.lost, self.frames = bool(state.lost), int(state.frames)

    def calibrate_scale(self, frames, camera: Camera | None = None, progress=None) -> ScaleEstimate:
        """Estimate the hand's global scale from ``frames`` (depth maps, the first
        ``config.scale_estimate.frames`` are used; ``optim/scale.py``) and track at it from now on.
        ``progress(round, scale)`` after each round.  Returns the estimate (also kept as ``scale_estimate``).
        Raises NoHandForScale (a ValueError) when no frame shows a hand."""
        est = estimate_scale(self.config, frames, camera or self.camera, self.config.scale_estimate, progress, self.model)
        self.set_scale(est.scale)
        self.scale_estimate = est
        return est

    def reset(self, pose: torch.Tensor | None = None) -> None:
        """Start over from ``pose`` (26,), or from the next frame's finger detection when None."""
        if pose is not None:
            pose = torch.as_tensor(pose, dtype=torch.float32).reshape(-1)
            if pose.shape != (26,) or not torch.isfinite(pose).all():
                raise ValueError("reset pose must be 26 finite numbers")
            pose = self.model.clamp(pose)
        self.pose = pose
        self.previous = None
        self.lost = pose is None
        self.frames = 0

    def _keep(self, status: str, timings: dict, obs=None, fingers=()) -> FrameResult:
        pose = self.pose if self.pose is not None else torch.full((26,), float("nan"))
        joints = self.model.joints(pose[None])[0] if self.pose is not None else torch.full((21, 3), float("nan"))
        return FrameResult(pose, joints, float("nan"), {}, status, timings, list(fingers), obs)

    def step(self, depth, camera: Camera | None = None) -> FrameResult:
        """Track one frame. depth: (H, W) mm (numpy or torch). Returns a FrameResult.  A "scale: auto"
        tracker that has not been calibrated estimates the scale from this frame first.

        The result's pose: "tracking" / "reinitialized": the new pose (finite), which the tracker keeps;
        "lost": the rejected fit (finite), the tracker keeps its last pose; "empty" (no hand, or an array
        that is no depth image: wrong shape, bool, complex): the last pose itself (NaN when there is none).
        TypeError when ``depth`` is not a numpy array or torch tensor at all, or ``camera`` not a Camera:
        a caller's mistake, not a frame without a hand."""
        _check_frame(depth, camera)
        if self.scale_pending:
            self._calibrate_or_wait([depth], camera)
        runtime.tick()  # adapts the thread count to the load, when the process asked for it (runtime.configure)
        if not self._warm:
            self._warm_up(depth, camera)
        return self._optimize(self._prepare(depth, camera, self.pose, self.lost, self._next_generator()))

    def _warm_up(self, depth, camera) -> None:
        """Before the first frame of a process whose thread count adapts to the load: the compiled optimizer
        for every thread count it may run at (a compile, or a load from inductor's disk cache, each), on
        this frame, the tracker's state put back after, so that no later frame compiles."""
        self._warm = True
        counts = [n for n in runtime.thread_counts() if n != torch.get_num_threads()]
        if not counts or self.config.baseline is not None:
            return
        state, threads = self.state(), torch.get_num_threads()
        try:
            for n in counts:
                torch.set_num_threads(n)
                self._optimize(self._prepare(depth, camera, self.pose, self.lost, self._next_generator()))
        finally:
            torch.set_num_threads(threads)
            self.restore(state)

    def _next_generator(self) -> torch.Generator:
        """The next frame's random generator (counted into ``frames``)."""
        g = torch.Generator().manual_seed(frame_seed(self.config.seed, self.frames))
        self.frames += 1
        return g

    def track(self, frames, camera: Camera | None = None, pipelined: bool = False):
        """Track an iterable of depth frames; yields one FrameResult per frame, in order.

        pipelined: prepare frame t+1 (preprocessing, finger detection, initialization) on the calling
        thread while frame t's optimizer runs on a worker thread (the compiled optimizer releases the
        GIL), with torch on one intra-op thread so the two stages share the two cores without
        oversubscribing them.  Two things differ from ``step``: frame t+1's forearm cut comes from the
        pose of frame t-1 (the latest known when it is prepared), so the poses are as good but not
        identical (each frame draws from its own generator, as in ``step``).  torch.compile guards on
        the thread count, so the first pipelined frame after sequential ones compiles the optimizer
        again (once per configuration).  ``benchmarks/bench_tracker.py`` times both.
        """
        if self.scale_pending:  # the first frames calibrate the scale, then all are tracked from the first
            frames = iter(frames)
            head = list(itertools.islice(frames, self.config.scale_estimate.frames))
            self._calibrate_or_wait(head, camera)
            frames = itertools.chain(head, frames)
        if not pipelined:
            for depth in frames:
                yield self.step(depth, camera)
            return
        from concurrent.futures import ThreadPoolExecutor

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with ThreadPoolExecutor(1) as pool:
                running = None
                pose, lost = self.pose, self.lost
                for depth in frames:
                    _check_frame(depth, camera)
                    prep = self._prepare(depth, camera, pose, lost, self._next_generator())
                    if running is not None:
                        yield running.result()
                    pose, lost = self.pose, self.lost  # after frame t-1: what frame t+1 is prepared with
                    running = pool.submit(self._optimize, prep)
                if running is not None:
                    yield running.result()
        finally:
            torch.set_num_threads(threads)

    def _calibrate_or_wait(self, frames, camera) -> None:
        """``calibrate_scale``, except that frames with no hand leave the tracker waiting (still at the
        initial scale, still pending) instead of raising: ``step`` must not raise on an empty frame."""
        try:
            self.calibrate_scale(frames, camera)
        except NoHandForScale:
            pass

    def _prepare(self, depth, camera, pose, lost: bool, generator: torch.Generator) -> "_Prepared":
        """Everything before the optimizer: observation (cut from ``pose``), fingers and their seeds."""
        cfg = self.config
        camera = camera or self.camera
        t0 = time.perf_counter()
        timings = {}
        # the forearm side of the last pose's wrist
        cut = None if pose is None or cfg.wrist_cut_mm is None else wrist_cut_plane(self.model, pose, cfg.wrist_cut_mm)
        try:
            obs = observe(depth, camera, cfg.observation, generator, cut)
        except DepthInputError as e:
            obs = Observation.empty_frame(camera, f"unusable frame: {e}")
        t1 = time.perf_counter()
        timings["preprocess"] = (t1 - t0) * 1e3
        if obs.empty:
            return _Prepared(obs, [], None, timings, t0, generator)
        fingers, seeds = [], None
        if cfg.finger_init or pose is None:
            fingers = detect_fingers(obs, cfg.fingers)
        t2 = time.perf_counter()
        timings["detect"] = (t2 - t1) * 1e3
        trusted = sum(f.confidence >= cfg.trust_min_confidence for f in fingers) >= cfg.trust_min_fingers
        if len(fingers) > 0 and (trusted or pose is None or lost):
            # a hand has five fingers: keep the five most confident detections
            best5 = sorted(fingers, key=lambda f: -f.confidence)[:5]
            hyp = init_hypotheses(self.model, obs, best5, cfg.init, palm_points=getattr(fingers, "palm_points", None),
                                  last=pose if cfg.init_from_last else None)
            if hyp is not None:
                seeds = hyp.thetas[: cfg.max_init_hypotheses]
        timings["init"] = (time.perf_counter() - t2) * 1e3
        return _Prepared(obs, fingers, seeds, timings, t0, generator)

    def _optimize(self, prep: "_Prepared") -> FrameResult:
        """The optimizer on a prepared frame, from the tracker's current pose; updates the tracker."""
        cfg = self.config
        obs, fingers, seeds, timings = prep.obs, prep.fingers, prep.seeds, dict(prep.timings)
        t3 = time.perf_counter()
        if obs.empty:
            self.lost = True
            self.previous = None
            return self._keep("empty", timings, obs)
        start = self.pose
        if start is None:
            if seeds is None:
                timings["total"] = (time.perf_counter() - prep.t0) * 1e3
                return self._keep("lost", timings, obs, fingers)
            start = seeds[0]
        # a lost tracker leans on detection: half the particles from it instead of a quarter
        fraction = cfg.init_fraction if not self.lost else max(cfg.init_fraction, 0.5)
        use_seeds = seeds if (cfg.finger_init or self.pose is None) else None
        n = self.optimizer.config.num_particles
        centre = start
        if cfg.motion_prediction > 0 and self.previous is not None and self.pose is not None and not self.lost:
            centre = self.model.clamp(start + cfg.motion_prediction * (start - self.previous))
        particles = init_particles(self.model, centre, n, prep.generator, seeds=use_seeds, seed_fraction=fraction)
        if centre is not start and n > 1:
            particles[1] = start  # the last pose stays a candidate: prediction can only add
        ot = ObservationTensors.from_observation(obs)
        res = self.optimizer(ot, particles, prep.generator)
        t4 = time.perf_counter()
        timings["optimize"] = (t4 - t3) * 1e3

        pose = res.best
        with torch.no_grad():
            terms, joints = self._score(ot, pose)
        rms = _point_rms(terms, cfg.cost.point_weight, ot.sampled.shape[0])
        status = "tracking"
        if rms > cfg.lost_point_rms_mm:
            status = "lost"
        elif self.lost or self.pose is None:
            status = "reinitialized"
        self.lost = status == "lost"
        if self.lost:
            self.previous = None
        if not self.lost or self.pose is None:
            self.previous = self.pose
            self.pose = pose
        timings["rest"] = (time.perf_counter() - t4) * 1e3
        timings["total"] = (time.perf_counter() - prep.t0) * 1e3
        return FrameResult(pose, joints, terms["total"], terms, status, timings, list(fingers), obs)

    def _score(self, ot: ObservationTensors, pose: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """The cost terms (dict of floats) and joints (21, 3) of ``pose`` (26,): one (compiled) call of
        the ICP-PSO optimizer's evaluation; the FORTH baseline scores with the cost and FK in eager."""
        if isinstance(self.optimizer, Optimizer):
            t, joints = self.optimizer.evaluate(ot, pose[None])
            point, silhouette, collision = (float(v) for v in t[0])
            return ({"total": point + silhouette + collision, "point": point, "silhouette": silhouette,
                     "collision": collision}, joints[0])
        from .cost import Cost

        t = Cost(self.model, ot, self.config.cost)(pose[None])
        return ({k: float(getattr(t, k)[0]) for k in ("total", "point", "silhouette", "collision")},
                self.model.joints(pose[None])[0])


def _point_rms(terms: dict, point_weight: float, num_points: int) -> float:
    """The RMS point residual (mm) over the ``num_points`` sampled points, from the cost's weighted point term."""
    return math.sqrt(terms["point"] / max(point_weight, 1e-12) / num_points)


def estimate_scale(config: TrackerConfig, frames, camera: Camera | None = None, scale_config: ScaleConfig | None = None,
                   progress=None, model: HandModel | None = None) -> ScaleEstimate:
    """The hand scale of a sequence from its first frames (``optim/scale.py``): each round tracks them from
    no pose at the last estimate (eagerly: no optimizer is compiled for a scale that is only a guess) and
    profiles the scale around it on the round's grid.

    frames: depth maps (H, W) mm, the first ``scale_config.frames`` are used.  progress(round, scale) after
    each round.  model: the hand model to scale (default: the config's).  Raises NoHandForScale (a
    ValueError) when no frame yields a pose (no hand in view)."""
    cfg = scale_config or config.scale_estimate
    frames = list(frames)[: cfg.frames]
    if not frames or not cfg.grids or cfg.steps_per_frame < 1:
        raise ValueError("the scale estimate needs at least one frame, one grid and one step per frame")
    scale = min(max(float(cfg.initial), cfg.bounds[0]), cfg.bounds[1])
    history, used_all, rms_all, profiles = [], [], [], []
    base = replace(config, optim=replace(config.optim, compile=False))
    for rnd, (half, points) in enumerate(cfg.grids):
        tracker = Tracker(replace(base, scale=scale), model.with_scale(scale) if model is not None else None)
        results = []
        for depth in frames:
            for _ in range(cfg.steps_per_frame):
                r = tracker.step(depth, camera)
            ok = r.status in ("tracking", "reinitialized") and r.observation is not None and not r.observation.empty
            results.append(r if ok else None)
        rms = [_point_rms(r.terms, base.cost.point_weight, r.observation.sampled.shape[0])
               if r is not None else float("nan") for r in results]
        finite = [x for x in rms if math.isfinite(x)]
        if not finite:
            raise NoHandForScale("no hand found in the first frames: the scale cannot be estimated")
        # the fits to trust: near the best frame's residual and, where any frame is, within max_rms_mm
        best = min(finite)
        limit = cfg.keep_rms_ratio * best if best > cfg.max_rms_mm else min(cfg.keep_rms_ratio * best, cfg.max_rms_mm)
        used = [i for i, x in enumerate(rms) if math.isfinite(x) and x <= limit]
        scale, cands, iou = profile_scale(tracker.model, [(results[i].observation, results[i].pose) for i in used],
                                          scale, base.cost, half, points, cfg.lm_iters, cfg.bounds)
        history.append(scale)
        used_all.append(used)
        rms_all.append(rms)
        profiles.append((cands.tolist(), iou.tolist()))
        if progress is not None:
            progress(rnd, scale)
    return ScaleEstimate(scale, history, used_all, rms_all, profiles)
