"""Replay: recordings (or third-party ``.tlog`` files through a mapping) fed back through the
controller, compared with what was commanded; and live re-emission of recorded MAVLink.
See ``docs/recording.md``."""

from cduuf_mav.replay.engine import ReplayInput, ReplayReport, load_recording, replay_inputs
from cduuf_mav.replay.run import ReplayRun, run_replay, write_outputs

__all__ = ["ReplayInput", "ReplayReport", "ReplayRun", "load_recording", "replay_inputs", "run_replay", "write_outputs"]
