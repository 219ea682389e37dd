"""``cduuf sweep``: the grid, resume, errors, the local process pool (and its stop), Dask.

Runs are short (``--mission-time`` well under the scenario's 30 s): what is checked is the
sweep machinery and that a run's row is the run's summary, not the controller's landing.
Ports (the Dask test only): 32500-32509, loopback.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from cduuf_mav.commands.sweep import main
from cduuf_mav.scenario import load_scenario
from cduuf_mav.sweep import run as sweep_run
from cduuf_mav.sweep.grid import GridError, build_grid, parse_seeds, parse_set_values, run_key, split_values
from cduuf_mav.sweep.run import TIMING_FIELDS
from cduuf_mav.sweep.table import group_rows

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--scenario", "paper-sinusoid", "--mission-time", "0.4", "--no-progress"]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


# ---- the grid (pure) -----------------------------------------------------------------------------
def test_seeds_ranges_lists_and_errors():
    assert parse_seeds("0..3") == (0, 1, 2, 3)
    assert parse_seeds("0..2,7,1") == (0, 1, 2, 7)
    for bad in ("3..1", "a", "0,,1", ""):
        with pytest.raises(GridError):
            parse_seeds(bad)


def test_set_values_are_toml_split_outside_brackets_and_checked():
    assert split_values('[1, 2],"a,b",3') == ["[1, 2]", '"a,b"', "3"]
    assert parse_set_values(["kappa=1e5,1e6", "profile=literal,default", "cbf_enabled=true,false,true"]) == [
        ("kappa", [1e5, 1e6]), ("profile", ["literal", "default"]), ("cbf_enabled", [True, False])]
    with pytest.raises(GridError, match="unknown configuration key 'kapa'"):
        parse_set_values(["kapa=1"])
    with pytest.raises(GridError, match="given twice"):
        parse_set_values(["kappa=2", "kappa=3"])
    with pytest.raises(GridError, match="expected key=value"):
        parse_set_values(["kappa"])


def test_grid_is_the_product_and_keys_are_stable_and_distinct():
    sc = load_scenario("paper-sinusoid")
    grid = build_grid([sc], (0, 1), parse_set_values(["kappa=1e5,1e6"]))
    assert [(r.seed, r.settings) for r in grid] == [(0, (("kappa", 1e5),)), (1, (("kappa", 1e5),)),
                                                    (0, (("kappa", 1e6),)), (1, (("kappa", 1e6),))]
    assert len({r.key for r in grid}) == 4
    assert grid[0].key == run_key(load_scenario("paper-sinusoid"), 0, (("kappa", 1e5),))  # same data, same key
    longer = msgspec.structs.replace(sc, duration_s=5.0)
    assert run_key(longer, 0, (("kappa", 1e5),)) != grid[0].key  # the scenario's data is in the key
    with pytest.raises(GridError, match="kappa must be > 1"):  # every combination loaded before any run
        build_grid([sc], (0,), parse_set_values(["kappa=1e5,0.5"]))


# ---- end to end ------------------------------------------------------------------------------------
def test_a_small_sweep_on_two_processes_writes_its_tables_and_figures(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = main([*SHORT, "--seeds", "0..1", "--set", "hysteresis_rel=0,0.05", "--jobs", "2", "--out", str(out)])
    assert rc == 0
    runs = _rows(out / "runs.csv")
    assert sorted((r["hysteresis_rel"], r["seed"]) for r in runs) == [("0", "0"), ("0", "1"), ("0.050", "0"),
                                                                      ("0.050", "1")]
    groups = _rows(out / "groups.csv")
    assert [g["group"] for g in groups] == ["paper-sinusoid hysteresis_rel=0", "paper-sinusoid hysteresis_rel=0.05"]
    assert all(g["runs"] == "2" for g in groups)
    # each row is its run's summary: the same run by cduuf sim's simulate gives the same figures
    from cduuf_mav.config import load_config
    from cduuf_mav.sim import simulate

    sc = load_scenario("paper-sinusoid")
    sc = msgspec.structs.replace(sc, duration_s=0.4)
    s = simulate(sc, load_config(overrides={**sc.controller, "hysteresis_rel": 0.05}), seed=1, progress=False).summary()
    row = next(r for r in runs if r["seed"] == "1" and r["hysteresis_rel"] == "0.050")
    assert float(row["min_distance_m"]) == pytest.approx(s["min_distance"]["distance_m"], abs=1e-3)
    assert int(row["switches"]) == s["switches"] and row["landed"] == "false"  # 0.4 s: nobody has landed
    md = (out / "sweep.md").read_text()
    assert "--set hysteresis_rel=0,0.05" in md and "| paper-sinusoid hysteresis_rel=0.05 | 0/2 |" in md
    assert {p.name for p in (out / "figures").iterdir()} == {"paper-sinusoid-cdf.png", "paper-sinusoid-box.png"}
    assert len(list((out / "runs").glob("*.json"))) == 4
    assert "| paper-sinusoid hysteresis_rel=0 |" in capsys.readouterr().out


def test_resume_skips_the_finished_runs(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sw"
    calls: list[tuple[int, tuple]] = []
    real = sweep_run.run_one

    def counting(spec, should_stop=None):
        calls.append((spec.seed, spec.settings))
        return real(spec, should_stop)

    monkeypatch.setattr(sweep_run, "run_one", counting)
    args = [*SHORT, "--set", "kappa=1e5,1e6", "--jobs", "1", "--no-figures", "--out", str(out)]
    assert main([*args, "--seeds", "0"]) == 0
    assert len(calls) == 2
    first = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    calls.clear()
    assert main([*args, "--seeds", "0..1"]) == 0  # a larger grid: only the new seed runs
    assert sorted(calls) == [(1, (("kappa", 1e5),)), (1, (("kappa", 1e6),))]
    assert all((out / "runs" / n).stat().st_mtime_ns == t for n, t in first.items())  # not rewritten
    assert len(_rows(out / "runs.csv")) == 4
    calls.clear()
    assert main([*args, "--seeds", "0..1"]) == 0
    assert calls == []
    assert "4 already finished" in capsys.readouterr().err
    # a damaged run file is not a finished run
    victim = next(iter(first))
    (out / "runs" / victim).write_text("{")
    assert main([*args, "--seeds", "0..1"]) == 0
    assert len(calls) == 1


def test_a_bad_set_key_or_value_is_a_usage_error(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main([*SHORT, "--seeds", "0", "--set", "kapa=1,2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cduuf sweep: --set 'kapa=1,2': unknown configuration key 'kapa'" in err and "known keys: profile" in err
    assert main([*SHORT, "--seeds", "0", "--set", "fallback=brake,sideways", "--out", str(out)]) == 2
    assert "fallback" in capsys.readouterr().err
    assert main([*SHORT, "--seeds", "9..1", "--out", str(out)]) == 2
    assert not (out / "runs").exists() or not any((out / "runs").iterdir())


def test_a_failed_run_is_reported_and_not_kept(tmp_path, monkeypatch, capsys):
    def broken(spec, should_stop=None):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(sweep_run, "run_one", broken)
    out = tmp_path / "sw"
    assert main([*SHORT, "--seeds", "0", "--jobs", "1", "--no-figures", "--out", str(out)]) == 1
    assert "solver exploded" in capsys.readouterr().err
    assert not list((out / "runs").glob("*.json"))


def test_group_statistics_of_rows():
    base = {"scenario": "s", "settings": {}, "ticks_below_d_min": 0, "switches": 1, "failed_usv_ticks": 0,
            "fallback_ticks": 0, "infeasible_ticks": 0, "tick_ms_median": 1.0, "tick_ms_p95": 2.0}
    rows = [{**base, "group": "a", "landed": True, "landing_time_s": t, "min_distance_m": d}
            for t, d in ((10.0, 2.0), (20.0, 1.5))]
    rows.append({**base, "group": "a", "landed": False, "landing_time_s": None, "min_distance_m": 0.5,
                 "ticks_below_d_min": 3, "fallback_ticks": 4})
    (g,) = group_rows(rows)
    assert (g["runs"], g["landed"], g["landing_time_s_median"], g["landing_time_s_max"]) == (3, 2, 15.0, 20.0)
    assert (g["min_distance_m_min"], g["runs_below_d_min"], g["fallback_ticks"], g["runs_with_fallback"]) == (0.5, 1, 4, 1)


def test_sigterm_stops_the_sweep_and_every_worker(tmp_path):
    out = tmp_path / "sw"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "cduuf_mav.cli", "sweep", "--scenario", "paper-sinusoid", "--seeds", "0..5",
                          "--jobs", "2", "--no-figures", "--no-progress", "--out", str(out)], stderr=subprocess.PIPE,
                         text=True, env=env, start_new_session=True)
    try:
        assert p.stderr is not None
        line = p.stderr.readline()  # printed once the grid is built, just before the pool starts
        assert "to run on 2 local processes" in line, line
        time.sleep(1.0)  # the workers are importing or flying (how many finish first is the machine's speed)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(60)
        err = p.stderr.read()
        assert rc == 130, err
        m = re.search(r"stopped; (\d+) runs? not finished", err)
        assert m and 1 <= int(m.group(1)) <= 6, err
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # every process of the session (the workers) is gone
            try:
                os.killpg(p.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.2)
        else:
            pytest.fail("a worker process outlived the sweep")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ---- Dask ------------------------------------------------------------------------------------------
def test_the_same_sweep_on_a_local_dask_cluster_gives_the_same_runs(tmp_path):
    distributed = pytest.importorskip("distributed", reason="the cluster extra is not installed: pip install '.[cluster]'")
    args = [*SHORT, "--seeds", "0..1", "--set", "hysteresis_rel=0,0.05", "--no-figures"]
    assert main([*args, "--jobs", "1", "--out", str(tmp_path / "local")]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  scheduler_port=32500, dashboard_address=None, worker_port="32501:32504",
                                  port="32505:32508") as cluster:
        assert main([*args, "--cluster", cluster.scheduler_address, "--out", str(tmp_path / "dask")]) == 0
    local, remote = ({json.loads(p.read_text())["key"]: json.loads(p.read_text())["row"]
                      for p in (tmp_path / d / "runs").glob("*.json")} for d in ("local", "dask"))
    assert set(local) == set(remote) and len(local) == 4
    for key, row in local.items():
        same = {k: v for k, v in row.items() if k not in TIMING_FIELDS}
        assert same == {k: v for k, v in remote[key].items() if k not in TIMING_FIELDS}, key


def test_an_unreachable_cluster_is_a_clear_failure(tmp_path, capsys):
    pytest.importorskip("distributed", reason="the cluster extra is not installed: pip install '.[cluster]'")
    rc = main([*SHORT, "--seeds", "0", "--cluster", "tcp://127.0.0.1:32509", "--out", str(tmp_path / "sw")])
    assert rc == 1
    assert "cannot reach the Dask scheduler tcp://127.0.0.1:32509" in capsys.readouterr().err
