"""The wave field and deck motion of cduuf_mav.sea_state: calm is flat, the spectrum gives its
significant wave height, the closed-form rates are the derivatives along a moving, turning boat,
and the field is a function of its seed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cduuf_mav.paths import CirclePath, SinusoidPath
from cduuf_mav.sea_state import CALM_DECK, SEA_STATE_HS_M, WaveField


def test_calm_sea_is_flat_everywhere():
    f = WaveField.from_code(0)
    assert f.calm and f.deck(12.3, np.array([5.0, -2.0, 0.0]), np.array([1.0, 0.5, 0.0])) == CALM_DECK
    assert float(f.elevation_m(3.0, 4.0, 5.0)) == 0.0


@pytest.mark.parametrize("code", [2, 3, 4])
def test_the_record_has_the_sea_states_significant_wave_height(code):
    """Hs = 4 sqrt(m0): over a long record at a point, 4 std(eta) is the code's Hs (sampling
    error of a 32-component, 2-hour record: a few per cent)."""
    hs = SEA_STATE_HS_M[code]
    t = np.arange(0.0, 7200.0, 0.25)
    eta = WaveField.from_code(code, seed=3).elevation_m(0.0, 0.0, t)
    assert 4.0 * eta.std() == pytest.approx(hs, rel=0.08)
    assert abs(eta.mean()) < 0.02 * hs


@pytest.mark.parametrize("path", [SinusoidPath(offset_m=4.0), CirclePath(radius_m=12.0, omega_radps=0.1)])
def test_deck_rates_are_the_derivatives_along_the_boats_motion(path):
    f = WaveField.from_code(3, seed=11, heading_rad=0.7)
    h = 1e-5
    for t in (0.0, 3.7, 11.2, 25.0):
        d = f.deck(t, *path.state(t))
        lo, hi = f.deck(t - h, *path.state(t - h)), f.deck(t + h, *path.state(t + h))
        for name in ("z", "roll", "pitch"):
            val = {"z": "z_m", "roll": "roll_rad", "pitch": "pitch_rad"}[name]
            rate = {"z": "z_rate_mps", "roll": "roll_rate_radps", "pitch": "pitch_rate_radps"}[name]
            numeric = (getattr(hi, val) - getattr(lo, val)) / (2 * h)
            assert getattr(d, rate) == pytest.approx(numeric, rel=1e-5, abs=1e-8), (t, name)
        pos = path.state(t)[0]
        assert d.z_m == pytest.approx(float(f.elevation_m(pos[0], pos[1], t)), abs=1e-12)


def test_pitch_and_roll_are_the_slope_along_and_across_the_hull():
    """One regular wave travelling east: a boat heading east pitches (slope ahead) and does not
    roll; heading north it rolls and does not pitch."""
    f = WaveField(1.0, peak_period_s=6.0, spread_rad=0.0, components=1, seed=0)
    for t in (0.3, 1.9, 4.4):
        east = f.deck(t, np.zeros(3), np.array([1.0, 0.0, 0.0]))
        north = f.deck(t, np.zeros(3), np.array([0.0, 1.0, 0.0]))
        slope = float(-(f.amplitude_m * f.kx * np.sin(f.phase_rad - f.omega_radps * t)).sum())
        assert east.pitch_rad == pytest.approx(math.atan(slope)) and east.roll_rad == pytest.approx(0.0, abs=1e-15)
        # heading north, the hull's left is west: the surface rising eastward is rising to the right
        assert north.roll_rad == pytest.approx(-math.atan(slope)) and north.pitch_rad == pytest.approx(0.0, abs=1e-15)


def test_the_field_is_a_function_of_its_seed():
    a, b, c = (WaveField.from_code(3, seed=s) for s in (5, 5, 6))
    t = np.linspace(0.0, 60.0, 200)
    assert np.array_equal(a.elevation_m(1.0, 2.0, t), b.elevation_m(1.0, 2.0, t))
    assert not np.allclose(a.elevation_m(1.0, 2.0, t), c.elevation_m(1.0, 2.0, t))


@pytest.mark.parametrize("kwargs", [{"hs_m": -1.0}, {"hs_m": float("nan")}, {"hs_m": 1.0, "components": 0},
                                    {"hs_m": 1.0, "peak_period_s": 0.0}])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError):
        WaveField(**kwargs)
    with pytest.raises(ValueError, match="0..6"):
        WaveField.from_code(7)
