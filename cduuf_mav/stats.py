"""Median, 95th percentile and maximum of a sample: the figures every report and benchmark prints.

The percentile is numpy's default (linear interpolation between the closest ranks).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def median_p95_max(values: ArrayLike, scale: float = 1.0) -> dict[str, float] | None:
    """``{"median", "p95", "max"}`` of ``values`` times ``scale`` (e.g. 1e3 for seconds to ms);
    None when ``values`` is empty. NaN values propagate (numpy's rules)."""
    a = np.asarray(values, dtype=float).ravel() * scale
    if a.size == 0:
        return None
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}
