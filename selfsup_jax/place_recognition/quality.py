"""Data-quality gate of stage 1: frames and experiences without usable texture, or whose VO mostly failed.

A frame is *usable* when both its images have texture: the **textured share** of an image is the
fraction of its pixels whose brightness gradient is at least `min_gradient` grey levels per pixel,
measured with central differences on the luma image (ITU-R BT.601 weights, 0–255 scale) reduced to
the means of `block_size` × `block_size` blocks. The block means divide uncorrelated pixel noise by
`block_size` and the threshold is in grey levels, so a capped lens, a blind or saturated camera
(constant images: share 0) and pixel noise up to σ ≈ 12 grey levels (4 × 4 blocks) fall below
`min_textured_share`, while a dark night image whose headlit road carries texture passes.

An experience is left out when fewer than `min_usable_frame_share` of its frames are usable, or when
its stereo VO fell back on its constant-velocity guess (`estimate_odometry`'s `fallback`) on more
than `max_vo_fallback_share` of its steps. In the experiences that are kept, unusable frames are
never the source or the target of a pair.

Everything here is a pure function of images and VO diagnostics; `pipeline.match_experiences`
applies it and `build_pairs` records its figures in report.json under "quality".
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np

# ITU-R BT.601 luma weights (OpenCV's RGB2GRAY); images are RGB at the API boundary.
LUMA_RGB = (0.299, 0.587, 0.114)


@dataclasses.dataclass(frozen=True)
class QualitySettings:
    """Thresholds of the gate (`config.quality` of experiments/configs/pairs.py)."""

    enabled: bool = True
    block_size: int = 4  # the luma image is reduced to means of blocks of this many pixels square
    min_gradient: float = 8.0  # grey levels per (block) pixel
    min_textured_share: float = 0.05  # a frame's images need at least this share of textured pixels
    min_usable_frame_share: float = 0.5  # an experience needs at least this share of usable frames
    max_vo_fallback_share: float = 0.8  # an experience may fall back on at most this share of VO steps

    def __post_init__(self):
        if int(self.block_size) != self.block_size or self.block_size < 1:
            raise ValueError(f"quality.block_size must be a positive integer, got {self.block_size}")
        if self.min_gradient <= 0:
            raise ValueError(f"quality.min_gradient must be positive, got {self.min_gradient}")
        for name in ("min_textured_share", "min_usable_frame_share", "max_vo_fallback_share"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"quality.{name} must lie in [0, 1], got {value}")

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None) -> QualitySettings:
        """From a `quality` config section; None (a config written before the gate) gives the defaults."""
        if config is None:
            return cls()
        values = dict(config.items()) if hasattr(config, "items") else dict(config)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown quality config keys {unknown} (known: {sorted(known)})")
        types = {"enabled": bool, "block_size": int}
        return cls(**{k: types.get(k, float)(v) for k, v in values.items()})


def luma(image: np.ndarray) -> np.ndarray:
    """(H, W) float64 luma of an (H, W, 3) RGB or (H, W) grey image, in the image's units."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] == 3:
        return image.astype(np.float64) @ np.asarray(LUMA_RGB)
    if image.ndim == 3 and image.shape[-1] == 1:
        return image[..., 0].astype(np.float64)
    if image.ndim == 2:
        return image.astype(np.float64)
    raise ValueError(f"expected an (H, W), (H, W, 1) or (H, W, 3) image, got shape {image.shape}")


def gradient_magnitude(image: np.ndarray, block_size: int = QualitySettings.block_size) -> np.ndarray:
    """(H/b − 2, W/b − 2) gradient magnitude of the b × b block-mean luma (b = block_size).

    Central differences, in grey levels per block; rows and columns beyond a whole block are dropped.
    """
    grey = luma(image)
    b = int(block_size)
    h, w = grey.shape[0] // b, grey.shape[1] // b
    if h < 3 or w < 3:
        raise ValueError(f"image of {grey.shape[1]}x{grey.shape[0]} pixels is too small to measure texture in "
                         f"{b}x{b} blocks")
    blocks = grey[:h * b, :w * b].reshape(h, b, w, b).mean(axis=(1, 3))
    gx = (blocks[1:-1, 2:] - blocks[1:-1, :-2]) / 2
    gy = (blocks[2:, 1:-1] - blocks[:-2, 1:-1]) / 2
    return np.hypot(gx, gy)


def textured_share(image: np.ndarray, min_gradient: float = QualitySettings.min_gradient,
                   block_size: int = QualitySettings.block_size) -> float:
    """Fraction of block pixels whose gradient is ≥ min_gradient grey levels (`gradient_magnitude`).

    0 for a constant image (black, white, a capped lens); close to 1 for coarse, strong texture.
    """
    return float(np.mean(gradient_magnitude(image, block_size) >= min_gradient))


def frame_texture(experience, settings: QualitySettings = QualitySettings()) -> np.ndarray:
    """(N,) per frame the smaller textured share of its left and right images (both feed stereo)."""
    shares = np.empty(len(experience))
    for k in range(len(experience)):
        left, right = experience.stereo(k)
        shares[k] = min(textured_share(x, settings.min_gradient, settings.block_size) for x in (left, right))
    return shares


def texture_verdict(shares: np.ndarray, settings: QualitySettings) -> tuple[np.ndarray, str | None]:
    """(usable (N,) bool, reason or None): frames with enough texture, and why the experience is left out."""
    shares = np.asarray(shares, np.float64)
    usable = shares >= settings.min_textured_share
    share = float(usable.mean()) if usable.size else 0.0
    if share < settings.min_usable_frame_share:
        return usable, (f"{int((~usable).sum())} of {usable.size} frames have too little texture (textured "
                        f"share median {np.median(shares):.3f}, max {shares.max():.3f}; a frame needs "
                        f"{settings.min_textured_share:g}, the experience {settings.min_usable_frame_share:.0%} "
                        f"usable frames)")
    return usable, None


def fallback_verdict(fallback: np.ndarray | None, settings: QualitySettings) -> tuple[float | None, str | None]:
    """(share of VO steps that fell back, reason or None); None share when the VO came with the dataset."""
    if fallback is None:
        return None, None
    fallback = np.asarray(fallback, bool)
    share = float(fallback.mean()) if fallback.size else 0.0
    if share > settings.max_vo_fallback_share:
        return share, (f"VO fell back on its constant-velocity guess on {int(fallback.sum())} of {fallback.size} "
                       f"steps ({share:.0%} > {settings.max_vo_fallback_share:.0%})")
    return share, None


def frame_ranges(frames: np.ndarray) -> str:
    """'3-5, 9, 12-13' for sorted frame indices."""
    frames = np.asarray(frames, np.int64)
    if frames.size == 0:
        return ""
    breaks = np.flatnonzero(np.diff(frames) != 1)
    starts = np.concatenate([[frames[0]], frames[breaks + 1]])
    ends = np.concatenate([frames[breaks], [frames[-1]]])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(starts, ends))


def warn(message: str) -> None:
    print(f"warning: stage 1: {message}", file=sys.stderr, flush=True)


def summary(shares: np.ndarray) -> dict[str, float]:
    """Minimum, 5th percentile and median of per-frame textured shares."""
    shares = np.asarray(shares, np.float64)
    return {"textured_share_min": float(shares.min()), "textured_share_p5": float(np.percentile(shares, 5)),
            "textured_share_median": float(np.median(shares))}
