"""cduuf_mav.miqp.lsap: scipy's linear_sum_assignment without importing scipy.optimize."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest


def test_lsap_gives_scipys_answers_on_random_and_infeasible_matrices():
    from scipy.optimize import linear_sum_assignment as reference

    from cduuf_mav.miqp.lsap import linear_sum_assignment

    rng = np.random.default_rng(3)
    for n_a, n_s in [(1, 1), (3, 3), (5, 6), (9, 9), (4, 10)]:
        cost = rng.uniform(0, 100, (n_a, n_s))
        cost[rng.uniform(size=cost.shape) < 0.2] = np.inf
        try:
            want = reference(cost)
        except ValueError:
            with pytest.raises(ValueError):
                linear_sum_assignment(cost)
            continue
        got = linear_sum_assignment(cost)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_the_bounds_module_does_not_import_scipy_optimize():
    code = ("import sys, cduuf_mav.miqp.bounds, cduuf_mav.controller; "
            "print('scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"
