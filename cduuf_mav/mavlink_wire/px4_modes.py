"""PX4's flight modes and their HEARTBEAT ``custom_mode`` encoding.

PX4 packs ``custom_mode = main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h): the emulator
sends it, the links read it back, the recording hook writes it. :class:`FlightMode` names the
modes the emulator's mode machine implements; MAV_CMD_DO_SET_MODE asks for one by
(base_mode, main_mode, sub_mode) (:func:`mode_from_do_set_mode`).
"""

from __future__ import annotations

import enum

# main modes (PX4_CUSTOM_MAIN_MODE_*)
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7

# AUTO sub modes (PX4_CUSTOM_SUB_MODE_AUTO_*)
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6

_MAIN_NAMES = {MAIN_MANUAL: "manual", MAIN_ALTCTL: "altctl", MAIN_POSCTL: "posctl", MAIN_AUTO: "auto",
               MAIN_ACRO: "acro", MAIN_OFFBOARD: "offboard", MAIN_STABILIZED: "stabilized"}
_AUTO_SUB_NAMES = {SUB_AUTO_READY: "ready", SUB_AUTO_TAKEOFF: "takeoff", SUB_AUTO_LOITER: "hold",
                   SUB_AUTO_MISSION: "mission", SUB_AUTO_RTL: "rtl", SUB_AUTO_LAND: "land"}


def custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode for a (main, sub) mode."""
    return (main_mode << 16) | (sub_mode << 24)


def decode_custom_mode(mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) from a HEARTBEAT.custom_mode."""
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


def is_offboard(mode: int) -> bool:
    """A HEARTBEAT.custom_mode in PX4's OFFBOARD main mode."""
    return ((mode >> 16) & 0xFF) == MAIN_OFFBOARD


def mode_name(mode: int) -> str:
    """A short name of a PX4 custom_mode: the AUTO sub mode's (``hold``, ``land``, ...) or the
    main mode's (``offboard``, ``posctl``, ...); ``auto.N`` / ``mode.N`` for others."""
    main, sub = decode_custom_mode(mode)
    if main == MAIN_AUTO:
        return _AUTO_SUB_NAMES.get(sub, f"auto.{sub}")
    return _MAIN_NAMES.get(main, f"mode.{main}")


class FlightMode(enum.Enum):
    """The modes the emulator implements; value = (main_mode, sub_mode)."""

    POSCTL = (MAIN_POSCTL, 0)
    OFFBOARD = (MAIN_OFFBOARD, 0)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    RTL = (MAIN_AUTO, SUB_AUTO_RTL)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return custom_mode(main, sub)


AUTO_MISSION_MODE = custom_mode(MAIN_AUTO, SUB_AUTO_MISSION)
"""custom_mode of AUTO.MISSION (a PX4 boat following its mission)."""


def mode_from_do_set_mode(base_mode: float, main_mode: float, sub_mode: float) -> FlightMode | None:
    """The mode a MAV_CMD_DO_SET_MODE (176) asks for, or None if it is not one we implement.

    ``base_mode`` must have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1); MAVSDK sends p1 = 129 and
    leaves unused params NaN. Manual-ish modes (MANUAL, ALTCTL, STABILIZED, POSCTL) all map to
    POSCTL, which holds position with no RC (the emulator has no stick input)."""
    try:
        b, m = int(base_mode), int(main_mode)
    except (ValueError, OverflowError):
        return None
    if not b & 1:
        return None
    s = 0
    if sub_mode == sub_mode:  # not NaN
        try:
            s = int(sub_mode)
        except (ValueError, OverflowError):
            return None
    if m == MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    if m in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_STABILIZED):
        return FlightMode.POSCTL
    if m == MAIN_AUTO:
        return {
            SUB_AUTO_LOITER: FlightMode.HOLD,
            SUB_AUTO_TAKEOFF: FlightMode.TAKEOFF,
            SUB_AUTO_LAND: FlightMode.LAND,
            SUB_AUTO_RTL: FlightMode.RTL,
            SUB_AUTO_READY: FlightMode.HOLD,
            0: FlightMode.HOLD,
        }.get(s)
    return None
