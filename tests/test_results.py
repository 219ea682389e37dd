"""results.py and run_folder.py: recorder, trajectory.csv round trip, and summarize() on the
hand-made trajectory (tests/builders.py) whose every figure is known by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from builders import SIZE_RULES, hand_made_trajectory
from cduuf_mav.results import TrajectoryRecorder, summarize
from cduuf_mav.run_folder import (
    read_trajectory_csv,
    trajectory_columns,
    write_run,
    write_ticks_csv,
    write_trajectory_csv,
)


def test_columns_exactly_as_the_issue_lists():
    cols = trajectory_columns((1, 2), (1,), ("size_m", "energy_wh"))
    assert cols == [
        "t",
        "uav1_x", "uav1_y", "uav1_z", "uav1_vx", "uav1_vy", "uav1_vz", "uav1_usv",
        "uav2_x", "uav2_y", "uav2_z", "uav2_vx", "uav2_vy", "uav2_vz", "uav2_usv",
        "usv1_x", "usv1_y", "usv1_z", "usv1_size_m", "usv1_energy_wh",
    ]


def test_csv_round_trip(tmp_path):
    traj = hand_made_trajectory()
    traj.assignment[0, 0] = 0  # an unassigned UAV survives the round trip as 0 / empty cell
    p = write_trajectory_csv(tmp_path / "trajectory.csv", traj)
    write_ticks_csv(tmp_path / "ticks.csv", traj.ticks, traj.t_s)
    back = read_trajectory_csv(p, traj.uav_features, SIZE_RULES)
    assert back.uav_ids == (1, 2) and back.usv_ids == (1, 2) and back.feature_names == ("size_m",)
    for name in ("t_s", "uav_position_enu_m", "uav_velocity_enu_mps", "assignment", "usv_position_enu_m", "usv_features"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name), err_msg=name)
    assert back.ticks == traj.ticks
    assert p.read_text().splitlines()[1].split(",")[7] == ""  # uav1_usv empty when unassigned


def test_reader_rejects_a_foreign_csv(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("time,a\n0,1\n")
    with pytest.raises(ValueError, match="trajectory.csv"):
        read_trajectory_csv(p)


def test_summarize_known_answers():
    s = summarize(hand_made_trajectory(), d_min_m=1.0, landing_threshold_m=0.1, final_window_s=1.5)
    assert s["n_ticks"] == 5 and s["duration_s"] == 4.0
    assert s["assignment_segments"] == [
        {"t_start_s": 0.0, "t_end_s": 0.0, "assignment": [2, 1]},
        {"t_start_s": 1.0, "t_end_s": 4.0, "assignment": [1, 2]},
    ]
    assert s["final_assignment"] == [1, 2]
    assert s["switches"] == 1 and s["switches_per_uav"] == [1, 1]
    # UAV1's error: 4, 2, 0.05, 0.2, 0.05 -> below 0.1 m for good from t = 4
    # UAV2's error: |(10,0,3)-(0,0,0)|, 0.05, 9.5..., 0.05, 0.05 -> from t = 3
    assert s["landing_time_s"] == [4.0, 3.0]
    assert s["final_window_max_error_m"] == pytest.approx([0.2, 0.05])
    assert s["final_error_m"] == pytest.approx([0.05, 0.05])
    assert s["min_distance"]["distance_m"] == pytest.approx(0.5)
    assert s["min_distance"]["t_s"] == 2.0 and s["min_distance"]["pair"] == [1, 2]
    assert s["first_below_d_min"] == {"t_s": 2.0, "pair": [1, 2], "distance_m": pytest.approx(0.5)}
    assert s["ticks_below_d_min"] == 1
    assert s["one_uav_per_usv"] is True and s["max_uavs_per_usv"] == 1
    assert s["min_altitude_m"] == pytest.approx([0.05, 0.05])
    assert s["min_altitude_t_s"] == [2.0, 1.0]
    assert s["first_below_surface"] is None
    # UAV2 (0.8 m) on USV1 (0.5 m) at t = 0, and on USV2 (0.1 m) from t = 3
    assert s["incompatible_assignment_ticks"] == 3
    assert s["first_incompatible_assignment"] == {"t_s": 0.0, "uav": 2, "usv": 1}
    assert s["final_usv_compatible"] == [True, False]
    assert s["infeasible_ticks"] == 1 and s["fallback_ticks"] == 1
    assert s["status_counts"] == {"optimal": 4, "infeasible": 1}
    assert s["backend"] == ["test"]
    assert s["solve_wall_ms"] == pytest.approx({"median": 3.0, "p95": 4.8, "max": 5.0})
    assert s["solver_ms"]["max"] == pytest.approx(2.5)


def test_summarize_counts_two_uavs_on_one_usv():
    traj = hand_made_trajectory()
    traj.assignment[3] = [2, 2]
    s = summarize(traj)
    assert s["max_uavs_per_usv"] == 2 and s["one_uav_per_usv"] is False
    assert s["switches"] == 3  # at t = 1, into and out of the shared tick


def test_landing_time_none_when_the_error_ends_high():
    traj = hand_made_trajectory()
    traj.uav_position_enu_m[-1, 0] = [0.0, 0.0, 1.0]
    s = summarize(traj)
    assert s["landing_time_s"][0] is None
    assert s["final_window_max_error_m"][0] == pytest.approx(1.0)


def test_write_run_folder(tmp_path):
    traj = hand_made_trajectory()
    paths = write_run(tmp_path / "run", traj, title="hand-made")
    names = {p.name for p in paths.values()}
    assert {"trajectory.csv", "ticks.csv", "summary.json", "trajectories_3d.png", "top_view.png",
            "landing_errors.png", "inter_uav_distances.png"} <= names
    for p in paths.values():
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["switches"] == 1 and s["first_below_d_min"]["pair"] == [1, 2]
    back = read_trajectory_csv(tmp_path / "run" / "trajectory.csv")
    assert back.ticks is not None and len(back.ticks) == 5


def test_summarize_ignores_unknown_positions():
    """A UAV whose position is unknown at a tick (NaN, e.g. a lost link in the ground station)
    does not poison the distance figures."""
    traj = hand_made_trajectory()
    traj.uav_position_enu_m[1, 1] = np.nan
    s = summarize(traj)
    assert s["min_distance"]["distance_m"] == pytest.approx(0.5)
    assert s["landing_time_s"] == [4.0, 3.0]


def test_summarize_reports_a_uav_below_the_sea_surface():
    traj = hand_made_trajectory()
    traj.uav_position_enu_m[2, 1, 2] = -0.5
    traj.uav_position_enu_m[3, 0, 2] = -0.8
    s = summarize(traj)
    assert s["min_altitude_m"] == pytest.approx([-0.8, -0.5])
    assert s["first_below_surface"] == {"t_s": 2.0, "uav": 2, "z_m": pytest.approx(-0.5)}


@settings(max_examples=40, deadline=None)
@given(
    n_a=st.integers(1, 4), n_s=st.integers(1, 4), n_t=st.integers(1, 6), seed=st.integers(0, 2**32 - 1),
    names=st.lists(st.sampled_from(["a_x", "b_y", "size_m", "energy_wh"]) | st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True).filter(lambda s: s not in ("x", "y", "z")),
                   min_size=0, max_size=3, unique=True),
)
def test_csv_round_trip_property(tmp_path_factory, n_a, n_s, n_t, seed, names):
    """Any recorded trajectory comes back bit for bit (floats written with repr)."""
    rng = np.random.default_rng(seed)
    rec = TrajectoryRecorder(range(1, n_a + 1), range(1, n_s + 1), names)
    for k in range(n_t):
        assign = [int(v) if v else None for v in rng.integers(0, n_s + 1, n_a)]
        rec.record(k * 0.1 + rng.random() * 1e-3, rng.normal(size=(n_a, 3)) * 1e3, rng.normal(size=(n_a, 3)),
                   assign, rng.normal(size=(n_s, 3)) * 1e2, rng.normal(size=(n_s, len(names))))
    traj = rec.trajectory()
    p = write_trajectory_csv(tmp_path_factory.mktemp("rt") / "trajectory.csv", traj)
    back = read_trajectory_csv(p)
    assert back.feature_names == tuple(names) and back.ticks is None
    for name in ("t_s", "uav_position_enu_m", "uav_velocity_enu_mps", "assignment", "usv_position_enu_m", "usv_features"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name), err_msg=name)


def test_results_is_a_leaf():
    """results.py imports nothing that imports it back (no files, no plots, no simulator): only
    the fleet types, the compatibility rule and the statistics."""
    import ast
    from pathlib import Path

    import cduuf_mav.results

    tree = ast.parse(Path(cduuf_mav.results.__file__).read_text())
    project = set()
    for node in ast.walk(tree):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
        project |= {n for n in names if n.split(".")[0] == "cduuf_mav"}
    assert project == {"cduuf_mav.fleet", "cduuf_mav.features", "cduuf_mav.stats"}
