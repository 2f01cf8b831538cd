"""Renders of the subject-1 motion (scale 1.1) written in the NYU, HANDS 2017, MSRA-2015 and ICVL formats, for
``torchhand eval DATASET`` (docs/datasets.md).

NYU and HANDS 2017 get camera-like scenes at their cameras (arm to the border, body behind, PrimeSense- or
SR305-like noise, the wrist moved to 550 mm on average); MSRA-2015 and ICVL the wristband scene of
``torchhand synth msra14`` at 320 x 240.  Joints of a dataset's layout that have no counterpart in ours are
filled with our wrist.

    python benchmarks/datasets_synthetic.py OUT [--frames 0:30]
    torchhand eval nyu OUT/nyu; torchhand eval hands17 OUT/hands17
    torchhand eval msra15 OUT/msra15/P0/1; torchhand eval icvl OUT/icvl
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from torchhand.data.hands17 import HANDS17_CAMERA, HANDS17_JOINT_MAP, write_hands17
from torchhand.data.icvl import ICVL_JOINT_MAP, write_icvl
from torchhand.data.msra15 import MSRA15_CAMERA, write_msra15
from torchhand.data.nyu import NYU_CAMERA, NYU_JOINT_MAP, write_nyu
from torchhand.data.sequence import expand_joints
from torchhand.model.hand import HandModel
from torchhand.synth.dataset import parse_frames
from torchhand.synth.motion import subject1_motion
from torchhand.synth.scene import SceneConfig, render_scene

SCALE = 1.1


def _fill(expanded: np.ndarray, joints: np.ndarray) -> np.ndarray:
    out = expanded.copy()
    out[:, np.isnan(out[0, :, 0])] = joints[:, :1]
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--frames", default="0:30")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = Path(a.out)
    motion = torch.as_tensor(subject1_motion())
    poses = motion[list(parse_frames(a.frames, len(motion)))]
    far = poses.clone()
    far[:, :3] *= 550.0 / float(poses[:, 2].mean())  # along the camera rays: the same image positions
    model = HandModel(scale=SCALE)
    with torch.no_grad():
        near_j, far_j = model.joints(poses).double().numpy(), model.joints(far).double().numpy()
    rng = np.random.default_rng(a.seed)

    def render(ps, camera, cfg):
        return [render_scene(p, SCALE, camera, cfg, rng).depth for p in ps]

    write_nyu(out / "nyu", render(far, NYU_CAMERA, SceneConfig.camera("primesense", noise="primesense")),
              _fill(expand_joints(far_j, NYU_JOINT_MAP, 36), far_j))
    write_hands17(out / "hands17", render(far, HANDS17_CAMERA, SceneConfig.camera("sr305", noise="sr305")),
                  expand_joints(far_j, HANDS17_JOINT_MAP, 21))
    small = render(poses, MSRA15_CAMERA, SceneConfig())
    write_msra15(out / "msra15" / "P0" / "1", small, near_j)
    write_icvl(out / "icvl", small, _fill(expand_joints(near_j, ICVL_JOINT_MAP, 16), near_j))
    print(f"wrote {out}/nyu, hands17, msra15/P0/1, icvl ({len(poses)} frames each)")


if __name__ == "__main__":
    main()
