"""What a real depth camera sees around the hand: a body behind it, a table below it, an object in front.

Each prop is a dataclass (loadable from YAML through ``torchhand.config.from_dict``) with a ``place``
step that draws its random placement from an explicit numpy Generator, relative to the posed hand, and a
renderer.  The body and the table are cast analytically per pixel (exact depth, no facets); the object is a
small triangle mesh that goes through the same z-buffer as the hand, so it occludes correctly.

Camera frame (OpenCV: x right, y down, z forward), mm.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .render import Intrinsics, pixel_rays


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = (float(v) for v in lo_hi)
    if hi < lo:
        raise ValueError(f"range must be (low, high), got {lo_hi!r}")
    return lo if hi == lo else float(rng.uniform(lo, hi))


# ----------------------------------------------------------------------------------------------- body


@dataclass
class BodyConfig:
    """A torso and a head behind the hand.

    The torso is an upright elliptic cylinder (``torso_width`` x ``torso_depth`` mm across) running down
    out of the image, closed at the top by half an ellipsoid ``shoulder_cap`` mm high (rounded shoulders);
    the head an ellipsoid (``head_radii``) above it.  The torso's front surface, on the view ray through
    the hand's centroid, lies ``gap`` mm behind the hand's farthest vertex; that ray meets the torso
    ``offset_x`` mm beside its axis and ``shoulder_drop`` mm below the shoulder line (the hand held in
    front of the chest).  Sizes of an adult: ~400 mm across the shoulders, ~240 mm deep; head
    ~150 x 210 x 190 mm.  Each range is drawn uniformly.
    """

    enabled: bool = False
    gap: tuple[float, float] = (100.0, 400.0)
    torso_width: float = 400.0
    torso_depth: float = 240.0
    shoulder_cap: float = 110.0
    offset_x: tuple[float, float] = (-120.0, 120.0)
    shoulder_drop: tuple[float, float] = (40.0, 300.0)
    head: bool = True
    head_radii: tuple[float, float, float] = (75.0, 105.0, 95.0)


@dataclass
class BodyPlacement:
    torso_centre: np.ndarray  # (3,): the torso's axis at the shoulder line (x, y_shoulder, z)
    head_centre: np.ndarray | None
    gap: float  # mm, body surface behind the hand's farthest vertex along the centroid ray
    ray: np.ndarray  # (3,) the centroid's ray (z = 1)


def ray_ellipsoid(rays: np.ndarray, centre, radii) -> np.ndarray:
    """Depth (z) of the first intersection of rays from the origin (P, 3), z = 1, with an axis-aligned
    ellipsoid; inf where they miss or the ellipsoid is behind the camera."""
    a = np.asarray(radii, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64) / a
    # column arrays: numpy reductions over a length-3 axis are several times slower
    r0, r1, r2 = rays[:, 0] / a[0], rays[:, 1] / a[1], rays[:, 2] / a[2]
    A = r0 * r0 + r1 * r1 + r2 * r2
    B = -2.0 * (r0 * c[0] + r1 * c[1] + r2 * c[2])
    C = c @ c - 1.0
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore"):
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t = (-B - sq) / (2 * A)
        t = np.where(t > 0, t, (-B + sq) / (2 * A))  # camera inside the ellipsoid: the far side
    return np.where(np.isfinite(t) & (t > 0), t, np.inf)


def ray_torso(rays: np.ndarray, top, width: float, depth: float, cap: float) -> np.ndarray:
    """Depth of the first hit of rays (P, 3), z = 1, on the torso: the elliptic cylinder about the vertical
    axis through ``top`` = (x, y_shoulder, z) below the shoulder line (y >= y_shoulder, camera y down)
    and the half ellipsoid above it; inf where they miss."""
    cx, ys, cz = (float(v) for v in top)
    rx, rz = width / 2, depth / 2
    # cylinder: ((t rx_ - cx) / rx)^2 + ((t - cz) / rz)^2 = 1 for rays with z = 1
    ax, az = rays[:, 0] / rx, rays[:, 2] / rz
    A = ax * ax + az * az
    B = -2.0 * (ax * cx / rx + az * cz / rz)
    C = (cx / rx) ** 2 + (cz / rz) ** 2 - 1.0
    disc = B * B - 4 * A * C
    t2 = ray_ellipsoid(rays, (cx, ys, cz), (rx, cap, rz))
    with np.errstate(invalid="ignore"):  # inf * 0 on misses: masked by isfinite
        t = (-B - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2 * A)
        cyl = np.where(np.isfinite(t) & (t > 0) & (t * rays[:, 1] >= ys), t, np.inf)
        dome = np.where(np.isfinite(t2) & (t2 * rays[:, 1] <= ys), t2, np.inf)
    return np.minimum(cyl, dome)


def place_body(cfg: BodyConfig, hand_vertices: np.ndarray, rng: np.random.Generator) -> BodyPlacement:
    """hand_vertices (V, 3) camera frame -> the torso and head placement."""
    cen = hand_vertices.mean(0)
    ray = cen / cen[2]
    gap = _uniform(rng, cfg.gap)
    z_body = hand_vertices[:, 2].max() + gap
    rx, rz = cfg.torso_width / 2, cfg.torso_depth / 2
    ox = _uniform(rng, cfg.offset_x)
    if abs(ox) >= 0.9 * rx:
        raise ValueError(f"body offset_x {cfg.offset_x} reaches beyond the torso's half width {rx}")
    p = ray * z_body
    top = np.array([p[0] - ox, p[1] - _uniform(rng, cfg.shoulder_drop), p[2] + rz * np.sqrt(1 - (ox / rx) ** 2)])
    # the oblique ray may meet the torso a little before p: slide the torso along the ray (which moves the
    # hit point by the same amount in z, since the ray has z = 1) until it meets it exactly at z_body
    for _ in range(4):
        hit = ray_torso(ray[None], top, cfg.torso_width, cfg.torso_depth, cfg.shoulder_cap)[0]
        if not np.isfinite(hit):
            break
        top = top + (z_body - hit) * ray
    head = None
    if cfg.head:
        hr = np.asarray(cfg.head_radii, dtype=np.float64)
        head = top + np.array([0.0, -(0.6 * cfg.shoulder_cap + 0.9 * hr[1]), 0.0])
    return BodyPlacement(top, head, gap, ray)


def render_body(cfg: BodyConfig, pl: BodyPlacement, rays: np.ndarray) -> np.ndarray:
    """rays (P, 3) -> depth (P,) of the body, inf where it is not seen."""
    d = ray_torso(rays, pl.torso_centre, cfg.torso_width, cfg.torso_depth, cfg.shoulder_cap)
    if pl.head_centre is not None:
        d = np.minimum(d, ray_ellipsoid(rays, pl.head_centre, cfg.head_radii))
    return d


# ---------------------------------------------------------------------------------------------- table


@dataclass
class TableConfig:
    """A horizontal table top (a plane of constant camera y) below the hand: ``drop`` mm below the hand's
    lowest vertex, its front edge ``front`` mm from the hand's centroid depth (negative: nearer the
    camera), ``depth`` mm deep and ``width`` mm wide, centred under the hand in x."""

    enabled: bool = False
    drop: tuple[float, float] = (80.0, 250.0)
    front: tuple[float, float] = (-200.0, 0.0)
    depth: tuple[float, float] = (600.0, 900.0)
    width: tuple[float, float] = (800.0, 1400.0)


@dataclass
class TablePlacement:
    y: float
    z_front: float
    z_back: float
    x_centre: float
    half_width: float


def place_table(cfg: TableConfig, hand_vertices: np.ndarray, rng: np.random.Generator) -> TablePlacement:
    cen = hand_vertices.mean(0)
    y = hand_vertices[:, 1].max() + _uniform(rng, cfg.drop)
    z0 = cen[2] + _uniform(rng, cfg.front)
    return TablePlacement(y, z0, z0 + _uniform(rng, cfg.depth), float(cen[0]), _uniform(rng, cfg.width) / 2)


def render_table(pl: TablePlacement, rays: np.ndarray) -> np.ndarray:
    """rays (P, 3) -> depth (P,) of the table top, inf where it is not seen."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = pl.y / rays[:, 1]
    x = t * rays[:, 0]
    ok = (rays[:, 1] > 0) & (t >= pl.z_front) & (t <= pl.z_back) & (np.abs(x - pl.x_centre) <= pl.half_width)
    return np.where(ok, t, np.inf)


# --------------------------------------------------------------------------------------------- object


@dataclass
class ObjectConfig:
    """One object nearer to the camera than the hand, elsewhere in the image (not overlapping the hand's
    bounding box plus ``margin`` pixels): a box, an upright cylinder (a mug, a bottle) or a sphere (a ball).

    ``nearer``: how much nearer than the hand's nearest vertex its farthest point is (mm); the real SR305
    sequence 231615 shows an object 20-85 mm nearer than the hand.  ``size``: its extent (box edges,
    cylinder diameter and height, sphere diameter), each uniform in the range, mm."""

    enabled: bool = False
    kind: str = "random"  # "box", "cylinder", "sphere" or "random"
    nearer: tuple[float, float] = (20.0, 100.0)
    size: tuple[float, float] = (50.0, 120.0)
    margin: int = 8


OBJECT_KINDS = ("box", "cylinder", "sphere")


def _box(h: np.ndarray):
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * h
    q = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return s, np.array([f for a, b, c, d in q for f in ((a, b, c), (a, c, d))], dtype=np.int64)


def _cylinder(r: float, half_h: float, n: int = 32):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([r * np.cos(phi), np.zeros(n), r * np.sin(phi)], 1)
    V = np.concatenate([ring + [0, -half_h, 0], ring + [0, half_h, 0], [[0, -half_h, 0], [0, half_h, 0]]])
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [(i, j, n + i), (j, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    return V, np.array(F, dtype=np.int64)


def _sphere(r: float, n: int = 24):
    th, ph = np.meshgrid(np.linspace(0, np.pi, n + 1), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    V = r * np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], -1).reshape(-1, 3)
    m = 2 * n
    F = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = i * m + j, i * m + (j + 1) % m, (i + 1) * m + j, (i + 1) * m + (j + 1) % m
            F += [(a, b, c), (b, d, c)]
    return V, np.array(F, dtype=np.int64)


@dataclass
class ObjectPlacement:
    kind: str
    vertices: np.ndarray  # (K, 3) camera frame
    faces: np.ndarray  # (M, 3)
    z_far: float  # farthest point's depth


def place_object(cfg: ObjectConfig, hand_vertices: np.ndarray, cam: Intrinsics,
                 rng: np.random.Generator) -> ObjectPlacement | None:
    """An object mesh nearer than the hand, its projection clear of the hand's box; None when no place
    in the image is free (the hand fills it) after 200 draws."""
    kind = cfg.kind if cfg.kind != "random" else OBJECT_KINDS[int(rng.integers(len(OBJECT_KINDS)))]
    if kind not in OBJECT_KINDS:
        raise ValueError(f"object kind must be one of {OBJECT_KINDS} or 'random', got {cfg.kind!r}")
    if kind == "box":
        V, F = _box(np.array([_uniform(rng, cfg.size) for _ in range(3)]) / 2)
        a = _uniform(rng, (0, np.pi / 2))  # yaw about the vertical axis
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        V = V @ R.T
    elif kind == "cylinder":
        V, F = _cylinder(_uniform(rng, cfg.size) / 2, _uniform(rng, cfg.size) / 2)
    else:
        V, F = _sphere(_uniform(rng, cfg.size) / 2)
    z_far = hand_vertices[:, 2].min() - _uniform(rng, cfg.nearer)
    zc = z_far - V[:, 2].max()
    if zc + V[:, 2].min() < 50.0:
        return None  # the object would reach the camera
    hz = hand_vertices[:, 2]
    hu = cam.fx * hand_vertices[:, 0] / hz + cam.cx
    hv = cam.fy * hand_vertices[:, 1] / hz + cam.cy
    m = cfg.margin
    box = (hu.min() - m, hu.max() + m, hv.min() - m, hv.max() + m)
    for _ in range(200):
        u, v = rng.uniform(0, cam.width), rng.uniform(0, cam.height)
        c = np.array([(u - cam.cx) / cam.fx * zc, (v - cam.cy) / cam.fy * zc, zc])
        P = V + c
        pu = cam.fx * P[:, 0] / P[:, 2] + cam.cx
        pv = cam.fy * P[:, 1] / P[:, 2] + cam.cy
        clear = pu.max() < box[0] or pu.min() > box[1] or pv.max() < box[2] or pv.min() > box[3]
        if clear:
            return ObjectPlacement(kind, P, F, float(P[:, 2].max()))
    return None


@functools.lru_cache(maxsize=4)
def all_rays(cam: Intrinsics) -> np.ndarray:
    """(H * W, 3) rays (z = 1) of every pixel, row-major (cached per camera; read-only)."""
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    r = pixel_rays(cam, uu.ravel(), vv.ravel())
    r.setflags(write=False)
    return r
