"""SuperPoint (DeTone, Malisiewicz & Rabinovich, CVPR-W 2018), the learned baseline of Table I, from a
local weights file (nothing is ever downloaded).

Network (`SuperPointNet`, MagicLeap's published SuperPointNet): a grey image in [0, 1], (B, H, W, 1)
with H and W multiples of 8, goes through a shared VGG-style encoder of 3x3 convs (padding 1) + ReLU,
conv1a/b (64), conv2a/b (64), conv3a/b (128), conv4a/b (128), with a 2x2 max pool after conv1b, conv2b
and conv3b, so its output has one cell per 8x8 pixels. Two heads on it:
  detector:   convPa (3x3, 256) + ReLU, convPb (1x1, 65): logits of the 64 pixels of a cell and a
              "no keypoint" dustbin (channel 64);
  descriptor: convDa (3x3, 256) + ReLU, convDb (1x1, 256), L2-normalised per cell.

Post-processing (`detect`), as MagicLeap's reference demo does it:
  1. heatmap (`heatmap_from_logits`, jitted with the network): softmax over the 65 channels, the
     dustbin dropped, depth to space: channel c = 8 r + s of cell [i, j] is pixel [8 i + r, 8 j + s]
     (row, column) of the (H, W) heatmap. The softmax is the stable one; the demo's divides unshifted
     exponentials by their sum + 1e-5, which differs only where a cell's exponentials sum to little.
  2. keypoints (`select_keypoints`, NumPy on the host): the pixels whose heatmap value is at least
     `threshold` (0.015); greedy non-maximum suppression (`nms`), strongest first, each kept pixel
     suppressing the others within `nms_radius` (4) pixels in max norm; then those within `border` (4)
     pixels of the image border dropped (after the NMS, as in the demo, so a border pixel can still
     suppress a neighbour inside); the strongest `max_keypoints` kept. Equal scores keep raster order.
  3. descriptors (`sample_descriptors`, jitted): the coarse (H/8, W/8, 256) descriptor map bilinearly
     sampled at each keypoint and L2-normalised again.

Pixel convention. A keypoint is the heatmap pixel [row, col] it came from, (u, v) = (col, row): in
the project's convention (docs/CONVENTIONS.md §2) its pixel centre, an integer. Its descriptor is read
on the coarse map at coarse coordinates (u (W/8 - 1) / W, v (H/8 - 1) / H), coarse cell [i, j] being at
(j, i): this is the demo's `grid_sample` of (u / (W/2) - 1, v / (H/2) - 1) with the behaviour of the
PyTorch it was written for (before 1.3, i.e. `align_corners=True`: -1 and +1 are the centres of the
first and last cells). These coordinates stay inside [0, W/8 - 1) x [0, H/8 - 1), so the zero padding
of `grid_sample` never enters. The same call in PyTorch >= 1.3 (`align_corners=False`) reads at
u / 8 - 0.5 instead, and the cells' own geometry (cell j covers pixels 8 j ... 8 j + 7, centre
8 j + 3.5) at (u - 3.5) / 8; the three differ by at most about half a cell (4 pixels). The weights
were published with the demo, so its convention is the one kept here.

File format (`.npz`): `{layer}/kernel` (k, k, in, out) HWIO float32 and `{layer}/bias` (out,) for the
12 convs of `LAYERS`. Converting MagicLeap's `superpoint_v1.pth` (the state dict of SuperPointNet from
the SuperPointPretrainedNetwork repository, obtained by the user: `conv1a.weight` (64, 1, 3, 3) OIHW,
`conv1a.bias`, ..., `convDb.bias`):

    python -m selfsup_jax.features.superpoint --torch-state-dict=superpoint_v1.pth --out=superpoint.npz

torch is needed for that command only; it is not a project dependency. Each weight is transposed
from OIHW to HWIO; torch and Flax convolutions are both cross-correlations, so no spatial flip.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import pathlib
import sys
from typing import Any, Mapping, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.features import sampling
from selfsup_jax.features.pretrained import read_torch_state_dict, read_weights, save_weights

CELL = 8                # pixels per side of a detector / descriptor cell
DESCRIPTOR_DIM = 256
# (name, in channels, out channels, kernel size) of every conv, in the order of the forward pass.
ENCODER: tuple[tuple[str, int, int, int], ...] = (
    ("conv1a", 1, 64, 3), ("conv1b", 64, 64, 3),
    ("conv2a", 64, 64, 3), ("conv2b", 64, 64, 3),
    ("conv3a", 64, 128, 3), ("conv3b", 128, 128, 3),
    ("conv4a", 128, 128, 3), ("conv4b", 128, 128, 3),
)
POOL_AFTER = ("conv1b", "conv2b", "conv3b")
DETECTOR_HEAD = (("convPa", 128, 256, 3), ("convPb", 256, CELL * CELL + 1, 1))
DESCRIPTOR_HEAD = (("convDa", 128, 256, 3), ("convDb", 256, DESCRIPTOR_DIM, 1))
LAYERS = ENCODER + DETECTOR_HEAD + DESCRIPTOR_HEAD


@dataclasses.dataclass(frozen=True)
class SuperPointSettings:
    """Keypoint selection of the reference demo (its defaults).

    threshold: minimum heatmap probability of a keypoint.
    nms_radius: non-maximum suppression radius, pixels (max norm).
    border: keypoints closer than this many pixels to the image border are dropped.
    """

    threshold: float = 0.015
    nms_radius: int = 4
    border: int = 4


class SuperPointFeatures(NamedTuple):
    """Keypoints of a batch of images, strongest first, padded to a fixed count K.

    keypoints: (B, K, 2) float32 (u, v) pixels, integers (zeros in the padding).
    scores: (B, K) float32 heatmap probabilities (zeros in the padding).
    descriptors: (B, K, 256) float32, unit L2 norm (zeros in the padding).
    counts: (B,) int32 number of real keypoints (the first counts[b] rows).
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    counts: np.ndarray


def _conv(name: str, features: int, size: int) -> nn.Conv:
    return nn.Conv(features, (size, size), padding=((size // 2,) * 2,) * 2, name=name)


def _l2_normalize(x: jax.Array) -> jax.Array:
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


class SuperPointNet(nn.Module):
    """MagicLeap's SuperPointNet: (B, H, W, 1) grey in [0, 1] -> (logits (B, H/8, W/8, 65),
    descriptors (B, H/8, W/8, 256) unit L2). Parameters `{layer: {'kernel': HWIO, 'bias'}}`, see LAYERS."""

    @nn.compact
    def __call__(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = images
        for name, _, out, size in ENCODER:
            x = nn.relu(_conv(name, out, size)(x))
            if name in POOL_AFTER:
                x = nn.max_pool(x, (2, 2), strides=(2, 2))
        (pa, _, pa_out, pa_size), (pb, _, pb_out, pb_size) = DETECTOR_HEAD
        logits = _conv(pb, pb_out, pb_size)(nn.relu(_conv(pa, pa_out, pa_size)(x)))
        (da, _, da_out, da_size), (db, _, db_out, db_size) = DESCRIPTOR_HEAD
        descriptors = _conv(db, db_out, db_size)(nn.relu(_conv(da, da_out, da_size)(x)))
        return logits, _l2_normalize(descriptors)


def heatmap_from_logits(logits: jax.Array) -> jax.Array:
    """Detector logits (..., Hc, Wc, 65) -> keypoint probabilities (..., 8 Hc, 8 Wc): softmax, dustbin
    (channel 64) dropped, channel 8 r + s of cell [i, j] placed at pixel [8 i + r, 8 j + s]."""
    *batch, hc, wc, _ = logits.shape
    cells = jax.nn.softmax(logits, axis=-1)[..., : CELL * CELL]
    cells = cells.reshape(*batch, hc, wc, CELL, CELL)
    return jnp.swapaxes(cells, -3, -2).reshape(*batch, hc * CELL, wc * CELL)


def nms(heatmap: np.ndarray, threshold: float, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy non-maximum suppression of the pixels at or above `threshold`.

    Candidates are taken strongest first (equal scores in raster order); one is kept unless a kept
    one lies within `radius` pixels in max norm, and then suppresses the others in that window.

    Args:
      heatmap: (H, W) scores.
    Returns:
      uv: (N, 2) int64 (u, v) = (column, row) of the kept pixels; scores: (N,), strongest first.
    """
    rows, cols = np.nonzero(heatmap >= threshold)
    scores = heatmap[rows, cols]
    order = np.argsort(-scores, kind="stable")
    free = np.ones((heatmap.shape[0] + 2 * radius, heatmap.shape[1] + 2 * radius), bool)
    kept = []
    for i in order:
        r, c = rows[i] + radius, cols[i] + radius  # in the padded grid
        if free[r, c]:
            kept.append(i)
            free[r - radius: r + radius + 1, c - radius: c + radius + 1] = False
    kept = np.asarray(kept, np.int64)
    return np.stack([cols[kept], rows[kept]], axis=-1).reshape(-1, 2), scores[kept]


def select_keypoints(heatmap: np.ndarray, settings: SuperPointSettings,
                     max_keypoints: int) -> tuple[np.ndarray, np.ndarray]:
    """Threshold + NMS (`nms`), then border removal and the strongest `max_keypoints`.

    Args:
      heatmap: (H, W) keypoint probabilities (`heatmap_from_logits`).
    Returns:
      uv: (N, 2) float32 (u, v) pixels, N <= max_keypoints; scores: (N,) float32, strongest first.
    """
    uv, scores = nms(heatmap, settings.threshold, settings.nms_radius)
    height, width = heatmap.shape
    b = settings.border
    inside = (uv[:, 0] >= b) & (uv[:, 0] < width - b) & (uv[:, 1] >= b) & (uv[:, 1] < height - b)
    return uv[inside][:max_keypoints].astype(np.float32), scores[inside][:max_keypoints].astype(np.float32)


def sample_descriptors(coarse: jax.Array, uv: jax.Array, image_size: tuple[int, int]) -> jax.Array:
    """Descriptors of full-resolution keypoints, bilinear on the coarse map, unit L2 norm.

    Args:
      coarse: (Hc, Wc, D) descriptor map of an image of `image_size`.
      uv: (N, 2) (u, v) full-resolution pixels.
      image_size: (H, W) of the image.
    Returns:
      (N, D) float32, read at (u (Wc - 1) / W, v (Hc - 1) / H) on the coarse map (module docstring).
    """
    height, width = image_size
    hc, wc = coarse.shape[:2]
    scale = jnp.array([(wc - 1) / width, (hc - 1) / height], jnp.float32)
    return _l2_normalize(sampling.bilinear_sample(coarse.astype(jnp.float32), uv.astype(jnp.float32) * scale))


def check_image_size(height: int, width: int) -> None:
    """Raises ValueError unless both sides are positive multiples of the 8-pixel cell."""
    if height <= 0 or width <= 0 or height % CELL or width % CELL:
        raise ValueError(f"SuperPoint needs image sides that are multiples of {CELL} (its cells), got "
                         f"{height}x{width}; crop or resize the images")


@jax.jit
def _network(variables: Any, images: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(B, H, W) grey -> (heatmaps (B, H, W), coarse descriptors (B, H/8, W/8, 256))."""
    logits, descriptors = SuperPointNet().apply(variables, images[..., None])
    return heatmap_from_logits(logits), descriptors


@functools.partial(jax.jit, static_argnames=("image_size",))
def _describe(coarse: jax.Array, uv: jax.Array, image_size: tuple[int, int]) -> jax.Array:
    return jax.vmap(lambda c, p: sample_descriptors(c, p, image_size))(coarse, uv)


def detect(variables: Any, images: np.ndarray, max_keypoints: int,
           settings: SuperPointSettings = SuperPointSettings()) -> SuperPointFeatures:
    """SuperPoint keypoints and descriptors of a batch of grey images.

    Args:
      variables: `load_superpoint` output ({'params': ...}).
      images: (B, H, W) float32 grey in [0, 1], H and W multiples of 8.
      max_keypoints: K, the count every image is padded to.
    Returns:
      SuperPointFeatures with K rows per image. The network and the descriptor sampling are jitted
      (one compile per image size and K); the keypoint selection runs on the host.
    """
    images = np.asarray(images, np.float32)
    if images.ndim != 3:
        raise ValueError(f"SuperPoint detect: images must be (B, H, W) grey, got shape {images.shape}")
    batch, height, width = images.shape
    check_image_size(height, width)
    heatmaps, coarse = _network(variables, images)
    keypoints = np.zeros((batch, max_keypoints, 2), np.float32)
    scores = np.zeros((batch, max_keypoints), np.float32)
    counts = np.zeros(batch, np.int32)
    for b, heatmap in enumerate(np.asarray(heatmaps)):
        uv, s = select_keypoints(heatmap, settings, max_keypoints)
        keypoints[b, : len(s)], scores[b, : len(s)], counts[b] = uv, s, len(s)
    descriptors = np.array(_describe(coarse, keypoints, (height, width)))
    descriptors[np.arange(max_keypoints)[None, :] >= counts[:, None]] = 0.0
    return SuperPointFeatures(keypoints, scores, descriptors, counts)


def expected_shapes() -> dict[str, tuple[int, ...]]:
    """Array name -> shape of the `.npz` layout: `{layer}/kernel` HWIO, `{layer}/bias`."""
    shapes = {}
    for name, in_c, out_c, size in LAYERS:
        shapes[f"{name}/kernel"] = (size, size, in_c, out_c)
        shapes[f"{name}/bias"] = (out_c,)
    return shapes


def convert_torch_state_dict(state_dict: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """MagicLeap SuperPointNet state dict -> the `.npz` layout (HWIO kernels).

    Args:
      state_dict: name -> array (numpy or anything `np.asarray` accepts), holding `{layer}.weight`
        (out, in, k, k) OIHW and `{layer}.bias` (out,) for every layer of LAYERS; other entries are
        ignored.
    Returns:
      {'conv1a/kernel': (3, 3, 1, 64) float32, 'conv1a/bias': (64,) float32, ...}.
    """
    weights = {}
    for name, in_c, out_c, size in LAYERS:
        weight_key, bias_key = f"{name}.weight", f"{name}.bias"
        for key in (weight_key, bias_key):
            if key not in state_dict:
                raise KeyError(f"SuperPoint state dict lacks '{key}' (for layer {name})")
        weight = np.asarray(state_dict[weight_key], dtype=np.float32)
        bias = np.asarray(state_dict[bias_key], dtype=np.float32)
        if weight.shape != (out_c, in_c, size, size) or bias.shape != (out_c,):
            raise ValueError(
                f"'{weight_key}' / '{bias_key}' (layer {name}) have shapes {weight.shape} / {bias.shape}, "
                f"expected {(out_c, in_c, size, size)} OIHW and {(out_c,)}"
            )
        weights[f"{name}/kernel"] = np.ascontiguousarray(weight.transpose(2, 3, 1, 0))
        weights[f"{name}/bias"] = bias
    return weights


def load_superpoint(path: str | os.PathLike) -> dict[str, Any]:
    """SuperPointNet variables {'params': {layer: {'kernel', 'bias'}}} from a converted `.npz` file,
    every array checked for presence, shape and finiteness (errors name the file and the array)."""
    weights = read_weights(path, expected_shapes(), "SuperPoint",
                           " (convert MagicLeap's superpoint_v1.pth with python -m selfsup_jax.features.superpoint)")
    params = {name: {kind: jnp.asarray(weights[f"{name}/{kind}"], jnp.float32) for kind in ("kernel", "bias")}
              for name, *_ in LAYERS}
    return {"params": params}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m selfsup_jax.features.superpoint",
        description="Convert MagicLeap's SuperPoint state dict (superpoint_v1.pth) into .npz weights.",
    )
    parser.add_argument("--torch-state-dict", required=True, type=pathlib.Path, help="input .pth file")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="output .npz file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    args = parser.parse_args(argv)
    if not args.torch_state_dict.is_file():
        raise SystemExit(f"input file not found: {args.torch_state_dict}")
    if args.out.exists() and not args.overwrite:
        raise SystemExit(f"{args.out} exists; pass --overwrite to replace it")
    weights = convert_torch_state_dict(read_torch_state_dict(args.torch_state_dict))
    save_weights(weights, args.out, overwrite=args.overwrite)
    print(f"wrote {len(weights) // 2} conv layers to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
