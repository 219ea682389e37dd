"""Bridge: MAVLink boat stand-in -> bridge -> Zenoh -> fleet view (ports 21300-21399).

The stand-in is a small pymavlink boat (MAV_TYPE_SURFACE_BOAT, ArduPilot) in this file that
follows a circle and answers LF_* parameter reads. Tolerance: a published position is within
POS_TOL_M of a position the boat sent (GLOBAL_POSITION_INT quantises to 1e-7 deg ~ 1.1 cm).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.usv_bridge import UsvBridge, compass_to_enu_yaw, open_mavlink
from cduuf_mav.fleet_view import FleetView
from cduuf_mav.frames import enu_to_geodetic
from cduuf_mav.paths import CirclePath
from cduuf_mav.zenoh_config import ZenohOptions, open_session

DATUM = (30.5, 114.4, 0.0)
POS_TOL_M = 0.05
VEL_TOL_MPS = 0.02


def _wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


class BoatStandIn:
    """A pymavlink surface boat on ``udpout:127.0.0.1:port`` following ``path`` at ``rate_hz``."""

    def __init__(self, port: int, path: CirclePath, *, sysid: int = 7, rate_hz: float = 20.0,
                 params: dict[str, float] | None = None, battery_pct: int = 80) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        self.path, self.rate_hz = path, rate_hz
        self.params = params or {"LF_SIZE_M": 1.0, "LF_ENERGY_WH": 200.0}
        self.battery_pct = battery_pct
        self.sent: list[tuple[np.ndarray, np.ndarray]] = []  # (ENU position, ENU velocity)
        self.param_reads = 0
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> BoatStandIn:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(3)
        self.conn.close()

    def _run(self) -> None:
        mav = self.conn.mav
        period, k, next_t = 1.0 / self.rate_hz, 0, time.monotonic()
        while not self.stop.is_set():
            t = time.monotonic() - self.t0
            ms = int(t * 1000)
            if k % int(self.rate_hz) == 0:
                mav.heartbeat_send(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                   mavlink.MAV_STATE_ACTIVE)
                mav.battery_status_send(0, 0, 0, 2500, [12000] + [65535] * 9, 150, -1, -1, self.battery_pct)
            pos, vel, _ = self.path.state(t)
            lat, lon, alt = enu_to_geodetic(pos, DATUM)
            hdg = int(round(math.degrees(math.atan2(vel[0], vel[1])) * 100)) % 36000
            mav.local_position_ned_send(ms, pos[1], pos[0], -pos[2], vel[1], vel[0], -vel[2])
            mav.global_position_int_send(ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0,
                                         int(round(vel[1] * 100)), int(round(vel[0] * 100)), 0, hdg)
            self.sent.append((pos.copy(), vel.copy()))
            while True:  # answer parameter reads
                m = self.conn.recv_match(type=["PARAM_REQUEST_READ"], blocking=False)
                if m is None:
                    break
                pid = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\x00")
                if pid in self.params:
                    self.param_reads += 1
                    mav.param_value_send(pid.encode(), self.params[pid], mavlink.MAV_PARAM_TYPE_REAL32,
                                         len(self.params), sorted(self.params).index(pid))
            k += 1
            next_t += period
            self.stop.wait(max(0.0, next_t - time.monotonic()))

    def nearest_sent(self, pos: np.ndarray) -> tuple[float, np.ndarray]:
        d = [float(np.linalg.norm(p[:2] - pos[:2])) for p, _ in list(self.sent)]
        k = int(np.argmin(d))
        return d[k], self.sent[k][1]


# ---- message handling (no sockets) -----------------------------------------------------------
def _msg(m, src: int = 7):
    m._header = mavlink.MAVLink_header(m.id, srcSystem=src, srcComponent=1)
    return m


def test_compass_to_enu_yaw() -> None:
    assert compass_to_enu_yaw(0) == pytest.approx(math.pi / 2)  # north
    assert compass_to_enu_yaw(9000) == pytest.approx(0.0)  # east
    assert compass_to_enu_yaw(18000) == pytest.approx(-math.pi / 2)  # south
    assert compass_to_enu_yaw(65535) is None


def test_handle_rules_without_sockets() -> None:
    b = UsvBridge(None, 4, None, datum=DATUM, feature_overrides={"size_m": 2.0, "energy_wh": 300.0},
                  energy_from_battery=True, clock=lambda: 100.0, epoch_unix_s=90.0)
    gcs_hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    assert b.handle(_msg(gcs_hb, src=255)) is None and b.sysid is None  # a GCS is not the boat
    boat_hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SURFACE_BOAT, 3, 0, 0, mavlink.MAV_STATE_CRITICAL, 3)
    b.handle(_msg(boat_hb))
    assert b.sysid == 7
    b.handle(_msg(mavlink.MAVLink_battery_status_message(0, 0, 0, 0, [0] * 10, 0, 0, 0, 50)))
    lat, lon, alt = enu_to_geodetic((100.0, -50.0, 0.0), DATUM)
    gp = mavlink.MAVLink_global_position_int_message(1, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), 0, 100, -200, 0, 9000)
    st = b.handle(_msg(gp), now=100.0)
    assert st is not None and st.usv_id == 4 and st.t_s == pytest.approx(10.0)
    assert st.position_enu_m == pytest.approx((100.0, -50.0, 0.0), abs=POS_TOL_M)
    assert st.velocity_enu_mps == pytest.approx((-2.0, 1.0, 0.0))  # NED cm/s -> ENU m/s
    assert st.heading_enu_rad == pytest.approx(0.0)
    assert st.features == {"size_m": 2.0, "energy_wh": 150.0}  # 300 Wh x 50 %
    assert st.status == "degraded"
    assert b.handle(_msg(gp, src=9), now=101.0) is None and b.counts["ignored_sysid"] == 1
    bad = mavlink.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 0)
    assert b.handle(_msg(bad), now=102.0) is None and b.counts["bad_fix"] == 1
    # no GNSS for > 1 s: LOCAL_POSITION_NED, offset by the EKF origin
    b.local_origin_enu_m = (10.0, 20.0, 0.0)
    lp = mavlink.MAVLink_local_position_ned_message(1, 3.0, 4.0, 0.0, 0.5, 0.25, 0.0)
    st = b.handle(_msg(lp), now=105.0)
    assert st is not None and st.position_enu_m == pytest.approx((14.0, 23.0, 0.0))
    assert st.velocity_enu_mps == pytest.approx((0.25, 0.5, 0.0))


def test_waits_for_feature_params() -> None:
    b = UsvBridge(None, 1, None, datum=DATUM, clock=lambda: 0.0)
    b.handle(_msg(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SURFACE_BOAT, 3, 0, 0, 4, 3)))
    lat, lon, alt = enu_to_geodetic((1.0, 1.0, 0.0), DATUM)
    gp = _msg(mavlink.MAVLink_global_position_int_message(1, int(lat * 1e7), int(lon * 1e7), 0, 0, 0, 0, 0, 0))
    assert b.handle(gp, now=1.0) is None and b.missing_features == ["size_m", "energy_wh"]
    b.handle(_msg(mavlink.MAVLink_param_value_message(b"LF_SIZE_M", 0.8, 9, 2, 0)))
    b.handle(_msg(mavlink.MAVLink_param_value_message(b"LF_ENERGY_WH", 150.0, 9, 2, 1)))
    st = b.handle(gp, now=2.0)
    assert st is not None and st.features == {"size_m": pytest.approx(0.8), "energy_wh": 150.0}


# ---- over sockets ----------------------------------------------------------------------------
@pytest.mark.integration
def test_boat_to_bridge_to_fleet_view_positions_match() -> None:
    mav_port, z_port, fleet = 21301, 21302, "br-inproc"
    path = CirclePath(radius_m=16.25, omega_radps=0.1, center_m=(5.0, -3.0))
    pub_s = open_session(ZenohOptions.loopback(z_port))
    sub_s = open_session(ZenohOptions.loopback(z_port, listen=False))
    conn = open_mavlink(f"udpin:127.0.0.1:{mav_port}")
    stop = threading.Event()
    bridge = UsvBridge(conn, 3, pub_s, datum=DATUM, fleet=fleet)  # features from LF_* params
    view = FleetView(sub_s, fleet, usv_ids=[3], stale_after_s=0.5)
    th = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    try:
        th.start()
        with BoatStandIn(mav_port, path, params={"LF_SIZE_M": 1.25, "LF_ENERGY_WH": 180.0}) as boat:
            assert _wait(lambda: view.counters()["accepted"] >= 20, 10.0), (view.counters(), bridge.counts)
            assert boat.param_reads >= 2
            worst_p = worst_v = 0.0
            for _ in range(10):
                s = view.snapshot()
                assert s.available.tolist() == [True]
                d, vel_sent = boat.nearest_sent(s.position_enu_m[0])
                worst_p = max(worst_p, d)
                worst_v = max(worst_v, float(np.linalg.norm(s.velocity_enu_mps[0, :2] - vel_sent[:2])))
                time.sleep(0.05)
            print(f"bridge error: position {worst_p:.4f} m, velocity {worst_v:.4f} m/s")
            assert worst_p <= POS_TOL_M, f"position off by {worst_p:.3f} m"
            assert worst_v <= VEL_TOL_MPS + 0.1 * 0.1 * 16.25, f"velocity off by {worst_v:.3f} m/s"
            st, _ = view.latest(3)
            assert st.features == {"size_m": 1.25, "energy_wh": 180.0} and st.source == "bridge"
            assert st.position_enu_m[2] == 0.0
            yaw_path = math.atan2(st.velocity_enu_mps[1], st.velocity_enu_mps[0])
            assert abs(math.remainder(st.heading_enu_rad - yaw_path, 2 * math.pi)) < 0.05
        # boat gone: the USV goes stale
        assert _wait(lambda: view.snapshot().stale.tolist() == [True], 3.0)
        assert view.counters()["rejected"] == 0
    finally:
        stop.set()
        th.join(3)
        view.close()
        bridge.close()
        conn.close()
        sub_s.close()
        pub_s.close()


@pytest.mark.integration
@pytest.mark.parametrize("autopilot,ports", [("ardupilot", (21331, 21332, 21333)), ("px4", (21341, 21342, 21343))])
def test_sitl_boat_to_bridge_to_fleet_view(autopilot: str, ports: tuple[int, int, int]) -> None:
    """The UAV-emulator helper's surface-boat profile (sitl.host.start_boat) as the boat."""
    from sitl.host import start_boat

    boat_port, mav_port, z_port = ports
    fleet = f"br-sitl-{autopilot}"
    path = CirclePath(radius_m=16.25, omega_radps=0.1, phase_rad=0.3)
    pub_s = open_session(ZenohOptions.loopback(z_port))
    sub_s = open_session(ZenohOptions.loopback(z_port, listen=False))
    conn = open_mavlink(f"udpin:127.0.0.1:{mav_port}")
    stop = threading.Event()
    bridge = UsvBridge(conn, 5, pub_s, datum=DATUM, fleet=fleet)
    view = FleetView(sub_s, fleet, usv_ids=[5], stale_after_s=0.5)
    th = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    host = None
    try:
        th.start()
        host = start_boat(path, 11, boat_port, mav_port, DATUM, {"size_m": 1.25, "energy_wh": 180.0}, autopilot)
        boat = host.nodes[0].vehicle
        assert _wait(lambda: view.counters()["accepted"] >= 10, 10.0), (view.counters(), bridge.counts)
        ts = np.linspace(0.0, 2 * math.pi / 0.1, 200_000)  # the whole circle, 3 mm apart
        curve = np.stack([16.25 * np.cos(0.1 * ts + 0.3), 16.25 * np.sin(0.1 * ts + 0.3)], axis=1)
        worst_curve = worst_lag = 0.0
        angles = []
        first = view.counters()["accepted"]
        for _ in range(400):  # until 10 more samples came in (bounded: 400 x 50 ms)
            s = view.snapshot()
            p = s.position_enu_m[0, :2]
            worst_curve = max(worst_curve, float(np.min(np.linalg.norm(curve - p, axis=1))))
            worst_lag = max(worst_lag, float(np.linalg.norm(np.array(boat.pos[:2]) - p)))
            angles.append(math.atan2(float(p[1]), float(p[0])))
            if view.counters()["accepted"] >= first + 10 and len(angles) >= 10:
                break
            time.sleep(0.05)
        # the lag behind the boat is a latency figure (tools/bench_zenoh.py), printed, not asserted:
        # under load it is whatever the machine makes it
        print(f"sitl boat ({autopilot}): off the path {worst_curve:.4f} m, behind the boat {worst_lag:.3f} m")
        assert worst_curve <= POS_TOL_M, f"published position {worst_curve:.3f} m off the boat's path"
        assert view.counters()["accepted"] >= first + 10, view.counters()
        # and it follows the boat: counter-clockwise (omega > 0), never back by more than 1 cm of arc
        turn = np.diff(np.unwrap(angles))
        assert (turn >= -0.01 / 16.25).all() and turn.sum() > 0, angles
        st, _ = view.latest(5)
        assert st.features == {"size_m": pytest.approx(1.25), "energy_wh": pytest.approx(180.0)}
        v_true = np.array(boat.vel[:2])
        assert float(np.linalg.norm(np.array(st.velocity_enu_mps[:2]) - v_true)) <= 0.05
        host.stop()
        host = None
        assert _wait(lambda: view.snapshot().stale.tolist() == [True], 3.0)
        assert view.counters()["rejected"] == 0
    finally:
        if host is not None:
            host.stop()
        stop.set()
        th.join(3)
        view.close()
        bridge.close()
        conn.close()
        sub_s.close()
        pub_s.close()


@pytest.mark.integration
def test_bridge_command_publishes_and_stops_on_sigterm() -> None:
    mav_port, z_port, fleet = 21311, 21312, "br-cli"
    path = CirclePath(radius_m=5.0, omega_radps=0.2)
    cmd = [sys.executable, "-m", "cduuf_mav.cli", "bridge", "--mavlink", f"udpin:127.0.0.1:{mav_port}",
           "--usv-id", "2", "--fleet", fleet, "--features", "size_m=0.6,energy_wh=90",
           "--datum", ",".join(map(str, DATUM)), "--zenoh-listen", f"tcp/127.0.0.1:{z_port}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sub_s = view = None
    try:
        sub_s = open_session(ZenohOptions.loopback(z_port, listen=False))
        view = FleetView(sub_s, fleet, usv_ids=[2], stale_after_s=1.0)
        with BoatStandIn(mav_port, path):
            assert _wait(lambda: view.counters()["accepted"] >= 5, 15.0), view.counters()
            s = view.snapshot()
            assert s.features[0].tolist() == [0.6, 90.0]
            assert float(np.linalg.norm(s.position_enu_m[0, :2])) == pytest.approx(5.0, abs=POS_TOL_M)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 130  # stopped by a signal (the CLI skeleton's exit codes)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        if view is not None:
            view.close()
        if sub_s is not None:
            sub_s.close()


def test_bridge_command_rejects_bad_options() -> None:
    from bridge.cli import main

    assert main(["--mavlink", "udpin:127.0.0.1:21321", "--usv-id", "1", "--fleet", "a/b"]) == 2
    assert main(["--mavlink", "udpin:127.0.0.1:21321", "--usv-id", "0"]) == 2
    assert main(["--mavlink", "x", "--usv-id", "1", "--features", "size_m"]) == 2  # argparse's usage error
