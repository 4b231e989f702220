"""Writing a car profile back as commented TOML: every field, its default and a one-line
comment taken from the field's own description (the schema is the one place help text lives);
the text loads back equal."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from onboard.profile.loading import model_type
from onboard.profile.schema import PROFILE_NAME, Profile

# Example values written (commented out) for optional fields that are unset.
_EXAMPLES: dict[str, Any] = {
    "CameraConfig.capture_width": 640,
    "CameraConfig.capture_height": 480,
    "CameraConfig.distortion": [-0.28, 0.07, 0.0, 0.0, 0.0],
    "CameraConfig.intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0,
                                "width": 640, "height": 480},
    "Intrinsics.width": 640,
    "Intrinsics.height": 480,
    "CloudConfig.token_file": "token.txt",
    "CloudConfig.tls_ca": "ca.pem",
    "RouterConfig.onnx": "router.onnx",
    "ControlConfig.route": "route.json",
    "MavlinkConfig.rc_override_time_s": 0.5,
    "MavlinkConfig.rc_full_throttle_mps": 3.0,
    "VescConfig.bitrate": 500000,
    "VescConfig.arm_min_battery_V": 10.5,
}

_SKIP = {"MavlinkConfig": {"url"}, "VescConfig": {"url"}}  # one URL per car: vehicle.url
_FIRST = {"VehicleConfig": ("link", "url")}

_HEADER = """\
# UniLCD car profile (TOML). Load it with: python -m onboard drive --profile {name}
# Every field is listed with its default; delete what you do not change. Units are in the
# names (_m metres, _s seconds, _hz Hz, _mps m/s, _rad radians, _J joules). Relative paths
# resolve against this file's folder. Unknown keys are errors, so a typo cannot go unnoticed.
"""


def render_profile_toml(profile: Profile, relative_to: str | Path | None = None) -> str:
    """The profile as commented TOML, every field with a one-line comment; loads back equal.

    Paths inside ``relative_to`` (the folder the file will live in) are written relative to it,
    all others absolute.
    """
    rel = Path(relative_to).resolve() if relative_to is not None else None
    name = str(rel / PROFILE_NAME) if rel is not None else PROFILE_NAME
    out = [_HEADER.format(name=name).rstrip()]
    for key, info in Profile.model_fields.items():
        out.append("")
        _render_table(out, key, getattr(profile, key), info.description, rel)
    return "\n".join(out).rstrip() + "\n"


def _help(model: type[BaseModel], name: str, info: Any) -> str:
    text = info.description
    if not text:
        raise AssertionError(f"no help text for {model.__name__}.{name}")  # caught by tests
    return " ".join(str(text).split())


def _render_table(out: list[str], table: str, model: BaseModel, doc: str | None,
                  rel: Path | None, commented: bool = False) -> None:
    cls = type(model)
    c = "# " if commented else ""
    if doc:
        out.append(f"# {doc}")
    out.append(f"{c}[{table}]")
    fields = dict(cls.model_fields)
    skip = _SKIP.get(cls.__name__, set())
    first = _FIRST.get(cls.__name__, ())
    order = [*first, *(n for n in fields if n not in first)]
    subtables = []
    for name in order:
        if name in skip:
            continue
        info = fields[name]
        key = info.alias or name
        value = getattr(model, name)
        if isinstance(value, BaseModel) or (value is None and model_type(info.annotation)):
            subtables.append((key, name, info, value))
            continue
        out.append(f"# {_help(cls, name, info)}")
        if value is None:
            example = _EXAMPLES.get(f"{cls.__name__}.{name}", "")
            out.append(f"# {key} = {_toml_value(example, rel)}")
        else:
            out.append(f"{c}{key} = {_toml_value(value, rel)}")
    for key, name, info, value in subtables:
        out.append("")
        doc = _help(cls, name, info)
        if value is None:
            example = model_type(info.annotation).model_validate(
                _EXAMPLES[f"{cls.__name__}.{name}"])
            _render_table(out, f"{table}.{key}", example, f"{doc} (unset; uncomment to set)",
                          rel, commented=True)
        else:
            _render_table(out, f"{table}.{key}", value, doc, rel, commented)


def _toml_value(value: Any, rel: Path | None) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, Path):
        if rel is not None and value.is_absolute() and value.is_relative_to(rel):
            value = value.relative_to(rel).as_posix() or "."
        return json.dumps(str(value))
    if isinstance(value, str):
        if rel is not None and os.path.isabs(value) and Path(value).is_relative_to(rel):
            value = Path(value).relative_to(rel).as_posix()  # a camera file, a route file
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v, rel) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} to TOML")

