"""The picture in docs/synthetic-scenes.md: a real SR305 frame beside camera-like renders (same colours).

    python benchmarks/scenes_figure.py /path/to/sr305 docs/images/synthetic_scenes.png
"""
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from torchhand.data.depth_io import read_depth
from torchhand.model.hand import HandModel
from torchhand.sensing.camera import Camera
from torchhand.synth.scene import SceneConfig, render_scene


def colour(d: np.ndarray, lo: float = 400.0, hi: float = 1000.0) -> np.ndarray:
    """Depth (mm) -> BGR, near = red, far = blue, no depth = black."""
    img = (255 - np.clip((d - lo) / (hi - lo) * 255, 0, 255)).astype(np.uint8)
    return cv2.applyColorMap(img, cv2.COLORMAP_JET) * (d[..., None] > 0)


def label(img: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def main(sr305: str, out: str) -> None:
    real = read_depth(Path(sr305) / "20210326-230536_110.png", depth_unit_mm=0.124987)
    model = HandModel(scale=1.1)
    th = model.rest_pose((-20.0, -30.0, 520.0))
    th[3:6] = torch.tensor([0.2, 0.3, 1.2])  # palm to the camera, fingers up and right, arm down-left
    th[6:] = torch.tensor([0.25, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.0, -0.15, 0.1, 0.1, 0.05, -0.3, 0.15, 0.1, 0.05,
                           0.3, 0.1, 0.1, 0.1])
    th = model.clamp(th)
    panels = [label(colour(real), "real SR305 (230536_110)")]
    for name, cfg, seed in [("synthetic: sr305 noise, body", SceneConfig.camera("sr305"), 1),
                            ("+ table, near object, shape", SceneConfig.camera("sr305", table=True, near_object=True,
                                                                             shape_seed=3), 4)]:
        fr = render_scene(th, 1.1, camera=Camera.sr305(), config=cfg, seed=seed)
        panels.append(label(colour(fr.depth), name))
    img = np.concatenate(panels, 1)
    cv2.imwrite(out, cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
