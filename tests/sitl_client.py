"""A small plain-pymavlink client for the sitl tests (not a test module).

It listens like a ground station (``udpin`` on the vehicle's API remote port) and offers bounded
waits: every call takes a timeout and fails the test (AssertionError) when it passes.
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ml

ACC_MASK = 3135  # MAVSDK's acceleration-only type_mask


def port_is_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


class Client:
    """pymavlink ``udpin`` on 127.0.0.1:``port``, talking to system ``sysid`` as a GCS (245/190)."""

    def __init__(self, port: int, sysid: int = 1) -> None:
        assert port_is_free(port), f"port {port} is in use (pymavlink udpin would share it silently)"
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245,
                                               source_component=190, dialect="common")
        self.sysid = sysid
        self.setpoint: tuple[float, float, float] | None = None  # NED acceleration streamed by pump()
        self._last_sp = 0.0
        self.seen: list = []  # every message received (for the caller's checks)

    def close(self) -> None:
        self.conn.close()

    # ---- sending ----------------------------------------------------------------------------
    def send_acc_ned(self, a_ned: tuple[float, float, float]) -> None:
        nan = math.nan
        self.conn.mav.set_position_target_local_ned_send(0, self.sysid, 1, ml.MAV_FRAME_LOCAL_NED, ACC_MASK,
                                                         nan, nan, nan, nan, nan, nan, *a_ned, nan, nan)

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int:
        """COMMAND_LONG, retried every 0.5 s like MAVSDK; returns the ACK's MAV_RESULT."""
        p = list(params) + [math.nan] * (7 - len(params))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
            ack = self.wait("COMMAND_ACK", 0.5, lambda m: m.command == cmd)
            if ack is not None:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for command {cmd} within {timeout_s} s")

    # ---- receiving --------------------------------------------------------------------------
    def _poll(self) -> object | None:
        now = time.monotonic()
        if self.setpoint is not None and now - self._last_sp >= 0.05:
            self._last_sp = now
            self.send_acc_ned(self.setpoint)
        m = self.conn.recv_match(blocking=True, timeout=0.01)
        if m is not None and m.get_type() != "BAD_DATA":
            self.seen.append(m)
            if len(self.seen) > 20000:
                del self.seen[:10000]
            return m
        return None

    def wait(self, mtype: str, timeout_s: float, cond: Callable[[object], bool] | None = None) -> object | None:
        """The next ``mtype`` from our vehicle satisfying ``cond``, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self._poll()
            if m is not None and m.get_type() == mtype and m.get_srcSystem() == self.sysid:
                if cond is None or cond(m):
                    return m
        return None

    def expect(self, mtype: str, timeout_s: float, cond: Callable[[object], bool] | None = None, what: str = ""):
        m = self.wait(mtype, timeout_s, cond)
        assert m is not None, f"no {mtype} {what} within {timeout_s} s"
        return m

    def pump(self, seconds: float) -> list:
        """Receive (and stream the setpoint, if any) for ``seconds``; returns what arrived."""
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            m = self._poll()
            if m is not None and m.get_srcSystem() == self.sysid:
                out.append(m)
        return out

    def param(self, name: str, timeout_s: float = 3.0) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            m = self.wait("PARAM_VALUE", 0.5, lambda m: m.param_id == name)
            if m is not None:
                return m.param_value
        raise AssertionError(f"no PARAM_VALUE {name}")

    def set_param(self, name: str, value: float, timeout_s: float = 3.0) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.param_set_send(self.sysid, 1, name.encode(), value, ml.MAV_PARAM_TYPE_REAL32)
            m = self.wait("PARAM_VALUE", 0.5, lambda m: m.param_id == name)
            if m is not None:
                return m.param_value
        raise AssertionError(f"no PARAM_VALUE {name} after PARAM_SET")

    def heartbeat_mode(self, custom_mode: int, timeout_s: float = 3.0) -> object:
        return self.expect("HEARTBEAT", timeout_s, lambda m: m.custom_mode == custom_mode, f"with mode {custom_mode:#x}")
