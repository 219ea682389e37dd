"""The pure MAVLink wire module (cduuf_mav/mavlink_wire/) against pymavlink, the reference.

Every fast path is checked byte for byte against pymavlink's own encoder and parser: the
setpoint encoder (unsigned and MAVLink 2 signed), signing an encoded frame, the fast telemetry
decoders (trimmed zero-trailing payloads, signed frames, damaged frames), framing, header and
CRC; and each telemetry message of the emulator makes a round trip through pymavlink's parser.

Adding a telemetry message: its builder and ``SENDERS`` entry in sitl/telemetry.py are then
checked by ``test_every_emulator_message_round_trips_through_pymavlink``; its handler entry in
``PymavlinkLink.HANDLERS`` by ``test_link_handlers_are_methods_of_known_messages``; a fast
decoder added to ``FAST_DECODERS`` by ``test_fast_decoder_agrees_with_pymavlink``. No sockets.
"""

from __future__ import annotations

import math
import os
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v10 import common as ml1
from pymavlink.dialects.v20 import common as ml

from cduuf_mav.frames import LocalTangentPlane
from cduuf_mav.mavlink_wire.crc import crc_extra, crc_ok, mavlink_crc
from cduuf_mav.mavlink_wire.frame import (
    frame_length,
    msgid,
    parse_header,
    single_frame_msgid,
    split_frames,
)
from cduuf_mav.mavlink_wire.px4_modes import FlightMode, decode_custom_mode, is_offboard, mode_name
from cduuf_mav.mavlink_wire.setpoint import ACCEL_TYPE_MASK, encode_accel_setpoint, encode_accel_setpoint_signed
from cduuf_mav.mavlink_wire.signature import sign_frame, signature_timestamp
from cduuf_mav.mavlink_wire.telemetry import FAST_DECODERS, FastDecoder
from cduuf_mav.mavlink_wire.units import cm_s_int16
from cduuf_mav.paths import CirclePath
from cduuf_mav.signing import SigningClock, SigningKey, install_signing
from cduuf_mav.vehicle_link.pymavlink_link import PymavlinkLink
from sitl.boat import Boat
from sitl.params import ParamStore
from sitl.telemetry import MSG_NAMES, SENDERS
from sitl.vehicle import Setpoint, Vehicle


class _Sink:
    last = b""

    def write(self, buf: bytes) -> None:
        self.last = bytes(buf)


def _key(seed: int = 0) -> SigningKey:
    return SigningKey(random.Random(seed).randbytes(32))


def _mav(sysid: int, compid: int, key: SigningKey | None = None, link_id: int = 0, ts: int | None = None) -> ml.MAVLink:
    """A pymavlink packer; with ``key``, pymavlink's own signing at timestamp ``ts``."""
    m = ml.MAVLink(_Sink(), srcSystem=sysid, srcComponent=compid)
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = ts if ts is not None else 10**12
    return m


def _parse(frame: bytes) -> ml.MAVLink_message:
    """pymavlink's parse of one frame (no signing state: the signature is not its business here)."""
    msgs = ml.MAVLink(None).parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


# ---- the setpoint encoder and signing ------------------------------------------------------------

def test_setpoint_encoder_is_pymavlinks_byte_for_byte():
    """The SET_POSITION_TARGET_LOCAL_NED encoder gives exactly pymavlink's frame; the C CRC equals
    pymavlink's x25crc."""
    rnd = random.Random(5)
    mav = _mav(245, 190)
    for _ in range(200):
        n, e, d = (rnd.uniform(-20.0, 20.0) for _ in range(3))
        t, sysid, seq = rnd.randrange(2**32), rnd.randrange(1, 256), mav.seq
        mav.set_position_target_local_ned_send(t, sysid, 1, ml.MAV_FRAME_LOCAL_NED, ACCEL_TYPE_MASK,
                                               0, 0, 0, 0, 0, 0, n, e, d, 0, 0)
        assert encode_accel_setpoint(seq, 245, 190, sysid, 1, t, n, e, d) == mav.file.last
    for k in range(64):
        data = bytes(rnd.randrange(256) for _ in range(k))
        assert mavlink_crc(data) == ml.x25crc(data).crc
        assert mavlink_crc(data, 77) == ml.x25crc(data + b"\x4d").crc


def test_signed_setpoint_encoder_is_pymavlinks_bytes():
    rng = random.Random(13)
    key = _key(1)
    for _ in range(200):
        seq, link_id = rng.randrange(256), rng.randrange(256)
        ts = rng.randrange(1 << 48)
        tgt, boot = rng.randrange(1, 255), rng.randrange(1 << 32)
        n, e, d = (rng.uniform(-20, 20) for _ in range(3))
        m = _mav(245, 190, key, link_id, ts)
        m.seq = seq
        ref = ml.MAVLink_set_position_target_local_ned_message(boot, tgt, 1, ml.MAV_FRAME_LOCAL_NED, 3135, 0, 0, 0, 0, 0, 0,
                                                               n, e, d, 0, 0).pack(m)
        ours = encode_accel_setpoint_signed(seq, 245, 190, tgt, 1, boot, n, e, d, key, link_id, ts)
        assert ours == ref
        assert ours[2] == 1 and len(ours) == len(encode_accel_setpoint(seq, 245, 190, tgt, 1, boot, n, e, d)) + 13
        assert signature_timestamp(ours) == ts and ours[-13] == link_id
        # re-signing an unsigned frame gives the same bytes too (replay --live)
        assert sign_frame(encode_accel_setpoint(seq, 245, 190, tgt, 1, boot, n, e, d), key, link_id, ts) == ref


def test_sign_frame_matches_pymavlink_for_other_messages():
    key = _key(2)
    msgs = [ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), ml.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
            ml.MAVLink_timesync_message(0, 123456789), ml.MAVLink_statustext_message(6, b"hello")]
    for k, msg in enumerate(msgs):
        ts = 10**12 + k
        signed = msg.pack(_mav(7, 1, key, 9, ts))
        plain = msg.pack(_mav(7, 1))
        assert sign_frame(plain, key, 9, ts) == signed
        assert sign_frame(signed, key, 9, ts) == signed  # re-signing replaces the old signature
    v1 = ml1.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(ml1.MAVLink(_Sink(), srcSystem=7, srcComponent=1))
    with pytest.raises(ValueError, match="only MAVLink 2"):
        sign_frame(v1, key, 9, 1)
    unknown = bytes((0xFD, 1, 0, 0, 0, 7, 1, 0x40, 0x42, 0x0F, 0, 0, 0))
    with pytest.raises(ValueError, match="not in the dialect"):
        sign_frame(unknown, key, 9, 1)


# ---- fast telemetry decoders ---------------------------------------------------------------------

_INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
               "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
               "int64_t": (-2**63, 2**63 - 1)}


def _random_fields(cls: type, rng: random.Random, zero_p: float) -> list[float | int]:
    out: list[float | int] = []
    for t in cls.fieldtypes:  # type: ignore[attr-defined]
        if rng.random() < zero_p:
            out.append(0)
        elif t in ("float", "double"):
            out.append(rng.uniform(-1e4, 1e4))
        else:
            out.append(rng.randint(*_INT_RANGES[t]))
    return out


# the registered decoders, and the generic decoder on messages with reordered and integer fields
_DECODERS = [*FAST_DECODERS.values(), *(FastDecoder(c) for c in (
    ml.MAVLink_heartbeat_message, ml.MAVLink_extended_sys_state_message, ml.MAVLink_global_position_int_message,
    ml.MAVLink_attitude_message, ml.MAVLink_timesync_message, ml.MAVLink_command_ack_message))]


@pytest.mark.parametrize("dec", _DECODERS, ids=lambda d: d.name)
def test_fast_decoder_agrees_with_pymavlink(dec: FastDecoder):
    """What a fast decoder reads is exactly what pymavlink's parser reads, unsigned and signed,
    with trailing zero bytes trimmed (MAVLink 2) or not; what it refuses (a bad CRC, a frame cut
    short or followed by a byte, the other signing state, another message) is left to the
    parser."""
    cls = ml.mavlink_map[dec.msgid]
    rng = random.Random(dec.msgid)
    key = _key(3)
    clock = SigningClock()
    plain, signed = _mav(3, 1), _mav(3, 1)
    install_signing(signed, key, clock, 0)
    trimmed = 0
    for k in range(300):
        vals = [0] * len(cls.fieldnames) if k % 25 == 0 else _random_fields(cls, rng, 0.3 if k % 2 else 0.0)
        for mav, is_signed in ((plain, False), (signed, True)):
            frame = cls(*vals).pack(mav)
            trimmed += frame[1] < cls.unpacker.size
            ref = _parse(frame)
            got = dec.decode(frame, is_signed)
            assert got is not None
            assert got[:2] == (ref.get_srcSystem(), ref.get_srcComponent()) == (3, 1)
            assert got[2] == tuple(getattr(ref, f) for f in cls.fieldnames)
            assert dec.decode(frame, not is_signed) is None
            bad = bytearray(frame)
            bad[-1 - (13 if is_signed else 0)] ^= 0x55  # the CRC's high byte
            assert dec.decode(bytes(bad), is_signed) is None
            assert dec.decode(frame[:-1], is_signed) is None
            assert dec.decode(frame + b"x", is_signed) is None
    assert trimmed > 0, "no payload was trimmed: the zero-trailing case was not exercised"
    other = ml.MAVLink_system_time_message(1, 2) if dec.msgid != ml.MAVLINK_MSG_ID_SYSTEM_TIME \
        else ml.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3)
    assert dec.decode(other.pack(_mav(3, 1))) is None


def test_fast_decoder_leaves_arrays_and_strings_to_pymavlink():
    for cls in (ml.MAVLink_param_value_message, ml.MAVLink_battery_status_message):
        with pytest.raises(ValueError, match="left to pymavlink"):
            FastDecoder(cls)


# ---- the emulator's telemetry through pymavlink's parser ------------------------------------------

@dataclass
class _Link:
    """What a telemetry builder needs of a link (sitl.telemetry.TelemetryLink)."""

    mav: ml.MAVLink


@dataclass
class _Node:
    """What a telemetry builder reads of a node (sitl.telemetry.TelemetryNode), without sockets."""

    vehicle: object
    profile: str = "uav"
    boat_autopilot: str = "ardupilot"
    noise: Callable[[], tuple[list[float], list[float]]] | None = None
    ltp: LocalTangentPlane = field(default_factory=lambda: LocalTangentPlane((30.5, 114.4, 0.0)))
    t_boot: float = 100.0
    uid: int = 0x4344_5546_0001_0002
    rejects: int = 3

    def time_boot_ms(self, now: float) -> int:
        return int(round((now - self.t_boot) * 1000.0)) & 0xFFFFFFFF


def _nodes() -> list[_Node]:
    uav = Vehicle(ParamStore(2, {"size_m": 0.3, "energy_wh": 70.0}), [3.0, -4.0, 20.0])
    uav.on_setpoint(Setpoint(acc=(0.4, -0.2, 0.1)), 0.0)
    uav.step(0.01, 0.01)
    boat = Boat(CirclePath(radius_m=20, omega_radps=0.1), ParamStore(51, {"size_m": 1.0, "energy_wh": 200.0}, None))
    return [_Node(uav), _Node(boat, "boat", "ardupilot"), _Node(boat, "boat", "px4")]


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-6)  # type: ignore[arg-type]
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))  # type: ignore[arg-type]
    return a == b


@pytest.mark.parametrize("name", sorted(SENDERS))
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_emulator_message_round_trips_through_pymavlink(name: str, signed: bool):
    """Each telemetry builder's frame is read back by pymavlink's parser as the same message with
    the same fields (floats to float32 precision), and re-encodes to the same bytes; where the
    links have a fast decoder for it, that decoder reads what pymavlink reads."""
    for node in _nodes():
        mav = _mav(2, 1)
        if signed:
            install_signing(mav, _key(4), SigningClock(), 0)
        link = _Link(mav)
        msg = SENDERS[name](node, link, 123.456)  # type: ignore[arg-type]
        assert msg.get_type() == name and MSG_NAMES[msg.get_msgId()] == name
        seq = mav.seq
        frame = msg.pack(mav)
        ref = _parse(frame)
        assert ref.get_type() == name and (ref.get_srcSystem(), ref.get_srcComponent(), ref.get_seq()) == (2, 1, seq)
        assert crc_ok(frame) is True and single_frame_msgid(frame) == msg.get_msgId()
        for f in msg.fieldnames:
            assert _same(getattr(ref, f), getattr(msg, f)), (name, f, getattr(ref, f), getattr(msg, f))
        plain = _mav(2, 1)
        plain.seq = seq
        repacked = ref.pack(plain)
        if signed:
            repacked = sign_frame(repacked, _key(4), frame[-13], signature_timestamp(frame))
        assert repacked == frame  # parsed and encoded again: the same bytes
        dec = FAST_DECODERS.get(msg.get_msgId())
        if dec is not None:
            got = dec.decode(frame, signed)
            assert got is not None and got[2] == tuple(getattr(ref, f) for f in ref.fieldnames)


def test_link_handlers_are_methods_of_known_messages():
    """Every message the pymavlink link reads has a handler method; the emulator sends every one
    of them that is telemetry."""
    for mid, (name, any_component) in PymavlinkLink.HANDLERS.items():
        assert mid in ml.mavlink_map, mid
        assert callable(getattr(PymavlinkLink, name, None)), name
        assert isinstance(any_component, bool)
    for mid in (ml.MAVLINK_MSG_ID_HEARTBEAT, ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
        assert mid in PymavlinkLink.HANDLERS and mid in MSG_NAMES


# ---- framing, header, CRC ------------------------------------------------------------------------

def _some_frames(rng: random.Random) -> list[bytes]:
    v2, v1 = _mav(9, 1), ml1.MAVLink(_Sink(), srcSystem=8, srcComponent=2)
    sv2 = _mav(7, 1, _key(5), 2, 10**12)
    out = []
    for k in range(60):
        m = [ml.MAVLink_heartbeat_message(2, 12, 0, k, 4, 3), ml.MAVLink_local_position_ned_message(k, 0, 0, 0, 0, 0, 0),
             ml.MAVLink_statustext_message(6, b"x" * (k % 50)), ml.MAVLink_attitude_message(k, 1, 2, 3, 0, 0, 0)][k % 4]
        mav = (v2, sv2, v1)[rng.randrange(3)]
        if mav is v1:
            m = ml1.MAVLink_heartbeat_message(2, 12, 0, k, 4, 3)
        out.append(m.pack(mav))
    return out


def test_framing_and_header_agree_with_pymavlink():
    rng = random.Random(6)
    frames = _some_frames(rng)
    for fr in frames:
        ref = ml.MAVLink(None).parse_buffer(fr)[0] if fr[0] == 0xFD else ml1.MAVLink(None).parse_buffer(fr)[0]
        hdr = parse_header(fr)
        assert (hdr.version, hdr.seq, hdr.sysid, hdr.compid, hdr.msgid) == (
            2 if fr[0] == 0xFD else 1, ref.get_seq(), ref.get_srcSystem(), ref.get_srcComponent(), ref.get_msgId())
        assert frame_length(fr) == len(fr) and msgid(fr) == ref.get_msgId()
        assert single_frame_msgid(fr) == (ref.get_msgId() if fr[0] == 0xFD else -1)
        assert single_frame_msgid(fr + b"\x00") == -1 and frame_length(fr[:5]) == -1
        assert crc_ok(fr) is True
        bad = bytearray(fr)
        bad[frame_length(fr) - 1 - (13 if fr[0] == 0xFD and fr[2] & 1 else 0)] ^= 0xFF
        assert crc_ok(bytes(bad)) is False
    junk = bytes(b if b not in (0xFD, 0xFE) else 0 for b in rng.randbytes(7))
    datagram = junk + b"".join(frames) + junk
    assert split_frames(datagram) == (frames, 2 * len(junk))
    assert crc_ok(bytes((0xFD, 1, 0, 0, 0, 7, 1, 0x40, 0x42, 0x0F, 0, 0, 0))) is None  # not in the dialect
    assert crc_extra(ml.MAVLINK_MSG_ID_HEARTBEAT) == ml.MAVLink_heartbeat_message.crc_extra
    assert crc_extra(0x0F4240) is None and msgid(b"") == -1 and frame_length(b"") == -1


def test_px4_custom_modes_and_their_names():
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16 and is_offboard(FlightMode.OFFBOARD.custom_mode)
    names = {FlightMode.POSCTL: "posctl", FlightMode.OFFBOARD: "offboard", FlightMode.HOLD: "hold",
             FlightMode.TAKEOFF: "takeoff", FlightMode.LAND: "land", FlightMode.RTL: "rtl"}
    for mode, name in names.items():
        assert mode_name(mode.custom_mode) == name
        assert decode_custom_mode(mode.custom_mode) == mode.value
        assert is_offboard(mode.custom_mode) == (mode is FlightMode.OFFBOARD)
    assert mode_name(4 << 16 | 9 << 24) == "auto.9" and mode_name(12 << 16) == "mode.12"



def test_speed_in_cm_s_saturates_at_int16():
    assert [cm_s_int16(v) for v in (0.0, 1.234, -1.236, 400.0, -400.0)] == [0, 123, -124, 32767, -32768]
