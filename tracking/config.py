"""What the frozen config dataclasses of `tracking/` share (BlobConfig, StereoConfig, WindowConfig, RenderConfig)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, TypeVar

C = TypeVar("C")


def config_from_dict(cls: type[C], values: dict[str, Any]) -> C:
    """A config `cls` from a plain dict (e.g. a TOML table); unknown keys are rejected by name."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown key(s) {unknown}; expected some of {sorted(known)}")
    return cls(**values)
