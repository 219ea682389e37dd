"""PX4's flight modes and their HEARTBEAT ``custom_mode`` encoding.

PX4 packs ``custom_mode = main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h). The emulator's
mode machine uses the ``FlightMode`` names below; MAVSDK reads them back from the heartbeat.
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
        return (main << 16) | (sub << 24)


def encode_custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode for ``mode``."""
    return mode.custom_mode


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) from a HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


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
