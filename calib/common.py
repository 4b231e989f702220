"""What every calibration command shares: the user-error type, progress display, the profile.

Decisions, documented:
- A mistake the user can fix (bad flag value, missing file, unreachable server, a measurement
  that cannot give an answer) is a ``CalibError`` (a ``ValueError``): the CLI prints it as one
  ``error:`` line and exits 2. Anything else is a bug and keeps its traceback.
- Progress goes to stderr (tqdm), so ``--json`` output on stdout stays one clean object; it is on
  by default only when stderr is a terminal (``--progress`` / ``--no-progress`` override).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

T = TypeVar("T")

DEFAULT_WHEELBASE_M = 0.325


class CalibError(ValueError):
    """A calibration that cannot go on; the message is one line saying what to do."""


def progress_enabled(flag: bool | None) -> bool:
    """``--progress``/``--no-progress`` if given, else on when stderr is a terminal."""
    return sys.stderr.isatty() if flag is None else flag


def progress(items: Iterable[T] | None = None, *, total: float | None = None, desc: str = "",
             enabled: bool = True, unit: str = "it") -> Any:
    """A tqdm bar on stderr (a no-op bar when disabled)."""
    return tqdm(items, total=total, desc=desc, unit=unit, file=sys.stderr, disable=not enabled,
                leave=False, dynamic_ncols=True)


def iterate(items: Iterable[T], desc: str, enabled: bool) -> Iterator[T]:
    yield from progress(items, desc=desc, enabled=enabled)


def load(path: str | Path):
    """The validated profile (``onboard.profile.load_profile``), as a CalibError on failure."""
    from onboard.profile import ProfileError, load_profile

    try:
        return load_profile(path)
    except ProfileError as e:
        raise CalibError(" / ".join(e.problems)) from None


def profile_file(path: str | Path) -> Path:
    """``DIR`` or ``DIR/car.toml`` -> the file path."""
    p = Path(path).expanduser()
    return p / "car.toml" if p.is_dir() else p


def wheelbase_m(profile: Any) -> float:
    """The car's wheelbase from the profile, wherever this version of the schema keeps it."""
    car = getattr(profile, "car", None)
    if car is not None and getattr(car, "wheelbase_m", None):
        return float(car.wheelbase_m)
    mav = getattr(getattr(profile, "vehicle", None), "mavlink", None)
    if mav is not None and getattr(mav, "wheelbase_m", None):
        return float(mav.wheelbase_m)
    return DEFAULT_WHEELBASE_M


def summary(doc: str | None) -> str:
    """A module docstring's first paragraph, as plain text for ``--help``."""
    first = (doc or "").split("\n\n")[0]
    return " ".join(first.replace("``", "").split())


def print_json(obj: dict[str, Any]) -> None:
    print(json.dumps(obj, allow_nan=False))


def rounded(value: float, digits: int = 6) -> float:
    """Numbers written to the profile: enough digits, no float noise."""
    return float(f"{value:.{digits}g}")
