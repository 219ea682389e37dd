"""Ground-station fault handling with real processes over loopback: a UAV emulator killed in
flight (the others still land, nobody comes closer than D_min, the lost UAV is reported) and a USV
that goes silent (the UAV it carried is reassigned and lands elsewhere), a ground station frozen
past the vehicles' offboard-loss timeout (it re-takes them), and one killed and replaced by a new
one mid-mission (the new one re-takes them). Ports 22500-22699."""

from __future__ import annotations

import json
import math
import queue
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cduuf_mav.features import compatibility
from cduuf_mav.fleet_view import USV_ACCEL_MAX_MPS2, USV_ERROR_BOUND_M
from cduuf_mav.run_folder import read_trajectory_csv
from cduuf_mav.scenario import load_scenario
from cduuf_mav.usv_schema import GcsAssignment, GcsDiagnostics, decode, gcs_assignment_key, gcs_diagnostics_key
from cduuf_mav.zenoh_config import ZenohOptions, open_session
from gcs_procs import Proc, read_assignments, run_up, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]


def _events(proc: Proc) -> queue.Queue:
    """JSON events of a ``cduuf gcs --events json`` child, read by a thread."""
    q: queue.Queue = queue.Queue()

    def pump() -> None:
        assert proc.p.stdout is not None
        for line in proc.p.stdout:
            try:
                q.put(json.loads(line))
            except ValueError:
                continue
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _next(q: queue.Queue, pred, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            ev = q.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        if ev is None:
            raise AssertionError(f"ground station exited while waiting for {what}")
        if pred(ev):
            return ev
    raise AssertionError(f"timed out waiting for {what}")


def _landed_ok(sc, tds: dict[int, dict], uavs: list[int]) -> None:
    assert sorted(tds) == uavs, tds
    uav_f = sc.uav_feature_matrix()
    for u, v in tds.items():
        m = compatibility(uav_f, sc.usv_feature_matrix(v["t_s"]), sc.feature_rules)
        assert m[v["usv"] - 1, u - 1], f"UAV {u} on incompatible USV {v['usv']}"
    assert len({v["usv"] for v in tds.values()}) == len(tds)


def test_killed_uav_emulator_others_still_land(tmp_path):
    """UAV 4 runs in its own emulator process, killed (SIGKILL) at mission time 6 s, about 1.3 s
    before UAV 5 passes closest to where it was (1.3-1.7 m in unfaulted runs): the lost UAV's
    growing margin has to keep UAV 5 farther off than D_min alone would."""
    port, fleet, victim = 22500, "t5faultkill", 4
    zen = f"tcp/127.0.0.1:{port + 40}"
    out = tmp_path / "run"
    sc = load_scenario("paper-sinusoid")
    procs: list[Proc] = []
    session = None
    try:
        for inst, count in ((0, 3), (3, 1), (4, 1)):  # UAVs 1-3, 4, 5
            procs.append(Proc(["sitl", "--scenario", "paper-sinusoid", "--instance", str(inst), "--count", str(count),
                               "--api-remote-base", str(port), "--api-local-base", str(port + 20), "--gcs-port", "0",
                               "--log-level", "WARNING"], tmp_path / f"sitl{inst}.log"))
        gcs = Proc(["gcs", "--scenario", "paper-sinusoid", "--events", "json", "--api-port-base", str(port),
                    "--fleet", fleet, "--zenoh-listen", zen, "--zenoh-connect", zen, "--out", str(out),
                    "--no-figures", "--no-record", "--time-limit", "25"], tmp_path / "gcs.log", stdout_pipe=True)
        procs.append(gcs)
        q = _events(gcs)
        _next(q, lambda e: e["event"] == "ready", 60, "ready")
        # a third party watching the ground station's key space
        session = open_session(ZenohOptions(connect=(zen,), listen=("tcp/127.0.0.1:0",)))
        got: dict[str, list] = {"assignment": [], "diagnostics": [], "bad": []}

        def on_sample(sample) -> None:
            key = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                got[key].append(decode(sample.payload.to_bytes()))
            except Exception as exc:  # noqa: BLE001
                got["bad"].append(exc)

        # keep the subscribers referenced: dropping them undeclares them
        subs = [session.declare_subscriber(gcs_assignment_key(fleet), on_sample),
                session.declare_subscriber(gcs_diagnostics_key(fleet), on_sample)]
        assert len(subs) == 2
        procs.append(Proc(["usv", "--scenario", "paper-sinusoid", "--fleet", fleet, "--epoch", repr(time.time()),
                           "--zenoh-connect", zen, "--zenoh-listen", "tcp/127.0.0.1:0"], tmp_path / "usv.log"))
        _next(q, lambda e: e["event"] == "progress" and e["t_s"] >= 6.0, 30, "mission time 6 s")
        procs[1].kill()  # UAV 4's emulator dies mid-flight
        ev = _next(q, lambda e: e["event"] == "progress" and victim in e["lost"], 5, "UAV 4 reported lost")
        assert ev["t_s"] < 8.0
        end = _next(q, lambda e: e["event"] == "end", 40, "mission end")
        assert end["reason"] == "all down"
        gcs.p.wait(timeout=30)
        # the others landed, but a UAV was lost: the mission failed, and the exit says why
        assert gcs.p.returncode == 1, gcs.text()[-2000:]
        assert f"mission FAILED: UAV {victim} lost" in gcs.text(), gcs.text()[-2000:]
    finally:
        if session is not None:
            session.close()
        for p in reversed(procs):
            p.stop()
    assert not wait_gone(fleet, 10.0)
    s = json.loads((out / "summary.json").read_text())
    tds = {int(u): v for u, v in s["gcs"]["touchdowns"].items()}
    _landed_ok(sc, tds, [1, 2, 3, 5])
    assert victim in s["gcs"]["lost_uavs"]
    # the assignment and diagnostics were published on Zenoh every tick, valid, naming the lost UAV
    assert not got["bad"]
    assert len(got["assignment"]) > 100 and len(got["diagnostics"]) > 100
    assert all(isinstance(m, GcsAssignment) and set(m.assignment) == {1, 2, 3, 4, 5} for m in got["assignment"])
    assert all(isinstance(m, GcsDiagnostics) and m.backend for m in got["diagnostics"])
    assert any(victim in m.lost_uavs for m in got["diagnostics"])
    assert not any(m.lost_uavs for m in got["diagnostics"] if m.t_s < 5.0)
    # nobody came closer than D_min, the lost UAV's propagated position included
    assert s["first_below_d_min"] is None and s["min_distance"]["distance_m"] >= 1.0
    _check_lost_margin(out, victim, d_min=1.0, cap=s["gcs"]["lost_margin_rule"]["cap_m"])


def _check_lost_margin(out: Path, victim: int, d_min: float, cap: float, tol_m: float = 0.01) -> None:
    """The lost UAV's margin grows from 0 to the cap while it is lost, only it gets one, every UAV
    carries the sampling margin on top (docs/gcs.md, *Sampling margin*), and the others keep
    D_min + its lost margin from its estimated position at every tick (the widened separation
    itself; ``tol_m`` of slack, the sampling margins and the look-ahead of the lost margin being
    there to absorb the discrete-time slip) and D_min + half the cap from its true last position
    (its last sample before the kill: the emulator froze there)."""
    traj = read_trajectory_csv(out / "trajectory.csv")
    rows = np.loadtxt(out / "vehicles.csv", delimiter=",", skiprows=1, ndmin=2)
    assert rows.shape[0] == traj.n_ticks
    np.testing.assert_allclose(rows[:, 0], traj.t_s, atol=1e-9)
    ctl, margin, lost_m = rows[:, 1::3].astype(bool), rows[:, 2::3], rows[:, 3::3]
    v = victim - 1
    lost = ~ctl[:, v]
    assert lost.any() and not lost[: int(np.argmax(lost))].any()
    first = int(np.argmax(lost))
    assert lost[first:].all(), "the killed UAV came back"
    others = [k for k in range(ctl.shape[1]) if k != v]
    assert (lost_m[:, others] == 0).all() and (lost_m[:first, v] == 0).all()
    m = lost_m[first:, v]
    assert m[0] > 0 and (np.diff(m) >= -1e-12).all() and m[-1] == pytest.approx(cap)
    # 0.5 sqrt(3) xi (H + a)^2, H = the keep-alive silence 3 T = 0.12 s (docs/gcs.md, *Stalls*),
    # a = age + lead in [0, 0.12 s] (StaleRules.sampling_max_age_s): 12.5-49.9 cm at 25 Hz, xi = 10
    # (the lost UAV: a = T, 22.2 cm)
    sampling = margin - lost_m
    k, hold = 0.5 * np.sqrt(3) * 10.0, 0.12
    lo, hi = k * hold**2, k * (hold + 0.12) ** 2
    assert (sampling >= lo - 1e-9).all() and (sampling <= hi + 1e-9).all(), (sampling.min(), sampling.max())
    q = traj.uav_position_enu_m
    d_est = np.linalg.norm(q[first:, others] - q[first:, v][:, None, :], axis=2).min(axis=1)
    worst = int(np.argmin(d_est - m))
    print(f"closest to the lost UAV's widened separation: {d_est[worst] - d_min - m[worst]:+.4f} m "
          f"at t {traj.t_s[first + worst]:.2f} s")
    assert d_est[worst] >= d_min + m[worst] - tol_m, (
        f"t {traj.t_s[first + worst]:.2f} s: {d_est[worst]:.3f} m from the lost UAV's estimate, lost margin {m[worst]:.3f} m")
    true_last = q[first - 1, v]
    d_true = np.linalg.norm(q[first:, others] - true_last, axis=2).min()
    assert d_true >= d_min + 0.5 * cap, f"{d_true:.3f} m from the lost UAV's last position"


def _silent_scenario(tmp_path: Path, silent_usv: int, t_s: float) -> Path:
    """paper-sinusoid without the charging failure, where USV ``silent_usv`` goes silent at ``t_s``."""
    text = load_scenario_text("paper-sinusoid")
    text = re.sub(r'name = "paper-sinusoid"', 'name = "t5-silent"', text, count=1)
    text = text[: text.index("[[events]]")]
    text += f'[[events]]\nt_s = {t_s}\nusv = {silent_usv}\nkind = "silent"\n'
    p = tmp_path / "t5-silent.toml"
    p.write_text(text)
    return p


def load_scenario_text(name: str) -> str:
    from importlib import resources

    return (resources.files("cduuf_mav") / "scenarios" / f"{name}.toml").read_text()


def test_silent_usv_its_uav_is_reassigned(tmp_path):
    silent, t_silent = 6, 5.0
    path = _silent_scenario(tmp_path, silent, t_silent)
    sc = load_scenario(path)
    out = tmp_path / "run"
    # the scenario's 30 s: the UAV that loses its boat at 5 s (out of the candidate set about 1.5 s
    # later) re-routes, and under load lands after 25 s (1 of 2 soak runs with CPU burners)
    res, wall, left = run_up(out, 22600, "t5faultsilent", "--scenario", str(path), "--time-limit", "30",
                             "--no-figures", "--no-record")
    assert not left, f"orphans: {left}"
    assert res.returncode == 0, res.stderr[-3000:]
    t, a = read_assignments(out)
    before = a[(t > t_silent - 1.5) & (t < t_silent)]
    carried = sorted({i + 1 for i in np.nonzero((before == silent).any(axis=0))[0]})
    assert carried, "no UAV was on the USV before it went silent: the test would prove nothing"
    # out once its error bound 0.5 a_max a^2 passes the bound: a = sqrt(2 bound / a_max) = 1.0 s
    # after its last sample (the view's defaults), with the same 0.5 s of slack as before
    horizon = math.sqrt(2.0 * USV_ERROR_BOUND_M / USV_ACCEL_MAX_MPS2)
    late = t > t_silent + horizon + 0.5
    assert not (a[late] == silent).any(), "a UAV stayed assigned to the silent USV"
    s = json.loads((out / "summary.json").read_text())
    tds = {int(u): v for u, v in s["gcs"]["touchdowns"].items()}
    _landed_ok(sc, tds, [1, 2, 3, 4, 5])
    for u in carried:
        assert tds[u]["usv"] != silent
    assert s["first_below_d_min"] is None


def _stack(tmp_path: Path, port: int, fleet: str, gcs_extra: tuple[str, ...] = (), name: str = "gcs") -> tuple[Proc, Proc]:
    """The emulators of paper-sinusoid's 5 UAVs and a ground station (JSON events) on ``port``."""
    sitl = Proc(["sitl", "--scenario", "paper-sinusoid", "--api-remote-base", str(port), "--api-local-base", str(port + 20),
                 "--gcs-port", "0", "--log-level", "WARNING"], tmp_path / "sitl.log")
    return sitl, _gcs(tmp_path, port, fleet, gcs_extra, name)


def _gcs(tmp_path: Path, port: int, fleet: str, extra: tuple[str, ...] = (), name: str = "gcs") -> Proc:
    zen = f"tcp/127.0.0.1:{port + 40}"
    return Proc(["gcs", "--scenario", "paper-sinusoid", "--events", "json", "--api-port-base", str(port),
                 "--fleet", fleet, "--zenoh-listen", zen, "--zenoh-connect", zen, "--out", str(tmp_path / name),
                 "--no-figures", "--no-record", "--time-limit", "40", *extra], tmp_path / f"{name}.log", stdout_pipe=True)


def _usv(tmp_path: Path, port: int, fleet: str) -> Proc:
    zen = f"tcp/127.0.0.1:{port + 40}"
    return Proc(["usv", "--scenario", "paper-sinusoid", "--fleet", fleet, "--epoch", repr(time.time()),
                 "--zenoh-connect", zen, "--zenoh-listen", "tcp/127.0.0.1:0"], tmp_path / "usv.log")


def test_frozen_ground_station_keepalive_then_retake(tmp_path):
    """The ground station frozen (SIGSTOP) for 2.5 s at mission time 6 s. Its keep-alive process
    takes over after 3 tick periods of silence and brakes every UAV to a stop (without it each
    UAV would fly its last acceleration until its COM_OF_LOSS_T, 1 s, ran out); here it gives up
    after 1 s (``--keepalive-give-up 1``), so the vehicles' own failsafe puts the stopped UAVs in
    Hold before the ground station runs again, which then asks each for offboard (the setpoint
    stream kept going) and lands every one on a compatible USV, no pair closer than D_min."""
    import os
    import signal

    port, fleet = 22640, "t5faultfreeze"
    sc = load_scenario("paper-sinusoid")
    procs: list[Proc] = []
    try:
        sitl, gcs = _stack(tmp_path, port, fleet, ("--keepalive-give-up", "1.0"))
        procs += [sitl, gcs]
        q = _events(gcs)
        _next(q, lambda e: e["event"] == "ready", 60, "ready")
        procs.append(_usv(tmp_path, port, fleet))
        _next(q, lambda e: e["event"] == "progress" and e["t_s"] >= 6.0, 30, "mission time 6 s")
        os.kill(gcs.p.pid, signal.SIGSTOP)
        try:
            time.sleep(2.5)
        finally:
            os.kill(gcs.p.pid, signal.SIGCONT)
        back = _next(q, lambda e: e["event"] == "retake", 20, "a UAV re-taken")
        assert 1 <= back["uav"] <= 5
        end = _next(q, lambda e: e["event"] == "end", 60, "mission end")
        assert end["reason"] == "all down", end
        gcs.p.wait(timeout=30)
        assert gcs.p.returncode == 0, gcs.text()[-2000:]
        s = json.loads((tmp_path / "gcs" / "summary.json").read_text())
        assert s["verdict"]["ok"], s["verdict"]
        assert s["first_below_d_min"] is None and s["min_distance"]["distance_m"] >= 1.0
        assert s["gcs"]["lost_uavs"], "no UAV left offboard during the freeze: the test proved nothing"
        assert set(s["gcs"]["lost_uavs"]) <= {int(u) for u in s["gcs"]["retakes"]}  # every one that left came back
        _landed_ok(sc, {int(u): v for u, v in s["gcs"]["touchdowns"].items()}, [1, 2, 3, 4, 5])
        assert re.search(r"keep-alive: took over 1 time\(s\), sent [1-9]", gcs.text()), gcs.text()[-2000:]
    finally:
        for p in reversed(procs):
            p.stop()


def test_new_ground_station_retakes_the_fleet_mid_mission(tmp_path):
    """The ground station killed (SIGKILL) at mission time 6 s; the vehicles fall to their own
    failsafe (Hold); a new ground station started on the same ports re-takes them all (arm,
    stream, offboard) and lands them on compatible USVs."""
    port, fleet = 22660, "t5faultrestart"
    sc = load_scenario("paper-sinusoid")
    procs: list[Proc] = []
    try:
        sitl, gcs = _stack(tmp_path, port, fleet)
        procs += [sitl, gcs]
        q = _events(gcs)
        _next(q, lambda e: e["event"] == "ready", 60, "ready")
        procs.append(_usv(tmp_path, port, fleet))
        _next(q, lambda e: e["event"] == "progress" and e["t_s"] >= 6.0, 30, "mission time 6 s")
        gcs.kill()
        time.sleep(1.5)  # past COM_OF_LOSS_T: the vehicles are in Hold
        second = _gcs(tmp_path, port, fleet, name="gcs2")
        procs.append(second)
        q2 = _events(second)
        _next(q2, lambda e: e["event"] == "ready", 60, "the second ground station ready")
        _next(q2, lambda e: e["event"] == "started", 30, "the second mission start")
        end = _next(q2, lambda e: e["event"] == "end", 60, "mission end")
        assert end["reason"] == "all down", end
        second.p.wait(timeout=30)
        assert second.p.returncode == 0, second.text()[-2000:]
        s = json.loads((tmp_path / "gcs2" / "summary.json").read_text())
        assert s["verdict"]["ok"], s["verdict"]
        assert read_trajectory_csv(tmp_path / "gcs2" / "trajectory.csv").t_s[0] > 6.0  # the mission clock went on
        _landed_ok(sc, {int(u): v for u, v in s["gcs"]["touchdowns"].items()}, [1, 2, 3, 4, 5])
    finally:
        for p in reversed(procs):
            p.stop()
