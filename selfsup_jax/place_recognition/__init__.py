"""Stage 1: place recognition (SeqSLAM), VO validation, experience graph, pair sampling.

The end-to-end stage (`build_pairs`) lives in `selfsup_jax.place_recognition.pipeline`.
"""

from selfsup_jax.place_recognition.graph import Correspondence, ExperienceGraph, invert_map
from selfsup_jax.place_recognition.pairs import sample_pairs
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
from selfsup_jax.place_recognition.validation import (
    NO_CANDIDATE,
    REJECTED,
    VALIDATED,
    DirectCorrespondences,
    validate_matches,
)

__all__ = [
    "NO_CANDIDATE",
    "REJECTED",
    "VALIDATED",
    "Correspondence",
    "DirectCorrespondences",
    "ExperienceGraph",
    "invert_map",
    "sample_pairs",
    "validate_matches",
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
