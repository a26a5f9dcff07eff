"""One drive along the taught route: lateral offsets, heading deviations and a varying speed.

Each experience follows the centreline with a smooth lateral offset (a sum of low-frequency sinusoids
with random phases, tapered to zero at both ends so that every drive starts and ends at the same
pose), a heading that follows the offset's slope plus a small extra yaw, and a speed that varies
within ±`speed_variation` along the route at a constant frame rate, so that frame k of two drives
shows different places.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from selfsup_jax.world.route import Route


@dataclasses.dataclass(frozen=True)
class Drive:
    """Per-frame ground truth of one experience, N frames.

    Attributes:
      s: (N,) float64 arc length along the centreline, metres (0 … route.length).
      offset: (N,) float64 lateral offset to the left of the centreline, metres.
      heading: (N,) float64 vehicle heading from the world x axis, radians.
      T_world_vehicle: (N, 4, 4) float64 vehicle poses (vehicle x forward, y left, z up).
      T_world_cam: (N, 4, 4) float64 left-camera poses, T_world_vehicle · T_sv⁻¹.
      times: (N,) float64 timestamps in seconds.
    """

    s: np.ndarray
    offset: np.ndarray
    heading: np.ndarray
    T_world_vehicle: np.ndarray
    T_world_cam: np.ndarray
    times: np.ndarray


def _smooth(x: np.ndarray, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Smoothstep of x / ramp clipped to [0, 1], and its derivative with respect to x."""
    t = np.clip(x / ramp, 0.0, 1.0)
    inside = (x > 0) & (x < ramp)
    return t * t * (3 - 2 * t), np.where(inside, 6 * t * (1 - t) / ramp, 0.0)


def end_taper(s: np.ndarray, length: float, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Smooth window w(s): 0 at s = 0 and s = length, 1 farther than `ramp` from both ends.

    Returns w and dw/ds, each shaped like s.
    """
    s = np.asarray(s, np.float64)
    a, da = _smooth(s, ramp)
    b, db = _smooth(length - s, ramp)
    return a * b, da * b - a * db


class SmoothSignal:
    """Σ_k a_k sin(2π x / λ_k + φ_k) / Σ_k a_k: a random smooth signal bounded by 1 in magnitude."""

    def __init__(self, rng: np.random.Generator, wavelengths):
        self.omega = 2 * np.pi / np.asarray(wavelengths, np.float64)
        weights = rng.uniform(0.4, 1.0, len(self.omega))
        self.amplitude = weights / weights.sum()
        self.phase = rng.uniform(0, 2 * np.pi, len(self.omega))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)[..., None]
        return np.sum(self.amplitude * np.sin(self.omega * x + self.phase), axis=-1)

    def derivative(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)[..., None]
        return np.sum(self.amplitude * self.omega * np.cos(self.omega * x + self.phase), axis=-1)


def planar_pose(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,) positions and yaw angles → (N, 4, 4) poses on the ground plane (z = 0)."""
    n = len(x)
    T = np.tile(np.eye(4), (n, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def make_drive(route: Route, rng: np.random.Generator, num_frames: int, T_sv: np.ndarray,
               config: Mapping[str, Any], start_time: float) -> Drive:
    """A random drive from s = 0 to s = route.length in `num_frames` frames.

    Args:
      route: the taught route; rng: source of the offsets, yaw and speed profile.
      num_frames: N ≥ 2.
      T_sv: (4, 4) vehicle → camera transform.
      config: the config's `trajectory` block: max_lateral_offset (m), offset_wavelengths (m),
        max_extra_yaw_deg, yaw_wavelengths (m), speed_variation (fraction), speed_wavelengths (m),
        end_ramp (m, taper length at both ends), frame_interval (s).
      start_time: timestamp of frame 0, seconds.
    """
    if num_frames < 2:
        raise ValueError(f"trajectory: num_frames must be at least 2, got {num_frames}")
    length = route.length
    ramp = float(config["end_ramp"])
    offset_signal = SmoothSignal(rng, config["offset_wavelengths"])
    yaw_signal = SmoothSignal(rng, config["yaw_wavelengths"])
    speed_signal = SmoothSignal(rng, config["speed_wavelengths"])

    # Speed is a function of the position along the route and frames are equally spaced in time, so
    # frame k sits where the elapsed time ∫ ds / v(s) reaches k / (N - 1) of the total.
    fine = np.linspace(0.0, length, 20 * num_frames + 1)
    pace = 1.0 / (1.0 + float(config["speed_variation"]) * speed_signal(fine))
    elapsed = np.concatenate([[0.0], np.cumsum(0.5 * (pace[1:] + pace[:-1]) * np.diff(fine))])
    s = np.interp(np.linspace(0.0, elapsed[-1], num_frames), elapsed, fine)

    max_offset = float(config["max_lateral_offset"])
    window, dwindow = end_taper(s, length, ramp)
    offset = max_offset * window * offset_signal(s)
    slope = max_offset * (dwindow * offset_signal(s) + window * offset_signal.derivative(s))
    kappa = route.curvature_at(s)
    extra_yaw = math.radians(float(config["max_extra_yaw_deg"])) * window * yaw_signal(s)
    # Moving along the offset curve: its direction turns by atan(o' / (1 − κ o)) from the centreline.
    heading = route.heading_at(s) + np.arctan2(slope, 1.0 - kappa * offset) + extra_yaw
    xy = route.position(s) + offset[:, None] * route.left_normal(s)

    T_world_vehicle = planar_pose(xy[:, 0], xy[:, 1], heading)
    T_vs = np.linalg.inv(T_sv)
    T_world_cam = T_world_vehicle @ T_vs
    times = start_time + float(config["frame_interval"]) * np.arange(num_frames)
    return Drive(s=s, offset=offset, heading=heading, T_world_vehicle=T_world_vehicle,
                 T_world_cam=T_world_cam, times=times)
