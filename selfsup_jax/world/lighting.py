"""Illumination of one experience (time of day) and Lambertian shading of surface points.

`conditions_for_hour` turns an hour of the day into a JSON-able `conditions` dict: sun direction
(solar geometry for a latitude and declination), sun and sky irradiance and colour (air-mass
extinction warms a low sun; twilight leaves a dim blue sky), the vehicle's headlight, and the camera's
exposure, white balance and noise (see sensor.py). Rendering reads only this dict, and the same dict
is written as the experience's metadata.

World frame: x east, y north, z up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from selfsup_jax.world.sensor import exposure_settings

# Per-channel (R, G, B) optical depth of the atmosphere at zenith: blue scatters most.
_OPTICAL_DEPTH = np.array([0.10, 0.17, 0.32])
_SKY_BLUE = np.array([0.72, 0.86, 1.18])
_SKY_WARM = np.array([1.15, 0.88, 0.68])
_TWILIGHT_BLUE = np.array([0.50, 0.66, 1.25])
_NIGHT_SKY = np.array([0.85, 0.9, 1.0])


def _smoothstep(x, lo, hi):
    t = np.clip((np.asarray(x) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def sun_direction(hour: float, latitude: float, declination: float, solar_noon: float) -> np.ndarray:
    """(3,) unit vector towards the sun in the world frame (x east, y north, z up).

    Args:
      hour: local time in hours; latitude, declination: radians; solar_noon: hour of the highest sun.
    """
    h = math.radians(15.0 * (hour - solar_noon))  # hour angle, positive in the afternoon
    east = -math.cos(declination) * math.sin(h)
    north = math.sin(declination) * math.cos(latitude) - math.cos(declination) * math.cos(h) * math.sin(latitude)
    up = math.sin(declination) * math.sin(latitude) + math.cos(declination) * math.cos(h) * math.cos(latitude)
    return np.array([east, north, up])


def _air_mass(elevation: float) -> float:
    """Kasten–Young relative air mass (finite at the horizon)."""
    el_deg = max(math.degrees(elevation), -0.5)
    return 1.0 / (math.sin(max(elevation, math.radians(-0.5))) + 0.50572 * (el_deg + 6.07995) ** -1.6364)


def time_label(hour: float, elevation: float) -> str:
    """'night', 'dawn', 'morning', 'noon', 'afternoon' or 'dusk' from the hour and sun elevation."""
    el = math.degrees(elevation)
    if el < -10.0:
        return "night"
    if el < 8.0:
        return "dawn" if hour < 12 else "dusk"
    if 11.0 <= hour <= 15.0:
        return "noon"
    return "morning" if hour < 12 else "afternoon"


def conditions_for_hour(hour: float, lighting: Mapping[str, Any], sensor: Mapping[str, Any],
                        seasonal: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The conditions dict of an experience driven at `hour` (see module docstring).

    Args:
      hour: local time in hours (e.g. 5.0 … 22.0).
      lighting: the config's `lighting` block (latitude_deg, declination_deg, solar_noon_hour,
        sun_irradiance, sky_irradiance, night_sky_irradiance, headlight_intensity, ...).
      sensor: the config's `sensor` block (see sensor.exposure_settings).
      seasonal: optional {'autumn', 'snow'} amounts, recorded and applied to the albedo.
    Returns:
      {'hour', 'label', 'sun_elevation', 'sun_azimuth' (radians, azimuth clockwise from north),
       'sun_direction' (unit vector to the sun), 'sun_rgb', 'sky_rgb' (irradiance), 'ambient' (mean
       sky irradiance), 'headlight_rgb' (at 1 m on the axis), 'headlight_position' (vehicle frame, m),
       'headlight_pitch', 'headlight_cone' ([inner, outer] half-angles, radians), 'seasonal', and the
       camera settings of `sensor.exposure_settings` ('exposure', 'gain', 'noise_sigma', ...)}.
    """
    lat = math.radians(float(lighting["latitude_deg"]))
    dec = math.radians(float(lighting["declination_deg"]))
    sun = sun_direction(hour, lat, dec, float(lighting["solar_noon_hour"]))
    elevation = math.asin(float(np.clip(sun[2], -1, 1)))
    azimuth = math.atan2(sun[0], sun[1])  # from north, clockwise (towards east)

    # Sun: air-mass extinction per channel; haze and the terrain on the horizon hide it below 1°.
    transmittance = np.exp(-_OPTICAL_DEPTH * _air_mass(elevation))
    rise = float(_smoothstep(elevation, math.radians(1.0), math.radians(4.0)))
    sun_rgb = float(lighting["sun_irradiance"]) * transmittance * rise

    # Sky: bright and blue by day, warm near sunrise/sunset, dim blue in twilight, a floor at night.
    sky_day = float(lighting["sky_irradiance"]) * (0.3 + 0.7 * math.sqrt(max(math.sin(elevation), 0.0)))
    warm = 1.0 - float(_smoothstep(elevation, math.radians(1.0), math.radians(14.0)))
    day_colour = (1 - warm) * _SKY_BLUE + warm * _SKY_WARM
    twilight = math.exp(min(math.degrees(elevation), 0.0) / float(lighting["twilight_scale_deg"]))
    below = float(_smoothstep(-elevation, math.radians(-1.0), math.radians(3.0)))
    colour = (1 - below) * day_colour + below * _TWILIGHT_BLUE
    sky_rgb = (sky_day * twilight * colour
               + float(lighting["night_sky_irradiance"]) * _NIGHT_SKY)

    headlight_rgb = float(lighting["headlight_intensity"]) * np.array([1.0, 0.9, 0.72])
    settings = exposure_settings(sun_rgb, sky_rgb, sensor)
    return {
        "hour": float(hour),
        "label": time_label(hour, elevation),
        "sun_elevation": elevation,
        "sun_azimuth": azimuth,
        "sun_direction": [float(x) for x in sun],
        "sun_rgb": [float(x) for x in sun_rgb],
        "sky_rgb": [float(x) for x in sky_rgb],
        "ambient": float(np.mean(sky_rgb)),
        "headlight_rgb": [float(x) for x in headlight_rgb],
        "headlight_position": [float(x) for x in lighting["headlight_position"]],
        "headlight_pitch": math.radians(float(lighting["headlight_pitch_deg"])),
        "headlight_cone": [math.radians(float(lighting["headlight_inner_deg"])),
                           math.radians(float(lighting["headlight_outer_deg"]))],
        "seasonal": dict(seasonal or {}),
        **settings,
    }


def irradiance(normal: np.ndarray, point: np.ndarray, shadowed: np.ndarray,
               conditions: Mapping[str, Any], T_world_vehicle: np.ndarray) -> np.ndarray:
    """RGB irradiance at surface points.

    Sky light is hemispherical (less on vertical faces than on the ground); the sun is Lambertian and
    blocked where `shadowed`; the headlight is a spotlight fixed to the vehicle with inverse-square
    falloff and a smooth cone (it casts no shadows: it sits next to the camera, so its shadows are
    hidden behind the objects that cast them).

    Args:
      normal: (N, 3) unit surface normals; point: (N, 3) world points; shadowed: (N,) bool.
      conditions: a `conditions_for_hour` dict.
      T_world_vehicle: (4, 4) vehicle pose carrying the headlight.
    Returns:
      (N, 3) float32.
    """
    normal = np.asarray(normal, np.float32)
    sky = np.asarray(conditions["sky_rgb"], np.float32)
    sun = np.asarray(conditions["sun_rgb"], np.float32)
    e = (np.float32(0.62) + np.float32(0.38) * normal[:, 2:3]) * sky
    if np.any(sun > 0):
        lambert = np.maximum(normal @ np.asarray(conditions["sun_direction"], np.float32), 0.0)
        lambert[shadowed] = 0.0
        e += lambert[:, None] * sun
    head = np.asarray(conditions["headlight_rgb"], np.float32)
    if np.any(head > 0):
        position = T_world_vehicle[:3, :3] @ np.asarray(conditions["headlight_position"]) + T_world_vehicle[:3, 3]
        pitch = float(conditions["headlight_pitch"])
        axis = T_world_vehicle[:3, :3] @ np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
        w = (point - position).astype(np.float32)
        dist2 = np.maximum(np.einsum("ij,ij->i", w, w), np.float32(1e-4))
        inv_dist = 1.0 / np.sqrt(dist2)
        inner, outer = conditions["headlight_cone"]
        cos_axis = (w @ axis.astype(np.float32)) * inv_dist
        cone = _smoothstep(cos_axis, math.cos(outer), math.cos(inner)).astype(np.float32)
        facing = np.maximum(-np.einsum("ij,ij->i", normal, w) * inv_dist, 0.0)
        e += (cone * facing / dist2)[:, None] * head
    return e


def sky_radiance(directions: np.ndarray, conditions: Mapping[str, Any]) -> np.ndarray:
    """(N, 3) radiance of the sky seen along world directions (N, 3): brighter towards the horizon."""
    sky = np.asarray(conditions["sky_rgb"], np.float32)
    up = directions[:, 2] / np.maximum(np.linalg.norm(directions, axis=1), 1e-12)
    gradient = 1.6 - 0.6 * np.clip(up, 0.0, 1.0)
    return (gradient[:, None] * sky).astype(np.float32)
