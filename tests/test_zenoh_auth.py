"""Issue 13, parts 3 and 4 against real Zenoh sessions (docs/security.md):

- credentials files (cduuf_mav.zenoh_auth): made 0600, refused when others can read them or
  when malformed, never shown; ``cduuf keys zenoh``; the zenohd configuration it writes parses;
- a ground-station session with the run's credentials (user/password + access control): an
  unauthenticated session and a wrong password deliver nothing to its fleet view; an identity
  that is not USV k cannot publish USV k's state; a viewer publishes nothing, not even on
  ``gcs/*``; the rightful publisher on the same session gets through (so the refusals are real);
- one ``cduuf up`` (signing and Zenoh authentication on, its defaults): the issue's row of ONE
  future-stamped USV-2 sample 6 m off, sent with the run's own USV credentials, is refused and
  counted (diagnostics and summary), unauthenticated fakes never arrive, and all UAVs land.

Ports 28000-28099 only.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import threading
import time
from pathlib import Path

import pytest

from cduuf_mav.fleet_view import FleetView
from cduuf_mav.usv_schema import (
    GcsDiagnostics,
    UsvState,
    decode,
    encode,
    gcs_diagnostics_key,
    usv_state_key,
)
from cduuf_mav.zenoh_auth import ZenohAuthError, acl_config, load_auth, write_credentials
from cduuf_mav.zenoh_config import ZenohConfigError, ZenohOptions, build_config, open_session
from gcs_procs import PY, describe, reap, start_up, wait_gone

GCS_PORT = 28060
UP_PORT = 28000  # cduuf up: ground station 28000+, emulators 28020+, Zenoh 28040
FEATS = {"size_m": 1.0, "energy_wh": 100.0}


def _state(usv: int, t: float, x: float = 0.0) -> bytes:
    return encode(UsvState(usv_id=usv, t_s=t, stamp_unix_s=time.time(), position_enu_m=(x + t, 0.0, 0.0),
                           velocity_enu_mps=(1.0, 0.0, 0.0), features=dict(FEATS)))


# ---- credentials files -------------------------------------------------------------------------
def test_credentials_files_modes_contents_and_refusals(tmp_path):
    made = write_credentials(tmp_path / "z", "f1", gcs=("gcs",), usv={"usv-1": [1], "usvs": [1, 2]}, viewer=("viewer",))
    assert sorted(made) == ["gcs", "usv-1", "usvs", "viewer"]
    assert (tmp_path / "z").stat().st_mode & 0o777 == 0o700
    for p in [*made.values(), tmp_path / "z" / "dictionary.txt"]:
        assert p.stat().st_mode & 0o777 == 0o600, p
    gcs, usv1 = load_auth(made["gcs"]), load_auth(made["usv-1"])
    assert gcs.acl is not None and gcs.dictionary_file is not None and usv1.acl is None and usv1.dictionary_file is None
    assert gcs.acl.usv == {"usv-1": (1,), "usvs": (1, 2)} and gcs.acl.gcs == ("gcs",)
    assert len({load_auth(p).password for p in made.values()}) == 4  # one password each
    assert gcs.password not in repr(gcs) and "password" not in repr(gcs)
    with pytest.raises(TypeError, match="not picklable"):
        pickle.dumps(gcs)
    lines = (tmp_path / "z" / "dictionary.txt").read_text().splitlines()
    assert sorted(ln.split(":")[0] for ln in lines) == ["gcs", "usv-1", "usvs", "viewer"]
    # the ACL: default deny, USV k's state only for the identities given k, gcs/* for the gcs
    acl = acl_config(gcs.acl)
    assert acl["default_permission"] == "deny"
    keys = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert ["cduuf/f1/usv/1/state"] in keys.values() and ["cduuf/f1/usv/1/state", "cduuf/f1/usv/2/state"] in keys.values()
    assert keys["gcs_publish"] == ["cduuf/f1/gcs/*"]
    # refusals, each with its reason
    os.chmod(made["usvs"], 0o644)
    with pytest.raises(ZenohAuthError, match="chmod 600"):
        load_auth(made["usvs"])
    bad = tmp_path / "bad.json"
    for text, match in (("[]", "schema"), ('{"schema": "cduuf.zenoh_auth.v1", "user": "a b", "password": "' + "x" * 20 + '"}', "user"),
                        ('{"schema": "cduuf.zenoh_auth.v1", "user": "a", "password": "short"}', "password"),
                        ('{"schema": "cduuf.zenoh_auth.v1", "user": "a", "password": "' + "x" * 20 + '", "acl": {"fleet": "f"}}',
                         "dictionary_file"), ("{not json", "JSON")):
        bad.write_text(text)
        os.chmod(bad, 0o600)
        with pytest.raises(ZenohAuthError, match=match):
            load_auth(bad)
    with pytest.raises(ZenohConfigError, match="chmod 600"):
        build_config(ZenohOptions(auth_file=str(made["usvs"])))
    with pytest.raises(ZenohAuthError, match="No such file"):
        load_auth(tmp_path / "missing.json")


def test_cduuf_keys_zenoh_and_a_zenohd_configuration(tmp_path):
    import zenoh

    env = {**os.environ}
    r = subprocess.run(PY + ["keys", "zenoh", str(tmp_path / "k"), "--usvs", "3", "--fleet", "sea", "--router"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "k").iterdir())
    assert names == ["dictionary.txt", "gcs.json", "router.json", "usv-1.json", "usv-2.json", "usv-3.json", "usvs.json",
                     "viewer.json", "zenohd.json5"]
    for p in (tmp_path / "k").iterdir():
        assert p.stat().st_mode & 0o777 == 0o600
        if p.name.endswith(".json"):
            pw = load_auth(p).password
            assert pw not in r.stdout and pw not in r.stderr
    # with a router the router checks: the ground station's file holds only its user/password
    assert load_auth(tmp_path / "k" / "gcs.json").acl is None
    assert load_auth(tmp_path / "k" / "router.json").acl is not None
    zenoh.Config.from_file(str(tmp_path / "k" / "zenohd.json5"))  # a valid zenohd configuration
    r = subprocess.run(PY + ["fleet", "--zenoh-auth", str(tmp_path / "nofile.json")], capture_output=True, text=True,
                       timeout=60, env=env)
    assert r.returncode == 2 and "Zenoh credentials file" in r.stderr, (r.returncode, r.stderr)


# ---- real sessions -----------------------------------------------------------------------------
class _Pub:
    """A session publishing as ``auth`` (None: no credentials) to the ground-station session."""

    def __init__(self, auth: Path | None, port: int = GCS_PORT, proto: str = "tcp") -> None:
        opts = ZenohOptions(connect=(f"{proto}/127.0.0.1:{port}",), listen=(),
                            auth_file=None if auth is None else str(auth))
        self.session = open_session(opts)

    def connected(self, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if list(self.session.info.peers_zid()):
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.session.close()


def _wait(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_only_authenticated_rightful_publishers_reach_the_fleet_view(tmp_path):
    made = write_credentials(tmp_path / "z", "acl1", gcs=("gcs",), usv={"usv-1": [1], "usv-2": [2]}, viewer=("viewer",))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({**json.loads(made["usv-1"].read_text()), "password": "0" * 64}))
    os.chmod(wrong, 0o600)
    gcs = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{GCS_PORT}", f"udp/127.0.0.1:{GCS_PORT}"), connect=(),
                                    auth_file=str(made["gcs"])))
    view = FleetView(gcs, "acl1", usv_ids=[1, 2])
    diags: list[bytes] = []
    sub = gcs.declare_subscriber("cduuf/acl1/gcs/*", lambda s: diags.append(s.payload.to_bytes()))
    pubs: list[_Pub] = []
    try:
        # no credentials (over TCP and over UDP), and a wrong password: no session, nothing delivered
        for auth, proto in ((None, "tcp"), (None, "udp"), (wrong, "tcp")):
            p = _Pub(auth, proto=proto)
            pubs.append(p)
            assert not p.connected(2.0), (auth, proto)
            for k in range(20):
                p.session.put(usv_state_key("acl1", 1), _state(1, 0.1 * k))
                time.sleep(0.02)
        # usv-1 publishing USV 2 (and USV 1, which must arrive: the refusal is the ACL's)
        p1 = _Pub(made["usv-1"])
        pubs.append(p1)
        assert p1.connected(5.0)
        k = 0
        while view.counters()["accepted"] < 5 and k < 400:
            p1.session.put(usv_state_key("acl1", 2), _state(2, 0.01 * k, x=6.0))
            p1.session.put(usv_state_key("acl1", 1), _state(1, 0.01 * k))
            k += 1
            time.sleep(0.02)
        assert view.counters()["accepted"] >= 5, view.counters()
        # the viewer: nothing, not even the ground station's diagnostics key
        pv = _Pub(made["viewer"])
        pubs.append(pv)
        assert pv.connected(5.0)
        for j in range(20):
            pv.session.put(usv_state_key("acl1", 2), _state(2, 10.0 + j, x=6.0))
            pv.session.put(gcs_diagnostics_key("acl1"), b"{}")
            time.sleep(0.02)
        # usv-2 on its own key arrives (the session path works for USV 2 too)
        p2 = _Pub(made["usv-2"])
        pubs.append(p2)
        assert p2.connected(5.0)
        t2 = 100.0
        while view.latest(2) is None and t2 < 104.0:
            p2.session.put(usv_state_key("acl1", 2), _state(2, t2))
            t2 += 0.02
            time.sleep(0.02)
        assert _wait(lambda: view.latest(2) is not None, 5.0)
        st, _ = view.latest(2)
        assert st.position_enu_m[0] == pytest.approx(st.t_s)  # usv-2's, never the 6 m off ones
        c = view.counters()
        # every sample that reached the view was a rightful one (none rejected: nothing else came)
        assert c["rejected"] == 0 and c["received"] == c["accepted"], c
        held1, _ = view.latest(1)
        assert held1.position_enu_m[0] == pytest.approx(held1.t_s)
        assert diags == []
    finally:
        sub.undeclare()
        view.close()
        for p in pubs:
            p.close()
        gcs.close()


# ---- the future-stamp row against a running cduuf up ------------------------------------
def test_future_stamped_usv_sample_with_valid_credentials_against_cduuf_up(tmp_path):
    """The issue's last row, now with signing and Zenoh authentication on (cduuf up's defaults)
    and the forged sample sent with the run's own USV credentials (plausibility, not auth, is
    under test); beside it, a session without credentials and one with the viewer's send fakes of
    USV 2 at 20 Hz. The flight is unchanged and the one future sample is counted."""
    from cduuf_mav.scenario import load_scenario

    run = tmp_path / "run"
    fleet = "t13zenoh"
    zport = UP_PORT + 40
    argv = PY + ["up", "--out", str(run), "--api-port-base", str(UP_PORT), "--api-local-base", str(UP_PORT + 20),
                 "--zenoh-port", str(zport), "--fleet", fleet, "--no-figures", "--quiet", "--time-limit", "40"]
    p, seen = start_up(argv, timeout_s=90.0)
    diags: list[GcsDiagnostics] = []
    result: dict[str, object] = {}
    sessions: list[_Pub] = []
    try:
        assert "USV emulators started" in seen, seen[-2000:]
        priv = run / "private" / "zenoh"
        viewer = _Pub(priv / "viewer.json", zport)
        sessions.append(viewer)
        sub = viewer.session.declare_subscriber(gcs_diagnostics_key(fleet),
                                                lambda s: diags.append(decode(s.payload.to_bytes(), GcsDiagnostics)))
        assert _wait(lambda: len(diags) > 0, 10.0), "no diagnostics reached the viewer"
        epoch = diags[-1].stamp_unix_s - diags[-1].t_s
        usv2 = load_scenario("paper-sinusoid").usvs[1].path
        forger = _Pub(priv / "usvs.json", zport)  # the USV emulators' own identity
        anon = _Pub(None, zport)
        sessions += [forger, anon]
        assert forger.connected(5.0) and not anon.connected(1.0)

        def fakes() -> None:  # unauthenticated and viewer fakes of USV 2: 6 m off, current stamps
            n = 0
            for _ in range(40):
                t = time.time() - epoch
                pos, vel, _acc = usv2.state(t)
                payload = encode(UsvState(usv_id=2, t_s=t, stamp_unix_s=time.time(),
                                          position_enu_m=(float(pos[0]) + 6.0, float(pos[1]), 0.0),
                                          velocity_enu_mps=(0.0, 0.0, 0.0), features=dict(FEATS)))
                for s in (anon, viewer):
                    s.session.put(usv_state_key(fleet, 2), payload)
                    n += 1
                time.sleep(0.05)
            result["fakes"] = n

        th = threading.Thread(target=fakes, daemon=True)
        th.start()
        # ONE future-stamped sample, 6 m off, not moving (the issue: stamp in the future, as t_s)
        t_now = time.time() - epoch
        pos, _vel, _acc = usv2.state(t_now)
        forged = encode(UsvState(usv_id=2, t_s=t_now + 100.0, stamp_unix_s=time.time() + 100.0,
                                 position_enu_m=(float(pos[0]) + 6.0, float(pos[1]), 0.0),
                                 velocity_enu_mps=(0.0, 0.0, 0.0), features=dict(FEATS), source="forger"))
        forger.session.put(usv_state_key(fleet, 2), forged)
        th.join(10.0)
        stdout, stderr = p.communicate(timeout=150)
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        reap(p)
    left = wait_gone(fleet, 10.0)
    assert not left, f"orphans: {describe(left)}"
    assert result.get("fakes") == 80
    # the flight: the mission succeeded on the emulators' truth, every UAV down on a USV, none lost
    assert p.returncode == 0, (stderr[-2500:], stdout[-2000:])
    s = json.loads((run / "summary.json").read_text())
    assert s["verdict"]["ok"] and s["verdict"]["basis"] == "truth", s["verdict"]
    g = s["gcs"]
    assert g["all_landed"] and g["landed"] == 5 and g["lost_uavs"] == [], g
    # the one future sample: refused and counted, in the summary and in the diagnostics; no
    # fake of the other two sessions reached the view (they would be jumps, and a conflict)
    pl = g["plausibility"]
    assert pl["usv"] == {"future": 1, "clock": 0, "jump": 0}, pl
    assert pl["usv_conflicts"] == {}, pl
    assert all(d == {"future": 0, "jump": 0} for d in pl["uav"].values()), pl
    assert diags and diags[-1].rejected_samples.get("future") == 1, diags[-1].rejected_samples
    assert diags[-1].rejected_samples.get("out_of_order", 0) == 0
    assert all(not d.conflict_usvs for d in diags)
    sec = s["security"]
    assert sec["zenoh"] == {"auth": "usrpwd+acl", "credentials": "private/zenoh"}
    assert sec["signing"] and sec["plausibility"]["usv"]["future"] == 1
    assert "Zenoh user/password authentication and access control on" in stdout
    assert "implausible samples refused: USV future 1" in stdout, stdout[-1500:]
    # the credentials are nowhere but in private/
    secrets_ = [load_auth(f).password for f in (run / "private" / "zenoh").glob("*.json")]
    for f in run.rglob("*"):
        if f.is_file() and "private" not in f.parts:
            data = f.read_bytes()
            assert not any(pw.encode() in data for pw in secrets_), f


# ---- across hosts: a router with TLS, user/password and the access control ---------------------
ROUTER_PORT = 28070


def _openssl_ca_and_router_cert(d: Path) -> None:
    """A throw-away CA and a router certificate for localhost / 127.0.0.1 (as docs/zenoh.md makes them)."""
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60, cwd=d)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    run("req", "-x509", *ec, "-days", "30", "-subj", "/CN=cduuf-fleet-ca", "-keyout", "ca.key", "-out", "ca.pem")
    run("req", *ec, "-subj", "/CN=router", "-keyout", "router.key", "-out", "router.csr")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "30",
        "-extfile", "ext.cnf", "-out", "router.pem")


def test_a_tls_router_authenticates_encrypts_and_enforces_the_acl(tmp_path):
    """docs/zenoh.md's two-host set-up on loopback: a router listening on tls/ with the
    credentials of ``cduuf keys zenoh --router`` (dictionary + ACL), the ground station and the
    USVs its clients. USV 1's identity reaches the ground station on its own key only; the
    viewer, no credentials, and a client that does not trust the router's CA reach nothing."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test's certificates")
    _openssl_ca_and_router_cert(tmp_path)
    made = write_credentials(tmp_path / "z", "two", gcs=("gcs",), usv={"usv-1": [1], "usv-2": [2]}, viewer=("viewer",),
                             router=True)
    ep = f"tls/localhost:{ROUTER_PORT}"
    srv = (("transport/link/tls/listen_certificate", json.dumps(str(tmp_path / "router.pem"))),
           ("transport/link/tls/listen_private_key", json.dumps(str(tmp_path / "router.key"))))
    ca = (("transport/link/tls/root_ca_certificate", json.dumps(str(tmp_path / "ca.pem"))),)
    router = open_session(ZenohOptions(mode="router", listen=(f"tls/127.0.0.1:{ROUTER_PORT}",), connect=(), overrides=srv,
                                       auth_file=str(made["router"])))
    gcs = open_session(ZenohOptions(mode="client", connect=(ep,), overrides=ca, auth_file=str(made["gcs"])))
    view = FleetView(gcs, "two", usv_ids=[1, 2])
    opened = []

    def client(auth: Path | None, trust: bool = True):
        try:
            s = open_session(ZenohOptions(mode="client", connect=(ep,), overrides=ca if trust else (),
                                          auth_file=None if auth is None else str(auth)))
        except ZenohConfigError:
            return None
        opened.append(s)
        return s

    try:
        assert client(None) is None  # a client's open fails when it cannot connect
        assert client(made["usv-2"], trust=False) is None
        v = client(made["viewer"])
        u1 = client(made["usv-1"])
        assert v is not None and u1 is not None
        k = 0
        while view.counters()["accepted"] < 5 and k < 300:
            t = 0.02 * k
            u1.put(usv_state_key("two", 1), _state(1, t))
            u1.put(usv_state_key("two", 2), _state(2, t, x=6.0))  # not usv-1's to publish
            v.put(usv_state_key("two", 2), _state(2, t, x=6.0))
            k += 1
            time.sleep(0.02)
        c = view.counters()
        assert c["accepted"] >= 5 and c["rejected"] == 0, c
        assert view.latest(2) is None and view.latest(1) is not None
    finally:
        view.close()
        for s in opened:
            s.close()
        gcs.close()
        router.close()
