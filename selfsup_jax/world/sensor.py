"""Camera response: auto exposure (time, then gain), partial white balance, noise, sRGB encoding.

Noise is shot noise (variance ∝ signal · gain / full well) plus read noise amplified by the gain, so
it grows in the dark, where the camera runs out of exposure time and raises the gain. The tone curve
is the sRGB one, whose steep toe makes noise in dark regions large in the 8-bit image.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def exposure_settings(sun_rgb: np.ndarray, sky_rgb: np.ndarray, sensor: Mapping[str, Any]) -> dict[str, Any]:
    """Exposure, gain, white balance and noise levels for one experience.

    The metered level is the radiance of a reference albedo lit by the sky and half the sun; the
    exposure brings it to `target` (linear), extending the time up to `max_exposure_time` first, then
    the gain up to `max_gain`.

    Args:
      sun_rgb, sky_rgb: (3,) irradiance of the sun and the sky.
      sensor: the config's `sensor` block (target, reference_albedo, max_exposure_time, max_gain,
        read_noise, full_well, white_balance_strength).
    Returns:
      {'exposure', 'exposure_time', 'gain', 'white_balance' (3 floats), 'read_noise' (σ, linear units),
       'shot_noise' (variance per unit signal), 'noise_sigma' (σ at 18 % grey, linear units)}.
    """
    sun_rgb = np.asarray(sun_rgb, np.float64)
    sky_rgb = np.asarray(sky_rgb, np.float64)
    illuminant = 0.5 * sun_rgb + sky_rgb
    level = float(sensor["reference_albedo"]) * float(np.mean(illuminant))
    wanted = float(sensor["target"]) / max(level, 1e-12)
    time = min(wanted, float(sensor["max_exposure_time"]))
    gain = float(np.clip(wanted / time, 1.0, float(sensor["max_gain"])))
    # Partial correction keeps warm mornings warm and twilight blue, as an auto white balance does.
    wb = (np.mean(illuminant) / np.maximum(illuminant, 1e-12)) ** float(sensor["white_balance_strength"])
    wb = wb / np.mean(wb)
    read = float(sensor["read_noise"]) * gain
    shot = gain / float(sensor["full_well"])
    return {
        "exposure": time * gain,
        "exposure_time": time,
        "gain": gain,
        "white_balance": [float(x) for x in wb],
        "read_noise": read,
        "shot_noise": shot,
        "noise_sigma": float(np.sqrt(read * read + 0.18 * shot)),
    }


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → sRGB-encoded [0, 1] (the standard piecewise curve)."""
    c = np.clip(linear, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


# 8-bit sRGB code of each of _LUT_SIZE evenly spaced linear levels in [0, 1] (steps far below 1/255).
_LUT_SIZE = 1 << 16
_SRGB_LUT = np.round(srgb_encode(np.linspace(0.0, 1.0, _LUT_SIZE)) * 255.0).astype(np.uint8)


def capture(radiance: np.ndarray, settings: Mapping[str, Any],
            rng: np.random.Generator | None) -> np.ndarray:
    """Scene radiance (H, W, 3) → 8-bit image (H, W, 3) uint8; no noise when `rng` is None."""
    gains = (float(settings["exposure"]) * np.asarray(settings["white_balance"])).astype(np.float32)
    signal = np.asarray(radiance, np.float32) * gains
    if rng is not None:
        variance = (np.maximum(signal, 0.0) * np.float32(settings["shot_noise"])
                    + np.float32(float(settings["read_noise"]) ** 2))
        signal += np.sqrt(variance) * rng.standard_normal(signal.shape, dtype=np.float32)
    index = np.clip(signal * np.float32(_LUT_SIZE - 1) + np.float32(0.5), 0, _LUT_SIZE - 1)
    return _SRGB_LUT[index.astype(np.int64)]
