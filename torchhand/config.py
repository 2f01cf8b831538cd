"""Config files and dataclass <-> YAML.

Configs live in the repository's top-level ``configs/``; ``TORCHHAND_CONFIG_DIR`` points elsewhere.
Every component's settings are a dataclass; ``load_config(cls, path_or_dict)`` fills one from YAML and
rejects unknown keys, so a typo in a preset is an error instead of a silently ignored setting.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


def config_dir() -> Path:
    env = os.environ.get("TORCHHAND_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "configs", here / "configs"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        "torchhand cannot find its configs/ directory; install from a clone (pip install -e .) "
        "or set TORCHHAND_CONFIG_DIR"
    )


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
