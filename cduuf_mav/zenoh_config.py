"""The one place Zenoh configuration is built, plus the ``--zenoh-*`` options every command shares.

Default (one machine, nothing to start): peer mode, multicast scouting off, loopback only.
Every process tries to listen on the rendezvous endpoint ``tcp/127.0.0.1:7447`` (the first one
to start gets it; the others' attempt fails quietly) and on an ephemeral loopback port, and
connects to the rendezvous endpoint. Zenoh's gossip scouting (over those links, not multicast)
then tells every peer the others' locators, and they connect to each other directly. So it works
whichever process starts first, keeps working when the first one exits (the peers are meshed),
and a process started later takes the free rendezvous port over (the others retry connecting).

Multi-host: run a Zenoh router (``zenohd``) per host or site and point each process at it with
``--zenoh-connect tcp/ROUTER:7447`` (peer mode; add ``--zenoh-mode client`` to route everything
through the router). Anything else goes through ``--zenoh-cfg KEY:JSON5``, as in zenoh-python's
examples (for example ``--zenoh-cfg 'transport/link/tls/root_ca_certificate:"ca.pem"'``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, TypedDict

if TYPE_CHECKING:
    import zenoh

ZenohMode = Literal["peer", "client", "router"]
RENDEZVOUS_ENDPOINT = "tcp/127.0.0.1:7447"
"""The well-known loopback endpoint of the one-machine default."""
EPHEMERAL_LOOPBACK = "tcp/127.0.0.1:0"
CONNECT_RETRY_JSON5 = "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}"
TRANSPORT_SETTINGS: tuple[tuple[str, str], ...] = (
    # A TCP and a UDP link to the same peer form one session (reliable messages, declarations
    # included, over TCP; best-effort ones, the USV state, over UDP): Zenoh's default is 1 link.
    ("transport/unicast/max_links", "4"),
    # Zenoh's handshake has no retransmission over UDP: a lost handshake datagram costs the
    # whole open timeout (default 10 s) before the next attempt; 2 s still covers TCP's 1 s SYN
    # retransmission (tools/bench_zenoh_loss.py, docs/zenoh.md).
    ("transport/unicast/open_timeout", "2000"),
    # Express samples take one batch each and the Data queue holds 2 by default: a burst of
    # more than 2 (an emulator's six USVs) waits wait_before_drop (1 ms) for the TX task and is
    # dropped, without any network loss, when that task is late on a loaded CPU. 16 is the maximum.
    ("transport/link/tx/queue/size/data", "16"),
)
"""Zenoh settings every cduuf session gets (before ``--zenoh-cfg``, which can override them)."""


class ZenohConfigError(ValueError):
    """Zenoh options that cannot be turned into a configuration; the message says which."""


class QosKwargs(TypedDict):
    """The keyword arguments of ``declare_publisher`` that :meth:`PublisherQos.kwargs` gives."""

    reliability: zenoh.Reliability
    congestion_control: zenoh.CongestionControl
    express: bool


@dataclass(frozen=True)
class PublisherQos:
    """The QoS a publisher is declared with (``session.declare_publisher(key, **qos.kwargs())``).

    ``reliable``: Zenoh reliability RELIABLE (else BEST_EFFORT). On a session with a reliable
    (TCP) and a best-effort (UDP) link, Zenoh sends each message over the link of its
    reliability; on one link it uses that link whatever the flag. ``block``: congestion control
    BLOCK (else DROP: a full transmission queue drops the sample instead of blocking ``put``).
    ``express``: sent at once, not batched with other messages (one sample per datagram over UDP).
    """

    reliable: bool = False
    block: bool = False
    express: bool = True

    def kwargs(self) -> QosKwargs:
        """``reliability``, ``congestion_control`` and ``express`` for ``declare_publisher``."""
        import zenoh

        return {
            "reliability": zenoh.Reliability.RELIABLE if self.reliable else zenoh.Reliability.BEST_EFFORT,
            "congestion_control": zenoh.CongestionControl.BLOCK if self.block else zenoh.CongestionControl.DROP,
            "express": bool(self.express),
        }


STATE_QOS = PublisherQos(reliable=False, block=False, express=True)
"""Periodic state (USV samples): newest wins, so best effort, drop under congestion, express.
A lost sample is replaced by the next one; retransmitting it would only delay that one
(docs/zenoh.md, *Transport and QoS*)."""


@dataclass(frozen=True)
class ZenohOptions:
    """What a process asks of Zenoh.

    ``connect``/``listen``: endpoint lists (``tcp/HOST:PORT``, ``udp/...``, ``tls/...``); None
    means the one-machine default (see the module docstring). ``multicast_scouting`` enables
    UDP multicast discovery (off by default: nothing leaks onto a network). ``overrides`` are
    ``(key, json5_value)`` pairs inserted last, e.g. ``("transport/shared_memory/enabled", "false")``.
    """

    mode: ZenohMode = "peer"
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    multicast_scouting: bool = False
    overrides: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    auth_file: str | None = None
    """A credentials file (``cduuf_mav.zenoh_auth``: user/password authentication and access
    control), read when the configuration is built; None: no authentication."""

    @classmethod
    def loopback(cls, port: int, *, listen: bool = True, extra_connect: Sequence[int] = ()) -> ZenohOptions:
        """Explicit loopback options on ``port`` (tests, tools): listen on it (when ``listen``),
        or only connect to it, plus connect to ``extra_connect`` ports."""
        ep = f"tcp/127.0.0.1:{int(port)}"
        conn = (ep,) + tuple(f"tcp/127.0.0.1:{int(p)}" for p in extra_connect)
        return cls(connect=conn, listen=(ep, EPHEMERAL_LOOPBACK) if listen else (EPHEMERAL_LOOPBACK,))

    @classmethod
    def rendezvous(cls, port: int) -> ZenohOptions:
        """The one-machine default convention on another port: listen on ``port`` if free (else
        only on an ephemeral port) and connect to it."""
        ep = f"tcp/127.0.0.1:{int(port)}"
        return cls(
            connect=(ep,),
            listen=(ep, EPHEMERAL_LOOPBACK),
            overrides=(("listen/exit_on_failure", "false"),),
        )


LOOPBACK_TRANSPORTS = ("tcp+udp", "udp", "tcp")
"""``cduuf up --zenoh-transport``: the ground station's loopback locators (docs/zenoh.md)."""


def loopback_endpoints(transport: str, port: int) -> tuple[str, ...]:
    """The loopback locators of ``transport`` on ``port``: ``tcp+udp`` -> ``tcp/127.0.0.1:PORT``
    and ``udp/127.0.0.1:PORT`` (one session over both links: reliable traffic, declarations
    included, over TCP; the best-effort USV state over UDP), ``udp`` -> the UDP one only,
    ``tcp`` -> the TCP one only. Raises ZenohConfigError on another name."""
    if transport not in LOOPBACK_TRANSPORTS:
        raise ZenohConfigError(f"bad Zenoh transport {transport!r}: use one of {', '.join(LOOPBACK_TRANSPORTS)}")
    return tuple(f"{proto}/127.0.0.1:{int(port)}" for proto in transport.split("+"))


def _check_endpoint(ep: str) -> str:
    proto, sep, addr = ep.partition("/")
    if not sep or not proto or not addr:
        raise ZenohConfigError(f"bad Zenoh endpoint {ep!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return ep


def build_config(opts: ZenohOptions | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` for ``opts`` (default: the one-machine loopback peer convention).
    Raises ZenohConfigError on a bad option."""
    import zenoh

    opts = opts or ZenohOptions()
    if opts.mode not in ("peer", "client", "router"):
        raise ZenohConfigError(f"bad Zenoh mode {opts.mode!r}: use peer, client or router")
    conf = zenoh.Config()
    settings: list[tuple[str, str]] = [("mode", json.dumps(opts.mode))]
    connect, listen = opts.connect, opts.listen
    default_listen_fail = None
    if opts.mode == "client":
        if not connect:
            connect = (RENDEZVOUS_ENDPOINT,)
        listen = listen or ()
    elif opts.mode == "router":
        listen = listen if listen is not None else (RENDEZVOUS_ENDPOINT,)
        connect = connect or ()
    else:  # peer
        if connect is None and listen is None:
            connect, listen = (RENDEZVOUS_ENDPOINT,), (RENDEZVOUS_ENDPOINT, EPHEMERAL_LOOPBACK)
            default_listen_fail = "false"
        elif listen is None:  # connecting to routers/peers given: accept inbound on loopback only
            listen = (EPHEMERAL_LOOPBACK,)
        elif connect is None:
            connect = ()
    assert connect is not None and listen is not None  # every branch above set both
    for ep in (*connect, *listen):
        _check_endpoint(ep)
    settings.append(("connect/endpoints", json.dumps(list(connect))))
    settings.append(("listen/endpoints", json.dumps(list(listen))))
    if default_listen_fail is not None:
        settings.append(("listen/exit_on_failure", default_listen_fail))
    settings.append(("scouting/multicast/enabled", "true" if opts.multicast_scouting else "false"))
    # Retry failed connects within a second (Zenoh's default backs off to 4 s), so a process
    # started before the one it connects to is linked about a second after that one appears.
    settings.append(("connect/retry", CONNECT_RETRY_JSON5))
    settings.extend(TRANSPORT_SETTINGS)
    if opts.auth_file is not None:
        from cduuf_mav.zenoh_auth import ZenohAuthError, auth_settings, load_auth

        try:
            settings.extend(auth_settings(load_auth(opts.auth_file)))
        except ZenohAuthError as exc:
            raise ZenohConfigError(str(exc)) from exc
    settings.extend(opts.overrides)
    for key, value in settings:
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError with the json5 parse/schema message
            shown = value if key != "transport/auth/usrpwd" else "(credentials)"  # never print a password
            raise ZenohConfigError(f"bad Zenoh setting {key}:{shown}: {exc}") from exc
    return conf


def open_session(opts: ZenohOptions | None = None) -> zenoh.Session:
    """Open a Zenoh session with :func:`build_config`. Raises ZenohConfigError if Zenoh refuses
    the configuration or cannot open (e.g. a listen endpoint already in use)."""
    import zenoh

    conf = build_config(opts)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise ZenohConfigError(f"cannot open a Zenoh session: {exc}") from exc


# ---- argparse helpers ------------------------------------------------------------------------
def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-mode``, ``--zenoh-connect``, ``--zenoh-listen``, ``--zenoh-multicast`` and
    ``--zenoh-cfg`` to ``parser`` (read them back with :func:`options_from_args`)."""
    g = parser.add_argument_group("Zenoh", "default: loopback peer on tcp/127.0.0.1:7447, no multicast")
    g.add_argument("--zenoh-mode", choices=("peer", "client", "router"), default="peer", help="Zenoh session mode")
    g.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (a router); repeatable",
    )
    g.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7448; repeatable",
    )
    g.add_argument("--zenoh-multicast", action="store_true", help="enable UDP multicast scouting (off by default)")
    g.add_argument(
        "--zenoh-cfg",
        action="append",
        metavar="KEY:JSON5",
        help="any Zenoh config setting, e.g. 'transport/shared_memory/enabled:false'; repeatable",
    )
    g.add_argument(
        "--zenoh-auth",
        metavar="FILE",
        default=None,
        help="Zenoh credentials file (mode 0600; cduuf keys zenoh DIR makes a set): user/password "
        "authentication, and the access control when the file has one (docs/security.md)",
    )


def parse_cfg_items(items: Sequence[str] | None) -> tuple[tuple[str, str], ...]:
    """``["KEY:VALUE", ...]`` -> ``((KEY, VALUE), ...)``; VALUE is JSON5 text. Raises
    ZenohConfigError on an item without ':'."""
    out = []
    for item in items or ():
        key, sep, value = item.partition(":")
        if not sep or not key.strip() or not value.strip():
            raise ZenohConfigError(f"bad --zenoh-cfg {item!r}: expected KEY:JSON5_VALUE, e.g. mode:\"peer\"")
        out.append((key.strip(), value.strip()))
    return tuple(out)


def options_from_args(ns: argparse.Namespace) -> ZenohOptions:
    """ZenohOptions from the options :func:`add_zenoh_arguments` added. Raises ZenohConfigError."""
    connect = tuple(ns.zenoh_connect) if ns.zenoh_connect else None
    listen = tuple(ns.zenoh_listen) if ns.zenoh_listen else None
    for ep in (*(connect or ()), *(listen or ())):
        _check_endpoint(ep)
    auth_file = getattr(ns, "zenoh_auth", None)
    if auth_file is not None:  # refuse a bad credentials file at start-up, with its reason
        from cduuf_mav.zenoh_auth import ZenohAuthError, load_auth

        try:
            load_auth(auth_file)
        except ZenohAuthError as exc:
            raise ZenohConfigError(str(exc)) from exc
    return ZenohOptions(
        mode=ns.zenoh_mode,
        connect=connect,
        listen=listen,
        multicast_scouting=bool(ns.zenoh_multicast),
        overrides=parse_cfg_items(ns.zenoh_cfg),
        auth_file=auth_file,
    )


def options_to_argv(opts: ZenohOptions) -> list[str]:
    """The command-line options reproducing ``opts`` (for a parent starting child processes)."""
    argv = ["--zenoh-mode", opts.mode]
    for ep in opts.connect or ():
        argv += ["--zenoh-connect", ep]
    for ep in opts.listen or ():
        argv += ["--zenoh-listen", ep]
    if opts.multicast_scouting:
        argv.append("--zenoh-multicast")
    for key, value in opts.overrides:
        argv += ["--zenoh-cfg", f"{key}:{value}"]
    if opts.auth_file is not None:  # the path, never the credentials
        argv += ["--zenoh-auth", str(opts.auth_file)]
    return argv
