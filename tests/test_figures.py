"""A run's figures: every figure written, non-empty and drawn without a warning; figures whose data
is absent left out with a reason; the replay comparison says "no differences" instead of an empty
panel; the figure process draws the same set beside the command (``cduuf sim``, ``cduuf
replay``) and reports progress. No timing is asserted (tools/bench_commands.py prints it)."""

from __future__ import annotations

import warnings
from pathlib import Path

import msgspec
import numpy as np
import pytest

from builders import hand_made_trajectory
from cduuf_mav import plots
from cduuf_mav.figure_process import FigureProcess, draw_in_process
from cduuf_mav.results import summarize
from cduuf_mav.run_folder import read_trajectory_csv, write_run

PNG = b"\x89PNG\r\n\x1a\n"
ALL = {"top_view", "assignment_timeline", "landing_errors", "inter_uav_distances", "accelerations", "solver_times",
       "trajectories_3d", "altitude", "summary_page"}


def _png_ok(p: Path) -> bool:
    return p.is_file() and p.read_bytes()[:8] == PNG and p.stat().st_size > 5000


@pytest.fixture(scope="module")
def short_run():
    """paper-sinusoid for 4 s in-process: USV-6's charging fails at t = 3 s."""
    from cduuf_mav.scenario import load_scenario
    from cduuf_mav.sim import simulate

    sc = msgspec.structs.replace(load_scenario("paper-sinusoid"), duration_s=4.0)
    res = simulate(sc, seed=0, progress=False)
    return res.trajectory, res.summary()


def test_every_figure_of_a_simulated_run_is_written_without_a_warning(short_run, tmp_path):
    traj, summary = short_run
    assert traj.uav_accel_enu_mps2 is not None and traj.uav_accel_enu_mps2.shape == (traj.n_ticks, 5, 3)
    assert traj.uav_accel_limit_mps2 is not None and np.all(traj.uav_accel_limit_mps2 == 10.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = plots.write_figures(tmp_path, traj, 1.0, "t", summary)
    assert [str(w.message) for w in caught] == []
    assert set(paths) == ALL
    assert all(_png_ok(p) for p in paths.values())
    assert paths["summary_page"].stat().st_size > paths["top_view"].stat().st_size


def test_run_events_mark_the_usv6_failure_and_the_touchdowns(short_run):
    traj, summary = short_run
    ev = plots.run_events(traj, summary)
    feature = [e for e in ev if e.kind == "feature"]
    assert len(feature) == 1 and feature[0].usv == 6 and feature[0].t_s == pytest.approx(3.0)
    assert "energy_wh 200 -> 0" in feature[0].label
    tds = {"1": {"usv": 3, "t_s": 2.5, "error_m": 0.01}}
    ev = plots.run_events(traj, {**summary, "gcs": {"touchdowns": tds}})
    downs = [e for e in ev if e.kind == "touchdown"]
    assert [(e.uav, e.usv, e.t_s) for e in downs] == [(1, 3, 2.5)]


def test_figures_without_their_data_are_left_out_and_said_why(tmp_path):
    traj = hand_made_trajectory()
    write_run(tmp_path / "run", traj, figures=False)
    (tmp_path / "run" / "ticks.csv").unlink()
    back = read_trajectory_csv(tmp_path / "run" / "trajectory.csv")
    jobs, skipped = plots.figure_plan(tmp_path / "figs", back)
    names = [n for n, _ in jobs]
    assert "accelerations" not in names and "solver_times" not in names
    assert set(skipped) == {"accelerations", "solver_times"} and all(skipped.values())
    out = draw_in_process(tmp_path / "figs", back, summary=summarize(back))
    assert set(out.paths) == ALL - {"accelerations", "solver_times"} and out.warnings == [] and out.errors == {}
    assert all(_png_ok(p) for p in out.paths.values())
    assert out.skipped == skipped


def test_distance_plot_colours_only_the_closest_pairs(short_run, tmp_path):
    import matplotlib.pyplot as plt

    traj, _ = short_run
    fig, ax = plt.subplots()
    plots.draw_inter_uav_distances(ax, traj, 1.0)
    labels = [h.get_label() for h in ax.get_legend().legend_handles]
    plt.close(fig)
    pairs = [lab for lab in labels if lab.startswith("UAV ")]
    assert len(pairs) == plots.CLOSEST_PAIRS
    assert any(lab.startswith("other 7 pairs") for lab in labels) and any("D_min" in lab for lab in labels)
    # the closest pair first, with its minimum
    pair_list, dist = traj.pair_distances_m()
    a, b = pair_list[int(np.argmin(dist.min(axis=0)))]
    assert pairs[0].startswith(f"UAV {a}-{b} (min {dist.min():.2f} m)")


def test_replay_diff_says_no_differences_instead_of_an_empty_panel(tmp_path):
    from cduuf_mav.replay.run import plot_replay_diff_data

    t = np.arange(50) * 0.04
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        same = plot_replay_diff_data(tmp_path / "same.png", t, np.zeros(50), np.zeros(50), 1e-6)
        nothing = plot_replay_diff_data(tmp_path / "none.png", t, np.full(50, np.nan), np.full(50, np.nan), 1e-6)
        d = np.zeros(50)
        d[20:25] = 0.3
        n = np.zeros(50)
        n[22] = 2
        differ = plot_replay_diff_data(tmp_path / "differ.png", t, d, n, 1e-6)
    assert [str(w.message) for w in caught] == []
    assert all(_png_ok(p) for p in (same, nothing, differ))
    assert differ.stat().st_size > same.stat().st_size  # two panels of data against one of text


def test_figure_process_draws_the_set_and_reports_progress(short_run, tmp_path):
    import io

    traj, summary = short_run
    fp = FigureProcess()
    try:
        fp.submit(tmp_path / "run", traj, 1.0, "t", summary)
        stream = io.StringIO()
        out = fp.wait("test", stream=stream)
    finally:
        fp.close()
    assert out.where == "figure process" and out.errors == {} and out.warnings == [] and not out.stopped
    assert set(out.paths) == ALL and all(_png_ok(p) for p in out.paths.values())
    text = stream.getvalue()
    assert "test: drawing 9 figures" in text and "test: 9 figures drawn in" in text
    assert fp.proc is not None and fp.proc.poll() == 0


def test_figure_process_that_dies_falls_back_to_drawing_here(short_run, tmp_path, capsys):
    traj, summary = short_run
    fp = FigureProcess()
    assert fp.proc is not None
    fp.proc.kill()
    fp.proc.wait(timeout=10)
    fp.submit(tmp_path / "run", traj, 1.0, "t", summary)
    out = fp.wait("test")
    assert out.where == "this process" and set(out.paths) == ALL
    assert "the figure process failed" in capsys.readouterr().err


def test_cduuf_sim_and_replay_write_their_figures_without_warnings(tmp_path, capfd):
    from cduuf_mav.commands import replay as replay_cmd
    from cduuf_mav.commands import sim as sim_cmd

    rec = tmp_path / "rec"
    rc = sim_cmd.main(["--scenario", "paper-sinusoid", "--mission-time", "3.2", "--set", "dt_s=0.04", "--record",
                       str(rec), "--out", str(tmp_path / "sim"), "--no-progress"])
    assert rc == 0
    err = capfd.readouterr().err
    assert "cduuf sim: drawing 9 figures" in err and "cduuf sim: 9 figures drawn" in err
    assert "Warning" not in err and "warning" not in err
    assert all(_png_ok(tmp_path / "sim" / f"{n}.png") for n in ALL)
    rc = replay_cmd.main([str(rec), "--out", str(tmp_path / "replay")])
    assert rc == 0
    cap = capfd.readouterr()
    assert "Warning" not in cap.err and "warning" not in cap.err
    assert "10 figures drawn" in cap.err
    assert all(_png_ok(tmp_path / "replay" / f"{n}.png") for n in ALL | {"replay_diff"})
    assert "replay_diff.png" in cap.out and "summary_page.png" in cap.out


@pytest.mark.parametrize("n", [1, 2])
def test_a_run_of_one_or_two_ticks_draws_without_a_warning(short_run, tmp_path, n):
    """A ground station stopped at once leaves a tick or two: every figure still draws cleanly."""
    import dataclasses

    traj, _ = short_run
    cut = dataclasses.replace(
        traj, t_s=traj.t_s[:n], uav_position_enu_m=traj.uav_position_enu_m[:n],
        uav_velocity_enu_mps=traj.uav_velocity_enu_mps[:n], assignment=traj.assignment[:n],
        usv_position_enu_m=traj.usv_position_enu_m[:n], usv_features=traj.usv_features[:n],
        ticks=traj.ticks[:n] if traj.ticks else None, uav_accel_enu_mps2=traj.uav_accel_enu_mps2[:n])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = plots.write_figures(tmp_path, cut, 1.0, "short", summarize(cut))
    assert [str(w.message) for w in caught] == []
    assert set(paths) == ALL and all(_png_ok(p) for p in paths.values())


def test_unknown_positions_and_an_unassigned_uav_draw_without_a_warning(tmp_path):
    """The ground station's trajectory can hold NaN (a UAV not heard) and unassigned UAVs."""
    traj = hand_made_trajectory()
    traj.uav_position_enu_m[1, 1] = np.nan
    traj.assignment[2, 0] = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = plots.write_figures(tmp_path, traj, 1.0, "gaps", summarize(traj))
    assert [str(w.message) for w in caught] == []
    assert set(paths) == ALL - {"accelerations"} and all(_png_ok(p) for p in paths.values())
