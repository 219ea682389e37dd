"""A small plain-pymavlink client for the sitl tests (not a test module).

It listens like a ground station (``udpin`` on the vehicle's API remote port) and offers bounded
waits: every call takes a timeout and fails the test (AssertionError) when it passes. Beside it,
what several sitl test files share: the double-integrator check of the telemetry and the
hostile datagrams of every reject category.
"""

from __future__ import annotations

import math
import os
import random
import socket
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
import pytest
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


def check_double_integrator(samples, a_ned, t_from_ms):
    """Pairs of consecutive-ish samples after ``t_from_ms`` obey the integrator; returns count."""
    ss = [m for m in samples if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= t_from_ms]
    assert len(ss) >= 20, f"too few LOCAL_POSITION_NED samples: {len(ss)}"
    checked = 0
    for m1, m2 in zip(ss, ss[5:]):
        dt = (m2.time_boot_ms - m1.time_boot_ms) / 1000.0
        if dt <= 0:
            continue
        for k, (p1, v1, p2, v2) in enumerate(((m1.x, m1.vx, m2.x, m2.vx), (m1.y, m1.vy, m2.y, m2.vy),
                                              (m1.z, m1.vz, m2.z, m2.vz))):
            assert v2 - v1 == pytest.approx(a_ned[k] * dt, abs=0.05), (k, dt)
            assert p2 == pytest.approx(p1 + v1 * dt + 0.5 * a_ned[k] * dt * dt, abs=0.1), (k, dt)
        checked += 1
    return checked


NAN, INF = math.nan, math.inf


def hostile_datagrams(rng: random.Random, sysid: int) -> list[tuple[str, bytes]]:
    """(kind expected to be counted, datagram) for every hostile category."""
    mav = ml.MAVLink(None, srcSystem=66, srcComponent=1)

    def pk(msg) -> bytes:
        return bytes(msg.pack(mav))

    def sp(*acc, mask=3135, target=sysid, frame=ml.MAV_FRAME_LOCAL_NED):
        return pk(mav.set_position_target_local_ned_encode(0, target, 1, frame, mask, 0, 0, 0, 0, 0, 0, *acc, 0, 0))

    good = sp(0.0, 0.0, 0.0)
    out: list[tuple[str, bytes]] = []
    for _ in range(1500):  # random bytes without a magic byte
        n = rng.randint(1, 300)
        out.append(("garbage", bytes(b if b not in (0xFD, 0xFE) else 0 for b in rng.randbytes(n))))
    out += [("garbage", b"")] * 100
    for _ in range(1500):  # truncated frames
        out.append(("truncated", good[: rng.randint(1, len(good) - 1)]))
    for _ in range(1500):  # bad CRC
        b = bytearray(good)
        b[-1] ^= 0x5A
        out.append(("bad_crc", bytes(b)))
    for _ in range(1000):  # unknown message id 60000 (a well-formed v2 header)
        payload = rng.randbytes(20)
        hdr = bytes([0xFD, len(payload), 0, 0, 7, 66, 1, 0x60, 0xEA, 0x00])
        out.append(("unknown_msg", hdr + payload + b"\x00\x00"))
    for acc in ((NAN, 0.0, 0.0), (0.0, INF, 0.0), (0.0, 0.0, -INF), (1e9, 0.0, 0.0), (0.0, -3e38, 0.0)):
        out += [("bad_setpoint", sp(*acc))] * 300
    out += [("bad_setpoint", sp(1.0, 0.0, 0.0, mask=3135 | 512))] * 200  # force bit
    out += [("bad_setpoint", sp(1.0, 0.0, 0.0, mask=0b111111111))] * 200  # nothing used
    out += [("bad_setpoint", sp(1.0, 0.0, 0.0, frame=ml.MAV_FRAME_GLOBAL))] * 200
    out += [("other_target", sp(5.0, 5.0, 5.0, target=sysid + 7))] * 500  # valid, for another vehicle
    out += [("bad_command", pk(mav.command_long_encode(sysid, 1, 400, 0, 5.0, 0, 0, 0, 0, 0, 0)))] * 300
    out += [("bad_command", pk(mav.command_long_encode(sysid, 1, 176, 0, NAN, INF, 0, 0, 0, 0, 0)))] * 300
    out += [("bad_command", pk(mav.command_long_encode(sysid, 1, 512, 0, NAN, 0, 0, 0, 0, 0, 0)))] * 300
    out += [("unsupported_cmd", pk(mav.command_long_encode(sysid, 1, 31999, 0, 1, 2, 3, 4, 5, 6, 7)))] * 300
    out += [("bad_param", pk(mav.param_set_encode(sysid, 1, b"CDUUF_ACC_MAX", NAN, 9)))] * 300
    out += [("bad_param", pk(mav.param_set_encode(sysid, 1, b"COM_OF_LOSS_T", -5.0, 9)))] * 300
    out += [("bad_param", pk(mav.param_set_encode(sysid, 1, b"NO_SUCH_PARAM", 1.0, 9)))] * 300
    out += [("bad_param", pk(mav.param_request_read_encode(sysid, 1, b"", 30000)))] * 300
    rng.shuffle(out)
    return out
