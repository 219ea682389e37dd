"""Vehicle links: one interface (:mod:`.base`) to a UAV autopilot over MAVLink, with a pymavlink
implementation (:mod:`.pymavlink_link`, the default) and a MAVSDK 4.x one (:mod:`.mavsdk_link`)."""

from cduuf_mav.vehicle_link.base import (
    CommandDenied,
    LinkError,
    LinkTimeout,
    UavSample,
    VehicleLink,
    VehicleStatus,
)

__all__ = ["CommandDenied", "LinkError", "LinkTimeout", "UavSample", "VehicleLink", "VehicleStatus"]
