"""Field encodings shared by every MAVLink encoder of this project."""

from __future__ import annotations


def cm_s_int16(v_mps: float) -> int:
    """A speed in m/s as the int16 cm/s of GLOBAL_POSITION_INT's vx, vy, vz (saturated)."""
    c = int(round(v_mps * 100.0))
    return -32768 if c < -32768 else (32767 if c > 32767 else c)
