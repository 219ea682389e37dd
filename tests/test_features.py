"""Feature matching: M (eq. 8), M_i (eq. 9), Pi_i (eq. 18)."""

import numpy as np
import pytest

from cduuf_mav.features import (
    AssumptionError,
    check_assumption1,
    compatibility,
    incompatibility_mask,
    projection,
    specialization,
)
from cduuf_mav.fleet import PAPER_FEATURES, FeatureRule

FIG2_USV = np.array([[0.4, 85], [0.6, 180], [1.0, 200]])
FIG2_UAV = np.array([[0.3, 70], [0.55, 100], [0.85, 175]])


def test_fig2_example_gives_the_papers_m_exactly():
    m = compatibility(FIG2_UAV, FIG2_USV, PAPER_FEATURES)
    assert m.shape == (3, 3)
    np.testing.assert_array_equal(m, [[1, 0, 0], [1, 1, 0], [1, 1, 1]])


def test_scenario1_features():
    fa = np.array([[0.3, 70], [0.3, 70], [0.55, 100], [0.55, 100], [0.85, 175]])
    fs = np.array([[0.4, 85], [0.6, 180], [0.6, 180], [1, 200], [1, 200]])
    m = compatibility(fa, fs, PAPER_FEATURES)
    assert m.shape == (5, 5)  # rows USVs, columns UAVs
    np.testing.assert_array_equal(m[:, 4], [0, 0, 0, 1, 1])  # UAV-5 only on the big USVs
    np.testing.assert_array_equal(m[0], [1, 1, 0, 0, 0])  # USV-1 only takes the small UAVs
    # the USV-6 style failure: energy 0 makes a USV incompatible with everyone
    fs2 = fs.copy()
    fs2[4, 1] = 0.0
    assert compatibility(fa, fs2, PAPER_FEATURES)[4].sum() == 0


def test_specialization_and_projection():
    m = compatibility(FIG2_UAV, FIG2_USV, PAPER_FEATURES)
    for i in range(3):
        mi = specialization(m, i)
        pi = projection(m, i)
        np.testing.assert_array_equal(mi, np.diag(m[:, i]))
        np.testing.assert_allclose(pi, np.diag(1 - m[:, i]), atol=1e-12)
        np.testing.assert_allclose(pi @ pi, pi, atol=1e-12)  # a projection
        np.testing.assert_allclose(pi @ mi, 0, atol=1e-12)  # onto the complement of M_i
    np.testing.assert_array_equal(incompatibility_mask(m), 1 - m)


def test_any_number_of_features_and_le_rule():
    rules = (FeatureRule("size_m", "ge"), FeatureRule("energy_wh", "ge"), FeatureRule("draft_m", "le"),
             FeatureRule("wind_ms", "ge"))
    fa = np.array([[0.3, 70, 2.0, 5.0], [0.3, 70, 0.5, 5.0]])
    fs = np.array([[0.4, 85, 1.0, 8.0], [0.4, 85, 1.0, 4.0]])
    m = compatibility(fa, fs, rules)
    # USV 1: draft 1.0 <= 2.0 ok for UAV 1, > 0.5 not for UAV 2; USV 2 fails wind for both
    np.testing.assert_array_equal(m, [[1, 0], [0, 0]])


def test_nan_feature_is_incompatible_and_shapes_checked():
    fa = np.array([[0.3, np.nan]])
    fs = np.array([[1.0, 200.0]])
    assert compatibility(fa, fs, PAPER_FEATURES)[0, 0] == 0
    with pytest.raises(ValueError, match="uav_features"):
        compatibility(np.ones((2, 3)), fs, PAPER_FEATURES)
    with pytest.raises(ValueError, match="usv_features"):
        compatibility(fa, np.ones(2), PAPER_FEATURES)


def test_assumption1():
    m = np.array([[1, 0], [1, 0]])
    with pytest.raises(AssumptionError, match=r"UAV\(s\) \[8\]"):
        check_assumption1(m, uav_ids=(7, 8))
    check_assumption1(np.array([[1, 0], [0, 1]]))
