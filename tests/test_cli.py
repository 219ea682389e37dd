"""The one CLI skeleton and vocabulary (cduuf_mav/commands/skeleton.py, options.py): exit codes and
signals on real processes, the deprecated spellings, every option's help, one error style for
input files, a closed stdout, the port-clash message. Ports 30000-30099."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cduuf_mav.cli import COMMANDS
from cduuf_mav.commands.skeleton import StopRequest, plain
from cduuf_mav.scenario import ScenarioError, load_scenario

PY = [sys.executable, "-m", "cduuf_mav.cli"]
ROOT = Path(__file__).resolve().parent.parent

SMALL = """
name = "small"
duration_s = 2.0
[uav_start]
x_m = [-5.0, 5.0]
y_m = [-5.0, 5.0]
z_m = [8.0, 10.0]
[[uavs]]
features = { size_m = 0.3, energy_wh = 70 }
[[uavs]]
features = { size_m = 0.55, energy_wh = 100 }
[[usvs]]
path = { kind = "stationary", position_m = [-6.0, 0.0] }
features = { size_m = 0.6, energy_wh = 180 }
[[usvs]]
path = { kind = "stationary", position_m = [6.0, 0.0] }
features = { size_m = 1.0, energy_wh = 200 }
"""


def _spawn(*args: str, stdout: int = subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen(PY + list(args), stdout=stdout, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    out = {}
    for name, (mod, _) in COMMANDS.items():
        out[name] = importlib.import_module(mod).build_parser()
    return out


def _wait_heartbeat(port: int, timeout_s: float) -> bool:
    """True once a MAVLink datagram arrives on UDP ``port`` (the emulator is up)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.5)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            try:
                if s.recvfrom(2048)[0]:
                    return True
            except TimeoutError:
                continue
        return False
    finally:
        s.close()


# ---- exit codes and signals on real processes ----------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_service_stopped_by_a_signal_exits_130_cleanly(sig):
    p = _spawn("sitl", "--count", "1", "--api-port-base", "30000", "--api-local-base", "30010", "--gcs-port", "0")
    try:
        assert _wait_heartbeat(30000, 20.0), "the emulator never sent"
        p.send_signal(sig)
        _, err = p.communicate(timeout=15)
        assert p.returncode == 130, err[-2000:]
        assert "Traceback" not in err
    finally:
        _kill(p)


def test_exit_codes_ok_and_usage():
    r = subprocess.run(PY + ["sitl", "--count", "1", "--api-port-base", "30020", "--api-local-base", "30030",
                             "--gcs-port", "0", "--wall-time", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run(PY + ["sitl", "--no-such-option"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unrecognized arguments: --no-such-option" in r.stderr
    r = subprocess.run(PY + ["sim", "--scenario", "no-such-scenario"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("cduuf sim: no-such-scenario: unknown scenario"), r.stderr
    r = subprocess.run(PY + ["nope"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2


def test_a_second_signal_interrupts_the_main_thread():
    """The first stop signal sets the request and runs the callbacks; a second one raises
    KeyboardInterrupt in the main thread, so a body stuck past the first still ends."""
    stop = StopRequest()
    called = []
    stop.on_stop(lambda: called.append(1))
    stop.request(signal.SIGTERM)
    assert stop.is_set() and called == [1]
    stop.on_stop(lambda: called.append(2))  # registered late: run at once
    assert called == [1, 2]
    # interrupt_main() runs Python's SIGINT handler, and does nothing while SIGINT is ignored or
    # default: whatever ran before in this (pytest-xdist worker) process, use Python's own here
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            threading.Thread(target=stop.request, args=(signal.SIGINT,)).start()
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        signal.signal(signal.SIGINT, prev)
    assert stop.signals == [signal.SIGTERM, signal.SIGINT] and called == [1, 2]


# ---- vocabulary: deprecated spellings still work ------------------------------------------------
ALIASES = [
    ("sim", ["--scenario", "x"], "--duration", "--mission-time", "3.5", "mission_time_s", 3.5),
    ("gcs", ["--scenario", "x"], "--time-limit", "--mission-time", "25", "mission_time_s", 25.0),
    ("up", [], "--time-limit", "--mission-time", "25", "mission_time_s", 25.0),
    ("gcs", ["--scenario", "x"], "--rate-hz", "--tick-hz", "50", "tick_hz", 50.0),
    ("up", [], "--rate-hz", "--tick-hz", "50", "tick_hz", 50.0),
    ("up", [], "--qgc-port", "--gcs-port", "30040", "gcs_port", 30040),
    ("sitl", [], "--duration", "--wall-time", "2", "wall_time_s", 2.0),
    ("sitl", [], "--api-remote-base", "--api-port-base", "30050", "api_remote_base", 30050),
    ("sitl", [], "--rate", "--stream-hz", "ATTITUDE=5", "rate", [("ATTITUDE", 5.0)]),
    ("sitl", [], "--gcs-rate", "--gcs-stream-hz", "ATTITUDE=5", "gcs_rate", [("ATTITUDE", 5.0)]),
    ("sitl", [], "--truth-rate-hz", "--truth-hz", "10", "truth_rate_hz", 10.0),
    ("usv", ["--scenario", "x"], "--duration", "--wall-time", "2", "wall_time_s", 2.0),
    ("usv", ["--scenario", "x"], "--rate-hz", "--publish-hz", "20", "publish_hz", 20.0),
    ("bridge", ["--mavlink", "u", "--usv-id", "1"], "--max-rate-hz", "--publish-hz", "20", "max_rate_hz", 20.0),
    ("fleet", [], "--stale-after", "--usv-stale", "2", "stale_after", 2.0),
    ("faults", ["--profile", "x"], "--gcs-base", "--api-port-base", "30060", "gcs_base", 30060),
    ("faults", ["--profile", "x"], "--emulator-base", "--api-local-base", "30070", "emulator_base", 30070),
]


@pytest.mark.parametrize("cmd, base, old, new, value, dest, expected", ALIASES, ids=[f"{a[0]}{a[2]}" for a in ALIASES])
def test_old_spellings_are_hidden_aliases_with_a_note(cmd, base, old, new, value, dest, expected, capsys):
    ap = _parsers()[cmd]
    a_new = ap.parse_args([*base, new, value])
    assert capsys.readouterr().err == ""
    a_old = ap.parse_args([*base, old, value])
    err = capsys.readouterr().err
    assert getattr(a_old, dest) == getattr(a_new, dest) == expected
    assert vars(a_old) == vars(a_new)
    assert err.strip() == f"cduuf {cmd}: {old} is deprecated: use {new}"
    assert old not in ap.format_help()  # hidden


def test_an_old_spelling_works_end_to_end(tmp_path):
    sc = tmp_path / "small.toml"
    sc.write_text(SMALL)
    r = subprocess.run(PY + ["sim", "--scenario", str(sc), "--duration", "0.2", "--no-figures", "--no-progress",
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "cduuf sim: --duration is deprecated: use --mission-time" in r.stderr
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["n_ticks"] == 11  # 0.2 s at 50 Hz, both ends


# ---- every option has help; no RST in --help -------------------------------------------------------
def _actions(ap: argparse.ArgumentParser):
    for a in ap._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub in a.choices.values():
                yield from _actions(sub)
        else:
            yield ap.prog, a


def test_every_option_has_help_and_no_rst_markup():
    for name, ap in _parsers().items():
        for prog, a in _actions(ap):
            if a.help == argparse.SUPPRESS:
                continue
            assert a.help and a.help.strip(), f"{prog} {a.option_strings or a.dest}: no help text"
        texts = [ap.format_help()] + [s.format_help() for a in ap._actions
                                      if isinstance(a, argparse._SubParsersAction) for s in a.choices.values()]
        for text in texts:
            assert "``" not in text, f"cduuf {name} --help shows RST markup"
            assert "NAME|FILE" not in text, f"cduuf {name}: the scenario is SCENARIO everywhere"
    assert plain("``cduuf up``: x ``--a``") == "cduuf up: x --a"


def test_the_readme_vocabulary_table_is_the_code_s():
    from cduuf_mav.commands.options import VOCABULARY

    readme = (ROOT / "README.md").read_text()
    parsers = _parsers()
    for concept, option, _, commands in VOCABULARY:
        assert f"| {concept} | `{option}` |" in readme, (concept, option)
        flag = option.split()[0]
        if commands == "every command":
            commands = ", ".join(COMMANDS)
        for cmd in (c.strip() for c in commands.split(",")):
            assert flag in parsers[cmd]._option_string_actions, (cmd, flag)


# ---- one error style for input files ------------------------------------------------------------------
def test_scenario_errors_name_the_file_and_count_from_1(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(SMALL.replace("features = { size_m = 0.55, energy_wh = 100 }", "features = { size_m = 0.55 }"))
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert str(e.value) == f"{p}: uavs[2].features: missing ['energy_wh'] unknown []"
    p.write_text(SMALL.replace("features = { size_m = 0.55, energy_wh = 100 }",
                               "features = { size_m = 0.55, energy_wh = 100 }\naccel_limit_mps2 = 'fast'"))
    with pytest.raises(ScenarioError) as e:  # msgspec counts from 0; the message from 1, as the paper
        load_scenario(p)
    assert str(e.value) == f"{p}: uavs[2].accel_limit_mps2: Expected `float`, got `str`"
    p.write_text(SMALL.replace('kind = "stationary", position_m = [6.0, 0.0]', 'kind = "stationary", position = 1'))
    with pytest.raises(ScenarioError, match=re.escape(f"{p}: usvs[2].path: ")):
        load_scenario(p)
    p.write_text("name = ")
    with pytest.raises(ScenarioError, match=re.escape(f"{p}: not valid TOML: ")):
        load_scenario(p)
    with pytest.raises(ScenarioError, match=re.escape(f"{tmp_path / 'gone.toml'}: unknown scenario: no such file")):
        load_scenario(tmp_path / "gone.toml")


def test_config_and_mapping_errors_share_the_style(tmp_path):
    from cduuf_mav.config import ConfigError, load_config
    from cduuf_mav.replay.tlog_source import MappingError, load_mapping

    c = tmp_path / "ctl.toml"
    c.write_text("p1 = [[1.0, 0.0, 0.0], [0.0, 'a', 0.0], [0.0, 0.0, 1.0]]\n")
    with pytest.raises(ConfigError) as e:
        load_config(c)
    assert str(e.value).startswith(f"{c}: p1[2][2]: Expected `float`"), e.value
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path / 'none.toml'}: no such configuration file")):
        load_config(tmp_path / "none.toml")
    m = tmp_path / "map.toml"
    m.write_text("[[uav]]\nsysid = 1\nfeatures = { size_m = 0.3, energy_wh = 70 }\n"
                 "[[uav]]\nsysid = 'two'\nfeatures = { size_m = 0.3, energy_wh = 70 }\n")
    with pytest.raises(MappingError) as e:
        load_mapping(m)
    assert str(e.value) == f"{m}: uav[2].sysid: Expected `int`, got `str`"


def test_the_cli_prints_the_file_in_the_error(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(SMALL.replace("features = { size_m = 0.55, energy_wh = 100 }", "features = { size_m = 0.55 }"))
    r = subprocess.run(PY + ["sim", "--scenario", str(p), "--out", str(tmp_path / "run")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip() == f"cduuf sim: {p}: uavs[2].features: missing ['energy_wh'] unknown []"


# ---- a closed stdout -----------------------------------------------------------------------------------
def test_a_closed_stdout_keeps_the_exit_status_and_the_run_folder(tmp_path):
    sc = tmp_path / "small.toml"
    sc.write_text(SMALL)
    out = tmp_path / "run"
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the command writes a byte (cduuf sim | head, tee killed by Ctrl-C)
    try:
        p = subprocess.run(PY + ["sim", "--scenario", str(sc), "--mission-time", "0.4", "--no-progress", "--out", str(out)],
                           stdout=w, stderr=subprocess.PIPE, text=True, timeout=180)
    finally:
        os.close(w)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "BrokenPipe" not in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert "cduuf sim: stdout is closed: the rest of its output is dropped" in p.stderr
    assert json.loads((out / "summary.json").read_text())["n_ticks"] > 10
    assert any(f.suffix == ".png" for f in out.iterdir()), sorted(f.name for f in out.iterdir())


# ---- replay --make-mapping on a file that is not a recording ------------------------------------------
def test_make_mapping_refuses_a_file_that_is_not_a_recording(tmp_path):
    junk = tmp_path / "random.bin"
    junk.write_bytes(os.urandom(20_000))
    target = tmp_path / "mapping.toml"
    r = subprocess.run(PY + ["replay", str(junk), "--make-mapping", str(target)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, r.stderr
    assert f"{junk}: not a MAVLink recording: no MAVLink frame in its 20000 bytes; nothing written" in r.stderr
    assert not target.exists()


# ---- cduuf up: the port-clash message names the option; the GCS link on by default ---------------
def test_a_port_clash_says_which_option_moves_the_ports(tmp_path):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 30082))  # UAV 3's ground-station port under --api-port-base 30080
    try:
        r = subprocess.run(PY + ["up", "--out", str(tmp_path / "run"), "--api-port-base", "30080", "--api-local-base",
                                 "30090", "--zenoh-port", "30089", "--gcs-port", "0"],
                           capture_output=True, text=True, timeout=60)
    finally:
        s.close()
    assert r.returncode == 2, r.stderr
    assert ("UAV 3 ground-station port: port 30082 on 127.0.0.1 is already in use (another cduuf up, PX4 SITL or "
            "ground station?): move the ports with --api-port-base") in r.stderr, r.stderr
    r = subprocess.run(PY + ["up", "--out", str(tmp_path / "run"), "--api-port-base", "30080", "--api-local-base",
                             "30090", "--gcs-port", "30083"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--gcs-port 30083 is UAV 4's port under --api-port-base 30080: move the ports with " \
        "--api-port-base or --gcs-port, or turn the GCS link off (--no-gcs-link)" in r.stderr, r.stderr


def test_up_streams_the_gcs_link_to_14550_by_default():
    ap = _parsers()["up"]
    assert ap.parse_args([]).gcs_port == 14550
    assert ap.parse_args(["--no-gcs-link"]).no_gcs_link
    assert ap.parse_args(["--gcs-port", "0"]).gcs_port == 0


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_ctrl_c_under_a_closed_pipe_keeps_the_summary_and_figures(tmp_path):
    """``cduuf up | tee`` and Ctrl-C: tee dies with the same signal, so the summary is printed
    into a closed pipe. The run still stops cleanly (130), writes summary.json and the figures."""
    out = tmp_path / "run"
    r, w = os.pipe()
    os.close(r)
    p = subprocess.Popen(PY + ["up", "--out", str(out), "--api-port-base", "30060", "--api-local-base", "30070",
                               "--zenoh-port", "30079", "--gcs-port", "0", "--fleet", "t30closedpipe", "--no-record"],
                         stdout=w, stderr=subprocess.PIPE, text=True, start_new_session=True)
    os.close(w)
    try:
        seen = ""
        deadline = time.monotonic() + 90
        assert p.stderr is not None
        while time.monotonic() < deadline and "| assignment {" not in seen:  # a progress line: flying
            line = p.stderr.readline()
            if not line:
                break
            seen += line
        assert "| assignment {" in seen, seen
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        _kill(p)
    err = seen + err
    assert p.returncode == 130, err[-2000:]
    assert "BrokenPipe" not in err and "Traceback" not in err, err[-2000:]
    assert "cduuf up: stdout is closed: the rest of its output is dropped" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["gcs"]["end_reason"] == "stopped" and s["n_ticks"] > 0
    assert any(f.suffix == ".png" for f in out.iterdir()), sorted(f.name for f in out.iterdir())
