"""One interface to one UAV autopilot, whatever library speaks MAVLink to it.

The ground station drives every UAV through :class:`VehicleLink`: connect, read parameters,
read the newest state sample (ENU, with its measurement time), stream a hold setpoint, arm,
start offboard the PX4 way, stream acceleration setpoints, land / disarm, and tell whether the
link is alive. Implementations: :mod:`cduuf_mav.vehicle_link.pymavlink_link` (the default) and
:mod:`cduuf_mav.vehicle_link.mavsdk_link` (MAVSDK 4.x). Both are thread-safe: a control loop
thread calls :meth:`VehicleLink.send_accel_enu` while the link's own threads receive.

Frames and units: ENU (x east, y north, z up, m, m/s, m/s^2) everywhere in this interface;
NED exists only inside the implementations, converted by :mod:`cduuf_mav.frames`. Times:
``*_unix_s`` are wall-clock seconds since the epoch (``time.time()``, the clock shared with the
USV samples' ``stamp_unix_s``); ``*_mono_s`` are ``time.perf_counter()`` seconds (latency
measurements inside one process).
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cduuf_mav.plausibility import CLOCK_SKEW_S, PlausibilityLimits, is_future, jump_reason

HOLD_GAIN_PER_S = 1.0
"""Hold setpoint: a = -HOLD_GAIN_PER_S * v (ENU, per axis clipped to the limit): brakes to a stop."""

DEFAULT_STREAM_PERIOD_S = 0.05
"""Keep-alive: the last setpoint is re-sent when none was sent for this long (PX4 needs > 2 Hz)."""

LINK_LOST_AFTER_S = 1.5
"""A link is alive while a heartbeat or a state sample arrived within this many seconds."""

UAV_PLAUSIBILITY_MARGIN = 1.0
"""Relative margin on a UAV's acceleration limit in the jump rule (gusts, free fall when
disarmed: g < 2 xi for xi >= 5 m/s^2)."""
UAV_POSITION_MARGIN_M = 1.0
UAV_VELOCITY_MARGIN_MPS = 5.0
"""Absolute margins of the UAV jump rule: the surface stops a descent at once (vz to 0)."""
REANCHOR_AFTER_S = 0.5
"""A sample arriving this long after the held one is taken whatever the jump rule says (a
restarted autopilot; an anchor that was itself wrong stops being refreshed)."""


class LinkError(RuntimeError):
    """Something a caller can handle went wrong on a vehicle link (port busy, no vehicle,
    command denied, timeout). The message names the vehicle and the step."""


class LinkTimeout(LinkError):
    """A bounded wait on a vehicle link expired."""


class CommandDenied(LinkError):
    """The autopilot answered a command with a result other than ACCEPTED."""


@dataclass(frozen=True)
class UavSample:
    """One measured UAV state. ``t_meas_unix_s`` is when the autopilot measured it (wall clock,
    s); ``t_recv_mono_s`` is when it arrived here (perf_counter, s). Position m, velocity m/s,
    both ENU about the vehicle's local origin (the fleet datum for the emulator)."""

    uav_id: int
    t_meas_unix_s: float
    t_recv_mono_s: float
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray


@dataclass(frozen=True)
class VehicleStatus:
    """What the heartbeat and extended status say. ``landed_state`` is MAV_LANDED_STATE
    (0 unknown, 1 on ground, 2 in air, 3 taking off, 4 landing)."""

    armed: bool = False
    offboard: bool = False
    mode: str = "unknown"
    landed_state: int = 0
    last_heard_mono_s: float = -math.inf


FrameHook = Callable[[str, bytes, int, float], None]
"""``hook(direction, datagram, sysid, t_unix_s)``: called for every MAVLink datagram received
from the vehicle (``direction="in"``) and sent to it (``"out"``), raw bytes as on the wire. Used by
the ground station's recorder. Must be cheap and must not raise (exceptions are swallowed)."""


def hold_accel_enu(velocity_enu_mps: np.ndarray | None, limit_mps2: float) -> np.ndarray:
    """The hold setpoint: brake towards zero velocity, per axis within ``limit_mps2`` (ENU m/s^2)."""
    if velocity_enu_mps is None:
        return np.zeros(3)
    return np.clip(-HOLD_GAIN_PER_S * np.asarray(velocity_enu_mps, dtype=float), -limit_mps2, limit_mps2)


class VehicleLink(abc.ABC):
    """One UAV: ``uav_id`` is 1-based (system id ``uav_id`` for the emulator's instance
    ``uav_id - 1``). Methods that wait take a ``timeout_s`` and raise :class:`LinkTimeout`."""

    name: str = "abstract"

    def __init__(self, uav_id: int, accel_limit_mps2: float = 10.0) -> None:
        self.uav_id = int(uav_id)
        self.accel_limit_mps2 = float(accel_limit_mps2)
        self._lock = threading.Lock()
        self._sample: UavSample | None = None
        self._samples_received = 0
        self._arrival_interval_s = math.nan
        self.clock_skew_s = CLOCK_SKEW_S
        """Plausibility: a sample measured more than this ahead of the wall clock is refused (s)."""
        self._plausibility: PlausibilityLimits | None = None
        self._implausible: dict[str, int] = {"future": 0, "jump": 0}

    # ---- lifecycle -----------------------------------------------------------------------
    @abc.abstractmethod
    def connect(self, timeout_s: float = 10.0) -> None:
        """Open the link and wait until the vehicle is heard (heartbeat). Raises LinkError."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop every thread and release the socket. Idempotent; never raises."""

    # ---- parameters ----------------------------------------------------------------------
    @abc.abstractmethod
    def read_params(self, names: Sequence[str], timeout_s: float = 5.0) -> dict[str, float]:
        """Read float parameters by name over the parameter protocol. Names the vehicle does not
        answer within ``timeout_s`` are absent from the result (never raises for them)."""

    # ---- state ---------------------------------------------------------------------------
    def latest_sample(self) -> UavSample | None:
        """The newest state sample by measurement time (None before the first)."""
        return self._sample

    @property
    def samples_received(self) -> int:
        return self._samples_received

    @property
    def arrival_interval_s(self) -> float:
        """Smoothed interval between state samples' arrivals (s; nan before two samples)."""
        return self._arrival_interval_s

    @property
    def plausibility(self) -> PlausibilityLimits:
        """The jump and future rules' limits, from ``accel_limit_mps2`` (which the ground station
        sets once it has read the vehicle's parameters)."""
        lim = self._plausibility
        a = max(float(self.accel_limit_mps2), 1e-3)
        if lim is None or lim.accel_max_mps2 != a or lim.clock_skew_s != self.clock_skew_s:
            lim = self._plausibility = PlausibilityLimits(
                accel_max_mps2=a, margin=UAV_PLAUSIBILITY_MARGIN, clock_skew_s=self.clock_skew_s,
                position_margin_m=UAV_POSITION_MARGIN_M, velocity_margin_mps=UAV_VELOCITY_MARGIN_MPS)
        return lim

    def implausible_counters(self) -> dict[str, int]:
        """State samples refused as implausible (cduuf_mav.plausibility): ``future`` (measured
        beyond the clock skew ahead of now, or a boot clock running ahead of the wall clock)
        and ``jump`` (position or velocity beyond the UAV's limits since the held sample)."""
        with self._lock:
            return dict(self._implausible)

    def _refuse_implausible(self, reason: str) -> None:
        with self._lock:
            self._implausible[reason] = self._implausible.get(reason, 0) + 1
            self._samples_received += 1

    def _offer_sample(self, sample: UavSample) -> None:
        """Keep ``sample`` if it is newer (by measurement time) than the one held and plausible:
        not in the future beyond the clock skew, and reachable from the held one within the
        UAV's limits (unless the held one arrived over ``REANCHOR_AFTER_S`` before)."""
        lim = self.plausibility
        if is_future(sample.t_meas_unix_s, time.time(), lim.clock_skew_s):
            self._refuse_implausible("future")
            return
        with self._lock:
            cur = self._sample
            if (cur is not None and sample.t_meas_unix_s >= cur.t_meas_unix_s
                    and sample.t_recv_mono_s - cur.t_recv_mono_s <= REANCHOR_AFTER_S
                    and jump_reason(sample.t_meas_unix_s - cur.t_meas_unix_s, cur.position_enu_m, cur.velocity_enu_mps,
                                    sample.position_enu_m, sample.velocity_enu_mps, lim) is not None):
                self._implausible["jump"] += 1
                self._samples_received += 1
                return
            if cur is None or sample.t_meas_unix_s >= cur.t_meas_unix_s:
                if cur is not None:
                    dt = sample.t_recv_mono_s - cur.t_recv_mono_s
                    if 0.0 < dt < 1.0:  # EWMA of the arrival interval (a gap of >= 1 s is an outage)
                        prev = self._arrival_interval_s
                        self._arrival_interval_s = dt if prev != prev else prev + 0.1 * (dt - prev)
                self._sample = sample
            self._samples_received += 1

    @abc.abstractmethod
    def status(self) -> VehicleStatus:
        """Armed / mode / landed state as last reported."""

    def link_alive(self, lost_after_s: float = LINK_LOST_AFTER_S) -> bool:
        """True while the vehicle was heard within ``lost_after_s``."""
        return time.perf_counter() - self.status().last_heard_mono_s <= lost_after_s

    # ---- commands ------------------------------------------------------------------------
    @abc.abstractmethod
    def start_hold_stream(self) -> None:
        """Start streaming the hold setpoint (see :func:`hold_accel_enu`) as an acceleration
        setpoint at >= 20 Hz. It keeps going until :meth:`send_accel_enu` takes over; the link
        re-sends the last setpoint whenever the caller pauses (PX4 needs > 2 Hz)."""

    @abc.abstractmethod
    def arm(self, timeout_s: float = 5.0) -> None:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM). Raises CommandDenied / LinkTimeout."""

    @abc.abstractmethod
    def start_offboard(self, timeout_s: float = 5.0) -> None:
        """Switch to offboard the PX4 way (setpoints already streaming, then DO_SET_MODE
        main mode 6) and wait until the heartbeat shows it. Raises CommandDenied / LinkTimeout."""

    def request_offboard(self) -> bool:
        """Ask for offboard again without waiting for the answer (the PX4 way: the setpoint
        stream kept going, the hold setpoint if none is set, then DO_SET_MODE main mode 6): for
        re-taking a UAV that its own failsafe put in Hold or Land. Returns whether the request
        went out (False: this link cannot, or is closed)."""
        return False

    @abc.abstractmethod
    def send_accel_enu(self, accel_enu_mps2: np.ndarray | tuple[float, ...]) -> float:
        """Send one acceleration setpoint (ENU m/s^2; SET_POSITION_TARGET_LOCAL_NED, type_mask
        3135 on the wire) and make it the one the keep-alive repeats. Returns the send time
        (perf_counter s). Never blocks on the network and never raises."""

    @abc.abstractmethod
    def land(self, timeout_s: float = 2.0) -> bool:
        """Command land (MAV_CMD_NAV_LAND); stops the setpoint stream. True if accepted."""

    @abc.abstractmethod
    def disarm(self, timeout_s: float = 2.0) -> bool:
        """Command disarm. True if accepted (PX4 denies it in the air)."""
