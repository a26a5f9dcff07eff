"""Sparse features of one image from trained network parameters (the inference API).

`extract_features(params, image, config)` is pure: it can be called inside a user's own `jax.jit`, be
`jax.vmap`-ed over a batch of images and be exported with `jax.export` (`export.py`). The model config
(the `model` section of a training config) fixes the network; it is static (hashable values only).

A frame gives one keypoint per 16×16 cell (the per-cell spatial-softmax expectation), the score map
bilinearly sampled at the keypoint and the normalised descriptor sampled there, so that ZNCC between
two descriptors is their dot product ÷ C.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from selfsup_jax.features import descriptors as descriptors_lib
from selfsup_jax.features import keypoints as keypoints_lib
from selfsup_jax.features import sampling
from selfsup_jax.features import unet


class Features(NamedTuple):
    """Sparse features of one image (a pytree; under vmap every field gains the batch axis).

    keypoints: (N, 2) float32, (u, v) pixels, one per cell in row-major cell order.
    descriptors: (N, C) float32, zero mean and unit std over C.
    scores: (N,) float32 in (0, 1).
    """

    keypoints: jax.Array
    descriptors: jax.Array
    scores: jax.Array


class DenseFeatures(NamedTuple):
    """Sparse features plus what dense matching against this image needs (a pytree).

    features: the image's `Features` (its own keypoints, used when it is the live frame).
    descriptor_maps: the encoder block maps (H / s_b, W / s_b, C_b), from which a descriptor at any
      sub-pixel point is `descriptors.sample_descriptors(descriptor_maps, uv)`.
    score_map: (H, W) float32 scores in (0, 1).
    """

    features: Features
    descriptor_maps: tuple
    score_map: jax.Array


# `mirror` (model config): '' = the network as trained; 'mean' / 'concat' = with its mirror image (`_network_outputs`).
MIRROR_MODES = ("", "mean", "concat")


class ImageSizeError(ValueError):
    """An image does not have the size that the extractor was built for."""


def _get(config: Any, name: str, default: Any) -> Any:
    if isinstance(config, Mapping):
        return config.get(name, default)
    return getattr(config, name, default)


def image_shape(config: Any) -> tuple[int, int]:
    """(height, width) that the model config was built for."""
    return int(_get(config, "image_height", 0)), int(_get(config, "image_width", 0))


def build_model(config: Any) -> unet.FeatureNet:
    """The `FeatureNet` described by a model config (`unet.feature_net_from_config`, as in training)."""
    if isinstance(config, Mapping):
        config = ml_collections.ConfigDict(dict(config))
    return unet.feature_net_from_config(config)


def _as_float_image(image: jax.Array) -> jax.Array:
    """uint8 images to [0, 1]; float images are taken to be in [0, 1] already."""
    if jnp.issubdtype(image.dtype, jnp.integer):
        return image.astype(jnp.float32) / 255.0
    return image.astype(jnp.float32)


def check_image(image_hw: tuple[int, ...], config: Any, where: str = "extract_features") -> None:
    """Raises `ImageSizeError` naming both sizes when an image does not match the config."""
    expected = image_shape(config)
    if all(expected) and tuple(image_hw) != expected:
        raise ImageSizeError(
            f"{where}: image is {image_hw[1]}x{image_hw[0]} (WxH) but the model config was built for "
            f"{expected[1]}x{expected[0]} (image_width x image_height)"
        )


def _network_outputs(params: Any, image: jax.Array, config: Any):
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"extract_features: image must be (H, W, 3), got shape {image.shape}")
    check_image(image.shape[:2], config)
    x = _as_float_image(image)[None]
    mirror = str(_get(config, "mirror", "") or "")
    if mirror not in MIRROR_MODES:
        raise ValueError(f"model config field 'mirror' must be one of {MIRROR_MODES}, got {mirror!r}")
    if not mirror:
        return build_model(config).apply({"params": params}, x)
    # The network on the image and on its mirror image, the mirror's outputs flipped back (every output's
    # width axis is axis 2): keypoint logits and scores averaged, the block maps averaged ('mean') or
    # side by side ('concat'). Either way the features of a mirrored image are the mirrored features.
    out = build_model(config).apply({"params": params}, jnp.concatenate([x, x[:, :, ::-1]]))
    flipped_back = lambda a: a[1:, :, ::-1]  # noqa: E731
    mean = lambda a: 0.5 * (a[:1] + flipped_back(a))  # noqa: E731
    side_by_side = lambda a: jnp.concatenate([a[:1], flipped_back(a)], axis=-1)  # noqa: E731
    maps = tuple((mean if mirror == "mean" else side_by_side)(m) for m in out.descriptor_maps)
    return out.replace(keypoint_logits=mean(out.keypoint_logits), scores=mean(out.scores), descriptor_maps=maps)


def _sparse(out, config: Any) -> Features:
    keypoints = keypoints_lib.spatial_softmax_keypoints(
        out.keypoint_logits[0],
        cell_size=int(_get(config, "cell_size", 16)),
        temperature=float(_get(config, "softmax_temperature", 1.0)),
    )
    maps = tuple(m[0] for m in out.descriptor_maps)
    eps = float(_get(config, "descriptor_eps", 1e-6))
    return Features(
        keypoints=keypoints,
        descriptors=descriptors_lib.sample_descriptors(maps, keypoints, eps),
        scores=sampling.bilinear_sample(out.scores[0], keypoints),
    )


def extract_dense_features(params: Any, image: jax.Array, config: Any) -> DenseFeatures:
    """`extract_features` plus the block maps and score map, for matching other images against this one.

    Same arguments as `extract_features`. The block maps take about 4 MB per 128x256 image at width ¼
    (twice that with mirror='concat').
    """
    out = _network_outputs(params, image, config)
    return DenseFeatures(features=_sparse(out, config),
                         descriptor_maps=tuple(m[0].astype(jnp.float32) for m in out.descriptor_maps),
                         score_map=out.scores[0])


def extract_features(params: Any, image: jax.Array, config: Any) -> Features:
    """Keypoints, descriptors and scores of one image.

    Args:
      params: the network's parameters (the `params` collection, as in `FeatureNet.init(...)['params']`).
      image: (H, W, 3) uint8, or float in [0, 1]; RGB. H and W must match the config's
        image_height / image_width when the config has them, and be multiples of 16.
      config: model config (mapping or ConfigDict, the `model` section of experiments/configs/paper.py):
        width, decoder_width, dtype, imagenet_normalize, cell_size (default 16), softmax_temperature
        (default 1.0), descriptor_eps (default 1e-6), image_height, image_width, mirror (default '': the
        network alone; 'mean': its outputs averaged with those of the mirrored image flipped back,
        a mirror-symmetric network; 'concat': the same, but the descriptor block maps of both side by
        side, twice the channels — an ensemble of the network and its mirror).
    Returns:
      Features with N = (H / cell) · (W / cell) keypoints and C = `unet.descriptor_dim(width, descriptor_head)`
      (twice that with mirror='concat').
    """
    return _sparse(_network_outputs(params, image, config), config)


def make_extractor(params: Any, config: Any, dense: bool = False) -> Callable[[Any], Features]:
    """A jitted `image -> Features` for one image (H, W, 3) or a batch (B, H, W, 3).

    With `dense`, the extractor returns `DenseFeatures` (`extract_dense_features`) instead.
    The size check happens before tracing, so a wrong-sized image is an `ImageSizeError` naming both
    sizes, not a shape error from inside the network. Returns NumPy-convertible JAX arrays.
    """
    fn = extract_dense_features if dense else extract_features
    single = jax.jit(lambda p, x: fn(p, x, config))
    batched = jax.jit(jax.vmap(lambda p, x: fn(p, x, config), in_axes=(None, 0)))

    def extractor(image) -> Features:
        image = jnp.asarray(image) if not isinstance(image, np.ndarray) else image
        if image.ndim not in (3, 4) or image.shape[-1] != 3:
            raise ValueError(f"extractor: expected (H, W, 3) or (B, H, W, 3) images, got shape {image.shape}")
        check_image(image.shape[-3:-1], config, where="extractor")
        return (single if image.ndim == 3 else batched)(params, image)

    return extractor
