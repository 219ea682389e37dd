"""The mission verdict (cduuf_mav.gcs.verdict) on the hand-made trajectory of tests/builders.py:
UAV1 0.3 m and UAV2 0.8 m; USV1 0.5 m; USV2's platform shrinks from 1.0 to 0.1 m at t = 3 s; the UAVs come
0.5 m apart at t = 2 s."""

from __future__ import annotations

from builders import hand_made_trajectory as hand_made
from cduuf_mav.gcs.verdict import mission_verdict


def test_a_clean_landing_on_compatible_usvs_succeeds():
    v = mission_verdict(hand_made(), {1: (1, 4.0), 2: (2, 2.5)}, "all down", d_min_m=0.4)
    assert v.ok and v.reasons == () and v.line == "mission succeeded"


def test_each_failure_is_named():
    traj = hand_made()
    v = mission_verdict(traj, {1: (1, 4.0), 2: (2, 3.0)}, "all down", d_min_m=1.0)
    assert not v.ok
    assert v.reasons == ("UAV 2 down on incompatible USV 2 at t = 3.00 s", "two UAVs 0.500 m apart (D_min = 1 m)")
    assert v.line == "mission FAILED: " + "; ".join(v.reasons)
    v = mission_verdict(traj, {1: (1, 4.0)}, "time limit", d_min_m=0.4)
    assert v.reasons == ("UAV 2 not down within the time limit",)
    v = mission_verdict(traj, {1: (1, 4.0)}, "stopped", d_min_m=0.4)
    assert v.reasons == ("UAV 2 not down when the run was stopped",)
    v = mission_verdict(traj, {1: (1, 4.0)}, "all down", d_min_m=0.4, lost_uavs=[2, 2])  # lost counts as done for the loop
    assert v.reasons == ("UAV 2 lost (no telemetry or out of offboard) during the mission",)
    assert mission_verdict(traj, {1: (1, 4.0), 2: (2, 2.5)}, "all down", 0.4, lost_uavs=[2]).ok  # re-taken, then down
    # lost for a while, re-taken, then not down in time: not down (and said so), not "lost"
    v = mission_verdict(traj, {1: (1, 4.0)}, "time limit", 0.4, lost_uavs=[2], lost_at_end=[])
    assert v.reasons == ("UAV 2 not down within the time limit (UAV 2 lost for a while, then re-taken)",)
    v = mission_verdict(traj, {1: (1, 4.0)}, "time limit", 0.4, lost_uavs=[2], lost_at_end=[2])  # still lost at the end
    assert v.reasons == ("UAV 2 lost (no telemetry or out of offboard) during the mission",)
    v = mission_verdict(traj, {1: (1, 2.5), 2: (1, 2.5)}, "all down", d_min_m=0.4)
    assert v.reasons == ("two UAVs down on USV 1", "UAV 2 down on incompatible USV 1 at t = 2.50 s")  # 0.5 m < 0.8 m
    v = mission_verdict(traj, {1: (7, 2.5), 2: (2, 2.5)}, "all down", d_min_m=0.4)
    assert v.reasons == ("UAV 1 down on unknown USV 7",)


def test_a_distance_measured_elsewhere_overrides_the_trajectorys():
    """The emulators' ground truth, when given, is what the D_min check reads."""
    traj = hand_made()
    assert mission_verdict(traj, {1: (1, 4.0), 2: (2, 2.5)}, "all down", 1.0, min_distance_m=1.2).ok
    v = mission_verdict(traj, {1: (1, 4.0), 2: (2, 2.5)}, "all down", 0.4, min_distance_m=0.3)
    assert v.reasons == ("two UAVs 0.300 m apart (D_min = 0.4 m)",)


def test_touchdowns_are_judged_on_the_truth_when_given():
    """A UAV the ground station declared down must be over its deck on the emulators' truth."""
    traj = hand_made()
    tds = {1: (1, 4.0), 2: (2, 2.5)}
    assert mission_verdict(traj, tds, "all down", 0.4, touchdown_truth_m={"1": 0.05, "2": 0.2}).ok  # 0.2: the limit
    v = mission_verdict(traj, tds, "all down", 0.4, touchdown_truth_m={"1": 27.93, "2": 0.05})
    assert v.reasons == ("UAV 1 declared down on USV 1 at t = 4.00 s but 27.93 m from it on the emulators' truth "
                         "(> 0.2 m: off the deck)",)
    v = mission_verdict(traj, tds, "all down", 0.4, touchdown_truth_m={"1": float("nan"), "2": None})
    assert v.reasons == ("UAV 1 declared down on USV 1 at t = 4.00 s but nan m from it on the emulators' truth "
                         "(> 0.2 m: off the deck)",
                         "UAV 2's touchdown on USV 2 at t = 2.50 s is not covered by the emulators' truth")
    assert mission_verdict(traj, tds, "all down", 0.4, touchdown_truth_m={"1": 0.3, "2": 0.0},
                           touchdown_truth_max_m=0.5).ok
    assert mission_verdict(traj, tds, "all down", 0.4).ok  # no truth given: the ground station's touchdowns stand
