"""Reading a car profile: TOML -> validated ``Profile``, with one line per problem.

A bad profile fails at load with one line per problem, naming the file, the field path, the
value and what is accepted (``ProfileError``, a ``ValueError``: the CLI prints it, exit 2).
Relative paths resolve against the profile file's folder (against the working directory for a
profile built in code), so a car folder can be moved as a whole.
"""

from __future__ import annotations

import difflib
import json
import re
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from onboard.profile.schema import (
    BACKENDS,
    LOCKSTEP_SLEW_MIN,
    PROFILE_NAME,
    TWIN_URLS,
    Profile,
)
from onboard.sensors.camera_source import TWIN

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


class ProfileError(ValueError):
    """A profile that cannot be used; ``str()`` is one line per problem, ``problems`` lists them."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = problems or [message]


def profile_from_dict(data: dict[str, Any], *, base_dir: str | Path | None = None,
                      where: str = "profile") -> Profile:
    """Validate a parsed profile; relative paths resolve against ``base_dir`` (default: cwd)."""
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    try:
        return Profile.model_validate(data, context={"base_dir": base})
    except ValidationError as e:
        problems = [f"{where}: {p}" for p in _describe(e)]
        raise ProfileError("\n".join(problems), problems) from None


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile file (or DIR/car.toml when given a folder)."""
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / PROFILE_NAME
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"profile {p} not found; create one with: python -m onboard init "
                           f"{p.parent}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ProfileError(f"cannot read profile {p}: {getattr(e, 'strerror', None) or e}"
                           ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{p}: not valid TOML: {e}") from None
    profile = profile_from_dict(data, base_dir=p.resolve().parent, where=str(p))
    profile._path = p.resolve()
    return profile


def default_profile(vehicle: str = "mavlink", base_dir: str | Path | None = None) -> Profile:
    """A real car's starting point (what ``init`` writes): camera 0, LiDAR /dev/ttyUSB0.

    Relative defaults (``telemetry.dir = "runs"``) resolve against ``base_dir`` (default: cwd).
    """
    _check_backend(vehicle)
    return profile_from_dict({"vehicle": {"backend": vehicle}}, base_dir=base_dir,
                             where="default profile")


def twin_profile(vehicle: str = "mavlink", url: str | None = None, link: str | None = None,
                 lockstep: bool = True, base_dir: str | Path | None = None) -> Profile:
    """Every sensor from the twin's link, the vehicle link to its mock autopilot or VESC; in
    lockstep the bridge's wall-clock slew limits are off (the twin models the actuators)."""
    return profile_from_dict(twin_profile_data(vehicle, url, link, lockstep), base_dir=base_dir,
                             where="twin profile")


def twin_profile_data(vehicle: str = "mavlink", url: str | None = None, link: str | None = None,
                      lockstep: bool = True) -> dict[str, Any]:
    """The settings ``twin_profile`` validates (a dict to adjust before validating)."""
    _check_backend(vehicle)
    data: dict[str, Any] = {
        "vehicle": {"backend": vehicle, "url": url or TWIN_URLS[vehicle]},
        "camera": {"source": TWIN}, "lidar": {"source": TWIN}, "odometry": {"source": TWIN},
        "twin": {"lockstep": lockstep}}
    if link is not None:
        data["twin"]["link"] = link
    if lockstep:
        data["vehicle"]["limits"] = {"steering_slew_rad_s": LOCKSTEP_SLEW_MIN,
                                     "accel_mps2": LOCKSTEP_SLEW_MIN,
                                     "decel_mps2": LOCKSTEP_SLEW_MIN}
    return data


def with_overrides(profile: Profile, overrides: dict[str, Any]) -> Profile:
    """The profile with dotted-path settings replaced (``{"router.kind": "cloud"}``; a value of
    None removes the setting), validated again as a whole, errors naming the override."""
    if not overrides:
        return profile
    data = profile.to_dict()
    for dotted, value in overrides.items():
        *tables, key = dotted.split(".")
        node = data
        for t in tables:
            node = node.setdefault(t, {})
        if value is None:
            node.pop(key, None)
        else:
            node[key] = str(value) if isinstance(value, Path) else value
    where = f"{profile.path or 'profile'} (with {', '.join(overrides)} from the command line)"
    base = profile.path.parent if profile.path is not None else None
    out = profile_from_dict(data, base_dir=base, where=where)
    out._path = profile.path
    return out


def _check_backend(vehicle: str) -> None:
    if vehicle not in BACKENDS:
        raise ProfileError(f"unknown vehicle backend {vehicle!r}: use one of {', '.join(BACKENDS)}")


def _describe(e: ValidationError) -> list[str]:
    """One line per pydantic error: the field path, the value, what is accepted."""
    lines = []
    for err in e.errors(include_url=False):
        loc = tuple(err["loc"])
        path = ".".join(str(p) for p in loc) or "(top level)"
        msg = err["msg"]
        for prefix in ("Value error, ", "Assertion failed, "):
            if msg.startswith(prefix):
                msg = msg[len(prefix):]
        msg = re.sub(r"^(Input|Tuple|List|Dictionary|String|Value) should", "should", msg)
        if err["type"] == "extra_forbidden":
            known = _known_keys(loc[:-1])
            close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
            hint = (f"did you mean {close[0]!r}?" if close
                    else f"known keys here: {', '.join(known)}")
            lines.append(f"{path}: unknown key; {hint}")
        elif err["type"] == "missing":
            lines.append(f"{path}: required; add it")
        elif err["type"] in ("value_error", "assertion_error") or isinstance(err.get("input"),
                                                                               dict):
            lines.append(f"{path}: {msg}")
        else:
            lines.append(f"{path} = {_short(err.get('input'))}: {msg}")
    return lines


def _short(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _known_keys(loc: tuple) -> list[str]:
    """The keys accepted by the table at ``loc`` (for 'did you mean')."""
    model: Any = Profile
    for part in loc:
        fields = _fields_by_key(model)
        info = fields.get(str(part))
        if info is None:
            return []
        model = model_type(info.annotation)
        if model is None:
            return []
    return sorted(_fields_by_key(model))


def _fields_by_key(model: type[BaseModel]) -> dict[str, Any]:
    return {(f.alias or name): f for name, f in model.model_fields.items()}


def model_type(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()):
        found = model_type(arg)
        if found is not None:
            return found
    return None

