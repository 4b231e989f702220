"""Write calibrated values into a car profile, keeping everything else, comments included.

``update_profile(path, {"camera": {"distortion": [...]}, "camera.intrinsics": {"fx": ...}})``
sets each key of each table (dotted table paths, plain values) and validates the new text as
``onboard.profile.load_profile`` would, before any file is touched; a result that does not
validate is raised as one line and nothing is written. Then the original is copied to a
timestamped backup and the new text replaces it atomically.

Decisions, documented:
- Values already in the file are replaced in place with tomlkit, which keeps the comment above
  each key, trailing comments and the layout.
- ``onboard init`` writes unset settings commented out (``# distortion = [...]``, a whole
  ``# [camera.intrinsics]`` block). A key that is missing is written where its commented line is
  (the comment is uncommented); a table whose header is commented out is uncommented in place.
  Only when neither exists is a line or table appended, after the last key of its table (a new
  table after its parent's last sub-table). tomlkit alone would append after the next table's
  doc comment.
- A command may change only its own section: any difference outside the tables it names is a bug
  and refuses the write.
- A profile without write permission (``chmod 0444``) is refused, not replaced: replacing a file
  needs only a writable folder, so the file's own mode bits are checked (root included). The new
  file gets the original's mode and owner (a 0600 profile stays 0600); it is created 0600, so it
  is never readable by others while it is written.
- A write that fails (disk full, a folder that became read-only) removes its temporary file and
  the backup it made: the profile is as it was and nothing stray is left beside it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomlkit

from calib.common import CalibError, profile_file

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\"]+)\s*\]\s*(#.*)?$")
_COMMENTED_HEADER = re.compile(r"^\s*#\s*\[\s*([A-Za-z0-9_.\-]+)\s*\]\s*$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")
_COMMENTED_KEY = re.compile(r"^(\s*)#\s*([A-Za-z0-9_\-]+)\s*=")
_UNSET_NOTE = " (unset; uncomment to set)"


@dataclass(frozen=True)
class Written:
    path: Path
    backup: Path
    profile: Any  # the re-validated onboard.profile.Profile


def update_profile(path: str | Path, updates: dict[str, dict[str, Any]]) -> Written:
    """Set ``updates`` (table path -> key -> value) in the profile file, validated, backed up."""
    path = profile_file(path)
    try:
        original = path.read_text(encoding="utf-8")
        mode = path.stat()
    except OSError as e:
        raise CalibError(f"cannot read profile {path}: {e.strerror or e}") from None
    refuse_read_only(path, mode)
    text = edit_text(original, updates, where=str(path))
    check_only_sections(original, text, {t.split(".")[0] for t in updates}, str(path))
    validate_text(text, path)
    backup = _backup(path)
    try:
        _write_atomic(path, text, mode)
    except CalibError:
        backup.unlink(missing_ok=True)  # the profile is untouched: its backup is not needed
        raise
    from onboard.profile import load_profile

    return Written(path, backup, load_profile(path))


def refuse_read_only(path: Path, st: os.stat_result) -> None:
    """A profile its owner made read-only is not replaced (root would be allowed to)."""
    if not st.st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH) or not os.access(path,
                                                                                     os.W_OK):
        raise CalibError(f"profile {path} is read-only (mode {stat.S_IMODE(st.st_mode):04o}); "
                         f"nothing written: make it writable (chmod u+w {path}) to calibrate")


def validate_text(text: str, path: Path) -> None:
    """The new text must load as the profile file would (paths relative to its folder)."""
    from onboard.profile import ProfileError, profile_from_dict

    try:
        profile_from_dict(tomllib.loads(text), base_dir=path.resolve().parent, where=str(path))
    except ProfileError as e:
        raise CalibError(f"the calibrated values do not validate, {path} left as it was: "
                         + " / ".join(e.problems)) from None


def edit_text(text: str, updates: dict[str, dict[str, Any]], where: str = "profile") -> str:
    """The profile text with ``updates`` applied (see the module docstring)."""
    try:
        doc = tomlkit.parse(text)
    except Exception as e:  # tomlkit raises its own ParseError subclasses
        raise CalibError(f"{where}: not valid TOML: {e}") from None
    lines = text.splitlines()
    for table, values in updates.items():
        existing = _lookup(doc, table)
        if existing is not None and _find_header(lines, table) is None:
            continue  # an inline or implicit table: tomlkit sets its keys below
        lines = _ensure_table(lines, table)
        for key in values:
            if existing is None or key not in existing:
                lines = _ensure_key(lines, table, key, values[key])
    new_text = "\n".join(lines) + ("\n" if text.endswith("\n") or not text else "")
    doc = tomlkit.parse(new_text)
    for table, values in updates.items():
        node = _lookup(doc, table)
        if node is None:
            node = _create(doc, table)
        for key, value in values.items():
            node[key] = value
    return tomlkit.dumps(doc)


def check_only_sections(before: str, after: str, sections: set[str], where: str) -> None:
    """Refuse an edit that changed anything outside ``sections`` (top-level tables)."""
    a, b = tomllib.loads(before), tomllib.loads(after)
    changed = {k for k in set(a) | set(b) if a.get(k) != b.get(k)}
    if not changed <= sections:
        raise CalibError(f"{where}: internal error: the edit would change "
                         f"{sorted(changed - sections)}; nothing written")


# -- text-level placement ------------------------------------------------------------------

def _lookup(doc: Any, table: str) -> Any:
    node = doc
    for part in table.split("."):
        if not hasattr(node, "get") or part not in node:
            return None
        node = node[part]
    return node if hasattr(node, "keys") else None


def _create(doc: Any, table: str) -> Any:
    node = doc
    for part in table.split("."):
        if part not in node:
            node[part] = tomlkit.table()
        node = node[part]
    return node


def _find_header(lines: list[str], table: str) -> int | None:
    for i, line in enumerate(lines):
        m = _HEADER.match(line)
        if m and m.group(1).replace('"', "") == table:
            return i
    return None


def _region_end(lines: list[str], start: int) -> int:
    """Index of the next table header (commented or not) after ``start``, or len(lines)."""
    for i in range(start + 1, len(lines)):
        if _HEADER.match(lines[i]) or _COMMENTED_HEADER.match(lines[i]):
            return i
    return len(lines)


def _last_key_line(lines: list[str], start: int, end: int) -> int:
    """The last line of the table's own content (its header when it has no key)."""
    last = start
    for i in range(start + 1, end):
        stripped = lines[i].strip()
        if stripped and not stripped.startswith("#"):
            last = i
    return last


def _ensure_table(lines: list[str], table: str) -> list[str]:
    if _find_header(lines, table) is not None:
        return lines
    for i, line in enumerate(lines):
        m = _COMMENTED_HEADER.match(line)
        if m and m.group(1) == table:
            out = list(lines)
            out[i] = f"[{table}]"
            if i > 0 and out[i - 1].endswith(_UNSET_NOTE):
                out[i - 1] = out[i - 1][: -len(_UNSET_NOTE)]
            return out
    parent = table.rpartition(".")[0]
    at = len(lines)
    if parent:
        spots = [i for i, line in enumerate(lines) if (m := _HEADER.match(line))
                 and (m.group(1) == parent or m.group(1).startswith(parent + "."))]
        if spots:
            last = spots[-1]
            at = _last_key_line(lines, last, _region_end(lines, last)) + 1
    return [*lines[:at], "", f"[{table}]", *lines[at:]]


def _ensure_key(lines: list[str], table: str, key: str, value: Any) -> list[str]:
    start = _find_header(lines, table)
    end = _region_end(lines, start)
    for i in range(start + 1, end):
        m = _KEY.match(lines[i])
        if m and m.group(1) == key:
            return lines
    rendered = f"{key} = {tomlkit.item(value).as_string()}"
    out = list(lines)
    for i in range(start + 1, end):
        m = _COMMENTED_KEY.match(lines[i])
        if m and m.group(2) == key:
            out[i] = m.group(1) + rendered
            return out
    at = _last_key_line(lines, start, end) + 1
    out.insert(at, rendered)
    return out


# -- files ---------------------------------------------------------------------------------

def _backup(path: Path) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    backup = path.with_name(f"{path.name}.{stamp}.bak")
    n = 1
    while backup.exists():
        backup = path.with_name(f"{path.name}.{stamp}-{n}.bak")
        n += 1
    try:
        shutil.copy2(path, backup)
    except OSError as e:
        raise CalibError(f"cannot back up {path} to {backup}: {e.strerror or e}") from None
    return backup


def _write_atomic(path: Path, text: str, original: os.stat_result) -> None:
    """Replace ``path`` by ``text`` with the original's mode and owner; on failure nothing of
    the attempt is left (the temporary file is removed) and ``path`` is unchanged."""
    tmp = path.with_name(f".{path.name}.calib.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            _keep_owner(tmp, original)
            os.chmod(tmp, stat.S_IMODE(original.st_mode))
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
    except OSError as e:
        raise CalibError(f"cannot write {path}: {e.strerror or e}; it was left as it was"
                         ) from None


def _keep_owner(tmp: Path, original: os.stat_result) -> None:
    """The original's owner and group; a user who may not give a file away keeps their own."""
    if (original.st_uid, original.st_gid) == (os.geteuid(), os.getegid()):
        return
    try:
        os.chown(tmp, original.st_uid, original.st_gid)
    except PermissionError:
        with contextlib.suppress(PermissionError):
            os.chown(tmp, -1, original.st_gid)  # a group of our own may still be kept
