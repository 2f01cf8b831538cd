"""A tracked sequence as a Rerun recording (.rrd): depth, hand points, spheres, skeleton, costs per frame.

    with RerunLog("out.rrd", camera, model.sphere_names) as log:
        for i, depth in enumerate(frames):
            r = tracker.step(depth, camera)
            log.frame(i, depth, r, centers, model.radii, fit_quality(model, r.pose, r.observation))

Open it with ``rerun out.rrd``.  The file is written as the frames come (nothing opens a window or a port)
and finalized by ``close``.  Entity paths are in ``ENTITIES``; 3D positions are in metres in the camera
frame (x right, y down, z forward), so the viewer's grid and the depth image's back-projection agree;
the scalars are the JSONL's numbers.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

INSTALL_HINT = 'pip install "torchhand[rerun]"'

#: what is logged where (``frame`` timeline, one row per tracked frame; the pinhole is static)
ENTITIES = {
    "camera": "world/camera",  # Pinhole: the intrinsics, so the depth image back-projects into 3D
    "depth": "world/camera/depth",  # DepthImage: the input frame, uint16 mm
    "points": "world/hand/points",  # Points3D: every hand-mask pixel, back-projected
    "sampled": "world/hand/sampled",  # Points3D: the points the cost used this frame
    "spheres": "world/hand/spheres",  # Ellipsoids3D: the model's 48 spheres at the tracked pose
    "skeleton": "world/hand/skeleton",  # LineStrips3D: 5 strips, wrist -> mcp -> pip -> dip -> tip
    "joints": "world/hand/joints",  # Points3D: the 21 joints (MSRA order)
    "fingertips": "world/hand/fingertips",  # Points3D: the detected fingertips (may be none)
    "status": "status",  # TextLog: tracking / reinitialized / lost ...
}
#: Scalars: the cost terms (r.terms) and the fit measures (fit_quality), as in the JSONL
SCALARS = {"total": "cost/total", "point": "cost/point", "silhouette": "cost/silhouette",
           "collision": "cost/collision", "point_rms_mm": "fit/point_rms_mm",
           "silhouette_iou": "fit/silhouette_iou"}

# RGB, the overlay's finger colours (torchhand/viz/plots.py), palm grey
_PART_RGB = {"index": (255, 60, 60), "middle": (60, 200, 60), "ring": (0, 160, 255), "little": (200, 0, 200),
             "thumb": (255, 200, 0), "palm": (170, 170, 170)}
_FINGER_ORDER = ("index", "middle", "ring", "little", "thumb")  # the joint layout's (model/layout.py)
_MM = 1e-3  # positions are logged in metres


class RerunMissing(ModuleNotFoundError):
    """rerun-sdk is not installed (it is an optional extra)."""


def _rerun():
    try:
        import rerun as rr
    except ImportError as e:
        raise RerunMissing(f"rerun-sdk could not be imported ({e}): {INSTALL_HINT}") from None
    return rr


def skeleton_strips(joints: np.ndarray) -> list[np.ndarray]:
    """joints (21, 3) in MSRA order -> 5 polylines (5, 3), wrist, mcp, pip, dip, tip of each finger."""
    j = np.asarray(joints)
    return [j[[0, 1 + 4 * f, 2 + 4 * f, 3 + 4 * f, 4 + 4 * f]] for f in range(len(_FINGER_ORDER))]


class RerunLog:
    """Writes one recording to ``path``.  camera: the frames' ``Camera``; sphere_names: the model's (their
    prefix, palm or a finger, picks the colour)."""

    def __init__(self, path: str | Path, camera, sphere_names, application_id: str = "torchhand"):
        rr = self._rr = _rerun()
        self.path = Path(path)
        self.rec = rr.RecordingStream(application_id)
        if not rr.is_enabled(recording=self.rec):  # RERUN=off would drop every call, and write no file
            raise ValueError(f"{self.path}: the environment variable RERUN={os.environ.get('RERUN')} turns "
                             "rerun's logging off; unset it to write the recording")
        self.rec.save(self.path)
        self._closed = False
        self._colors = np.array([_PART_RGB[n.split("_")[0]] for n in sphere_names], np.uint8)
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.rec.log(ENTITIES["camera"], rr.Pinhole(focal_length=[camera.fx, camera.fy],
                                                     principal_point=[camera.cx, camera.cy],
                                                     width=camera.width, height=camera.height,
                                                     image_plane_distance=0.1), static=True)

    def frame(self, i: int, depth, result, centers, radii, quality: dict | None = None) -> None:
        """Log frame ``i``: depth (H, W) mm, the tracker's FrameResult, sphere centres (48, 3) mm at its pose
        (None when the pose is not finite: the hand entities are cleared), radii (48,) mm, and the
        fit measures (``fit_quality``'s dict)."""
        rr, rec = self._rr, self.rec
        rec.set_time("frame", sequence=int(i))
        d = np.asarray(depth, np.float32)
        mm = np.clip(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), 0, 65535).round().astype(np.uint16)
        rec.log(ENTITIES["depth"], rr.DepthImage(mm, meter=1000.0))
        obs = result.observation
        if obs is not None:
            rec.log(ENTITIES["points"], rr.Points3D(_np(obs.points) * _MM, colors=(120, 180, 230), radii=0.0008))
            rec.log(ENTITIES["sampled"], rr.Points3D(_np(obs.sampled) * _MM, colors=(255, 255, 255), radii=0.0015))
        else:
            for key in ("points", "sampled"):
                rec.log(ENTITIES[key], rr.Clear(recursive=False))
        joints = _np(result.joints)
        if centers is not None and np.isfinite(joints).all():
            c = _np(centers) * _MM
            rec.log(ENTITIES["spheres"], rr.Ellipsoids3D(centers=c, radii=_np(radii) * _MM, colors=self._colors,
                                                         fill_mode="solid"))
            rec.log(ENTITIES["skeleton"], rr.LineStrips3D([s * _MM for s in skeleton_strips(joints)],
                                                          colors=[_PART_RGB[f] for f in _FINGER_ORDER],
                                                          radii=0.0015))
            rec.log(ENTITIES["joints"], rr.Points3D(joints * _MM, colors=(255, 255, 255), radii=0.003))
        else:
            for key in ("spheres", "skeleton", "joints"):
                rec.log(ENTITIES[key], rr.Clear(recursive=False))
        tips = np.array([np.asarray(f.tip, np.float64) for f in result.fingers]).reshape(-1, 3)
        rec.log(ENTITIES["fingertips"], rr.Points3D(tips * _MM, colors=(255, 0, 0), radii=0.004))
        rec.log(ENTITIES["status"], rr.TextLog(result.status, level="WARN" if result.status == "lost" else "INFO"))
        values = {**{k: result.terms.get(k) for k in ("total", "point", "silhouette", "collision")},
                  **{k: (quality or {}).get(k) for k in ("point_rms_mm", "silhouette_iou")}}
        for key, v in values.items():
            if v is not None:
                rec.log(SCALARS[key], rr.Scalars(float(v)))

    def close(self) -> None:
        """Flush and finalize the file (its footer: the chunk index readers use); safe to call twice."""
        if not self._closed:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _np(t) -> np.ndarray:
    if hasattr(t, "detach"):
        t = t.detach().cpu().numpy()
    return np.asarray(t, np.float64)
