"""scipy's ``linear_sum_assignment`` without importing ``scipy.optimize``.

``from scipy.optimize import linear_sum_assignment`` runs the whole ``scipy.optimize`` package
(``scipy.linalg``, ``scipy.fft``, ``scipy.special``, docstring parsing: about 0.6 s of CPU at
start-up, more than half of ``cduuf sim``'s imports), for one function that lives in a
stand-alone C extension, ``scipy/optimize/_lsap``, which needs only numpy. This module loads that
extension file directly; it is the very same built-in function (a later ``import
scipy.optimize`` hands out the same object), so results are identical. If the file cannot be
found or loaded (another scipy layout), it falls back to the ordinary import.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _load() -> Callable[..., Any]:
    try:
        spec = importlib.util.find_spec("scipy")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("scipy not found")
        folder = Path(next(iter(spec.submodule_search_locations))) / "optimize"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"_lsap{suffix}"
            if path.is_file():
                break
        else:
            raise ImportError("scipy/optimize/_lsap extension not found")
        name = "scipy.optimize._lsap"
        loader = importlib.machinery.ExtensionFileLoader(name, str(path))
        ext_spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
        if ext_spec is None:
            raise ImportError("no spec")
        module = importlib.util.module_from_spec(ext_spec)
        loader.exec_module(module)
        fn: Callable[..., Any] = module.linear_sum_assignment
        return fn
    except Exception:  # noqa: BLE001 - any failure: the ordinary (slower) import
        from scipy.optimize import linear_sum_assignment as fallback

        return fallback


linear_sum_assignment: Callable[..., Any] = _load()
"""``scipy.optimize.linear_sum_assignment(cost, maximize=False) -> (row_ind, col_ind)``."""
