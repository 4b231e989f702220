"""What a camera source string names; the profile validates with it and the camera opens by it."""

from __future__ import annotations

TWIN = "twin"
KINDS = ("twin", "device", "pipeline", "url", "file")


def source_kind(source: str | int) -> str:
    """twin, device (an index: "0" = /dev/video0), pipeline (GStreamer, has '!'), url or file."""
    s = str(source).strip()
    if s == TWIN:
        return "twin"
    if s.isdigit():
        return "device"
    if "!" in s:
        return "pipeline"
    if "://" in s:
        return "url"
    return "file"
