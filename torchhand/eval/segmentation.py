"""Hand-pixel precision and recall of the segmentation on camera-like synthetic scenes.

Scenes (:func:`camera_scenes`): the skinned LibHand mesh in subject-1 motion poses (MSRA-2014), each
turned by a random rotation about the camera axis and a tilt of up to ~35 deg, at 300-700 mm, with no
wristband, a long arm (a 1 m tube, which leaves the image or runs into the body), the body as a plane
100-400 mm behind the hand, sensor noise, hand scales 0.9-1.15, on a 640x480 SR305 or PrimeSense
camera; half of the frames also hold an object nearer than the hand (a ball or a box face 30-150 mm in
front of the hand's nearest point, beside the hand or partly over it).  The truth is the renderer's hand
label (``labels == 1``) minus what the object hides.

:func:`evaluate` runs ``observe`` on every scene and pools precision and recall by condition;
``python -m torchhand.eval.segmentation`` prints the table (``--help``).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..sensing.camera import Camera
from ..sensing.observation import ObservationConfig, observe

PRIMESENSE = Camera(575.8, 575.8, 319.5, 239.5, 640, 480)
OBJECT = 4  # label of the near object


@dataclass
class Scene:
    """One frame: depth (H, W) float32 mm with noise, hand (H, W) bool truth, labels (H, W) uint8 (the
    renderer's: 1 hand, 2 forearm, 3 body; 4 the near object), camera, and its conditions."""

    depth: np.ndarray
    hand: np.ndarray
    labels: np.ndarray
    camera: Camera
    distance_mm: float
    near_object: str  # "none", "ball" or "box"
    camera_name: str


def _place(theta: np.ndarray, rng: np.random.Generator, depth_mm: float) -> np.ndarray:
    """theta (26,) with its palm turned by a random in-plane rotation and tilt, at ``depth_mm``; the arm
    (the palm frame's +y) is kept from pointing at the camera (it runs back toward the body)."""
    R0 = Rotation.from_euler("XYZ", theta[3:6])
    for _ in range(100):
        turn = Rotation.from_euler("zxy", [rng.uniform(-np.pi, np.pi), *rng.normal(0.0, 0.35, 2)])
        R = turn * R0
        if R.apply([0.0, 1.0, 0.0])[2] > -0.2:
            break
    out = theta.copy()
    out[3:6] = R.as_euler("XYZ")
    out[0:3] = [rng.uniform(-0.25, 0.25) * depth_mm, rng.uniform(-0.18, 0.18) * depth_mm, depth_mm]
    return out


def _object_depth(cam: Camera, kind: str, centre: np.ndarray, size: float) -> np.ndarray:
    """(H, W) depth of a ball of radius ``size`` or a fronto-parallel square box face of half-side
    ``size`` centred at ``centre`` (3,) mm; 0 where it is not."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    rx, ry = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    if kind == "box":
        z = centre[2]
        inside = (np.abs(rx * z - centre[0]) <= size) & (np.abs(ry * z - centre[1]) <= size)
        return np.where(inside, z, 0.0).astype(np.float32)
    # ray (rx, ry, 1) t meets the sphere |p - c| = r at the smaller root t
    a = rx * rx + ry * ry + 1.0
    b = -2.0 * (rx * centre[0] + ry * centre[1] + centre[2])
    c = centre @ centre - size * size
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where(disc > 0, t, 0.0).astype(np.float32)


def camera_scenes(n: int, seed: int = 0, object_fraction: float = 0.5, mesh=None):
    """Yield ``n`` :class:`Scene` s (see the module docstring), reproducible from ``seed``."""
    from ..synth.mesh import LibHandMesh
    from ..synth.motion import subject1_motion
    from ..synth.noise import NoiseConfig, apply_noise
    from ..synth.scene import HAND, SceneConfig, render_scene

    mesh = mesh or LibHandMesh.load()
    poses = subject1_motion()
    rng = np.random.default_rng(seed)
    for i in range(n):
        theta = poses[i % len(poses)].astype(np.float64)
        dist = rng.uniform(300.0, 700.0)
        theta = _place(theta, rng, dist)
        scale = rng.uniform(0.9, 1.15)
        cam_name = "sr305" if rng.random() < 0.5 else "primesense"
        cam = Camera.sr305() if cam_name == "sr305" else PRIMESENSE
        cfg = SceneConfig(wristband=False, forearm_length=1000.0, background=True,
                          background_depth=dist + rng.uniform(100.0, 400.0), noise=NoiseConfig(enabled=False))
        f = render_scene(torch.as_tensor(theta, dtype=torch.float32), scale, camera=cam, config=cfg, mesh=mesh)
        depth, hand, labels = f.clean.copy(), f.labels == HAND, f.labels.copy()
        kind = "none"
        if rng.random() < object_fraction and hand.any():
            kind = "ball" if rng.random() < 0.5 else "box"
            zs = depth[hand]
            vs, us = np.nonzero(hand)
            # beside the hand or partly over it: centre 60-160 mm from the hand's centre in the image plane
            ang, off = rng.uniform(0, 2 * np.pi), rng.uniform(60.0, 160.0)
            zc = float(zs.min()) - rng.uniform(30.0, 150.0)
            size = rng.uniform(30.0, 60.0)
            hx = (us.mean() - cam.cx) / cam.fx * zc
            hy = (vs.mean() - cam.cy) / cam.fy * zc
            centre = np.array([hx + off * np.cos(ang), hy + off * np.sin(ang), zc + (size if kind == "ball" else 0.0)])
            od = _object_depth(cam, kind, centre, size)
            front = (od > 0) & ((depth == 0) | (od < depth))
            depth[front] = od[front]
            labels[front] = OBJECT
            hand &= ~front
        noisy = apply_noise(depth, NoiseConfig(), np.random.default_rng([seed, i]))
        yield Scene(noisy, hand & (noisy > 0), labels, cam, dist, kind, cam_name)


def precision_recall(mask: np.ndarray, truth: np.ndarray) -> tuple[int, int, int]:
    """(true positives, predicted, true) pixel counts of one frame; mask, truth: (H, W) bool."""
    mask, truth = np.asarray(mask, bool), np.asarray(truth, bool)
    return int((mask & truth).sum()), int(mask.sum()), int(truth.sum())


def evaluate(scenes, config: ObservationConfig | None = None) -> list[dict]:
    """One row per scene: conditions, tp / predicted / true pixel counts, and observe's time (ms)."""
    rows = []
    for s in scenes:
        t0 = time.perf_counter()
        obs = observe(s.depth, s.camera, config)
        ms = (time.perf_counter() - t0) * 1e3
        tp, pred, true = precision_recall(obs.mask.numpy(), s.hand)
        rows.append({"distance_mm": s.distance_mm, "object": s.near_object, "camera": s.camera_name,
                     "tp": tp, "pred": pred, "true": true, "empty": obs.empty, "ms": ms,
                     "segment_ms": obs.timings_ms.get("segment", float("nan"))})
    return rows


def summarize(rows: list[dict]) -> list[dict]:
    """Pooled precision / recall (pixel sums) and per-frame medians, by condition and overall."""
    def group(name, sel):
        if not sel:
            return None
        tp, pred, true = (sum(r[k] for r in sel) for k in ("tp", "pred", "true"))
        fp = [r["tp"] / r["pred"] if r["pred"] else 0.0 for r in sel]
        fr = [r["tp"] / r["true"] if r["true"] else 1.0 for r in sel]
        return {"condition": name, "frames": len(sel), "precision": tp / max(pred, 1), "recall": tp / max(true, 1),
                "median_precision": float(np.median(fp)), "median_recall": float(np.median(fr)),
                "wrong_hand": sum(p < 0.5 for p in fp), "median_ms": float(np.median([r["ms"] for r in sel]))}

    out = [group("all", rows)]
    out += [group(f"object: {k}", [r for r in rows if r["object"] == k]) for k in ("none", "ball", "box")]
    out += [group(f"camera: {k}", [r for r in rows if r["camera"] == k]) for k in ("sr305", "primesense")]
    for lo, hi in ((300, 433), (433, 567), (567, 700)):
        out.append(group(f"distance {lo}-{hi} mm", [r for r in rows if lo <= r["distance_mm"] < hi + 1e-9]))
    return [g for g in out if g is not None]


def markdown(summary: list[dict]) -> str:
    lines = ["| condition | frames | precision | recall | median P | median R | wrong blob | median ms |",
             "|---|---|---|---|---|---|---|---|"]
    for g in summary:
        lines.append(f"| {g['condition']} | {g['frames']} | {g['precision']:.3f} | {g['recall']:.3f} | "
                     f"{g['median_precision']:.3f} | {g['median_recall']:.3f} | {g['wrong_hand']} | {g['median_ms']:.1f} |")
    return "\n".join(lines)


def timing(scenes, repeats: int = 3) -> dict:
    """Median ``observe`` time (ms) per frame in "geometric" and "gap" mode, the two alternating frame by
    frame so that both see the same load; and the geometric segmentation step alone."""
    geo, gap = ObservationConfig(), ObservationConfig(segmentation="gap")
    out = {"geometric": [], "gap": [], "geometric_segment": []}
    for s in scenes:
        for _ in range(repeats):
            for name, cfg in (("geometric", geo), ("gap", gap)):
                t0 = time.perf_counter()
                obs = observe(s.depth, s.camera, cfg)
                out[name].append((time.perf_counter() - t0) * 1e3)
                if name == "geometric":
                    out["geometric_segment"].append(obs.timings_ms.get("segment", float("nan")))
    return {k: float(np.median(v)) for k, v in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchhand.eval.segmentation", description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--segmentation", choices=["geometric", "gap"], default="geometric")
    p.add_argument("--json", default=None)
    p.add_argument("--timing", action="store_true", help="also time observe in both modes, alternating")
    a = p.parse_args(argv)
    scenes = list(camera_scenes(a.frames, a.seed))
    rows = evaluate(scenes, ObservationConfig(segmentation=a.segmentation))
    summary = summarize(rows)
    print(markdown(summary))
    if a.timing:
        t = timing(scenes)
        print(f"observe, median ms per frame: geometric {t['geometric']:.2f} (its segmentation step "
              f"{t['geometric_segment']:.2f}), gap {t['gap']:.2f}")
    if a.json:
        import json
        from pathlib import Path

        Path(a.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
