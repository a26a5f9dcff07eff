"""Stage 1: place recognition (SeqSLAM)."""

from selfsup_jax.place_recognition.preprocess import (
    StereoFrames,
    area_resize_matrix,
    patch_normalize,
    preprocess,
    preprocess_experience,
)
from selfsup_jax.place_recognition.seqslam import (
    DEFAULT_VELOCITIES,
    SeqSLAMResult,
    difference_matrix,
    enhance_contrast,
    line_offsets,
    select_matches,
    seqslam,
    seqslam_preprocessed,
    sequence_scores,
)

__all__ = [
    "DEFAULT_VELOCITIES",
    "SeqSLAMResult",
    "StereoFrames",
    "area_resize_matrix",
    "difference_matrix",
    "enhance_contrast",
    "line_offsets",
    "patch_normalize",
    "preprocess",
    "preprocess_experience",
    "select_matches",
    "seqslam",
    "seqslam_preprocessed",
    "sequence_scores",
]
