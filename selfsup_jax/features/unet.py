"""The feature network: VGG16 encoder, keypoint and score decoders, dense descriptor maps.

Input: (B, H, W, 3) float in [0, 1], RGB channel order (the order of torchvision's ImageNet VGG16;
OpenCV reads BGR, so convert with cv2.cvtColor(image, cv2.COLOR_BGR2RGB)), H and W multiples of 16. With `imagenet_normalize` (the default) the network standardises its input
with the ImageNet mean/std that torchvision's VGG16 was trained with, so pretrained weights
(`pretrained.load_vgg16_weights`) see the statistics they expect; the same affine map is harmless for
a randomly initialised network, so the default does not depend on whether weights are loaded.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from selfsup_jax.features import descriptors, sampling

# Output channels of the 13 conv layers of VGG16 up to conv5_3, per block.
VGG16_BLOCKS: tuple[tuple[int, ...], ...] = (
    (64, 64),
    (128, 128),
    (256, 256, 256),
    (512, 512, 512),
    (512, 512, 512),
)
# The descriptors concatenate blocks 1-4 (64 + 128 + 256 + 512 = 960 channels at full width).
NUM_DESCRIPTOR_BLOCKS = 4
# Four 2x2 pools put the bottleneck at 1/16; the keypoint cells are 16x16 too.
DOWNSAMPLING = 2 ** (len(VGG16_BLOCKS) - 1)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def scaled_channels(channels: int, width: float) -> int:
    """Channel count of a layer under the width multiplier (at least 1)."""
    return max(1, int(round(channels * width)))


def block_channels(width: float = 1.0) -> tuple[int, ...]:
    """Output channels of the five encoder blocks."""
    return tuple(scaled_channels(layers[-1], width) for layers in VGG16_BLOCKS)


def descriptor_dim(width: float = 1.0, head: int = 0) -> int:
    """Descriptor length C: sum of the channels of encoder blocks 1-4 (960 at width 1), plus the
    channels of the learned descriptor head (`FeatureNet.descriptor_head`, 0 = none)."""
    return sum(block_channels(width)[:NUM_DESCRIPTOR_BLOCKS]) + int(head)


def _conv(features: int, kernel: int, dtype: Any, name: str) -> nn.Conv:
    # He initialisation: the stack is 13+ ReLU convs deep without normalisation layers.
    return nn.Conv(
        features,
        (kernel, kernel),
        padding="SAME",
        dtype=dtype,
        kernel_init=nn.initializers.he_normal(),
        name=name,
    )


@flax.struct.dataclass
class NetOutput:
    """Network outputs for a batch.

    Attributes:
      keypoint_logits: (B, H, W) float32, input to the per-cell spatial softmax.
      scores: (B, H, W) float32 in (0, 1), sigmoid of the score decoder.
      descriptor_maps: tuple of the outputs of encoder blocks 1-4, (B, H / 2^b, W / 2^b, C_b) for
        b = 0..3, in the network's compute dtype, before resizing and normalisation; turn them into
        descriptors with `descriptors.sample_descriptors` / `dense_descriptors` or match them with
        `matching.soft_assign_maps`.
    """

    keypoint_logits: jnp.ndarray
    scores: jnp.ndarray
    descriptor_maps: tuple[jnp.ndarray, ...]


class VGG16Encoder(nn.Module):
    """VGG16 convolutions conv1_1 ... conv5_3 (3x3, ReLU), 2x2 max-pool between the five blocks.

    Layer names `conv{block}_{layer}` match the pretrained-weights file layout.
    """

    width: float = 1.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
        """(B, H, W, 3) -> five block outputs (B, H / 2^b, W / 2^b, C_b), b = 0..4."""
        outputs = []
        for b, layers in enumerate(VGG16_BLOCKS, start=1):
            if b > 1:
                x = nn.max_pool(x, (2, 2), strides=(2, 2))
            for layer, channels in enumerate(layers, start=1):
                conv = _conv(scaled_channels(channels, self.width), 3, self.dtype, f"conv{b}_{layer}")
                x = nn.relu(conv(x))
            outputs.append(x)
        return tuple(outputs)


class UNetDecoder(nn.Module):
    """U-Net decoder from the 1/16 bottleneck back to full resolution, one output channel.

    At each level: bilinear x2 upsampling, 3x3 conv + ReLU, concatenation with the skip (the output
    of the encoder block at that resolution), two 3x3 conv + ReLU; a final 1x1 conv gives the map.
    The convs of a level have `decoder_width` x the skip's channel count (1.0 = the U-Net pattern;
    the decoders cost about twice the encoder's FLOPs then, so small CPU configs use less). Layer
    names carry the index of the encoder block whose skip they use.

    `features` > 1 gives a (B, H, W, features) map in the compute dtype (the learned descriptor head,
    treated like the encoder's block maps) instead of one float32 channel.
    """

    decoder_width: float = 1.0
    dtype: Any = jnp.float32
    features: int = 1

    @nn.compact
    def __call__(self, blocks: tuple[jnp.ndarray, ...]) -> jnp.ndarray:
        """Five encoder block outputs -> (B, H, W) float32 map ((B, H, W, features) if features > 1)."""
        x = blocks[-1]
        for b in range(len(blocks) - 1, 0, -1):
            skip = blocks[b - 1]
            channels = scaled_channels(skip.shape[-1], self.decoder_width)
            x = sampling.resize_bilinear(x, skip.shape[-3:-1])
            x = nn.relu(_conv(channels, 3, self.dtype, f"up{b}")(x))
            x = jnp.concatenate([x, skip], axis=-1)
            x = nn.relu(_conv(channels, 3, self.dtype, f"conv{b}_1")(x))
            x = nn.relu(_conv(channels, 3, self.dtype, f"conv{b}_2")(x))
        out = _conv(self.features, 1, self.dtype, "head")(x)
        return out[..., 0].astype(jnp.float32) if self.features == 1 else out


class FeatureNet(nn.Module):
    """Keypoint / score / descriptor network of the paper (§III-B).

    Attributes:
      width: channel multiplier for every layer (1.0 = VGG16; pretrained weights need 1.0).
      decoder_width: decoder channels relative to the encoder skip they join (see UNetDecoder).
      dtype: compute dtype of the convolutions (parameters stay float32); outputs other than the
        descriptor maps are float32.
      imagenet_normalize: standardise the input with the ImageNet mean/std (see module docstring).
      descriptor_block_norm: normalise each descriptor block map per pixel (zero mean, unit std over
        its channels) and scale it by sqrt(C / (n_blocks · C_b)), so that every block weighs the same
        in the ZNCC of the concatenated descriptor. Without it a block weighs by its channel count:
        at width ¼ the 1/8-resolution block holds 128 of 240 channels and the full-resolution one 16,
        which blurs matches. No parameters; off = the paper.
      descriptor_instance_norm: standardise every channel of every descriptor block map over the
        image (zero mean, unit std over H and W, per image). ReLU features share a per-channel
        offset at every pixel, and that offset changes with the lighting of the image; left in, it
        makes the ZNCC of any two pixels 0.8-1.0 and swamps the part that tells places apart.
        Applied before `descriptor_block_norm`. No parameters; off = the paper.
      descriptor_head: channels of a learned full-resolution descriptor map, the output of a third
        U-Net decoder (`descriptor_head_width` x the skip channels per level), appended to the
        encoder block maps (0 = none, the paper). The encoder blocks below full resolution see a
        growing neighbourhood but are sampled bilinearly between their coarse cells; the decoder
        map is both full-resolution and informed by the 1/16 bottleneck.
    """

    width: float = 1.0
    decoder_width: float = 1.0
    dtype: Any = jnp.float32
    imagenet_normalize: bool = True
    descriptor_block_norm: bool = False
    descriptor_instance_norm: bool = False
    descriptor_head: int = 0
    descriptor_head_width: float = 1.0

    def setup(self):
        self.encoder = VGG16Encoder(width=self.width, dtype=self.dtype)
        self.keypoint_decoder = UNetDecoder(decoder_width=self.decoder_width, dtype=self.dtype)
        self.score_decoder = UNetDecoder(decoder_width=self.decoder_width, dtype=self.dtype)
        if self.descriptor_head:
            self.descriptor_decoder = UNetDecoder(decoder_width=self.descriptor_head_width, dtype=self.dtype,
                                                  features=self.descriptor_head)

    def _check_images(self, images: jnp.ndarray) -> None:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"FeatureNet: images must be (B, H, W, 3) NHWC, got shape {images.shape}")
        if not jnp.issubdtype(images.dtype, jnp.floating):
            raise ValueError(
                f"FeatureNet: images must be float in [0, 1], got dtype {images.dtype} "
                "(convert uint8 images with x / 255)"
            )
        height, width = images.shape[1:3]
        if height % DOWNSAMPLING or width % DOWNSAMPLING:
            raise ValueError(
                f"FeatureNet: image height and width must be multiples of {DOWNSAMPLING}, "
                f"got images of shape {images.shape} (H={height}, W={width})"
            )

    def encode(self, images: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
        """Encoder only: (B, H, W, 3) in [0, 1] -> five block outputs (B, H / 2^b, W / 2^b, C_b)."""
        self._check_images(images)
        x = images.astype(jnp.float32)
        if self.imagenet_normalize:
            x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        return self.encoder(x.astype(self.dtype))

    def __call__(self, images: jnp.ndarray) -> NetOutput:
        """(B, H, W, 3) float in [0, 1] -> NetOutput."""
        blocks = self.encode(images)
        maps = blocks[:NUM_DESCRIPTOR_BLOCKS]
        if self.descriptor_head:
            maps = (*maps, self.descriptor_decoder(blocks))
        if self.descriptor_instance_norm:
            maps = tuple(instance_normalize(m).astype(m.dtype) for m in maps)
        if self.descriptor_block_norm:
            total = sum(m.shape[-1] for m in maps)
            maps = tuple((descriptors.normalize_descriptors(m) * jnp.sqrt(total / (len(maps) * m.shape[-1])))
                         .astype(m.dtype) for m in maps)
        return NetOutput(
            keypoint_logits=self.keypoint_decoder(blocks),
            scores=nn.sigmoid(self.score_decoder(blocks)),
            descriptor_maps=maps,
        )


def instance_normalize(x: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """Zero mean, unit std of every channel over the spatial axes, per image, in float32.

    (..., H, W, C) -> (..., H, W, C). A channel that is constant over the image maps to 0.
    """
    x = x.astype(jnp.float32)
    centred = x - x.mean(axis=(-3, -2), keepdims=True)
    return centred * jax.lax.rsqrt((centred**2).mean(axis=(-3, -2), keepdims=True) + eps)


def feature_net_from_config(model_config) -> FeatureNet:
    """Build the network from a config's `model` sub-dict (keys width, decoder_width, dtype,
    imagenet_normalize; see experiments/configs/paper.py)."""
    return FeatureNet(
        width=model_config.width,
        decoder_width=model_config.decoder_width,
        dtype=jnp.dtype(model_config.dtype),
        imagenet_normalize=model_config.imagenet_normalize,
        descriptor_block_norm=bool(model_config.get("descriptor_block_norm", False)),
        descriptor_instance_norm=bool(model_config.get("descriptor_instance_norm", False)),
        descriptor_head=int(model_config.get("descriptor_head", 0)),
        descriptor_head_width=float(model_config.get("descriptor_head_width", 1.0)),
    )
