"""SeqSLAM image preprocessing: grey, area resize, patch normalisation.

Sizes are given OpenCV-style as ``(width, height)``; arrays are ``(N, height, width)``. The default
``size=(64, 32)`` therefore yields ``(N, 32, 64)`` arrays, 64 columns by 32 rows.

The resize is a box-filter ("area") resampling done in JAX as two small matrix products: output pixel
``o`` averages the input pixels over the interval ``[o * s, (o + 1) * s)`` (``s = n_in / n_out``),
each weighted by its overlap with that interval. For downscaling this is OpenCV's ``INTER_AREA``
(tested against ``cv2.resize``); for upscaling it is the same overlap rule (a nearest/linear mix),
which differs from OpenCV's ``INTER_AREA`` upscaling.
"""

import functools
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.progress import Progress

# ITU-R BT.601 luma weights, the ones OpenCV's RGB2GRAY uses; images are RGB at the API boundary.
_LUMA_RGB = (0.299, 0.587, 0.114)
# A patch is flat when its std is below this fraction of its mean brightness (or ~0 when dark):
# float32 rounding of a constant patch after resizing is ~1e-7 relative, real texture far above.
_FLAT_RELATIVE_STD = 1e-5
_FLAT_ABSOLUTE_STD = 1e-8


class StereoFrames(Protocol):
    """What :func:`preprocess_experience` needs: ``len(x)`` and ``x.left(k) -> (H, W, 3) uint8``."""

    def __len__(self) -> int: ...

    def left(self, k: int) -> np.ndarray: ...


@functools.lru_cache(maxsize=32)
def area_resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Box-filter resampling weights along one axis.

    Returns: (n_out, n_in) float32; row ``o`` holds the overlap of input pixel ``i`` (interval
    ``[i, i + 1)``) with ``[o * n_in / n_out, (o + 1) * n_in / n_out)``, divided by that
    interval's length, so every row sums to 1.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"resize lengths must be positive, got n_in={n_in}, n_out={n_out}")
    scale = n_in / n_out
    lo = np.arange(n_out)[:, None] * scale
    hi = lo + scale
    pixel = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(hi, pixel + 1) - np.maximum(lo, pixel), 0.0, None)
    weights = (overlap / overlap.sum(axis=1, keepdims=True)).astype(np.float32)
    weights.setflags(write=False)
    return weights


@functools.partial(jax.jit, static_argnames=("patch_size",))
def patch_normalize(images: jax.Array, patch_size: int = 8) -> jax.Array:
    """Normalise every non-overlapping ``patch_size``² patch to zero mean and unit std.

    The std is the population std (divisor patch_size²), so each patch has exactly unit std;
    a flat patch (std below 1e-5 of its mean, or 1e-8 absolute) becomes all zeros.

    Args:
      images: (N, H, W) float, H and W multiples of ``patch_size``.
    Returns:
      (N, H, W) float32.
    """
    n, h, w = images.shape
    p = patch_size
    patches = images.astype(jnp.float32).reshape(n, h // p, p, w // p, p)
    mean = patches.mean(axis=(2, 4), keepdims=True)
    centred = patches - mean
    std = jnp.sqrt(jnp.mean(centred * centred, axis=(2, 4), keepdims=True))
    textured = std > _FLAT_RELATIVE_STD * jnp.abs(mean) + _FLAT_ABSOLUTE_STD
    normalised = jnp.where(textured, centred / jnp.where(textured, std, 1.0), 0.0)
    return normalised.reshape(n, h, w)


@functools.partial(jax.jit, static_argnames=("patch_size",))
def _preprocess(images: jax.Array, rows: jax.Array, cols: jax.Array, patch_size: int) -> jax.Array:
    if images.ndim == 4:
        grey = jnp.tensordot(images.astype(jnp.float32), jnp.asarray(_LUMA_RGB, jnp.float32), axes=1)
    else:
        grey = images.astype(jnp.float32)
    if jnp.issubdtype(images.dtype, jnp.integer):
        grey = grey / 255.0
    small = jnp.einsum("yh,nhw,xw->nyx", rows, grey, cols, precision=jax.lax.Precision.HIGHEST)
    return patch_normalize(small, patch_size)


def preprocess(images, size: tuple[int, int] = (64, 32), patch_size: int = 8) -> jax.Array:
    """SeqSLAM image representation: grey, area resize, patch normalisation.

    Args:
      images: (N, H, W, 3) RGB or (N, H, W) grey; uint8 (scaled to [0, 1]) or float (taken as is).
      size: output ``(width, height)``, both multiples of ``patch_size``.
      patch_size: side of the square normalisation patches.
    Returns:
      (N, height, width) float32, every patch zero mean and unit std (flat patches 0).
    """
    images = jnp.asarray(images)
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[-1] != 3):
        raise ValueError(f"images must be (N, H, W) or (N, H, W, 3), got shape {images.shape}")
    if images.shape[0] == 0 or images.shape[1] == 0 or images.shape[2] == 0:
        raise ValueError(f"images must be non-empty, got shape {images.shape}")
    width, height = size
    if patch_size < 1 or width % patch_size or height % patch_size:
        raise ValueError(f"size (width, height)={size} must be a positive multiple of patch_size={patch_size}")
    rows = area_resize_matrix(images.shape[1], height)
    cols = area_resize_matrix(images.shape[2], width)
    return _preprocess(images, rows, cols, patch_size)


def preprocess_experience(
    frames: StereoFrames,
    size: tuple[int, int] = (64, 32),
    patch_size: int = 8,
    chunk_size: int = 256,
    show_progress: bool = False,
) -> np.ndarray:
    """Preprocess the left images of an experience in chunks, never holding all of them.

    Args:
      frames: an object with ``len(frames)`` and ``frames.left(k) -> (H, W, 3) uint8``.
      size, patch_size: as in :func:`preprocess`.
      chunk_size: frames read and preprocessed at a time.
      show_progress: print progress lines (frames, rate, ETA) to stderr.
    Returns:
      (N, height, width) float32 on the host.
    """
    total = len(frames)
    if total == 0:
        raise ValueError("experience has no frames to preprocess")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    width, height = size
    out = np.empty((total, height, width), np.float32)
    first_shape = None
    progress = Progress("seqslam preprocess", total, unit="frames") if show_progress else None
    for start in range(0, total, chunk_size):
        chunk = []
        for k in range(start, min(start + chunk_size, total)):
            image = np.asarray(frames.left(k))
            if first_shape is None:
                first_shape = image.shape
            if image.shape != first_shape:
                raise ValueError(
                    f"left image {k} has shape {image.shape}, frame 0 has {first_shape}; "
                    "all frames of an experience must have the same size")
            chunk.append(image)
        out[start:start + len(chunk)] = np.asarray(preprocess(np.stack(chunk), size, patch_size))
        if progress is not None:
            progress.update(len(chunk))
    if progress is not None:
        progress.close()
    return out
