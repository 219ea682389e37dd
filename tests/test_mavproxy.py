"""MAVProxy beside ``cduuf up``: the GCS link is on by default and streams every vehicle to the
GCS port, where MAVProxy (the ``mavproxy`` package, a test extra) listens as it does beside
PX4 SITL. It must see every vehicle, read the parameters and follow the modes to the landing.
The run is signed (the default) with a key MAVProxy also has (its ``signing.keys`` passphrase,
whose SHA-256 is the fleet's key file), and uses ``--gcs-port`` to move the GCS port into this
file's block (two test files run at once). Ports 30100-30199."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cduuf_mav.scenario import load_scenario
from gcs_procs import PY, reap, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(200)]

GCS_PORT = 30160
# this interpreter's own script, never another Python's on PATH (a pyenv shim of it is a bash
# script, which sys.executable cannot run): the one that `pip install '.[test]'` installed here
MAVPROXY = str(Path(sys.executable).with_name("mavproxy.py"))


def _px4_modes(tlog: Path) -> tuple[dict[int, list[str]], dict[int, list[str]]]:
    """Each system's sequence of PX4 modes (changes only) and its STATUSTEXTs, in MAVProxy's own
    telemetry log."""
    from pymavlink import mavutil

    modes: dict[int, list[str]] = {}
    texts: dict[int, list[str]] = {}
    mlog = mavutil.mavlink_connection(str(tlog))
    while True:
        m = mlog.recv_match(type=["HEARTBEAT", "STATUSTEXT"])
        if m is None:
            break
        if m.get_type() == "STATUSTEXT":
            texts.setdefault(m.get_srcSystem(), []).append(str(m.text))
            continue
        seq = modes.setdefault(m.get_srcSystem(), [])
        name = mavutil.mode_string_v10(m)
        if not seq or seq[-1] != name:
            seq.append(name)
    return modes, texts


@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="mavproxy not installed (pip install '.[test]')")
def test_mavproxy_follows_the_fleet_of_cduuf_up(tmp_path):
    fleet = "t30mavproxy"
    out = tmp_path / "run"
    sc = load_scenario("paper-sinusoid")
    mp_dir = tmp_path / "mavproxy"
    (mp_dir / ".mavproxy").mkdir(parents=True)
    passphrase = "cduuf-test-fleet"
    key = tmp_path / "fleet.key"  # MAVProxy's key is SHA-256 of a passphrase: the fleet's key is that digest
    key.write_text(hashlib.sha256(passphrase.encode()).hexdigest() + "\n")
    key.chmod(0o600)
    master = f"udpin:127.0.0.1:{GCS_PORT}"
    (mp_dir / ".mavproxy" / "signing.keys").write_text(f"{master} {passphrase}\n")
    up_argv = PY + ["up", "--out", str(out), "--api-port-base", "30100", "--api-local-base", "30120",
                    "--zenoh-port", "30140", "--gcs-port", str(GCS_PORT), "--fleet", fleet, "--no-figures", "--quiet",
                    "--signing-key", str(key), "--mission-time", "25"]
    mp_argv = [sys.executable, MAVPROXY, f"--master={master}", "--non-interactive", "--nowait",
               f"--state-basedir={mp_dir}", "--logfile=mav.tlog",
               "--default-modules=signing,log,param,mode,misc,cmdlong,arm"]
    env = {**os.environ, "HOME": str(mp_dir)}
    up = subprocess.Popen(up_argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    mp = subprocess.Popen(mp_argv, cwd=mp_dir, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
    try:
        up_out, up_err = up.communicate(timeout=160)
        time.sleep(1.0)  # the last heartbeats reach MAVProxy
        os.killpg(mp.pid, signal.SIGTERM)
        mp_out, _ = mp.communicate(timeout=20)
    finally:
        reap(up)
        if mp.poll() is None:
            os.killpg(mp.pid, signal.SIGKILL)
            mp.wait(5)
    assert not wait_gone(fleet, 10.0)
    # the mission's own outcome is test_up.py's; here the run must have flown (0 landed, 1 a verdict failed)
    assert up.returncode in (0, 1) and "mission ended" in up_err, up_err[-2000:]
    # every vehicle detected on the one GCS port
    seen = {int(m) for m in re.findall(r"Detected vehicle (\d+):1 on link", mp_out)}
    assert seen == set(range(1, len(sc.uavs) + 1)), mp_out[-3000:]
    # the parameters read over MAVLink (the one MAVProxy targets: UAV 1), its landing features among them
    m = re.search(r"Received (\d+) parameters", mp_out)
    assert m is not None and int(m.group(1)) >= 20, mp_out[-3000:]
    parm = {ln.split()[0]: float(ln.split()[1]) for ln in (mp_dir / "mav.parm").read_text().splitlines()
            if len(ln.split()) >= 2 and not ln.startswith("#")}
    assert parm["LF_SIZE_M"] == pytest.approx(sc.uavs[0].features["size_m"], abs=1e-6)
    assert parm["LF_ENERGY_WH"] == pytest.approx(sc.uavs[0].features["energy_wh"], abs=1e-4)
    # it followed UAV 1's modes on its console: offboard (how each came down is read from its log below)
    assert "Mode OFFBOARD" in mp_out, mp_out[-3000:]
    # and every vehicle's modes reached it: each went to offboard, then ended in LAND or disarmed (the
    # ground station's LAND after a declared touchdown; or, for a UAV that met the surface first,
    # issue 16, the autopilot's own disarm or the ground station's disarm, still in offboard)
    tlog = next(mp_dir.rglob("mav.tlog"))
    modes, texts = _px4_modes(tlog)
    for i in range(1, len(sc.uavs) + 1):
        seq, said = modes.get(i, []), texts.get(i, [])
        assert "OFFBOARD" in seq, (i, seq)
        # down: LAND after offboard, or the vehicle's own report of its touchdown / disarm (the stack
        # stops right after, so the disarmed heartbeat may not reach the log)
        landed = "LAND" in seq[seq.index("OFFBOARD"):] or any("Touchdown" in t or "isarmed" in t for t in said)
        assert landed, (i, seq, said)
    s = json.loads((out / "summary.json").read_text())
    # signed end to end: MAVProxy's requests were accepted (signed with the fleet's key), none refused as unsigned
    sec = s["security"]
    refused = sec["emulators_refused"]
    assert sec["signing"] and not refused.get("unsigned") and not refused.get("bad_signature"), refused
