"""``cduuf up`` end to end: the paper's scenario 2 (paper-sinusoid, USV-6 failure at t = 3 s) flown
by real processes (UAV emulators, USV emulators, ground station) over loopback UDP and Zenoh,
through each vehicle link; and a clean stop on SIGTERM. No orphan process may survive.
Ports 22300-22499."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cduuf_mav.features import compatibility
from cduuf_mav.run_folder import read_trajectory_csv
from cduuf_mav.scenario import load_scenario
from gcs_procs import describe, mission_time_s, read_assignments, read_until, reap, run_up, start_up, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]

MISSION_LIMIT_S = 25.0
"""Stated time: every UAV is down on its USV (within 0.1 m) before the scenario's 25 s of mission
time (measured: the last at 19.6-20.0 s over either link)."""
WALL_LIMIT_S = 100.0
"""The whole ``cduuf up`` (start-up, mission, landing, shutdown) must finish within this."""


def _up(tmp_path: Path, link: str, port: int, fleet: str) -> tuple[subprocess.CompletedProcess, Path, float]:
    out = tmp_path / "run"
    extra = ("--no-signing",) if link == "mavsdk" else ()  # MAVSDK cannot sign (docs/security.md)
    res, wall, left = run_up(out, port, fleet, "--link", link, "--time-limit", str(MISSION_LIMIT_S), "--no-figures",
                             *extra, timeout_s=WALL_LIMIT_S + 20)
    assert not left, (f"orphan processes survived cduuf up (exit {res.returncode}): {describe(left)}\n"
                      f"stderr tail: {res.stderr[-1500:]}")
    return res, out, wall


def check_paper_sinusoid(out: Path, scenario_name: str = "paper-sinusoid", failed_usv: int | None = 6,
                         failure_t_s: float = 3.0) -> dict:
    """The issue's invariants on a ground-station run folder; returns summary.json."""
    sc = load_scenario(scenario_name)
    s = json.loads((out / "summary.json").read_text())
    g = s["gcs"]
    assert g["end_reason"] == "all down", g
    tds = {int(u): v for u, v in g["touchdowns"].items()}
    assert sorted(tds) == list(range(1, len(sc.uavs) + 1)), f"not every UAV landed: {tds}"
    assert max(v["t_s"] for v in tds.values()) < MISSION_LIMIT_S
    # the deck-landing thresholds (docs/gcs.md): down means within 10 cm of the deck
    assert g["touchdown_rules"]["error_m"] == 0.1 and g["touchdown_rules"]["speed_mps"] == 0.25
    assert all(v["error_m"] <= 0.1 for v in tds.values()), tds
    # each on a compatible USV (features in force at its touchdown), at most one UAV per USV
    uav_f = sc.uav_feature_matrix()
    for u, v in tds.items():
        m = compatibility(uav_f, sc.usv_feature_matrix(v["t_s"]), sc.feature_rules)
        assert m[v["usv"] - 1, u - 1], f"UAV {u} landed on incompatible USV {v['usv']}"
    assert len({v["usv"] for v in tds.values()}) == len(tds), f"two UAVs on one USV: {tds}"
    assert s["one_uav_per_usv"] is True and s["max_uavs_per_usv"] <= 1
    # the minimum inter-UAV distance stays at or above D_min at every tick
    assert s["first_below_d_min"] is None and s["ticks_below_d_min"] == 0
    assert s["min_distance"]["distance_m"] >= s["d_min_m"] == 1.0
    if failed_usv is not None:
        assert failed_usv not in {v["usv"] for v in tds.values()}
        t, a = read_assignments(out)
        assert (a[t < failure_t_s] == failed_usv).any(), "scenario should use the USV before its failure"
        # The window is measured from the first tick whose snapshot carries the USV's new features
        # (trajectory.csv records the features each tick was given), not from the scenario's t:
        # under load the sample with the change can arrive a few ticks late, which says nothing
        # about the controller. Delivery is bounded separately.
        traj = read_trajectory_csv(out / "trajectory.csv")
        np.testing.assert_allclose(traj.t_s, t)
        f = traj.usv_features[:, traj.usv_ids.index(failed_usv), :]
        changed = (f != f[0]).any(axis=1) & (t >= failure_t_s - 0.1)
        assert changed.any(), "the USV's feature change never reached the ground station"
        t_seen = float(t[int(np.argmax(changed))])
        assert t_seen - failure_t_s < 1.0, f"the feature change reached the ground station only at t = {t_seen:.2f} s"
        late = t >= t_seen  # the controller re-decides every tick: from that tick on, no UAV on it
        on_failed = (a[late] == failed_usv).any(axis=1)
        assert on_failed.sum() <= max(2, 0.01 * late.sum()), f"{on_failed.sum()} ticks on the failed USV"
        assert not on_failed[t[late] > t[-1] - 5.0].any(), "a UAV is on the failed USV in the last 5 s"
    return s


@pytest.mark.parametrize(("link", "port"), [("pymavlink", 22300), pytest.param("mavsdk", 22360, marks=pytest.mark.interop)])
def test_up_flies_paper_sinusoid_end_to_end(tmp_path, link, port):
    fleet = f"t5up{link}{port}"
    res, out, wall = _up(tmp_path, link, port, fleet)
    assert res.returncode == 0, res.stderr[-3000:]
    s = check_paper_sinusoid(out)
    assert s["gcs"]["link"] == link
    # the printout is the simulator's summary
    assert "assignment over time" in res.stdout and "at most one UAV per USV: True" in res.stdout
    # parameters were read from the vehicles, not taken from the scenario
    for params in s["gcs"]["param_sources"].values():
        assert all(src == "vehicle" for _, src in params.values()), params
    # the recording is beside the results (pymavlink: raw frames in the .tlog)
    rec = out / "recording"
    assert (rec / "manifest.json").exists() and (rec / "fleet.mcap").stat().st_size > 1000
    if link == "pymavlink":
        assert (rec / "mavlink.tlog").stat().st_size > 10_000
        # signed by default, with a key of the run's own, kept out of the recording; nothing refused
        sec = s["security"]
        assert sec["signing"] and sec["requested"], sec
        key_file = out / sec["signing"]["key_file"]
        assert key_file.stat().st_mode & 0o777 == 0o600 and (out / "private").stat().st_mode & 0o777 == 0o700
        key_hex = key_file.read_text().strip()
        for f in rec.iterdir():
            data = f.read_bytes()
            assert bytes.fromhex(key_hex) not in data and key_hex.encode() not in data, f
        assert not any(sec["emulators_refused"].values()) and not any(sec["gcs_refused"].values()), sec
        assert all(c["signed_ok"] > 100 for c in sec["emulators"].values()), sec
    else:
        assert s["security"]["signing"] is None
    for name in ("sitl", "gcs", "usv"):
        assert (out / "logs" / f"{name}.log").exists()


def test_up_stops_cleanly_on_sigterm(tmp_path):
    fleet = "t5upterm"
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "cduuf_mav.cli", "up", "--out", str(out), "--api-port-base", "22420",
            "--api-local-base", "22440", "--zenoh-port", "22460", "--fleet", fleet, "--no-figures", "--no-record"]
    p, seen = start_up(argv)
    try:
        assert "USV emulators started" in seen, seen
        # flying: the mission clock past 1 s in a progress line (printed at least every 2 s)
        seen += read_until(p, lambda text: mission_time_s(text) >= 1.0, 90.0)
        assert mission_time_s(seen) >= 1.0, seen[-2000:]
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=40)
    finally:
        reap(p)
    left = wait_gone(fleet, 10.0)
    assert not left, f"orphans after SIGTERM: {left}"
    assert p.returncode == 130, stderr[-2000:]  # stopped on request
    # the ground station landed the fleet and still wrote its run folder, with the ticks it flew
    s = json.loads((out / "summary.json").read_text())
    assert s["gcs"]["end_reason"] == "stopped" and s["n_ticks"] >= 1


def test_up_fails_when_the_usv_emulators_die_mid_mission(tmp_path):
    """USV emulators killed while the UAVs fly: no boat to land on, so ``cduuf up`` stops the
    mission and exits 1, saying which process died and what the mission missed."""

    fleet = "t5upusvdie"
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "cduuf_mav.cli", "up", "--out", str(out), "--api-port-base", "24000",
            "--api-local-base", "24020", "--zenoh-port", "24040", "--fleet", fleet, "--no-figures", "--no-record",
            "--quiet"]
    p, seen = start_up(argv)
    try:
        m = re.search(r"USV emulators started \(pid (\d+)\)", seen)
        assert m, seen
        time.sleep(2.0)  # flying
        os.kill(int(m.group(1)), signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        reap(p)
    left = wait_gone(fleet, 10.0)
    assert not left, f"orphans: {left}"
    assert p.returncode == 1, stderr[-2000:]
    last = [ln for ln in stderr.splitlines() if ln.startswith("cduuf up: FAILED:")]
    assert last and "usv exited early (code -9)" in last[-1] and "mission FAILED: UAV" in last[-1], stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"]["ok"] is False and s["gcs"]["end_reason"] == "stopped"
