"""The in-process simulator on small user-written scenarios (real controller, real solver), the
``cduuf sim`` command, and scenario-file validation errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import msgspec
import numpy as np
import pytest

from cduuf_mav.scenario import Event, ScenarioError, load_scenario

SMALL = """
name = "small"
duration_s = {duration}
[uav_start]
x_m = [-5.0, 5.0]
y_m = [-5.0, 5.0]
z_m = [8.0, 10.0]
[[uavs]]
features = {{ size_m = 0.3, energy_wh = 70 }}
[[uavs]]
features = {{ size_m = 0.55, energy_wh = 100 }}
accel_limit_mps2 = 8.0
[[usvs]]
path = {{ kind = "stationary", position_m = [-6.0, 0.0] }}
features = {{ size_m = 0.6, energy_wh = 180 }}
[[usvs]]
path = {{ kind = "circle", radius_m = 6.0, omega_radps = 0.1 }}
features = {{ size_m = 1.0, energy_wh = 200 }}
[[usvs]]
path = {{ kind = "stationary", position_m = [0.0, 8.0] }}
features = {{ size_m = 1.0, energy_wh = 200 }}
{extra}
"""


def write_scenario(tmp_path, duration=2.0, extra="", name="small.toml"):
    p = tmp_path / name
    p.write_text(SMALL.format(duration=duration, extra=textwrap.dedent(extra)))
    return p


# ---- scenario files ------------------------------------------------------------------------
def test_user_scenario_file_loads(tmp_path):
    sc = load_scenario(write_scenario(tmp_path))
    assert sc.name == "small" and len(sc.uavs) == 2 and len(sc.usvs) == 3
    pos, _ = sc.uav_initial_states(3)
    assert pos.shape == (2, 3) and np.all((pos[:, 2] >= 8) & (pos[:, 2] <= 10))


def test_unknown_key_is_named(tmp_path):
    p = write_scenario(tmp_path, extra="[[events]]\nt_s = 1.0\nusv = 1\nkind = 'silent'\nwhen = 3\n")
    with pytest.raises(ScenarioError, match=r"events.*when|when.*events"):
        load_scenario(p)


def test_unknown_top_level_key_is_named(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(SMALL.format(duration=2.0, extra="").replace('name = "small"', 'name = "small"\nspeed = 3'))
    with pytest.raises(ScenarioError, match="speed"):
        load_scenario(p)


def test_event_on_missing_usv_is_named(tmp_path):
    p = write_scenario(tmp_path, extra="[[events]]\nt_s = 1.0\nusv = 7\nkind = 'silent'\n")
    with pytest.raises(ScenarioError, match=r"events\[1\]\.usv = 7"):
        load_scenario(p)


def test_assumption1_violated_at_start_is_named(tmp_path):
    p = tmp_path / "a1.toml"
    p.write_text(SMALL.format(duration=2.0, extra="").replace("size_m = 0.55, energy_wh = 100", "size_m = 1.5, energy_wh = 100"))
    with pytest.raises(ScenarioError, match=r"Assumption 1.*uavs\[2\]\.features"):
        load_scenario(p)


def test_assumption1_violated_by_an_event_is_named(tmp_path):
    # UAV 2 (0.55 m) fits USVs 1..3; after both 1 m boats and USV 1 lose their charge it fits none
    extra = "".join(
        f"[[events]]\nt_s = 1.0\nusv = {j}\nkind = 'set_features'\nfeatures = {{ energy_wh = 0.0 }}\n" for j in (1, 2, 3)
    )
    with pytest.raises(ScenarioError, match=r"Assumption 1 fails from t = 1.0 s.*uavs\[1\]\.features, uavs\[2\]\.features"):
        load_scenario(write_scenario(tmp_path, extra=extra))


# ---- the simulator -------------------------------------------------------------------------
def test_scenario_snapshot_holds_a_silent_usvs_last_published_state(tmp_path):
    """Scenario.snapshot: scripted USV states and features; a silent USV unavailable with the rows
    of the previous snapshot (moving USV 2 on its circle, a feature event while it is silent);
    back to the script on resume; UAV states copied; overrides of the UAV features and limits."""
    events = [Event(1.0, 2, "silent"), Event(1.2, 2, "set_features", {"energy_wh": 150.0}), Event(1.5, 2, "resume")]
    sc = msgspec.structs.replace(load_scenario(write_scenario(tmp_path)), events=events)
    sc.validate()
    q, p = sc.uav_initial_states(0)
    snap = None
    for k in range(21):
        t = 0.1 * k
        snap = sc.snapshot(t, q, p, previous=snap)
        eta, nu, tau = sc.usv_states(t)
        silent = 1.0 <= t < 1.5
        assert list(snap.usv_available) == [True, not silent, True], t
        usv2 = sc.usv_states(0.1 * 9) if silent else (eta, nu, tau)  # silent: as last published, at t = 0.9
        got = (snap.usv_position_enu_m, snap.usv_velocity_enu_mps, snap.usv_accel_enu_mps2)
        for g, scripted, u2 in zip(got, (eta, nu, tau), usv2):
            np.testing.assert_array_equal(g[[0, 2]], scripted[[0, 2]], err_msg=str(t))
            np.testing.assert_array_equal(g[1], u2[1], err_msg=str(t))
        assert snap.usv_features[1, 1] == (150.0 if t >= 1.5 else 200.0), t
    assert snap.uav_ids == (1, 2) and snap.usv_ids == (1, 2, 3) and snap.uav_controlled.all()
    np.testing.assert_array_equal(snap.uav_accel_limit_mps2, [10.0, 8.0])
    np.testing.assert_array_equal(snap.uav_features, sc.uav_feature_matrix())
    q[0, 0] += 1.0  # the snapshot holds a copy
    assert snap.uav_position_enu_m[0, 0] == q[0, 0] - 1.0
    alone = sc.snapshot(1.2, q, p)  # no previous: the silent USV shows its scripted state
    assert not alone.usv_available[1]
    np.testing.assert_array_equal(alone.usv_position_enu_m[1], sc.usv_states(1.2)[0][1])
    other = sc.snapshot(0.0, q, p, uav_features=np.ones((2, 2)), uav_accel_limit_mps2=np.full(2, 3.0))
    np.testing.assert_array_equal(other.uav_features, np.ones((2, 2)))
    np.testing.assert_array_equal(other.uav_accel_limit_mps2, [3.0, 3.0])


def test_exact_zoh_integration_and_the_snapshots(tmp_path):
    """Each step advances q, p exactly under the held command; the controller sees the scripted
    USV states, the feature event and the silent USV."""
    from cduuf_mav.sim import simulate

    extra = """
    [[events]]
    t_s = 0.5
    usv = 2
    kind = "set_features"
    features = { energy_wh = 150.0 }
    [[events]]
    t_s = 1.0
    usv = 3
    kind = "silent"
    """
    sc = load_scenario(write_scenario(tmp_path, duration=1.5, extra=extra))
    seen = []
    res = simulate(sc, seed=5, progress=False, on_tick=lambda snap, r: seen.append((snap, r)))
    tr = res.trajectory
    dt = res.config.dt_s
    n = int(round(1.5 / dt)) + 1
    assert tr.n_ticks == n == len(seen)
    np.testing.assert_allclose(tr.t_s, np.arange(n) * dt)
    q0, _ = sc.uav_initial_states(5)
    np.testing.assert_array_equal(tr.uav_position_enu_m[0], q0)
    xi = np.array([10.0, 8.0])
    for k in range(n - 1):
        u = np.asarray(seen[k][1].accel_enu_mps2)
        assert np.all(np.abs(u) <= xi[:, None] + 1e-9)
        q, p = tr.uav_position_enu_m[k], tr.uav_velocity_enu_mps[k]
        np.testing.assert_allclose(tr.uav_position_enu_m[k + 1], q + p * dt + 0.5 * u * dt * dt, atol=1e-12)
        np.testing.assert_allclose(tr.uav_velocity_enu_mps[k + 1], p + u * dt, atol=1e-12)
    for snap, _ in seen:
        eta, nu, _ = sc.usv_states(snap.t_s)
        live = snap.t_s < 1.0
        assert bool(snap.usv_available[2]) == live
        np.testing.assert_allclose(snap.usv_position_enu_m[:2], eta[:2])
        assert snap.usv_features[1, 1] == (150.0 if snap.t_s >= 0.5 else 200.0)
        if not live:  # a silent USV keeps its last published state
            np.testing.assert_allclose(snap.usv_position_enu_m[2], sc.usv_states(1.0 - dt)[0][2])
    # nobody is sent to the silent USV 3
    assert all(3 not in r.assignment for snap, r in seen if snap.t_s >= 1.0)


def test_run_is_deterministic_per_seed(tmp_path):
    from cduuf_mav.sim import simulate

    sc = load_scenario(write_scenario(tmp_path, duration=0.4))
    a = simulate(sc, seed=2, progress=False).trajectory
    b = simulate(sc, seed=2, progress=False).trajectory
    c = simulate(sc, seed=3, progress=False).trajectory
    np.testing.assert_array_equal(a.uav_position_enu_m, b.uav_position_enu_m)
    np.testing.assert_array_equal(a.assignment, b.assignment)
    assert not np.array_equal(a.uav_position_enu_m[0], c.uav_position_enu_m[0])


# ---- cduuf sim ---------------------------------------------------------------------------
def test_cduuf_sim_writes_the_run_folder(tmp_path, capsys):
    from cduuf_mav.commands.sim import main

    sc = write_scenario(tmp_path, duration=30.0)
    out = tmp_path / "run"
    rc = main(["--scenario", str(sc), "--seed", "4", "--out", str(out), "--no-progress", "--set", "dt_s=0.05",
               "--duration", "1.0"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "assignment over time" in printed and "min inter-UAV distance" in printed and "switches" in printed
    for name in ("trajectory.csv", "ticks.csv", "summary.json", "trajectories_3d.png", "top_view.png",
                 "landing_errors.png", "inter_uav_distances.png"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["seed"] == 4 and s["dt_s"] == 0.05 and s["n_ticks"] == 21
    assert len((out / "trajectory.csv").read_text().splitlines()) == 22
    assert f"{s['switches']}" in printed


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--scenario", "no-such-scenario"], "unknown scenario"),
        (["--scenario", "paper-circles", "--set", "no_such_key=1"], "no_such_key"),
        (["--scenario", "paper-circles", "--set", "dt_s=-1"], "dt_s"),
        (["--scenario", "paper-circles", "--set", "novalue"], "key=value"),
        (["--scenario", "paper-circles", "--duration", "-1"], "--duration"),
        (["--scenario", "paper-circles", "--out", "{tmp}/afile/run"], "not a directory"),
    ],
)
def test_cduuf_sim_bad_input_is_a_clear_error(argv, needle, capsys, tmp_path):
    from cduuf_mav.commands.sim import main

    (tmp_path / "afile").write_text("")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc = main(argv + ([] if "--out" in argv else ["--out", str(tmp_path / "x")]) + ["--no-progress"])
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cduuf_sim_stops_on_ctrl_c_and_sigterm(tmp_path, sig):
    """A real ``cduuf sim`` process stops within seconds on SIGINT / SIGTERM, exit status 130,
    writing nothing (Gurobi's own Ctrl-C handler must not swallow the signal)."""
    sc = write_scenario(tmp_path, duration=600.0)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cduuf_mav.cli", "sim", "--scenario", str(sc), "--out", str(out), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # even if our parent ignores it
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        time.sleep(6.0)  # imports done and ticking (a signal before the first tick stops it too)
        assert proc.poll() is None, proc.communicate()
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err
        assert time.monotonic() - t0 < 10
        assert b"interrupted" in err
        assert not out.exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
