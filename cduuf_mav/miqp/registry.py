"""The MIQP backends: one registry from which the configuration's choice (``backend``),
``make_backend`` and the backend list in docs/controller.md are derived.

A backend is registered by name with a factory (``"module:Class"``, imported only when the
backend is opened, or a callable ``config -> MiqpBackend``) and a one-line summary for the docs.
``auto`` is not a backend: it opens the first of ``AUTO_ORDER`` that is available here, and the
controller moves to the next one when a backend refuses a model (licence size limit).

    python -m cduuf_mav.miqp.registry     # the docs' backend list (Markdown), from this registry

Importing this module imports no solver.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cduuf_mav.config import ControllerConfig
    from cduuf_mav.miqp.strategy import MiqpBackend

AUTO = "auto"


@dataclass(frozen=True)
class BackendSpec:
    """One backend: ``name`` (the configuration's ``backend`` value), ``factory``
    (``"module:Class"`` or a callable taking the ControllerConfig), ``summary`` (one line)."""

    name: str
    factory: str | Callable[[Any], MiqpBackend]
    summary: str
    module: str = ""  # the source file named in the docs' list

    def open(self, config: ControllerConfig) -> MiqpBackend:
        """Instantiate it (raises BackendUnavailable when it cannot run here)."""
        if callable(self.factory):
            return self.factory(config)
        mod, _, cls = self.factory.partition(":")
        return getattr(importlib.import_module(mod), cls)(config)


_REGISTRY: dict[str, BackendSpec] = {}
AUTO_ORDER: tuple[str, ...] = ("gurobi", "scip")


def register(spec: BackendSpec) -> None:
    """Add a backend (a name already taken is refused)."""
    if spec.name == AUTO or spec.name in _REGISTRY:
        raise ValueError(f"backend name {spec.name!r} is taken")
    _REGISTRY[spec.name] = spec


def unregister(name: str) -> None:
    """Remove a backend added by :func:`register` (tests)."""
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    """The registered backends, in registration order."""
    return tuple(_REGISTRY)


def choices() -> tuple[str, ...]:
    """The values the configuration's ``backend`` accepts: ``auto`` and every backend."""
    return (AUTO, *_REGISTRY)


def spec(name: str) -> BackendSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(choices())}") from None


def next_in_auto(name: str) -> str | None:
    """The backend ``auto`` falls back to after ``name`` (None: none left)."""
    order = [n for n in AUTO_ORDER if n in _REGISTRY]
    if name not in order:
        return None
    k = order.index(name)
    return order[k + 1] if k + 1 < len(order) else None


def markdown() -> str:
    """The docs' backend list: one line per backend, then ``auto``."""
    lines = [f"- `{s.name}` (`{s.module}`): {s.summary}" for s in _REGISTRY.values()]
    lines.append(f"- `{AUTO}`: the first of {', '.join(f'`{n}`' for n in AUTO_ORDER)} that is available here; "
                 "on a licence refusal during a run the next one")
    return "\n".join(lines) + "\n"


register(BackendSpec(
    "gurobi", "cduuf_mav.miqp.gurobi_backend:GurobiBackend", module="cduuf_mav/miqp/gurobi_backend.py",
    summary="gurobipy; branch and bound on a model built once per fleet shape and updated in place; "
            "its QP model where the dual method does not apply"))
register(BackendSpec(
    "scip", "cduuf_mav.miqp.scip_backend:ScipBackend", module="cduuf_mav/miqp/scip_backend.py",
    summary="PySCIPOpt, licence-free; bounded enumeration before its (slow) branch and bound; "
            "QPs on Clarabel where the dual method does not apply"))
register(BackendSpec(
    "cvxpy", "cduuf_mav.miqp.cvxpy_backend:CvxpyBackend", module="cduuf_mav/miqp/cvxpy_backend.py",
    summary="the rows stated in cvxpy (parameters, compiled once per shape), solved by cvxpy's GUROBI "
            "or SCIP interface: the cross-check"))
register(BackendSpec(
    "exact", "cduuf_mav.miqp.exact_backend:ExactBackend", module="cduuf_mav/miqp/exact_backend.py",
    summary="licence-free, structure-exploiting: the QP of an assignment per component of the CBF interaction "
            "graph, the assignment by a branch and bound over exact per-pair bounds (Murty k-best, LAP); "
            "deadline-bounded, optimal or feasible with a proven gap"))


if __name__ == "__main__":
    print(markdown(), end="")
