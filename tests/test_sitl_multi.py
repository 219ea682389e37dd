"""Five emulated UAVs in one host, each flown independently by its own pymavlink client on its
own port: each follows its own acceleration, none hears another's setpoints."""

import pytest

from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from sitl.host import UavConfig, start_uavs
from sitl_client import Client, check_double_integrator

pytestmark = pytest.mark.integration

BASE = 20300  # this file's ports: 20300-20399
N = 5


def test_five_instances_flown_independently():
    cfgs = [UavConfig(instance=i, api_remote_base=BASE + 40, api_local_base=BASE + 80, gcs_port=0,
                      position_enu_m=(10.0 * i, 0.0, 20.0)) for i in range(N)]
    host = start_uavs(cfgs)
    clients = []
    try:
        clients = [Client(BASE + 40 + i, sysid=1 + i) for i in range(N)]
        for c in clients:
            c.expect("HEARTBEAT", 5.0)
            c.setpoint = (0.0, 0.0, 0.0)
        for _ in range(20):  # stream to all for ~0.2 s
            for c in clients:
                c._poll()
        for c in clients:
            assert c.command(176, 129, 6) == 0
        # every client keeps streaming while we wait for every heartbeat to show OFFBOARD
        in_offboard: set[int] = set()
        for _ in range(400):
            for c in clients:
                m = c._poll()
                if m is not None and m.get_type() == "HEARTBEAT" and m.get_srcSystem() == c.sysid \
                        and m.custom_mode == FlightMode.OFFBOARD.custom_mode:
                    in_offboard.add(c.sysid)
            if len(in_offboard) == N:
                break
        assert len(in_offboard) == N, in_offboard
        accs = [(0.2 * (i + 1), -0.3 * i, 0.5 - 0.25 * i) for i in range(N)]
        for c, a in zip(clients, accs):
            c.setpoint = a
        got = {c.sysid: [] for c in clients}
        t_from = {}
        for _ in range(250):  # ~2.5 s of interleaved streaming and reception
            for c in clients:
                m = c._poll()
                if m is not None and m.get_srcSystem() == c.sysid:
                    got[c.sysid].append(m)
                    if c.sysid not in t_from and m.get_type() == "LOCAL_POSITION_NED":
                        t_from[c.sysid] = m.time_boot_ms + 300
        for c, a in zip(clients, accs):
            assert check_double_integrator(got[c.sysid], a, t_from[c.sysid]) >= 10, c.sysid
        for i, node in enumerate(host.nodes):
            assert node.sysid == 1 + i
            assert node.counters["other_target"] == 0 and node.rejects == 0
            assert node.vehicle.mode is FlightMode.OFFBOARD
            # each vehicle moved along its own acceleration (ENU = (east, north, up) from NED)
            a = accs[i]
            assert node.vehicle.vel[0] * a[1] >= 0 and node.vehicle.vel[1] * a[0] >= 0
        assert len({n.uid for n in host.nodes}) == N  # distinct UIDs
    finally:
        for c in clients:
            c.close()
        host.stop()
