"""Benchmark: USV state over Zenoh through a lossy, delayed link, per transport.

A publisher process (the real :class:`sitl.usv.UsvEmulator`, ``paper-sinusoid``'s six USVs at
``--rate-hz``, default 10 Hz as ``cduuf usv``) and a subscriber session in this process, one
Zenoh link between them, for each transport:

| name | locator(s) | publisher QoS |
|---|---|---|
| ``tcp`` | ``tcp/127.0.0.1:P`` | declared without QoS: Zenoh's reliable, drop, not express (the code before this bench) |
| ``tcp-be`` | ``tcp/127.0.0.1:P`` | best effort, drop, express |
| ``udp-rel`` | ``udp/127.0.0.1:P`` | Zenoh's defaults (reliable, drop, not express) |
| ``udp`` | ``udp/127.0.0.1:P`` | best effort, drop, express |
| ``udp-batched`` | ``udp/127.0.0.1:P`` | best effort, drop, batched (express off) |
| ``tcp+udp`` | both, one session (``transport/unicast/max_links``, ``cduuf up``'s default) | best effort, drop, express (Zenoh sends it over the UDP link, declarations over TCP) |
| ``quic`` | ``quic/127.0.0.1:P`` (TLS, self-signed CA made with ``openssl``) | Zenoh's defaults (reliable QUIC streams) |
| ``quic-dgram`` | ``quic/127.0.0.1:P?rel=0`` (QUIC unreliable datagrams) | best effort, drop, express |

Impairment (``--impair nfqueue``, the only one): as root, the whole run happens in a private
network namespace (``ip netns``) whose loopback has an MTU of 1500 (a real link's, not
loopback's 64 KiB) and whose every loopback packet goes through an iptables NFQUEUE rule to an
impairer process (``NetfilterQueue``: ``pip install NetfilterQueue``; ``apt-get install
iptables libnetfilter-queue-dev``), run under SCHED_FIFO so that the machine's load does not
delay it. The impairer drops each packet, in either direction (TCP
segments and ACKs, UDP datagrams, QUIC packets alike), with probability ``loss`` and delays the
others by ``delay +- jitter`` (normal, clipped at 3 sigma), first in, first out (one queue, as
one radio link: no reordering). So TCP loses real segments and recovers them by its own
retransmissions (RTO, backoff, fast retransmit): no stall model.

Conditions (``--conditions``): ``none`` (no rule), ``delay`` (50 +- 12 ms), ``loss5``,
``loss20``, ``loss40`` (that loss plus the same delay).

Per USV it prints: samples received of those published, the time from the publisher's session
open to the first sample, the inter-arrival gap (median, p95, max), the largest staleness (the
age of the newest sample held, just before the next arrives: arrival - newest stamp held) and
the share of the time the newest sample held was older than 0.5 s and than 1.0 s; then one
summary row per transport and condition (gaps pooled over the USVs, max over them).

Both ends open their sessions with the project's ``open_session`` (so with
``zenoh_config.TRANSPORT_SETTINGS``), gossip off so that the link under test is the only one.
``--repeat N`` runs each transport and condition N times and adds how many runs heard every USV
within ``--duration`` (session setup under loss). ``--zenoh-cfg KEY:JSON5`` sets a Zenoh
setting on both ends (e.g. ``transport/unicast/open_timeout:10000``, Zenoh's default).

    sudo python tools/bench_zenoh_loss.py [--transports tcp,udp,tcp+udp] [--conditions none,loss20]
        [--duration 20] [--rate-hz 10] [--port 26100] [--seed 1] [--repeat N] [--json FILE] [--no-per-usv]

Ports: ``--port`` + 0, 1, ... (one per run), inside the private namespace only.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import random
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()
FLEET = "lossbench"
QUEUE_NUM = 7
STEADY_AFTER_S = 5.0
"""The *steady* columns count only arrivals this long after the publisher's session opened."""
EXTRA_CFG: list[tuple[str, str]] = []
"""``--zenoh-cfg KEY:JSON5`` items, applied to both ends."""


@dataclass(frozen=True)
class Transport:
    name: str
    protos: tuple[str, ...]
    qos: str  # "default" (declared without QoS), "state" (STATE_QOS), "batched"
    note: str = ""


TRANSPORTS: dict[str, Transport] = {t.name: t for t in (
    Transport("tcp", ("tcp",), "default", "before: reliable, drop, not express"),
    Transport("tcp-be", ("tcp",), "state"),
    Transport("udp-rel", ("udp",), "default"),
    Transport("udp", ("udp",), "state"),
    Transport("udp-batched", ("udp",), "batched"),
    Transport("tcp+udp", ("tcp", "udp"), "state"),
    Transport("quic", ("quic",), "default"),
    Transport("quic-dgram", ("quic-dgram",), "state"),
)}

CONDITIONS: dict[str, tuple[float, float, float]] = {  # loss, delay ms, jitter ms
    "none": (0.0, 0.0, 0.0),
    "delay": (0.0, 50.0, 12.0),
    "loss5": (0.05, 50.0, 12.0),
    "loss20": (0.20, 50.0, 12.0),
    "loss40": (0.40, 50.0, 12.0),
}


# ---- Zenoh configuration of both ends -----------------------------------------------------
def endpoints(t: Transport, port: int) -> list[str]:
    out = []
    for p in t.protos:
        if p == "quic-dgram":
            out.append(f"quic/127.0.0.1:{port}?rel=0")
        else:
            out.append(f"{p}/127.0.0.1:{port}")
    return out


def zenoh_options(t: Transport, port: int, listener: bool, certs: Path | None) -> Any:
    from cduuf_mav.zenoh_config import ZenohOptions

    eps = tuple(endpoints(t, port))
    over: list[tuple[str, str]] = [("scouting/gossip/enabled", "false"), *EXTRA_CFG]
    if any(p.startswith("quic") for p in t.protos):
        if certs is None:
            raise RuntimeError("quic needs certificates")
        if listener:
            over += [("transport/link/tls/listen_private_key", json.dumps(str(certs / "server.key"))),
                     ("transport/link/tls/listen_certificate", json.dumps(str(certs / "server.pem")))]
        else:
            over += [("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem"))),
                     ("transport/link/tls/verify_name_on_connect", "false")]
    if listener:
        return ZenohOptions(connect=(), listen=eps, overrides=tuple(over))
    return ZenohOptions(connect=eps, listen=(), overrides=tuple(over))


def make_certs(d: Path) -> None:
    """A throw-away CA and a server certificate for 127.0.0.1 / localhost (openssl CLI)."""
    def run(*a: str) -> None:
        subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True)
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=bench-ca")
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "server.pem", "-days", "2", "-extfile", "san.ext")


# ---- the impairer (NFQUEUE) ---------------------------------------------------------------
def impairer_main(a: argparse.Namespace) -> int:
    """Drop with probability ``loss``, delay the rest (FIFO) until SIGTERM; print stats JSON."""
    from netfilterqueue import NetfilterQueue

    rng_loss, rng_jit = random.Random(a.seed), random.Random(a.seed + 1)
    delay, jit = a.delay_ms / 1000.0, a.jitter_ms / 1000.0
    held: list[tuple[float, int, Any]] = []  # (release time, seq, packet)
    st = {"packets": 0, "dropped": 0, "delay_s_sum": 0.0, "held_max": 0}
    state = {"last": -math.inf, "seq": 0}
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def cb(pkt: Any) -> None:
        now = time.monotonic()
        st["packets"] += 1
        if rng_loss.random() < a.loss:
            st["dropped"] += 1
            pkt.drop()
            return
        if delay <= 0 and jit <= 0:
            pkt.accept()
            return
        d = delay + max(-3.0, min(3.0, rng_jit.gauss(0.0, 1.0))) * jit
        r = max(now + max(0.0, d), state["last"])  # FIFO: never before the previous packet
        state["last"] = r
        state["seq"] += 1
        st["delay_s_sum"] += r - now
        heapq.heappush(held, (float(r), int(state["seq"]), pkt))
        st["held_max"] = max(st["held_max"], len(held))

    try:  # a link emulator must not be starved by the load it is measured under (CPU burners)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (AttributeError, OSError):
        pass
    nfq = NetfilterQueue()
    nfq.bind(a.queue, cb, max_len=20000)
    sock = socket.fromfd(nfq.get_fd(), socket.AF_UNIX, socket.SOCK_STREAM)
    print("ready", flush=True)
    try:
        while not stop.is_set():
            now = time.monotonic()
            timeout = 0.05 if not held else min(0.05, max(0.0, held[0][0] - now))
            r, _, _ = select.select([sock], [], [], timeout)
            if r:
                nfq.run(block=False)
            now = time.monotonic()
            while held and held[0][0] <= now:
                heapq.heappop(held)[2].accept()
    finally:
        while held:
            heapq.heappop(held)[2].accept()
        nfq.unbind()
        sock.close()
    passed = st["packets"] - st["dropped"]
    print(json.dumps({"packets": st["packets"], "dropped": st["dropped"],
                      "loss": st["dropped"] / st["packets"] if st["packets"] else None,
                      "delay_ms_mean": 1000.0 * st["delay_s_sum"] / passed if passed else None,
                      "held_max": st["held_max"]}), flush=True)
    return 0


# ---- the publisher ------------------------------------------------------------------------
def publisher_main(a: argparse.Namespace) -> int:
    from cduuf_mav.scenario import load_scenario
    from cduuf_mav.zenoh_config import STATE_QOS, PublisherQos, open_session
    from sitl.usv import UsvEmulator

    t = TRANSPORTS[a.transport]
    session = open_session(zenoh_options(t, a.port, False, Path(a.certs) if a.certs else None))
    qos = {"default": None, "state": STATE_QOS, "batched": PublisherQos(express=False)}[t.qos]
    try:
        emu = UsvEmulator(load_scenario("paper-sinusoid"), session, fleet=FLEET, rate_hz=a.rate_hz, qos=qos)
        print(f"ready {time.time():.6f}", flush=True)
        emu.run(a.duration)
        print(f"done {emu.published // len(emu.usv_ids)}", flush=True)
        emu.stop()
    finally:
        session.close()
    return 0


# ---- one run ------------------------------------------------------------------------------
def _iptables(*args: str) -> None:
    subprocess.run(["iptables", "-w", *args], check=True, capture_output=True)


def _readline(proc: subprocess.Popen[str], timeout_s: float) -> str | None:
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], timeout_s)
    return proc.stdout.readline().strip() if r else None


def _stop(proc: subprocess.Popen[str] | None) -> str:
    if proc is None:
        return ""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def run_one(t: Transport, cond: str, port: int, a: argparse.Namespace, certs: Path | None) -> dict[str, Any]:
    from cduuf_mav.zenoh_config import open_session

    loss, delay_ms, jitter_ms = CONDITIONS[cond]
    py = [sys.executable, str(HERE)]
    imp: subprocess.Popen[str] | None = None
    ruled = False
    arrivals: list[tuple[float, bytes]] = []
    pub: subprocess.Popen[str] | None = None
    out: dict[str, Any] = {"transport": t.name, "condition": cond, "port": port}
    try:
        if cond != "none":
            imp = subprocess.Popen(py + ["--impairer", "--loss", str(loss), "--delay-ms", str(delay_ms),
                                         "--jitter-ms", str(jitter_ms), "--seed", str(a.seed + port),
                                         "--queue", str(QUEUE_NUM)], stdout=subprocess.PIPE, text=True)
            if _readline(imp, 10.0) != "ready":
                raise RuntimeError("impairer did not start")
            _iptables("-A", "OUTPUT", "-o", "lo", "-j", "NFQUEUE", "--queue-num", str(QUEUE_NUM))
            ruled = True
        session = open_session(zenoh_options(t, port, True, certs))
        try:
            sub = session.declare_subscriber(f"cduuf/{FLEET}/usv/*/state",
                                             lambda s: arrivals.append((time.time(), s.payload.to_bytes())))
            pub = subprocess.Popen(py + ["--publisher", "--transport", t.name, "--port", str(port),
                                         "--rate-hz", str(a.rate_hz), "--duration", str(a.duration),
                                         "--certs", str(certs or ""),
                                         *[f"--zenoh-cfg={k}:{v}" for k, v in EXTRA_CFG]], stdout=subprocess.PIPE, text=True,
                                   cwd=str(HERE.parent.parent))
            line = _readline(pub, 30.0) or ""
            if not line.startswith("ready"):
                raise RuntimeError(f"publisher did not start ({line!r})")
            t_ready = float(line.split()[1])
            line = _readline(pub, a.duration + 30.0) or ""
            published = int(line.split()[1]) if line.startswith("done") else 0
            t_done = time.time()
            time.sleep(0.5 + 3 * delay_ms / 1000.0)  # what is still in flight
            out.update(t_ready=t_ready, t_done=t_done, published_per_usv=published)
            sub.undeclare()
        finally:
            try:
                session.close()
            except Exception as exc:  # noqa: BLE001 - a close timing out under loss does not void the run
                out["close_error"] = f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - one failed run is reported, the others go on
        out["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        _stop(pub)
        if ruled:
            try:
                _iptables("-D", "OUTPUT", "-o", "lo", "-j", "NFQUEUE", "--queue-num", str(QUEUE_NUM))
            except subprocess.CalledProcessError:
                pass
        txt = _stop(imp).strip().splitlines()
        if txt:
            try:
                out["impairer"] = json.loads(txt[-1])
            except ValueError:
                pass
    out["udp_snmp"] = _udp_snmp()
    out["per_usv"] = analyse(arrivals, out.get("t_ready"), out.get("published_per_usv", 0), a.thresholds)
    return out


def _udp_snmp() -> dict[str, int]:
    """This namespace's UDP counters (/proc/net/snmp): datagrams in/out, receive/send buffer errors."""
    try:
        lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
        return {k: int(v) for k, v in zip(lines[0][1:], lines[1][1:])}
    except (OSError, IndexError, ValueError):
        return {}


def analyse(arrivals: list[tuple[float, bytes]], t_ready: float | None, published: int,
            thresholds: tuple[float, ...]) -> dict[int, dict[str, Any]]:
    """Per USV: counts, first-sample delay, gaps, staleness and time stale (module docstring)."""
    by: dict[int, list[tuple[float, float]]] = {}
    for t_rx, raw in arrivals:
        try:
            d = json.loads(raw)
            by.setdefault(int(d["usv_id"]), []).append((t_rx, float(d["stamp_unix_s"])))
        except (ValueError, KeyError, TypeError):
            continue
    res: dict[int, dict[str, Any]] = {}
    for uid, rows in sorted(by.items()):
        rows.sort()
        r = np.array([x[0] for x in rows])
        s = np.maximum.accumulate(np.array([x[1] for x in rows]))  # newest stamp held after each arrival
        gaps = np.diff(r)
        stale_before = r[1:] - s[:-1]  # age of the newest held just before each arrival
        span = r[-1] - r[0]
        over = {}
        for thr in thresholds:
            tot = float(np.sum(np.maximum(0.0, r[1:] - np.maximum(r[:-1], s[:-1] + thr)))) if len(r) > 1 else 0.0
            over[f"{thr:g}"] = tot / span if span > 0 else 0.0
        lat = r - np.array([x[1] for x in rows])
        late = (r[1:] - t_ready >= STEADY_AFTER_S) if t_ready is not None else np.zeros(len(gaps), dtype=bool)
        res[uid] = {
            "received": len(rows), "published": published,
            "first_s": float(r[0] - t_ready) if t_ready is not None else None,
            "gaps": gaps.tolist(),
            "arrivals_s": (r - t_ready).tolist() if t_ready is not None else [],
            "gap_median_s": float(np.median(gaps)) if len(gaps) else math.nan,
            "gap_p95_s": float(np.percentile(gaps, 95)) if len(gaps) else math.nan,
            "gap_max_s": float(gaps.max()) if len(gaps) else math.nan,
            "stale_max_s": float(stale_before.max()) if len(stale_before) else math.nan,
            "steady_gap_max_s": float(gaps[late].max()) if late.any() else math.nan,
            "steady_stale_max_s": float(stale_before[late].max()) if late.any() else math.nan,
            "time_over": over,
            "latencies_s": lat.tolist(),
            "latency_median_s": float(np.median(lat)), "latency_p95_s": float(np.percentile(lat, 95)),
            "out_of_order": int(np.sum(np.diff(np.array([x[1] for x in rows])) < 0)),
        }
    return res


# ---- reporting ----------------------------------------------------------------------------
def summary_row(o: dict[str, Any], n_usv: int, thresholds: tuple[float, ...]) -> str:
    pu = o["per_usv"]
    if "error" in o and not pu:
        return f"| {o['transport']} | {o['condition']} | failed: {o['error']} |" + " |" * 11
    gaps = np.array([g for u in pu.values() for g in u["gaps"]]) if pu else np.array([])
    recv = sum(u["received"] for u in pu.values())
    pubd = o.get("published_per_usv", 0) * n_usv
    heard = len(pu)
    first = max((u["first_s"] for u in pu.values() if u["first_s"] is not None), default=math.nan)
    stale_max = max((u["stale_max_s"] for u in pu.values()), default=math.nan)
    over = [max((u["time_over"][f"{thr:g}"] for u in pu.values()), default=math.nan) for thr in thresholds]
    lat = max((u["latency_p95_s"] for u in pu.values()), default=math.nan)
    steady = max((u["steady_stale_max_s"] for u in pu.values()), default=math.nan)
    imp = o.get("impairer") or {}
    loss = f"{100 * imp['loss']:.1f} %" if imp.get("loss") is not None else "-"

    def ms(x: float) -> str:
        return "-" if not math.isfinite(x) else f"{1000 * x:.0f}"

    cells = [o["transport"], o["condition"], loss, f"{heard}/{n_usv}",
             f"{100 * recv / pubd:.1f} %" if pubd else "-", f"{first:.2f}" if math.isfinite(first) else "-",
             ms(float(np.median(gaps)) if len(gaps) else math.nan),
             ms(float(np.percentile(gaps, 95)) if len(gaps) else math.nan),
             ms(float(gaps.max()) if len(gaps) else math.nan), ms(stale_max), ms(steady),
             *[f"{100 * x:.2f} %" if math.isfinite(x) else "-" for x in over], ms(lat)]
    return "| " + " | ".join(cells) + " |"


def summary_header(thresholds: tuple[float, ...]) -> str:
    cols = ["transport", "condition", "packets dropped", "USVs heard", "delivered", "first sample s",
            "gap median ms", "gap p95 ms", "gap max ms", "staleness max ms",
            f"staleness max after {STEADY_AFTER_S:g} s ms",
            *[f"time age > {thr:g} s (worst USV)" for thr in thresholds], "latency p95 ms (worst USV)"]
    return "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols)


def per_usv_lines(o: dict[str, Any]) -> list[str]:
    lines = []
    for uid, u in o["per_usv"].items():
        lines.append(f"  {o['transport']:<11} {o['condition']:<7} USV {uid}: {u['received']:>4}/{u['published']:<4} "
                     f"first {u['first_s']:.2f} s  gap median {1000 * u['gap_median_s']:.0f} / p95 "
                     f"{1000 * u['gap_p95_s']:.0f} / max {1000 * u['gap_max_s']:.0f} ms  staleness max "
                     f"{1000 * u['stale_max_s']:.0f} ms")
    return lines


# ---- orchestration ------------------------------------------------------------------------
def inside_main(a: argparse.Namespace) -> int:
    subprocess.run(["ip", "link", "set", "lo", "up", "mtu", str(a.mtu)], check=True)
    names = [x for x in a.transports.split(",") if x]
    conds = [x for x in a.conditions.split(",") if x]
    certs: Path | None = None
    tmp = Path(tempfile.mkdtemp(prefix="zlossbench-"))
    try:
        if any(any(p.startswith("quic") for p in TRANSPORTS[n].protos) for n in names):
            try:
                make_certs(tmp)
                certs = tmp
            except (OSError, subprocess.CalledProcessError) as exc:
                print(f"quic skipped: cannot make certificates ({exc})", file=sys.stderr)
                names = [n for n in names if not TRANSPORTS[n].protos[0].startswith("quic")]
        results = []
        port = a.port
        for cond in conds:
            for n in [n for n in names for _ in range(a.repeat)]:
                o = run_one(TRANSPORTS[n], cond, port, a, certs)
                port += 1
                results.append(o)
                print(summary_row(o, 6, a.thresholds) + ("  " + o["error"] if "error" in o else ""), file=sys.stderr, flush=True)
                if a.per_usv:
                    for line in per_usv_lines(o):
                        print(line, file=sys.stderr, flush=True)
        print(json.dumps(results))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transports", default="tcp,tcp-be,udp-rel,udp,udp-batched,tcp+udp,quic,quic-dgram")
    ap.add_argument("--conditions", default="none,delay,loss5,loss20,loss40")
    ap.add_argument("--duration", type=float, default=20.0, help="publishing time per run (s)")
    ap.add_argument("--rate-hz", type=float, default=10.0, help="samples per second per USV (cduuf usv's default)")
    ap.add_argument("--port", type=int, default=26100, help="first port (one per run, inside the namespace)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1, help="runs per transport and condition (session setup statistics)")
    ap.add_argument("--mtu", type=int, default=1500, help="the namespace's loopback MTU")
    ap.add_argument("--thresholds", default="0.5,1.0", help="ages whose share of the time is reported (s)")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write every run's figures (gaps included)")
    ap.add_argument("--no-per-usv", dest="per_usv", action="store_false", help="summary rows only")
    ap.add_argument("--impair", choices=("nfqueue",), default="nfqueue")
    # internal roles
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--impairer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--transport", default="tcp", help=argparse.SUPPRESS)
    ap.add_argument("--certs", default="", help=argparse.SUPPRESS)
    ap.add_argument("--loss", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--delay-ms", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--jitter-ms", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--queue", type=int, default=QUEUE_NUM, help=argparse.SUPPRESS)
    ap.add_argument("--zenoh-cfg", action="append", default=[], metavar="KEY:JSON5",
                    help="a Zenoh setting for both ends (repeatable), e.g. transport/link/tx/queue/size/data:16")
    a = ap.parse_args(argv)
    from cduuf_mav.zenoh_config import parse_cfg_items

    EXTRA_CFG.extend(parse_cfg_items(a.zenoh_cfg))
    a.thresholds = tuple(float(x) for x in str(a.thresholds).split(",") if x)
    if a.impairer:
        return impairer_main(a)
    if a.publisher:
        return publisher_main(a)
    if a.inside:
        return inside_main(a)
    bad = [n for n in a.transports.split(",") if n and n not in TRANSPORTS]
    bad += [c for c in a.conditions.split(",") if c and c not in CONDITIONS]
    if bad:
        print(f"bench_zenoh_loss: unknown transport/condition {bad}; transports {list(TRANSPORTS)}, "
              f"conditions {list(CONDITIONS)}", file=sys.stderr)
        return 2
    if os.geteuid() != 0 or shutil.which("iptables") is None:
        print("bench_zenoh_loss: needs root and iptables (a private network namespace with an NFQUEUE rule)",
              file=sys.stderr)
        return 2
    try:
        import netfilterqueue  # noqa: F401
    except ImportError:
        print("bench_zenoh_loss: needs NetfilterQueue (pip install NetfilterQueue; apt-get install libnetfilter-queue-dev)",
              file=sys.stderr)
        return 2
    ns = f"cduuf-zloss-{os.getpid()}"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        args = [a_ for a_ in (argv if argv is not None else sys.argv[1:]) if a_ != "--inside"]
        print(f"commit {_commit()}; {a.rate_hz:g} Hz x 6 USVs, {a.duration:g} s per run, loopback MTU {a.mtu}, "
              f"NFQUEUE loss/delay in netns {ns}", file=sys.stderr)
        print(summary_header(a.thresholds), file=sys.stderr)
        proc = subprocess.run(["ip", "netns", "exec", ns, sys.executable, str(HERE), "--inside", *args],
                              stdout=subprocess.PIPE, text=True, cwd=str(HERE.parent.parent))
        results = json.loads(proc.stdout or "[]")
    finally:
        pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
        for pid in pids:  # only our own children live in this namespace
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        subprocess.run(["ip", "netns", "delete", ns], check=False)
    print(f"\ncommit {_commit()}; {a.rate_hz:g} Hz x 6 USVs, {a.duration:g} s per run\n")
    print(summary_header(a.thresholds))
    for o in results:
        print(summary_row(o, 6, a.thresholds))
    if a.repeat > 1:
        print("\nsession setup: time from the publisher's session open to the first sample of every USV")
        groups: dict[tuple[str, str], list[float]] = {}
        for o in results:
            firsts = [u["first_s"] for u in o["per_usv"].values() if u["first_s"] is not None]
            ok = len(firsts) == 6
            groups.setdefault((o["transport"], o["condition"]), []).append(max(firsts) if ok else math.inf)
        for (tn, cond), xs in groups.items():
            fin = sorted(x for x in xs if math.isfinite(x))
            print(f"  {tn:<11} {cond:<7} {len(fin)}/{len(xs)} runs heard all USVs within {a.duration:g} s"
                  + (f"; median {np.median(fin):.2f} s, max {fin[-1]:.2f} s" if fin else ""))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0 if results and not any("error" in o for o in results) else 1


def _commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE.parent, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=HERE.parent,
                               capture_output=True, text=True).stdout.strip()
        return sha + (" (tree has uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
