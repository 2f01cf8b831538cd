"""Write a synthetic subject in the MSRA-2014 layout from the fitted subject-1 motion or sampled poses."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..baselines.sphere_render import render_spheres
from ..data.msra14 import write_subject
from ..model.hand import HandModel
from ..sensing.camera import Camera
from .motion import sample_poses, subject1_motion
from .noise import NoiseConfig
from .scene import SceneConfig, render_scene
from .shape import HandShape, shaped_model


def parse_frames(spec: str | None, total: int) -> range:
    """'A:B' or 'A:B:STEP' (Python slice bounds, B exclusive; any may be empty) -> range within [0, total)."""
    if not spec:
        return range(total)
    parts = spec.split(":")
    try:
        if not 2 <= len(parts) <= 3:
            raise ValueError
        a, b, step = (parts + [""])[:3]
        r = range(total)[slice(int(a) if a else None, int(b) if b else None, int(step) if step else None)]
    except ValueError:
        raise ValueError(f"frames must look like 'A:B' or 'A:B:STEP', got {spec!r}") from None
    if len(r) == 0:
        raise ValueError(f"frames {spec!r} select nothing out of {total}")
    return r


SCENES = ("wristband", "camera")


def synthesize_subject(out_dir: str | Path, subject: str = "Subject1", frames: str | None = None,
                       scale: float = 1.1, noise: bool = True, seed: int = 0, source: str = "msra14",
                       num_random: int = 200, progress: bool = True, overwrite: bool = True,
                       renderer: str = "mesh", scene: str = "wristband", camera: str | None = None,
                       noise_model: str = "structured-light", body: bool = True, table: bool = False,
                       near_object: bool = False, hand_depth: float | None = None,
                       shape_seed: int | None = None) -> Path:
    """Render poses with the LibHand mesh and write ``out_dir/subject`` (``%06d_depth.bin`` + ``joint.txt``).

    source: "msra14" (the fitted subject-1 motion, 200 frames) or "random" (``num_random`` sampled poses).
    The ground-truth joints are the model's at ``scale`` (the same anatomical points as the dataset's).
    renderer: "mesh" (the LibHand mesh in its scene: noise, wristband, forearm) or "spheres" (the
    48-sphere model alone, exact depth, no noise: the cost's global minimum is the ground truth).
    scene: "wristband" (the paper's set-up, MSRA camera) or "camera" (``SceneConfig.camera``: no band,
    the arm to the border, ``body`` / ``table`` / ``near_object``, ``camera`` default 'sr305', the
    ``noise_model`` preset).  Mesh renders also write ``%06d_handmask.png`` per frame (the visible hand,
    after noise), and any camera but MSRA's a ``camera.json``.  hand_depth: move the whole
    sequence along the camera rays (every translation times one factor, so the motion and the image
    positions are kept) until the wrist's mean depth is this many mm (the SR305 frames: 470-690).
    shape_seed: render a hand of another shape (``HandShape.sample``: bones +-10 %, thickness +-15 %);
    the joints written are that shaped skeleton's, and its factors go to ``shape.json``.
    Returns the subject folder.  Also writes ``poses.npy`` (F, 26) beside the data, which our tools
    do not need (they read joint.txt only) but which is handy for analysis.
    """
    if renderer not in ("mesh", "spheres"):
        raise ValueError(f"renderer must be 'mesh' or 'spheres', got {renderer!r}")
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    if scene == "camera" and renderer != "mesh":
        raise ValueError("the camera scene renders the mesh; renderer='spheres' has no arm, body or noise")
    cam = Camera.parse(camera or ("sr305" if scene == "camera" else "msra"))
    model = HandModel(scale=scale)
    if source == "msra14":
        poses = torch.as_tensor(subject1_motion())
    elif source == "random":
        poses = sample_poses(model, num_random, torch.Generator().manual_seed(seed))
    else:
        raise ValueError(f"source must be 'msra14' or 'random', got {source!r}")
    sel = parse_frames(frames, len(poses))
    poses = poses[list(sel)]
    if hand_depth is not None:
        if not hand_depth > 0:
            raise ValueError(f"hand_depth must be positive (mm), got {hand_depth}")
        poses = poses.clone()
        poses[:, :3] *= hand_depth / float(poses[:, 2].mean())
    shape = None if shape_seed is None else HandShape.sample(shape_seed)
    if shape is not None and renderer != "mesh":
        raise ValueError("a hand shape needs the mesh renderer")
    with torch.no_grad():
        joints = shaped_model(model, shape).joints(poses).double().numpy()
    if scene == "camera":
        cfg = SceneConfig.camera(camera or "sr305", body=body, table=table, near_object=near_object,
                                 noise=noise_model if noise else None, shape=shape)
    else:
        cfg = SceneConfig(shape=shape) if noise else SceneConfig(noise=NoiseConfig(enabled=False), shape=shape)
    rng = np.random.default_rng(seed)

    def frames_iter():
        it = range(len(poses))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"render {subject}", unit="frame")
        for i in it:
            if renderer == "spheres":
                with torch.no_grad():
                    centers, _ = model(poses[i][None])
                yield render_spheres(centers.double(), model.radii.double(), cam)[0].float().numpy()
            else:
                fr = render_scene(poses[i], scale=scale, camera=cam, config=cfg, seed=rng)
                yield fr.depth, fr.hand_mask

    is_msra = cam == Camera.msra()
    folder = write_subject(out_dir, subject, frames_iter(), joints, overwrite=overwrite,
                           camera=None if is_msra else cam)
    np.save(folder / "poses.npy", poses.numpy())
    if shape is not None:
        import json
        from dataclasses import asdict

        (folder / "shape.json").write_text(json.dumps({"shape_seed": shape_seed, **asdict(shape)}, indent=1) + "\n")
    return folder
