"""Fault injection for ``cduuf up --faults FILE`` (docs/faults.md).

``profile``: the TOML fault profile (links and processes), validated with errors naming the
field. ``model``: the pure, seeded impairment models (datagrams and TCP streams). ``proxy``: the
UDP (MAVLink) and TCP (Zenoh) proxies in one selector loop. ``cduuf faults`` (``cduuf_mav/
commands/faults.py``) runs them as the child process ``cduuf up`` starts; packaged profiles (the
conditions of ``tools/bench_faults.py``) are in ``profiles/``.
"""

from cduuf_mav.faults.profile import FaultProfile, Impairment, ProcessFault, ProfileError, load_profile

__all__ = ["FaultProfile", "Impairment", "ProcessFault", "ProfileError", "load_profile"]
