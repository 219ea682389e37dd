"""The ground station's touchdown detection is the project's one touchdown rule,
:mod:`cduuf_mav.touchdown` (also used by ``cduuf sim``); re-exported here for the ground
station's modules."""

from __future__ import annotations

from cduuf_mav.touchdown import Contact, Touchdown, TouchdownDetector, TouchdownRules, format_touchdowns

__all__ = ["Contact", "Touchdown", "TouchdownDetector", "TouchdownRules", "format_touchdowns"]
