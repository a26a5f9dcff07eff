"""Stage 2 features: the U-Net keypoint/score/descriptor network and its matching layer; the SuperPoint
baseline network (`superpoint`)."""

from selfsup_jax.features.descriptors import (
    dense_descriptors,
    descriptors_on_grid,
    grid_coordinates,
    normalize_descriptors,
    sample_descriptors,
)
from selfsup_jax.features.keypoints import cell_grid_shape, spatial_softmax_keypoints
from selfsup_jax.features.matching import (
    SoftMatch,
    mutual_nearest_neighbours,
    soft_assign,
    soft_assign_maps,
    soft_match,
    zncc,
)
from selfsup_jax.features.pretrained import convert_torchvision_state_dict, load_vgg16_weights
from selfsup_jax.features.sampling import (
    bilinear_sample,
    bilinear_sample_finite,
    inside_image,
    resize_bilinear,
)
from selfsup_jax.features.superpoint import SuperPointNet, load_superpoint
from selfsup_jax.features.unet import (
    FeatureNet,
    NetOutput,
    block_channels,
    descriptor_dim,
    feature_net_from_config,
)

__all__ = [
    "FeatureNet",
    "NetOutput",
    "SoftMatch",
    "SuperPointNet",
    "bilinear_sample",
    "bilinear_sample_finite",
    "block_channels",
    "cell_grid_shape",
    "convert_torchvision_state_dict",
    "dense_descriptors",
    "feature_net_from_config",
    "descriptor_dim",
    "descriptors_on_grid",
    "grid_coordinates",
    "inside_image",
    "load_superpoint",
    "load_vgg16_weights",
    "mutual_nearest_neighbours",
    "normalize_descriptors",
    "resize_bilinear",
    "sample_descriptors",
    "soft_assign",
    "soft_assign_maps",
    "soft_match",
    "spatial_softmax_keypoints",
    "zncc",
]
