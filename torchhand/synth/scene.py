"""Synthetic depth frames: the skinned LibHand mesh, a wristband gap, a forearm, a background, sensor noise.

``render_frame(theta, scale, camera=None, config=SceneConfig(), seed=None) -> depth (H, W) float32 mm``
(0 = no depth).  The scene, in the hand's palm frame at scale 1 (y runs from the fingers to the wrist;
every length below is multiplied by the global scale):

- the hand: LibHand mesh posed by ``LibHandMesh.pose`` (its forearm stub is cut at the band's far edge);
- a black wristband: the sensor returns nothing from hand or arm surfaces with palm-frame
  ``band_start <= y <= band_start + band_width`` (the paper's users wear one; it makes the gap that
  segments the hand from the arm);
- the forearm: a tapered elliptic tube continuing from the wrist away from the fingers (+y), starting under
  the band with the cross-section of the mesh there and widening by ``forearm_taper`` over
  ``forearm_length``; it moves rigidly with the palm (there is no wrist DOF);
- an optional background plane, fronto-parallel at ``background_depth`` mm (optionally tilted);
- optional props (``props.py``): a body (torso and head) behind the hand, a table below it, an object
  nearer to the camera than the hand elsewhere in the image, placed at random from the seed;
- an optional hand shape (``shape.py``): bone lengths and thickness that are not the model's;
- sensor noise (``noise.py``), each effect switchable, seeded.

``SceneConfig.camera(...)`` is the preset that looks like a real sensor: no wristband (the forearm joins
the hand with no gap and runs on, ``forearm_extension`` mm past the elbow, to the image border or into the
body), the body behind the hand, a 640x480 camera and that camera's noise model.  The random draws (props
first, then noise) all come from the one generator built from ``seed``, so a seed reproduces a frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..model.hand import euler_xyz_to_matrix
from .mesh import LibHandMesh
from .noise import NoiseConfig, apply_noise, make_rng
from .props import (BodyConfig, ObjectConfig, TableConfig, all_rays, place_body, place_object, place_table,
                    render_body, render_table)
from .render import intrinsics, pixel_rays, rasterize
from .shape import HandShape

# label values; 0 = no depth (nothing there, lost under the band, or dropped by the sensor noise)
HAND, FOREARM, BACKGROUND, BODY, TABLE, OBJECT = 1, 2, 3, 4, 5, 6
LABEL_NAMES = {0: "none", HAND: "hand", FOREARM: "forearm", BACKGROUND: "background", BODY: "body",
               TABLE: "table", OBJECT: "object"}


@dataclass
class SceneConfig:
    """Scene switches; lengths in mm at scale 1 (palm frame), ``background_depth``/``max_range`` in camera mm.

    The hand mesh ends at palm-frame y = ``band_start + band_width`` (the band's far edge; without a band
    set ``band_width = 0`` so that the hand ends at ``band_start``).  The forearm tube starts
    ``forearm_overlap`` mm before ``band_start`` (inside the mesh, so no pixel gap opens between them),
    widens by ``forearm_taper`` over ``forearm_length`` (wrist to elbow) and continues straight for
    ``forearm_extension`` mm (the rest of the arm).  ``camera_name``: a ``Camera.parse`` name used when
    ``render_scene`` gets no camera.  ``max_range``: depth beyond it is not returned (0), as a sensor's
    range limit does.  ``shape``: a :class:`HandShape` (bone lengths, thickness) for the rendered hand;
    its ground-truth joints are ``shaped_model(model, shape).joints(theta)``."""

    forearm: bool = True
    wristband: bool = True
    band_start: float = 5.0
    band_width: float = 25.0
    forearm_length: float = 150.0
    forearm_taper: float = 1.25
    forearm_overlap: float = 0.0
    forearm_extension: float = 0.0
    background: bool = False
    background_depth: float = 700.0
    background_normal: tuple[float, float, float] = (0.0, 0.0, -1.0)
    body: BodyConfig = field(default_factory=BodyConfig)
    table: TableConfig = field(default_factory=TableConfig)
    near_object: ObjectConfig = field(default_factory=ObjectConfig)
    max_range: float | None = None
    camera_name: str | None = None
    shape: HandShape | None = None
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    @classmethod
    def clean(cls, **kw) -> "SceneConfig":
        """The same scene with every noise effect off."""
        return cls(noise=NoiseConfig(enabled=False), **kw)

    @classmethod
    def camera(cls, camera: str = "sr305", body: bool = True, table: bool = False, near_object: bool = False,
               noise: str | NoiseConfig | None = "structured-light", shape_seed=None,
               max_range: float | None = 1500.0, **kw) -> "SceneConfig":
        """A scene that looks like a real depth sensor: no wristband, the forearm joined to the hand and
        running 1.55 m (at scale 1) to the image border, into the body or out of range, the body 100-400 mm behind the
        hand, optional table and near object, a 640x480 camera (``camera``: 'sr305', 'primesense', or
        any ``Camera.parse`` name) and a noise model (``noise``: a ``NoiseConfig.preset`` name, where
        'structured-light' is the camera's own, 'none' / None, or a NoiseConfig).  ``shape_seed``: None
        (the model's hand) or a seed for ``HandShape.sample`` (bones +-10 %, thickness +-15 %).
        ``max_range``: the SR305 recordings' 1.5 m.  Other keywords override SceneConfig fields."""
        if isinstance(noise, NoiseConfig):
            nc = noise
        elif noise in (None, "none", "off"):
            nc = NoiseConfig(enabled=False)
        else:
            nc = NoiseConfig.preset(noise, camera if isinstance(camera, str) else None)
        base = dict(wristband=False, band_width=0.0, forearm_length=250.0, forearm_taper=1.35,
                    forearm_overlap=4.0, forearm_extension=1300.0, body=BodyConfig(enabled=body),
                    table=TableConfig(enabled=table), near_object=ObjectConfig(enabled=near_object),
                    max_range=max_range, camera_name=camera, noise=nc,
                    shape=None if shape_seed is None else HandShape.sample(shape_seed))
        base.update(kw)
        return cls(**base)


@dataclass
class Frame:
    """depth (H, W) float32 mm with noise; clean: before noise; labels (H, W) uint8 of what each pixel
    of ``depth`` shows (``LABEL_NAMES``; 0 where ``depth`` is 0: nothing, under the band, beyond the
    range or dropped by the noise; a flying pixel keeps the label of the surface it belongs to);
    face: (H, W) visible mesh face of the hand (-1 elsewhere); props: the random placements drawn
    ("body", "table", "object": see ``props.py``)."""

    depth: np.ndarray
    clean: np.ndarray
    labels: np.ndarray
    face: np.ndarray
    props: dict = field(default_factory=dict)

    @property
    def hand_mask(self) -> np.ndarray:
        """(H, W) bool: the pixels where the hand mesh is the visible surface and the sensor returned depth."""
        return self.labels == HAND


def _section(points: np.ndarray, y: float, half: float = 2.0):
    """Centre (x, z) and half-extents of the mesh's cross-section around palm-frame height y."""
    sl = points[np.abs(points[:, 1] - y) < half]
    lo, hi = sl[:, [0, 2]].min(0), sl[:, [0, 2]].max(0)
    return (lo + hi) / 2, (hi - lo) / 2


def forearm_tube(mesh: LibHandMesh, cfg: SceneConfig, segments: int = 48, rings: int = 12, shape=None):
    """Vertices (K, 3) in the unit-hand palm frame and outward faces (M, 3) of the forearm tube (closed at
    its far end).  It starts ``forearm_overlap`` mm before the band's near edge with the stub's
    cross-section there; past ``forearm_length`` it runs straight on for ``forearm_extension`` mm in
    rings 20 mm apart (short triangles, so that the z-buffer's near-plane cut of an arm reaching toward
    the camera removes little)."""
    rest = mesh.shaped_rest_vertices(shape)[mesh.stub]
    y0 = cfg.band_start - cfg.forearm_overlap
    span = cfg.band_width if cfg.band_width > 0 else 25.0  # how much of the stub gives its direction
    top = min(y0 + span, rest[:, 1].max() - 2.0)
    c0, r0 = _section(rest, y0)
    c1, _ = _section(rest, top)
    slope = (c1 - c0) / max(top - y0, 1e-6)  # follow the stub's direction
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ys = y0 + np.linspace(0, cfg.forearm_length, rings)
    if cfg.forearm_extension > 0:
        n_ext = int(np.ceil(cfg.forearm_extension / 20.0))
        ys = np.concatenate([ys, y0 + cfg.forearm_length + np.linspace(0, cfg.forearm_extension, n_ext + 1)[1:]])
        rings = len(ys)
    along = ys - y0 if cfg.forearm_extension <= 0 else np.minimum(ys - y0, cfg.forearm_length)  # taper's length
    verts = []
    for y, a in zip(ys, along):
        f = 1 + (cfg.forearm_taper - 1) * a / cfg.forearm_length
        c = c0 + slope * (y - y0)
        verts.append(np.stack([c[0] + f * r0[0] * np.cos(phi), np.full_like(phi, y), c[1] + f * r0[1] * np.sin(phi)], 1))
    c_end = c0 + slope * (cfg.forearm_length + max(cfg.forearm_extension, 0.0))
    verts = np.concatenate(verts + [np.array([[c_end[0], ys[-1], c_end[1]]])])
    faces = []
    for r in range(rings - 1):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, c, b), (b, c, d)]
    centre = len(verts) - 1
    last = (rings - 1) * segments
    faces += [(last + s, centre, last + (s + 1) % segments) for s in range(segments)]
    faces = np.array(faces, dtype=np.int64)
    # orient outward: the normal of the first face must point away from the axis
    p = verts[faces[0]]
    n = np.cross(p[1] - p[0], p[2] - p[0])
    if n @ (p[0] - np.array([c0[0], p[0][1], c0[1]])) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def _scene_geometry(mesh: LibHandMesh, cfg: SceneConfig, shape=None):
    """Hand faces cut at the band's far edge, forearm vertices (palm frame) and faces, the hand faces'
    vertex indices; cached on the mesh.
    The cut is made on the plain bind pose (the same faces whatever the shape); the tube takes the shaped
    wrist's cross-section."""
    key = (cfg.band_start, cfg.band_width, cfg.forearm, cfg.forearm_length, cfg.forearm_taper, cfg.forearm_overlap,
           cfg.forearm_extension, shape)
    cache = mesh.__dict__.setdefault("_scene_cache", {})
    if key not in cache:
        far = mesh.rest_vertices[:, 1] > cfg.band_start + cfg.band_width
        hand_faces = mesh.faces[~far[mesh.faces].any(1)]
        if cfg.forearm:
            fv, ff = forearm_tube(mesh, cfg, shape=shape)
        else:
            fv, ff = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
        cache[key] = (hand_faces, fv, ff, np.unique(hand_faces))
    return cache[key]


def _palm_transform(theta: torch.Tensor):
    """Rotation (3, 3) and translation (3,) of the palm frame, numpy float64."""
    return euler_xyz_to_matrix(theta[None, 3:6].double())[0].numpy(), theta[:3].double().numpy()


def render_scene(theta, scale: float | None = None, camera=None, config: SceneConfig | None = None, seed=None,
                 mesh: LibHandMesh | None = None) -> Frame:
    """Render one frame; see the module docstring.  theta (26,) mm/rad (numpy or torch).

    ``camera``: None (``config.camera_name``, else MSRA 320x240), a ``Camera.parse`` name, a dict or any
    object with fx, fy, cx, cy, width, height.  ``seed``: int, numpy or torch Generator (None: fresh)."""
    cfg = config or SceneConfig()
    mesh = mesh or LibHandMesh.load()
    s = mesh.model.scale if scale is None else float(scale)
    if camera is None and cfg.camera_name is not None:
        camera = cfg.camera_name
    if isinstance(camera, str):
        from ..sensing.camera import Camera

        camera = Camera.parse(camera)
    cam = intrinsics(camera)
    rng = make_rng(seed)
    theta = torch.as_tensor(np.asarray(theta, dtype=np.float64) if not torch.is_tensor(theta) else theta).reshape(-1)
    shape = cfg.shape if not isinstance(cfg.shape, dict) else HandShape(**cfg.shape)
    hand_faces, fv, ff, hand_idx = _scene_geometry(mesh, cfg, shape)
    V = mesh.pose(theta.float(), s, shape=shape).double().numpy()
    Rg, t = _palm_transform(theta)
    hand_v = V[hand_idx]
    parts = [(hand_faces, HAND)]
    if len(fv):
        parts.append((ff + len(V), FOREARM))
        V = np.concatenate([V, t + s * fv @ Rg.T])
    props = {}
    if cfg.near_object.enabled:
        ob = place_object(cfg.near_object, hand_v, cam, rng)
        props["object"] = ob
        if ob is not None:
            parts.append((ob.faces + len(V), OBJECT))
            V = np.concatenate([V, ob.vertices])
    faces = np.concatenate([f for f, _ in parts]) if len(parts) > 1 else hand_faces
    depth, face = rasterize(V, faces, cam)
    depth = depth.astype(np.float64)
    if [lab for _, lab in parts] in ([HAND], [HAND, FOREARM]):
        labels = np.where(face >= 0, np.where(face < len(hand_faces), HAND, FOREARM), 0).astype(np.uint8)
    else:
        bounds = np.cumsum([len(f) for f, _ in parts])
        part_label = np.array([lab for _, lab in parts] + [0], dtype=np.uint8)
        labels = np.where(face >= 0, part_label[np.searchsorted(bounds, face, side="right")], 0).astype(np.uint8)
    if cfg.wristband:
        ys = np.flatnonzero(depth.ravel() > 0)
        vv, uu = np.divmod(ys, cam.width)
        X = pixel_rays(cam, uu, vv) * depth.ravel()[ys, None]
        y = ((X - t) @ Rg)[:, 1] / s  # palm-frame y at scale 1
        band = (y >= cfg.band_start) & (y <= cfg.band_start + cfg.band_width)
        depth.ravel()[ys[band]] = 0.0
        labels.ravel()[ys[band]] = 0
        face.ravel()[ys[band]] = -1
        occluded = np.zeros(depth.size, dtype=bool)
        occluded[ys[band]] = True
        occluded = occluded.reshape(depth.shape)
    else:
        occluded = np.zeros(depth.shape, dtype=bool)
    if cfg.body.enabled or cfg.table.enabled:
        rays = all_rays(cam)
        analytic = []
        if cfg.body.enabled:
            pl = place_body(cfg.body, hand_v, rng)
            props["body"] = pl
            analytic.append((render_body(cfg.body, pl, rays), BODY))
        if cfg.table.enabled:
            pl = place_table(cfg.table, hand_v, rng)
            props["table"] = pl
            analytic.append((render_table(pl, rays), TABLE))
        for d, lab in analytic:  # composite by depth: the nearer surface wins
            d = d.reshape(depth.shape)
            win = np.isfinite(d) & ((depth == 0) | (d < depth)) & ~occluded
            depth[win] = d[win]
            labels[win] = lab
            face[win] = -1
    if cfg.background:
        vv, uu = np.mgrid[0:cam.height, 0:cam.width]
        r = pixel_rays(cam, uu, vv)
        n = np.asarray(cfg.background_normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        with np.errstate(divide="ignore", invalid="ignore"):
            dz = (n @ np.array([0.0, 0.0, cfg.background_depth])) / (r @ n)
        ok = np.isfinite(dz) & (dz > 0) & (labels == 0) & ~occluded
        depth[ok] = dz[ok]
        labels[ok] = BACKGROUND
    if cfg.max_range is not None:
        far = depth > cfg.max_range
        depth[far] = 0.0
        labels[far] = 0
    clean = depth.astype(np.float32)
    noisy = apply_noise(clean, cfg.noise, rng)
    labels[noisy == 0] = 0  # what the sensor lost has no label: labels == HAND is the visible hand
    hand_face = np.where(labels == HAND, face, -1)
    return Frame(depth=noisy, clean=clean, labels=labels, face=hand_face, props=props)


def render_frame(theta, scale: float | None = None, camera=None, config: SceneConfig | None = None, seed=None,
                 mesh: LibHandMesh | None = None) -> np.ndarray:
    """(H, W) float32 depth in mm, 0 = no depth.  ``camera``: None (MSRA 320x240, f = 241.42), a dict or any
    object with fx, fy, cx, cy, width, height.  ``seed``: int, numpy or torch Generator (None: fresh)."""
    return render_scene(theta, scale, camera, config, seed, mesh).depth

