"""Every labelled dataset behind one call: ``open_dataset(name, path, **options) -> HandSequence``.

=========  ======================================  =========  ===========================================
name       reader                                  camera     joints shared with our 21
=========  ======================================  =========  ===========================================
nyu        :func:`torchhand.data.nyu.open_nyu`      640x480    all 21 (wrist = midpoint of the wrist sides)
icvl       :func:`torchhand.data.icvl.open_icvl`    320x240    13: 5 tips, 4 MCPs, 4 PIPs (no wrist)
msra15     :func:`torchhand.data.msra15.open_msra15` 320x240  all 21 (MSRA-2014's order)
hands17    :func:`torchhand.data.hands17.open_hands17` 640x480 all 21
msra14     :func:`open_msra14`                      320x240    all 21 (our own order)
=========  ======================================  =========  ===========================================

docs/datasets.md gives each format, its joint map and its camera.
"""
from __future__ import annotations

from pathlib import Path

from ..model.layout import JOINT_NAMES
from .hands17 import open_hands17
from .icvl import open_icvl
from .msra14 import open_subject
from .msra15 import open_msra15
from .nyu import open_nyu
from .sequence import HandSequence

__all__ = ["DATASETS", "open_dataset", "open_msra14"]


def open_msra14(root, subject: str | None = None, scale: float | None = None) -> HandSequence:
    """An MSRA-2014 subject (:func:`torchhand.data.msra14.open_subject`) as a HandSequence."""
    sub = open_subject(root, subject, scale)

    def load(p):
        from .msra14 import read_depth_bin

        return read_depth_bin(p, sub.camera_params["width"], sub.camera_params["height"])

    return HandSequence("msra14", sub.path, dict(sub.camera_params), JOINT_NAMES, sub.joints.copy(),
                        list(sub.depth_paths), load, scale=sub.scale, name=sub.name)


_OPENERS = {"nyu": open_nyu, "icvl": open_icvl, "msra15": open_msra15, "hands17": open_hands17,
            "msra14": open_msra14}
DATASETS = tuple(_OPENERS)


def open_dataset(name: str, path, **options) -> HandSequence:
    """Open ``path`` with dataset ``name``'s reader (one of :data:`DATASETS`); ``options`` go to that reader
    (e.g. ``kinect=`` for nyu, ``subject=`` and ``gesture=`` for msra15, ``labels=`` for icvl)."""
    if name not in _OPENERS:
        raise ValueError(f"unknown dataset {name!r}; one of {', '.join(DATASETS)}")
    return _OPENERS[name](Path(path), **options)
