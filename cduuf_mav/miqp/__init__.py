"""MIQP (17) backends behind one strategy.

- ``rows.py``: (17) of a ``TickProblem`` as matrices, stated once;
- ``strategy.py``: the backend protocol (``solve_qp``, ``solve_miqp``, capabilities) and
  ``Solver``, which owns certify / enumerate / branch and bound, the fixed-assignment guard, the
  deadline and the counters;
- ``registry.py``: the backends by name (``gurobi``, ``scip``, ``cvxpy``; ``auto``), from which
  the configuration's choice, ``make_backend`` and the docs' list are derived;
- one module per backend, each translating the rows into its solver.

``make_backend(config, name)`` returns a ``Solver`` on the named backend; ``auto`` tries the
registry's ``AUTO_ORDER`` (gurobi, then scip) and logs why it passed one over.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from cduuf_mav.miqp import registry
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem
from cduuf_mav.miqp.strategy import Capabilities, MiqpBackend, Solver

if TYPE_CHECKING:
    from cduuf_mav.config import ControllerConfig

log = logging.getLogger(__name__)

__all__ = ["BackendUnavailable", "Capabilities", "MiqpBackend", "Solution", "Solver", "TickProblem", "make_backend",
           "registry"]


def make_backend(config: ControllerConfig, name: str | None = None) -> Solver:
    """A Solver on the backend ``name`` (default: ``config.backend``; ``auto`` = the first of
    ``registry.AUTO_ORDER`` available here). Raises BackendUnavailable when an explicitly named
    backend (or every ``auto`` one) cannot run here, ValueError for an unknown name."""
    name = name or config.backend
    if name != registry.AUTO:
        return Solver(registry.spec(name).open(config), config)
    err: BackendUnavailable | None = None
    for cand in registry.AUTO_ORDER:
        try:
            return make_backend(config, cand)
        except BackendUnavailable as exc:
            log.warning("MIQP backend: %s unavailable (%s); trying the next", cand, exc)
            err = exc
    raise err or BackendUnavailable("no backend available")
