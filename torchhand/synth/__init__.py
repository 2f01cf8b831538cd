"""Synthetic depth: the LibHand polygon mesh skinned to a pose of our model, a z-buffer renderer, the
scene (wristband gap, forearm, background) and a sensor noise model.

The LibHand 3D Hand Model by Marin Šarić is licensed under CC BY 3.0 (``torchhand/assets/libhand``).

    from torchhand.synth import LibHandMesh, SceneConfig, render_frame
    depth = render_frame(theta, scale=1.1, seed=0)        # (240, 320) float32 mm, 0 = no depth
    cfg = SceneConfig.camera("sr305", body=True, table=False, near_object=False, noise="structured-light")
    fr = render_scene(theta, scale=1.1, config=cfg, seed=0)   # 640x480; fr.labels == HAND is the hand mask
"""
from .mesh import LibHandMesh
from .noise import NoiseConfig, apply_noise
from .render import MSRA_CAMERA, backproject, rasterize, render_depth
from .props import BodyConfig, ObjectConfig, TableConfig
from .shape import HandShape, shaped_model
from .scene import BACKGROUND, BODY, FOREARM, HAND, OBJECT, TABLE, Frame, SceneConfig, render_frame, render_scene

__all__ = [
    "LibHandMesh", "NoiseConfig", "apply_noise", "MSRA_CAMERA", "backproject", "rasterize", "render_depth",
    "Frame", "SceneConfig", "render_frame", "render_scene", "BodyConfig", "ObjectConfig", "TableConfig",
    "HAND", "FOREARM", "BACKGROUND", "BODY", "TABLE", "OBJECT", "HandShape", "shaped_model",
]
