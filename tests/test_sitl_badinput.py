"""Hostile input: >= 10,000 malformed or hostile datagrams hit a flying vehicle's API port from
another socket while a legitimate pymavlink client flies it in offboard. The vehicle keeps
following the legitimate acceleration (same double-integrator check as the pymavlink test),
every reject is counted by kind, and its state never holds a NaN."""

import math
import os
import random
import socket
import threading
import time

import pytest

from sitl_client import Client, check_double_integrator, hostile_datagrams

os.environ.setdefault("MAVLINK20", "1")

from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from sitl.host import UavConfig, start_uavs

pytestmark = pytest.mark.integration

BASE = 20400  # this file's ports: 20400-20499
def test_vehicle_survives_10000_hostile_datagrams(caplog):
    cfg = UavConfig(instance=0, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                    position_enu_m=(0.0, 0.0, 30.0))
    caplog.set_level("WARNING", logger="sitl")
    t0 = time.monotonic()
    host = start_uavs([cfg])
    c = Client(BASE + 40, sysid=1)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        node = host.nodes[0]
        c.expect("HEARTBEAT", 5.0)
        c.setpoint = (0.0, 0.0, 0.0)
        c.pump(0.3)
        assert c.command(176, 129, 6) == 0
        c.heartbeat_mode(FlightMode.OFFBOARD.custom_mode)
        datagrams = hostile_datagrams(random.Random(42), 1)
        assert len(datagrams) == 10_600
        sent: dict[str, int] = {}
        for kind, _ in datagrams:
            sent[kind] = sent.get(kind, 0) + 1

        rx0 = node.counters["rx_datagrams"]

        def attack() -> None:
            for k, (_, d) in enumerate(datagrams):
                attacker.sendto(d, ("127.0.0.1", BASE + 80))
                if k % 50 == 49:
                    # pace on what the vehicle has taken in, so the kernel never drops a datagram
                    # (a loaded machine can starve the host thread for a while)
                    limit = time.monotonic() + 5.0
                    while node.counters["rx_datagrams"] - rx0 < k - 150 and time.monotonic() < limit:
                        time.sleep(0.002)

        a_ned = (0.3, 0.4, -0.5)
        c.setpoint = a_ned
        first = c.expect("LOCAL_POSITION_NED", 2.0)
        th = threading.Thread(target=attack)
        th.start()
        samples = []
        t_attack = time.monotonic()
        deadline = t_attack + 20.0
        while (th.is_alive() or time.monotonic() < t_attack + 2.0) and time.monotonic() < deadline:
            samples += c.pump(0.2)
        th.join(5.0)
        samples += c.pump(0.5)
        assert check_double_integrator(samples, a_ned, first.time_boot_ms + 200) >= 30
        # every datagram counted once, under its own kind (the legitimate client's traffic is
        # all valid and for this vehicle; the pacing above keeps the kernel from dropping any);
        # the same count in process: tests/test_mavlink_input.py
        assert {kind: node.counters[kind] for kind in sent} == sent
        assert node.rejects == len(datagrams) - sent["other_target"] == 10_100
        assert node.vehicle.mode is FlightMode.OFFBOARD and node.vehicle.armed
        assert node.vehicle.params.get("CDUUF_ACC_MAX") == 10.0 and node.vehicle.params.get("COM_OF_LOSS_T") == 1.0
        v = node.vehicle
        assert all(math.isfinite(x) for x in v.pos + v.vel + v.acc)
        # the rejects are reported on the wire too: SYS_STATUS.errors_comm and a STATUSTEXT
        st = c.expect("SYS_STATUS", 2.0)
        assert st.errors_comm == min(node.rejects, 65535)
        c.expect("STATUSTEXT", 6.0, lambda m: m.text.startswith("rx rejects"))
        # logged at a bounded rate (one line per 10 s at most), not once per datagram
        lines = [r for r in caplog.records if "rejected input" in r.getMessage()]
        assert 1 <= len(lines) <= 1 + (time.monotonic() - t0) / 10.0
    finally:
        attacker.close()
        c.close()
        host.stop()


def test_flood_of_refused_commands_is_answered_but_statustext_is_rate_limited():
    cfg = UavConfig(instance=1, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                    position_enu_m=(0.0, 0.0, 30.0))
    host = start_uavs([cfg])
    c = Client(BASE + 41, sysid=2)
    try:
        c.expect("HEARTBEAT", 5.0)
        t0 = time.monotonic()
        got = []
        for k in range(2000):  # valid disarm requests in the air: each DENIED, each would say why
            c.conn.mav.command_long_send(2, 1, 400, 0, 0.0, 0, k, 0, 0, 0, 0)
            if k % 50 == 49:
                got += c.pump(0.02)  # keep our receive buffer drained
        got += c.pump(1.0)
        elapsed = time.monotonic() - t0
        acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == 400]
        texts = [m for m in got if m.get_type() == "STATUSTEXT" and "Disarming denied" in m.text]
        assert len(acks) >= 1800 and all(m.result == 2 for m in acks)
        assert 1 <= len(texts) <= 10 * (elapsed + 1)
        node = host.nodes[0]
        assert node.counters["statustext_dropped"] >= 1000 and node.vehicle.armed
    finally:
        c.close()
        host.stop()
