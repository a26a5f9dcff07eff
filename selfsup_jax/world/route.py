"""The taught route: a smooth planar centreline parameterised by arc length.

The heading is a closed-form sum of sinusoids of arc length, θ(s) = θ₀ + Σ A_k sin(2π s/λ_k + φ_k), on
[0, length] and constant outside it (straight lead-in and run-out, so that the cameras at both ends look
along a road rather than off its end). Positions are the integral of (cos θ, sin θ), sampled finely.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Route:
    """Centreline samples from `s[0] < 0` (lead-in) to `s[-1] > length` (run-out).

    Attributes:
      s: (M,) float64 arc length in metres, uniform spacing; s = 0 is the start of every drive.
      xy: (M, 2) float64 world positions (x east, y north) in metres.
      heading: (M,) float64 direction of travel, radians from the world x axis.
      curvature: (M,) float64 dθ/ds in 1/m.
      length: metres driven by every experience, from s = 0 to s = length.
    """

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    length: float

    def _interp(self, values: np.ndarray, s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s, np.float64), self.s, values)

    def position(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths → (N, 2) centreline positions."""
        return np.stack([self._interp(self.xy[:, 0], s), self._interp(self.xy[:, 1], s)], axis=-1)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths → (N,) heading in radians."""
        return self._interp(self.heading, s)

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths → (N,) curvature in 1/m."""
        return self._interp(self.curvature, s)

    def left_normal(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths → (N, 2) unit vectors to the left of the direction of travel."""
        theta = self.heading_at(s)
        return np.stack([-np.sin(theta), np.cos(theta)], axis=-1)


def make_route(rng: np.random.Generator, length: float, lead_in: float, run_out: float,
               wavelengths: tuple[float, ...], max_curvature: float, step: float = 0.05) -> Route:
    """Random smooth route.

    Args:
      rng: source of the initial heading, the amplitudes and the phases.
      length: driven length in metres.
      lead_in, run_out: straight extensions before s = 0 and after s = length, metres.
      wavelengths: λ_k of the heading sinusoids, metres.
      max_curvature: the amplitudes are scaled so that Σ_k A_k 2π/λ_k (a bound on |κ|) equals this, 1/m.
      step: sample spacing in metres.
    """
    if length <= 0 or lead_in < 0 or run_out < 0 or max_curvature < 0:
        raise ValueError("route: length must be positive; lead_in, run_out, max_curvature non-negative")
    wavelengths = np.asarray(wavelengths, np.float64)
    weights = rng.uniform(0.5, 1.0, len(wavelengths))
    omega = 2 * np.pi / wavelengths
    amplitudes = weights * max_curvature / max(float(np.sum(weights * omega)), 1e-12)
    phases = rng.uniform(0, 2 * np.pi, len(wavelengths))
    theta0 = rng.uniform(-np.pi, np.pi)

    s = np.arange(-lead_in, length + run_out + step / 2, step)
    sc = np.clip(s, 0.0, length)
    inside = (s >= 0) & (s <= length)
    heading = theta0 + np.sum(amplitudes[:, None] * (np.sin(omega[:, None] * sc + phases[:, None])
                                                     - np.sin(phases[:, None])), axis=0)
    curvature = inside * np.sum(amplitudes[:, None] * omega[:, None] *
                                np.cos(omega[:, None] * sc + phases[:, None]), axis=0)
    # Trapezoidal integration of the unit tangent; xy(0) = (0, 0).
    tangent = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (tangent[1:] + tangent[:-1]) * step, axis=0)])
    xy -= xy[np.argmin(np.abs(s))]
    return Route(s=s, xy=xy, heading=heading, curvature=curvature, length=float(length))
