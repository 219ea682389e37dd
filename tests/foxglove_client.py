"""A minimal Foxglove WebSocket protocol client for the tests, over the ``websockets`` package:
connect, read the server's ``advertise`` messages, ``subscribe`` to chosen topics and collect the
binary ``messageData`` frames (opcode 1: subscription id u32 LE, log time u64 LE ns, payload).
Every wait is bounded."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01


@dataclass
class Received:
    """What a session collected: the advertised channels by topic, and per topic the messages as
    (log time ns, payload bytes)."""

    subprotocol: str | None = None
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)

    def schema_bytes(self, topic: str) -> bytes:
        """The advertised schema of ``topic`` (base64 for binary encodings such as protobuf)."""
        ch = self.channels[topic]
        if ch.get("schemaEncoding") in ("protobuf", "flatbuffer", "ros2msg") or ch.get("encoding") == "protobuf":
            return base64.b64decode(ch["schema"])
        return str(ch["schema"]).encode()


async def _session(url: str, wanted: set[str], prefixes: tuple[str, ...], connect_s: float, advertise_s: float,
                   collect_s: float) -> Received:
    import websockets

    got = Received()
    deadline = time.monotonic() + connect_s
    ws = None
    while ws is None:
        try:
            ws = await asyncio.wait_for(websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None,  # type: ignore[arg-type]
                                                           open_timeout=2.0), timeout=3.0)
        except (TimeoutError, OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.3)
    async with ws:
        got.subprotocol = ws.subprotocol
        by_sub: dict[int, str] = {}
        next_sub = 1
        t_adv = time.monotonic() + advertise_s
        t_end: float | None = None
        while True:
            now = time.monotonic()
            if t_end is None and (wanted <= set(got.channels) or now > t_adv):
                t_end = now + collect_s
            if t_end is not None and now > t_end:
                break
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    got.server_info = msg
                elif msg.get("op") == "advertise":
                    subs = []
                    for ch in msg.get("channels", []):
                        topic = ch["topic"]
                        got.channels[topic] = ch
                        if topic in wanted or topic.startswith(prefixes):
                            subs.append({"id": next_sub, "channelId": ch["id"]})
                            by_sub[next_sub] = topic
                            next_sub += 1
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            data = bytes(frame)
            if data and data[0] == OP_MESSAGE_DATA and len(data) >= 13:
                sub, log_ns = struct.unpack_from("<IQ", data, 1)
                topic = by_sub.get(sub)
                if topic is not None:
                    got.messages.setdefault(topic, []).append((log_ns, data[13:]))
    return got


def collect(url: str, wanted: set[str], prefixes: tuple[str, ...] = (), connect_s: float = 60.0,
            advertise_s: float = 60.0, collect_s: float = 6.0) -> Received:
    """Connect to ``url`` (retrying for ``connect_s``), subscribe to ``wanted`` topics and those
    starting with ``prefixes`` as they are advertised, and collect for ``collect_s`` once every
    wanted topic is advertised (or ``advertise_s`` passed)."""
    return asyncio.run(asyncio.wait_for(_session(url, set(wanted), prefixes, connect_s, advertise_s, collect_s),
                                        timeout=connect_s + advertise_s + collect_s + 10.0))
