"""Localization and teach-and-repeat evaluation (SPEC §7).

- `inference`: `extract_features(params, image, config) -> Features`, `make_extractor`.
- `localize`: `localize.localize(map_features, live_features, map_disparity, live_disparity,
  calibration, key)` -> `PoseEstimate` with T_ts = T_map_live; the shared stereo + RANSAC pipeline
  (import it from the module: the package attribute `localize` is that module).
- `export`: `export_extractor(params, config, path)`, `load_exported(path)` (jax.export artifact).
- `classical`: OpenCV ORB / SIFT / AKAZE baselines through the same pipeline.
- `evaluate`: teach & repeat evaluation (the paper's Table I) and its report.

Names are imported on first use, so that `load_exported` runs an artifact without importing the model
code (`selfsup_jax.features`).
"""

import importlib

_EXPORTS = {
    "Features": "inference",
    "ImageSizeError": "inference",
    "build_model": "inference",
    "extract_features": "inference",
    "make_extractor": "inference",
    "LocalizationSettings": "localize",
    "keypoint_points": "localize",
    "match_features": "localize",
    "pose_from_matches": "localize",
    "export_extractor": "export",
    "load_exported": "export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
