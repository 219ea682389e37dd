"""A vehicle's MAVLink input counted exactly, in process (no sockets, no host thread): each of
test_sitl_badinput's 10,600 hostile datagrams is fed to ``MavlinkNode.on_datagram`` directly and
is counted once, under the kind it was made as, and the vehicle's state is untouched."""

import random

from pymavlink.dialects.v20 import common as ml

from cduuf_mav.mavlink_wire.px4_modes import FlightMode
from sitl.host import UavConfig
from sitl.mavlink_node import REJECT_KINDS, MavlinkNode
from sitl.params import ParamStore
from sitl.vehicle import Vehicle
from sitl_client import hostile_datagrams


class _Link:
    """What ``on_datagram`` needs of a link, without a socket: replies are recorded."""

    remote = ("127.0.0.1", 9)

    def __init__(self) -> None:
        self.peers: dict = {}
        self.mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent: list[str] = []

    def send(self, msg, to=None) -> None:
        self.sent.append(msg.get_type())


def _node() -> MavlinkNode:
    cfg = UavConfig(instance=0, api_remote_base=20440, api_local_base=20480, gcs_port=0,
                    position_enu_m=(0.0, 0.0, 30.0))
    params = ParamStore(1, cfg.features, {"CDUUF_ACC_MAX": float(cfg.accel_limit_mps2)})
    vehicle = Vehicle(params, list(cfg.position_enu_m), list(cfg.velocity_enu_mps), cfg.disturbance,
                      datum_alt_m=cfg.datum[2])
    clock = iter(range(10**9)).__next__  # 1 s per call: no wall time involved
    return MavlinkNode(vehicle, 1, [], cfg.datum, clock=lambda: float(clock()))


def test_every_hostile_datagram_is_counted_once_by_kind():
    node = _node()
    node.vehicle.mode = FlightMode.OFFBOARD  # as in test_sitl_badinput: armed in the air, offboard
    datagrams = hostile_datagrams(random.Random(42), 1)
    sent: dict[str, int] = {}
    for kind, _ in datagrams:
        sent[kind] = sent.get(kind, 0) + 1
    assert len(datagrams) == 10_600 and sent["other_target"] == 500
    link = _Link()
    for k, (_, data) in enumerate(datagrams):
        node.on_datagram(link, data, ("127.0.0.1", 6666), 1000.0 + 0.001 * k)
    c = node.counters
    assert {k: c[k] for k in sent} == sent  # each datagram once, under its own kind
    assert all(c[k] == 0 for k in REJECT_KINDS if k not in sent)
    # (before the fix each bad-CRC frame also counted as garbage, for the bytes skipped to
    # resynchronise: 11,600 rejects)
    assert node.rejects == 10_100 == len(datagrams) - sent["other_target"]
    assert c["rx_datagrams"] == 10_600 and c["setpoints"] == 0
    v = node.vehicle
    assert v.mode is FlightMode.OFFBOARD and v.armed and v.setpoint is None
    assert v.params.get("CDUUF_ACC_MAX") == 10.0 and v.params.get("COM_OF_LOSS_T") == 1.0
