"""Sea state: a seeded, closed-form wave field and the deck motion (heave, roll, pitch) it gives a
small boat moving through it. Pure: no I/O, no clock; every value is a function of time and the
boat's horizontal state, so the simulator, the USV emulators and replay compute the same deck.

Waves (deep water, linear): a sum of ``components`` regular waves whose amplitudes follow the
Pierson-Moskowitz (Bretschneider) spectrum of a significant wave height Hs (m) and a peak
period Tp (s),

    S(w) = 5/16 Hs^2 wp^4 w^-5 exp(-5/4 (wp / w)^4),   wp = 2 pi / Tp,

sampled on equal frequency bins over [0.5 wp, 3 wp] (each bin's frequency drawn uniformly inside
it, so the record does not repeat), amplitude a_i = sqrt(2 S(w_i) dw), wave number
k_i = w_i^2 / g, direction theta_i = heading + spread * U(-1, 1), phase U(0, 2 pi); all draws
from ``numpy.random.default_rng(seed)``. Elevation at ENU point (x, y) and time t:

    eta = sum_i a_i cos(k_i (x cos theta_i + y sin theta_i) - w_i t + phi_i).

The deck of a boat much shorter than the waves follows the surface (response amplitude 1): its
height is eta at the boat, its pitch and roll are the surface slope along and across the hull
(hull heading = direction of the boat's horizontal velocity; pitch positive bow up, roll
positive starboard down, radians). Rates are the total derivatives along the boat's motion
(the encounter frequency comes with them), in closed form.

Sea state codes (WMO, code 3700): significant wave heights 0 (calm, the paper's sea), 0.05,
0.3, 0.875, 1.875, 3.25, 5.0 m for codes 0..6 (the middle of each code's band); the default peak
period for Hs is the fully developed sea's, Tp = 2 pi / (0.4 sqrt(g / Hs)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G_MPS2 = 9.81
SEA_STATE_HS_M = (0.0, 0.05, 0.3, 0.875, 1.875, 3.25, 5.0)
"""Significant wave height (m) of WMO sea state codes 0..6 (mid-band)."""


@dataclass(frozen=True)
class DeckState:
    """A deck's motion at one instant: height above the mean sea surface (m, ENU z), roll and
    pitch (rad, hull frame: roll positive starboard down, pitch positive bow up) and their time
    rates (m/s, rad/s)."""

    z_m: float
    roll_rad: float
    pitch_rad: float
    z_rate_mps: float
    roll_rate_radps: float
    pitch_rate_radps: float


CALM_DECK = DeckState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class WaveField:
    """The seeded wave field of one sea state (module docstring). ``hs_m`` 0 is a calm sea
    (every deck flat at z = 0)."""

    def __init__(self, hs_m: float, peak_period_s: float | None = None, heading_rad: float = 0.0,
                 spread_rad: float = math.radians(30.0), components: int = 32, seed: int = 0) -> None:
        if not (math.isfinite(hs_m) and hs_m >= 0.0):
            raise ValueError(f"significant wave height must be >= 0 m, got {hs_m!r}")
        if components < 1:
            raise ValueError(f"components must be >= 1, got {components!r}")
        self.hs_m = float(hs_m)
        if self.hs_m == 0.0:
            self.peak_period_s = 0.0
            self.amplitude_m = np.zeros(0)
            self.omega_radps = self.k_radpm = self.phase_rad = self.kx = self.ky = np.zeros(0)
            return
        tp = peak_period_s if peak_period_s is not None else 2.0 * math.pi / (0.4 * math.sqrt(G_MPS2 / self.hs_m))
        if not (math.isfinite(tp) and tp > 0.0):
            raise ValueError(f"peak period must be > 0 s, got {peak_period_s!r}")
        self.peak_period_s = float(tp)
        rng = np.random.default_rng(seed)
        wp = 2.0 * math.pi / tp
        edges = np.linspace(0.5 * wp, 3.0 * wp, components + 1)
        dw = edges[1] - edges[0]
        w = edges[:-1] + rng.uniform(0.0, 1.0, components) * dw
        spectrum = 5.0 / 16.0 * self.hs_m**2 * wp**4 * w**-5 * np.exp(-1.25 * (wp / w) ** 4)
        self.amplitude_m = np.sqrt(2.0 * spectrum * dw)
        self.omega_radps = w
        self.k_radpm = w * w / G_MPS2
        theta = heading_rad + spread_rad * rng.uniform(-1.0, 1.0, components)
        self.kx = self.k_radpm * np.cos(theta)
        self.ky = self.k_radpm * np.sin(theta)
        self.phase_rad = rng.uniform(0.0, 2.0 * math.pi, components)

    @classmethod
    def from_code(cls, code: int, seed: int = 0, heading_rad: float = 0.0) -> WaveField:
        """The field of WMO sea state ``code`` (0..6) with the fully developed sea's peak period."""
        if not 0 <= int(code) < len(SEA_STATE_HS_M):
            raise ValueError(f"sea state code must be 0..{len(SEA_STATE_HS_M) - 1}, got {code!r}")
        return cls(SEA_STATE_HS_M[int(code)], heading_rad=heading_rad, seed=seed)

    @property
    def calm(self) -> bool:
        return self.amplitude_m.size == 0

    def elevation_m(self, x_m: float | np.ndarray, y_m: float | np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
        """Surface height eta (m) at ENU (x, y) and time t (broadcast over arrays)."""
        x, y, t = (np.asarray(v, dtype=float)[..., None] for v in (x_m, y_m, t_s))
        arg = self.kx * x + self.ky * y - self.omega_radps * t + self.phase_rad
        return (self.amplitude_m * np.cos(arg)).sum(-1)

    def deck(self, t_s: float, position_enu_m: np.ndarray, velocity_enu_mps: np.ndarray,
             accel_enu_mps2: np.ndarray | None = None) -> DeckState:
        """The deck of a boat at ``position_enu_m`` moving at ``velocity_enu_mps`` (its
        acceleration, for the hull's turn rate, optional) at time ``t_s`` (module docstring)."""
        if self.calm:
            return CALM_DECK
        p = np.asarray(position_enu_m, dtype=float)
        v = np.asarray(velocity_enu_mps, dtype=float)
        a = np.zeros(3) if accel_enu_mps2 is None else np.asarray(accel_enu_mps2, dtype=float)
        arg = self.kx * p[0] + self.ky * p[1] - self.omega_radps * t_s + self.phase_rad
        c, s = np.cos(arg), np.sin(arg)
        amp = self.amplitude_m
        # phase rate along the boat: d(arg)/dt = k . v - w
        arg_rate = self.kx * v[0] + self.ky * v[1] - self.omega_radps
        eta = float((amp * c).sum())
        eta_rate = float((-amp * s * arg_rate).sum())
        grad = np.array([(-amp * self.kx * s).sum(), (-amp * self.ky * s).sum()])  # d eta / d(x, y)
        grad_rate = np.array([(-amp * self.kx * c * arg_rate).sum(), (-amp * self.ky * c * arg_rate).sum()])
        speed2 = float(v[0] ** 2 + v[1] ** 2)
        if speed2 > 1e-12:
            speed = math.sqrt(speed2)
            fwd = np.array([v[0], v[1]]) / speed
            turn = float(v[0] * a[1] - v[1] * a[0]) / speed2  # heading rate (rad/s), left positive
        else:
            fwd, turn = np.array([1.0, 0.0]), 0.0  # at rest: the hull faces east
        left = np.array([-fwd[1], fwd[0]])
        slope_fwd, slope_left = float(grad @ fwd), float(grad @ left)
        # d(fwd)/dt = turn * left, d(left)/dt = -turn * fwd
        slope_fwd_rate = float(grad_rate @ fwd) + turn * slope_left
        slope_left_rate = float(grad_rate @ left) - turn * slope_fwd
        # bow up when the surface rises ahead; starboard (right) down when it rises to the left
        pitch, roll = math.atan(slope_fwd), math.atan(slope_left)
        return DeckState(eta, roll, pitch, eta_rate,
                         slope_left_rate / (1.0 + slope_left**2), slope_fwd_rate / (1.0 + slope_fwd**2))
