"""The SURFACE-BOAT profile (``sitl.host.start_boat``) that the bridge tests fly against: a
MAV_TYPE_SURFACE_BOAT moving along a scripted path, read with plain pymavlink."""

import math

import numpy as np
import pytest

from cduuf_mav.frames import geodetic_to_enu
from cduuf_mav.paths import CirclePath, SinusoidPath
from sitl.host import start_boat
from sitl_client import Client

pytestmark = pytest.mark.integration

BASE = 20600  # this file's ports: 20600-20699
DATUM = (30.5, 114.4, 0.0)


@pytest.mark.parametrize("autopilot,ap_id", [("ardupilot", 3), ("px4", 12)])
def test_boat_follows_its_path_and_answers_params(autopilot, ap_id):
    path = CirclePath(radius_m=20.0, omega_radps=0.2, phase_rad=0.5)
    local, remote = (BASE, BASE + 1) if autopilot == "ardupilot" else (BASE + 2, BASE + 3)
    c = Client(remote, sysid=51)
    host = start_boat(path, 51, local, remote, DATUM, {"size_m": 1.0, "energy_wh": 200.0}, autopilot=autopilot)
    try:
        boat = host.nodes[0].vehicle
        hb = c.expect("HEARTBEAT", 5.0)
        assert hb.type == 11 and hb.autopilot == ap_id and hb.base_mode & 128
        if autopilot == "ardupilot":
            assert hb.custom_mode == 10  # Rover AUTO
        assert c.param("LF_SIZE_M") == pytest.approx(1.0)
        assert c.param("LF_ENERGY_WH") == pytest.approx(200.0)
        lps = [m for m in c.pump(1.5) if m.get_type() in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")]
        n_local = n_global = 0
        for m in lps:
            t = m.time_boot_ms / 1000.0 - boat.t0_s
            exp, vel, _ = path.state(t)
            if m.get_type() == "LOCAL_POSITION_NED":
                np.testing.assert_allclose([m.y, m.x, -m.z], exp, atol=0.2)
                np.testing.assert_allclose([m.vy, m.vx, -m.vz], vel, atol=0.1)
                n_local += 1
            else:
                enu = geodetic_to_enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, DATUM)
                np.testing.assert_allclose(enu, exp, atol=0.3)
                n_global += 1
        assert n_local >= 5 and n_global >= 5
        bat = c.expect("BATTERY_STATUS", 3.0)
        assert 0 < bat.battery_remaining <= 100
        assert c.command(400, 1) == 0
        assert c.command(31999) == 3
    finally:
        c.close()
        host.stop()


def test_boat_sinusoid_speed():
    path = SinusoidPath(offset_m=8.0)
    c = Client(BASE + 11, sysid=52)
    host = start_boat(path, 52, BASE + 10, BASE + 11, DATUM)
    try:
        m = c.expect("GLOBAL_POSITION_INT", 5.0)
        assert m.vy == pytest.approx(100.0, abs=2)  # 1 m/s east, in cm/s
        assert math.isfinite(m.lat) and m.relative_alt == 0
    finally:
        c.close()
        host.stop()
