"""Heterogeneous-feature matching (paper Sec. III-A): the cooperative landing ability M (eq. 8),
the specialization matrices M_i (eq. 9) and the projections Pi_i (eq. 18).

Feature bundles are arrays with one column per feature, in the order of the rules: UAV bundle
F^a of shape (n_a, n_f), USV bundle F^s of shape (n_s, n_f). Any number of named features is
allowed; each rule says how the USV's value must compare with the UAV's (``ge``: USV >= UAV,
as for the paper's platform side vs. UAV diagonal and charging energy vs. battery energy).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cduuf_mav.fleet import FeatureRule


class AssumptionError(ValueError):
    """Assumption 1 fails: some UAV has no compatible USV."""


def compatibility(uav_features: np.ndarray, usv_features: np.ndarray, rules: Sequence[FeatureRule]) -> np.ndarray:
    """M of eq. (8), shape (n_s, n_a), dtype int: M[j, i] = 1 iff USV j meets every feature rule
    of UAV i (rows USVs, columns UAVs, as in the paper). A NaN feature value is incompatible."""
    fa = np.asarray(uav_features, dtype=float)
    fs = np.asarray(usv_features, dtype=float)
    n_f = len(rules)
    if fa.ndim != 2 or fa.shape[1] != n_f:
        raise ValueError(f"uav_features must have shape (n_a, {n_f}), got {fa.shape}")
    if fs.ndim != 2 or fs.shape[1] != n_f:
        raise ValueError(f"usv_features must have shape (n_s, {n_f}), got {fs.shape}")
    ok = np.ones((fs.shape[0], fa.shape[0]), dtype=bool)
    for k, rule in enumerate(rules):
        s = fs[:, k][:, None]
        a = fa[:, k][None, :]
        if rule.rule == "ge":
            ok &= s >= a
        elif rule.rule == "le":
            ok &= s <= a
        else:  # pragma: no cover - FeatureRule's Literal type excludes it
            raise ValueError(f"feature {rule.name!r}: unknown rule {rule.rule!r}")
    return ok.astype(int)


def specialization(m: np.ndarray, i: int) -> np.ndarray:
    """M_i = diag(M[:, i]) of eq. (9), shape (n_s, n_s); ``i`` is the 0-based UAV column."""
    return np.diag(np.asarray(m, dtype=float)[:, i])


def projection(m: np.ndarray, i: int) -> np.ndarray:
    """Pi_i = I - M_i M_i^+ of eq. (18), shape (n_s, n_s): 1 on the diagonal for the USVs that
    are incompatible with UAV ``i`` (0-based), 0 elsewhere."""
    mi = specialization(m, i)
    return np.eye(mi.shape[0]) - mi @ np.linalg.pinv(mi)


def incompatibility_mask(m: np.ndarray) -> np.ndarray:
    """diag(Pi_i) for every UAV at once, shape (n_s, n_a): 1 - M (Pi_i is 0/1 diagonal)."""
    return 1 - np.asarray(m, dtype=int)


def check_assumption1(m: np.ndarray, uav_ids: Sequence[int] | None = None) -> None:
    """Raise AssumptionError naming the UAVs (1-based ids) that no USV can take."""
    m = np.asarray(m)
    bad = np.flatnonzero(m.sum(axis=0) < 1)
    if bad.size:
        ids = [uav_ids[int(k)] if uav_ids is not None else int(k) + 1 for k in bad]
        raise AssumptionError(f"Assumption 1 fails: no compatible USV for UAV(s) {ids}")
