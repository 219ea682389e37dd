"""The emulated autopilot's parameters (PX4 param protocol: names <= 16 chars, values as float).

Landing features appear as ``LF_<FEATURE NAME UPPERCASE>`` (``LF_SIZE_M`` UAV diagonal in m,
``LF_ENERGY_WH`` rated battery energy in Wh). ``CDUUF_ACC_MAX`` is the paper's xi (per-axis
acceleration limit, m/s^2), mirrored in PX4's ``MPC_ACC_HOR_MAX`` (and ``MPC_ACC_UP_MAX`` /
``MPC_ACC_DOWN_MAX``): setting any of them sets all of them. ``COM_OF_LOSS_T`` is the offboard
loss timeout in s. The rest are what MAVSDK and QGroundControl expect to find.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

from pymavlink.dialects.v20 import common as ml

REAL32 = ml.MAV_PARAM_TYPE_REAL32
INT32 = ml.MAV_PARAM_TYPE_INT32

ACC_ALIASES = ("CDUUF_ACC_MAX", "MPC_ACC_HOR_MAX", "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX")


class ParamError(ValueError):
    """A parameter name or value that cannot be stored."""


def _defaults(sysid: int) -> dict[str, tuple[float, int]]:
    return {
        "CDUUF_ACC_MAX": (10.0, REAL32),
        "MPC_ACC_HOR_MAX": (10.0, REAL32),
        "MPC_ACC_UP_MAX": (10.0, REAL32),
        "MPC_ACC_DOWN_MAX": (10.0, REAL32),
        "COM_OF_LOSS_T": (1.0, REAL32),
        "COM_OBL_RC_ACT": (0.0, INT32),  # 4: land at once; any other value: hold, then land
        "CDUUF_FS_HOLD_T": (5.0, REAL32),  # s in HOLD after offboard loss before LAND
        "COM_DISARM_LAND": (2.0, REAL32),
        "MIS_TAKEOFF_ALT": (2.5, REAL32),
        "MPC_LAND_SPEED": (0.7, REAL32),
        "MPC_TKO_SPEED": (1.5, REAL32),
        "MPC_XY_VEL_MAX": (12.0, REAL32),
        "MPC_Z_VEL_MAX_UP": (3.0, REAL32),
        "MPC_Z_VEL_MAX_DN": (1.5, REAL32),
        "CAL_ACC0_ID": (1310988.0, INT32),
        "CAL_GYRO0_ID": (1310988.0, INT32),
        "CAL_MAG0_ID": (197388.0, INT32),
        "SYS_HITL": (0.0, INT32),
        "SYS_AUTOSTART": (10040.0, INT32),
        "MAV_SYS_ID": (float(sysid), INT32),
        "MAV_TYPE": (float(ml.MAV_TYPE_QUADROTOR), INT32),
        "BAT1_CAPACITY": (5000.0, REAL32),
        "BAT1_N_CELLS": (4.0, INT32),
        "SIM_WIND_MPS": (0.0, REAL32),
        "SIM_NOISE_M": (0.0, REAL32),
    }


class ParamStore:
    """Ordered parameters (index = insertion order, as PARAM_VALUE.param_index reports)."""

    def __init__(self, sysid: int, features: Mapping[str, float] | None = None,
                 overrides: Mapping[str, float] | None = None) -> None:
        self._values: dict[str, tuple[float, int]] = _defaults(sysid)
        for name, value in (features or {}).items():
            pname = "LF_" + name.upper()
            if len(pname) > 16:
                raise ParamError(f"feature {name!r}: parameter name {pname!r} is longer than 16 chars")
            self._values[pname] = (float(value), REAL32)
        for name, value in (overrides or {}).items():  # unknown names are typos: rejected
            self.set(name, float(value))
        self._names = list(self._values)
        self._index = {n: i for i, n in enumerate(self._names)}

    def __len__(self) -> int:
        return len(self._names)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def get(self, name: str) -> float:
        """The value of ``name``; KeyError if unknown."""
        return self._values[name][0]

    def entry(self, name: str) -> tuple[float, int, int]:
        """(value, MAV_PARAM_TYPE, index) of ``name``; KeyError if unknown."""
        v, t = self._values[name]
        return v, t, self._index[name]

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def set(self, name: str, value: float, create: bool = False) -> list[str]:
        """Set ``name``; returns the names changed (aliases of the acceleration limit included).
        Raises ParamError for unknown names (unless ``create``), non-finite or out-of-range values."""
        if not isinstance(value, float) or not math.isfinite(value):
            raise ParamError(f"{name}: value must be a finite float, got {value!r}")
        if name not in self._values and not create:
            raise ParamError(f"unknown parameter {name!r}")
        if name in ACC_ALIASES:
            if not 0.0 < value <= 1000.0:
                raise ParamError(f"{name}: acceleration limit must be in (0, 1000] m/s^2")
            for a in ACC_ALIASES:
                self._values[a] = (value, REAL32)
            return list(ACC_ALIASES)
        if name == "COM_OF_LOSS_T" and not 0.0 < value <= 60.0:
            raise ParamError("COM_OF_LOSS_T must be in (0, 60] s")
        if name.startswith("LF_") and value < 0.0:
            raise ParamError(f"{name}: landing features must be >= 0")
        is_new = name not in self._values
        typ = self._values.get(name, (0.0, REAL32))[1]
        if typ == INT32:
            value = float(round(value))
        self._values[name] = (value, typ)
        if is_new:  # appended: existing indices never move
            self._names.append(name)
            self._index[name] = len(self._names) - 1
        return [name]
