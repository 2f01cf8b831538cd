"""Config files and dataclass <-> YAML.

The presets (``*.yaml``) and the hand model (``hand/``) are package data in ``torchhand/configs``, read
through ``importlib.resources`` so that an installed wheel finds them; a clone's top-level ``configs/``
is a link to that directory.  ``TORCHHAND_CONFIG_DIR`` points elsewhere.
Every component's settings are a dataclass; ``load_config(cls, path_or_dict)`` fills one from YAML and
rejects unknown keys, so a typo in a preset is an error instead of a silently ignored setting.
"""
from __future__ import annotations

import dataclasses
import os
from importlib.resources import files
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


def _package_configs() -> Path:
    root = files("torchhand") / "configs"
    # a zipped install would hand out a Traversable without a file-system path: the URDF and the
    # sphere tables are read by path, so say so instead of failing later on a missing file
    if not isinstance(root, Path):
        raise FileNotFoundError(f"torchhand's configs are not on the file system ({root!r}); install the "
                                "package unpacked (pip install), or set TORCHHAND_CONFIG_DIR")
    return root


def config_dir() -> Path:
    """The directory of the presets and ``hand/``: ``TORCHHAND_CONFIG_DIR`` when set, else the package's."""
    env = os.environ.get("TORCHHAND_CONFIG_DIR")
    root = Path(env) if env else _package_configs()
    if not root.is_dir():
        raise FileNotFoundError(f"torchhand's config directory {root} does not exist"
                                + (" (TORCHHAND_CONFIG_DIR)" if env else "; reinstall torchhand"))
    return root


def source_config_dir() -> Path:
    """Where the tools that generate configs (``model.calibrate``, ``synth.fit_spheres``) write by default:
    ``TORCHHAND_CONFIG_DIR`` when set, else the package's directory when torchhand runs from a source
    checkout (a ``pyproject.toml`` beside the package: the files git tracks).  From an installed package
    it raises instead: rewriting the installed files would change every user's hand silently, and a
    reinstall would undo it; pass an output path there."""
    if os.environ.get("TORCHHAND_CONFIG_DIR"):
        return config_dir()
    root = _package_configs()
    if not (root.parent.parent / "pyproject.toml").is_file():
        raise FileNotFoundError(f"torchhand is installed, not run from a source checkout ({root}): give an "
                                "output path (--out / --out-dir) or set TORCHHAND_CONFIG_DIR")
    return root


def config_path(relative: str) -> Path:
    p = config_dir() / relative
    if not p.exists():
        raise FileNotFoundError(f"missing config file {p}")
    return p


def find_config(source: str | Path, subdir: str = "") -> Path | None:
    """``source`` itself if it is a file, else the file of that name in ``configs/<subdir>``; None if
    neither exists (the caller says what was missing)."""
    path = Path(source)
    if path.is_file():
        return path
    alt = config_dir() / subdir / source
    return alt if alt.is_file() else None


def from_dict(cls: type[T], data: dict[str, Any] | None) -> T:
    """Build dataclass ``cls`` from a (nested) dict, rejecting unknown keys."""
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown setting(s) {sorted(unknown)}; valid: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        ftype = fields[name].type
        sub = _dataclass_type(cls, name)
        kwargs[name] = from_dict(sub, value) if sub is not None and isinstance(value, dict) else value
    return cls(**kwargs)


def _dataclass_type(cls, name):
    import typing

    hints = typing.get_type_hints(cls)
    t = hints.get(name)
    return t if dataclasses.is_dataclass(t) else None


def load_config(cls: type[T], source: str | Path | dict | None = None) -> T:
    """``cls`` from a YAML file path, a dict, or defaults when ``source`` is None."""
    if source is None:
        return cls()
    if isinstance(source, dict):
        return from_dict(cls, source)
    path = find_config(source)
    if path is None:
        raise FileNotFoundError(f"config file not found: {source}")
    return from_dict(cls, yaml.safe_load(path.read_text()) or {})


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)
