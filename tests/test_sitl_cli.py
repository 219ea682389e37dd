"""``cduuf sitl`` as a real process: a scenario's five UAVs on PX4's port pattern (shifted into
this file's range), their features as parameters, their seeded starts in telemetry, clean exit
on SIGTERM, clear errors on bad options."""

import os
import signal
import subprocess
import sys
import time

import pytest

from cduuf_mav.scenario import load_scenario
from sitl_client import Client

pytestmark = pytest.mark.integration

BASE = 20500  # this file's ports: 20500-20599
API_REMOTE, API_LOCAL, GCS_LOCAL, GCS = BASE + 40, BASE + 80, BASE + 10, BASE + 30


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cduuf_mav.cli", "sitl", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)


def test_cli_runs_scenario_fleet_and_stops_on_sigterm():
    clients = [Client(API_REMOTE + i, sysid=1 + i) for i in range(5)]
    gcs = Client(GCS, sysid=0)
    p = _spawn("--scenario", "paper-circles", "--seed", "3", "--api-remote-base", str(API_REMOTE),
               "--api-local-base", str(API_LOCAL), "--gcs-local-base", str(GCS_LOCAL), "--gcs-port", str(GCS),
               "--param", "COM_OF_LOSS_T=0.7")
    try:
        sc = load_scenario("paper-circles")
        pos, _ = sc.uav_initial_states(3)
        for i, c in enumerate(clients):
            hb = c.expect("HEARTBEAT", 10.0)
            assert hb.type == 2 and hb.autopilot == 12 and hb.base_mode & 128  # quadrotor, PX4, armed in the air
            assert c.param("LF_SIZE_M") == pytest.approx(sc.uavs[i].features["size_m"])
            assert c.param("LF_ENERGY_WH") == pytest.approx(sc.uavs[i].features["energy_wh"])
            assert c.param("COM_OF_LOSS_T") == pytest.approx(0.7)
            lp = c.expect("LOCAL_POSITION_NED", 3.0)
            assert [lp.y, lp.x, -lp.z] == pytest.approx(pos[i].tolist(), abs=0.05)
        # the GCS link: every vehicle's heartbeat arrives on the one GCS port
        seen = set()
        deadline = time.monotonic() + 5.0
        while len(seen) < 5 and time.monotonic() < deadline:
            m = gcs.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None:
                seen.add(m.get_srcSystem())
        assert seen == {1, 2, 3, 4, 5}
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 130  # stopped by a signal (the CLI skeleton's exit codes)
    finally:
        _kill(p)
        for c in clients + [gcs]:
            c.close()


def test_cli_rejects_bad_options_clearly():
    cases = [
        (["--count", "2", "--rate", "NOPE=5"], "unknown telemetry message"),
        (["--scenario", "no-such-scenario"], "unknown scenario"),
        (["--scenario", "paper-circles", "--instance", "4", "--count", "3"], "do not exist"),
        (["--count", "0"], "count >= 1"),
        (["--param", "COM_OF_LOS_T=0.5"], "unknown parameter"),
        (["--accel-limit", "-1"], "acceleration limit"),
        (["--physics-hz", "0"], "physics_hz"),
        (["--gcs-local-base", "70000"], "port out of range"),
    ]
    for args, msg in cases:
        p = _spawn(*args, "--api-remote-base", str(API_REMOTE), "--api-local-base", str(API_LOCAL),
                   "--gcs-port", "0", "--duration", "1")
        try:
            _, err = p.communicate(timeout=20)
            assert p.returncode == 2, (args, err)
            assert msg in err, (args, err)
        finally:
            _kill(p)


def test_cli_port_in_use_is_a_clear_error():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", API_LOCAL + 7))
    try:
        p = _spawn("--instance", "7", "--api-remote-base", str(API_REMOTE), "--api-local-base", str(API_LOCAL),
                   "--gcs-port", "0", "--duration", "1")
        _, err = p.communicate(timeout=20)
        assert p.returncode == 2 and "cannot bind" in err, err
    finally:
        s.close()


def _configs(*argv: str):
    from sitl.cli import build_parser, configs_from_args

    return configs_from_args(build_parser().parse_args(list(argv)))


def test_instances_beyond_ten_keep_14540_plus_i_and_drop_a_colliding_gcs_link():
    cfgs = _configs("--count", "12")
    assert [c.links()[0].remote[1] for c in cfgs] == [14540 + i for i in range(12)]  # no collapse onto 14549
    assert all(c.gcs_port == 0 for c in cfgs)  # 14550 is instance 10's API port: GCS link off
    cfgs = _configs("--count", "12", "--gcs-port", "14450")
    assert all(c.links()[1].remote == ("127.0.0.1", 14450) for c in cfgs)
    assert [c.links()[1].local[1] for c in cfgs] == [18570 + i for i in range(12)]
    with pytest.raises(ValueError, match="--gcs-port 14550 is instance 10's --api-port-base port: move it with"):
        _configs("--count", "12", "--gcs-port", "14550")
    cfgs = _configs("--count", "3", "--instance", "4")
    assert [c.instance for c in cfgs] == [4, 5, 6] and cfgs[0].links()[0].local == ("127.0.0.1", 14584)
    assert cfgs[0].gcs_port == 14550


def test_scenario_features_limits_and_options_reach_the_configs():
    cfgs = _configs("--scenario", "paper-sinusoid", "--seed", "5", "--param", "COM_OF_LOSS_T=0.4",
                    "--wind", "0.1,0,0", "--start-on-ground")
    sc = load_scenario("paper-sinusoid")
    assert len(cfgs) == len(sc.uavs)
    for c, u in zip(cfgs, sc.uavs):
        assert dict(c.features) == u.features and c.accel_limit_mps2 == u.accel_limit_mps2
        assert c.position_enu_m[2] == 0.0 and c.params == {"COM_OF_LOSS_T": 0.4}
        assert c.disturbance.wind_acc_mps2 == (0.1, 0.0, 0.0) and c.datum == tuple(sc.datum)


def test_cli_stops_cleanly_on_sigint():
    c = Client(API_REMOTE + 20, sysid=21)
    p = _spawn("--instance", "20", "--api-remote-base", str(API_REMOTE), "--api-local-base", str(API_LOCAL),
               "--gcs-port", "0")
    try:
        c.expect("HEARTBEAT", 10.0)
        p.send_signal(signal.SIGINT)
        assert p.wait(10) == 130
        assert "Traceback" not in p.stderr.read()
    finally:
        _kill(p)
        c.close()
