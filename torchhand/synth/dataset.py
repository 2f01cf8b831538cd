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
from .scene import SceneConfig, render_frame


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


def synthesize_subject(out_dir: str | Path, subject: str = "Subject1", frames: str | None = None,
                       scale: float = 1.1, noise: bool = True, seed: int = 0, source: str = "msra14",
                       num_random: int = 200, progress: bool = True, overwrite: bool = True,
                       renderer: str = "mesh") -> Path:
    """Render poses with the LibHand mesh and write ``out_dir/subject`` (``%06d_depth.bin`` + ``joint.txt``).

    source: "msra14" (the fitted subject-1 motion, 200 frames) or "random" (``num_random`` sampled poses).
    The ground-truth joints are the model's at ``scale`` (the same anatomical points as the dataset's).
    renderer: "mesh" (the LibHand mesh in its scene: noise, wristband, forearm) or "spheres" (the
    48-sphere model alone, exact depth, no noise: the cost's global minimum is the ground truth).
    Returns the subject folder.  Also writes ``poses.npy`` (F, 26) beside the data, which our tools
    do not need (they read joint.txt only) but which is handy for analysis.
    """
    if renderer not in ("mesh", "spheres"):
        raise ValueError(f"renderer must be 'mesh' or 'spheres', got {renderer!r}")
    model = HandModel(scale=scale)
    if source == "msra14":
        poses = torch.as_tensor(subject1_motion())
    elif source == "random":
        poses = sample_poses(model, num_random, torch.Generator().manual_seed(seed))
    else:
        raise ValueError(f"source must be 'msra14' or 'random', got {source!r}")
    sel = parse_frames(frames, len(poses))
    poses = poses[list(sel)]
    with torch.no_grad():
        joints = model.joints(poses).double().numpy()
    cfg = SceneConfig() if noise else SceneConfig(noise=NoiseConfig(enabled=False))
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
                yield render_spheres(centers.double(), model.radii.double(), Camera.msra())[0].float().numpy()
            else:
                yield render_frame(poses[i], scale=scale, config=cfg, seed=rng)

    folder = write_subject(out_dir, subject, frames_iter(), joints, overwrite=overwrite)
    np.save(folder / "poses.npy", poses.numpy())
    return folder
