"""``cduuf gcs`` / ``cduuf up`` option handling: bad input gets a clear error and exit status 2,
before any socket is opened; the explicit-fleet stand-in scenario."""

from __future__ import annotations

import socket

import pytest

from cduuf_mav.commands import gcs as gcs_cmd
from cduuf_mav.commands import up as up_cmd
from cduuf_mav.gcs.links import explicit_fleet
from cduuf_mav.gcs.settings import GcsError


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--scenario", "no-such-scenario"], "unknown scenario"),
        ([], "either --scenario"),
        (["--uavs", "2"], "either --scenario"),
        (["--scenario", "paper-sinusoid", "--uavs", "2", "--usvs", "2"], "either --scenario"),
        (["--uavs", "2", "--usvs", "2", "--features", "size_m:maybe"], "--features"),
        (["--scenario", "paper-sinusoid", "--fleet", "bad/name"], "fleet"),
        (["--scenario", "paper-sinusoid", "--set", "no_such_key=1"], "no_such_key"),
        (["--scenario", "paper-sinusoid", "--zenoh-connect", "nonsense"], "endpoint"),
        (["--scenario", "paper-sinusoid", "--api-port-base", "65534"], "port"),
    ],
)
def test_gcs_bad_input_exits_2_with_a_clear_message(argv, needle, capsys):
    assert gcs_cmd.main(argv + ["--no-record"]) == 2
    assert needle in capsys.readouterr().err


def test_gcs_rejects_bad_numbers_at_parse_time(capsys):
    assert gcs_cmd.main(["--scenario", "paper-sinusoid", "--tick-hz", "-5"]) == 2
    assert "argument --tick-hz: must be > 0" in capsys.readouterr().err


def test_up_refuses_a_busy_port(tmp_path, capsys):
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 22902))
    try:
        rc = up_cmd.main(["--out", str(tmp_path / "run"), "--api-port-base", "22900", "--api-local-base", "22920",
                          "--zenoh-port", "22940", "--fleet", "t5cli"])
    finally:
        blocker.close()
    assert rc == 2 and "22902" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing started


def test_explicit_fleet_stand_in():
    sc = explicit_fleet(3, 4, [("size_m", "ge"), ("energy_wh", "le")], duration_s=42.0)
    assert (len(sc.uavs), len(sc.usvs), sc.duration_s) == (3, 4, 42.0)
    assert [(r.name, r.rule) for r in sc.feature_rules] == [("size_m", "ge"), ("energy_wh", "le")]
    assert sc.uav_feature_matrix().shape == (3, 2) and sc.usv_states(1.0)[0].shape == (4, 3)
    with pytest.raises(GcsError):
        explicit_fleet(0, 1, [("size_m", "ge")])


def test_rt_priority_option_reaches_the_settings():
    from cduuf_mav.commands.gcs import build_parser

    args = build_parser().parse_args(["--scenario", "paper-sinusoid", "--rt-priority", "10"])
    assert args.rt_priority == 10
    assert build_parser().parse_args(["--scenario", "paper-sinusoid"]).rt_priority == 0


def test_loop_cpu_option_reaches_the_settings(capsys):
    from cduuf_mav.commands.gcs import build_parser

    assert build_parser().parse_args(["--scenario", "paper-sinusoid", "--loop-cpu", "1"]).loop_cpu == 1
    assert build_parser().parse_args(["--scenario", "paper-sinusoid"]).loop_cpu is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--scenario", "paper-sinusoid", "--loop-cpu", "-1"])
    assert "CPU numbers are >= 0" in capsys.readouterr().err
