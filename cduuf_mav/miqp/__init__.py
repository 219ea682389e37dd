"""MIQP (17) backends behind one interface: ``backend.solve(problem, fixed_assignment=None)
-> Solution`` and ``backend.name``. One module per backend:

- ``gurobi`` (gurobi_backend.py): gurobipy, model built once, updated in place;
- ``scip`` (scip_backend.py): PySCIPOpt, licence-free, exact MIQP;
- ``cvxpy`` (cvxpy_backend.py): a readable cvxpy statement of (17), solved through cvxpy's
  GUROBI or SCIP interface (the cross-check).

``make_backend(config)`` picks one; ``auto`` tries gurobi and falls back to scip when gurobipy is
missing or its licence refuses the model (the reason is logged once).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Protocol

from cduuf_mav.config import ControllerConfig
from cduuf_mav.miqp.problem import BackendUnavailable, Solution, TickProblem

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger(__name__)

BACKENDS = ("gurobi", "scip", "cvxpy")

__all__ = ["BACKENDS", "BackendUnavailable", "MiqpBackend", "Solution", "TickProblem", "make_backend"]


class MiqpBackend(Protocol):
    """The interface every backend implements."""

    name: str

    def solve(self, prob: TickProblem, fixed_assignment: np.ndarray | None = None) -> Solution: ...


def make_backend(config: ControllerConfig, name: str | None = None) -> MiqpBackend:
    """Instantiate the backend ``name`` (default: ``config.backend``; ``auto`` = gurobi, else
    scip). Raises BackendUnavailable when an explicitly named backend cannot run here."""
    name = name or config.backend
    if name == "gurobi":
        from cduuf_mav.miqp.gurobi_backend import GurobiBackend

        return GurobiBackend(config)
    if name == "scip":
        from cduuf_mav.miqp.scip_backend import ScipBackend

        return ScipBackend(config)
    if name == "cvxpy":
        from cduuf_mav.miqp.cvxpy_backend import CvxpyBackend

        return CvxpyBackend(config)
    if name == "auto":
        try:
            return make_backend(config, "gurobi")
        except BackendUnavailable as exc:
            log.warning("MIQP backend: gurobi unavailable (%s); using scip", exc)
            return make_backend(config, "scip")
    raise ValueError(f"unknown backend {name!r}; choose one of auto, {', '.join(BACKENDS)}")
