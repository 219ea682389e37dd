"""Recording: every run as one folder holding ``manifest.json``, a MAVLink ``.tlog`` and an MCAP
of the ground station's inputs and decisions. See ``docs/recording.md``."""

from cduuf_mav.recording.manifest import Manifest, RecordingError, read_manifest
from cduuf_mav.recording.recorder import Recorder, default_folder

__all__ = ["Manifest", "Recorder", "RecordingError", "default_folder", "read_manifest"]
