"""Recording: every run as one folder holding ``manifest.json``, a MAVLink ``.tlog`` and an MCAP
of the ground station's inputs and decisions. See ``docs/recording.md``.

``Recorder`` and ``default_folder`` are imported on first use (the recorder's writers are not
needed by ``cduuf replay``, which only reads)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from cduuf_mav.recording.manifest import Manifest, RecordingError, read_manifest

if TYPE_CHECKING:
    from cduuf_mav.recording.recorder import Recorder, default_folder

__all__ = ["Manifest", "Recorder", "RecordingError", "default_folder", "read_manifest"]


def __getattr__(name: str) -> Any:
    if name in ("Recorder", "default_folder"):
        from cduuf_mav.recording import recorder

        return getattr(recorder, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
