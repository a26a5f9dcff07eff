"""Data model, readers and writers, cached stereo disparity (formats: docs/CONVENTIONS.md §4)."""

from selfsup_jax.data.calibration import CalibrationError, StereoCalibration, default_T_sv
from selfsup_jax.data.disparity import (DisparityCache, DisparityParams, compute_disparity,
                                        experience_disparity, params_for_width)
from selfsup_jax.data.euroc import read_euroc
from selfsup_jax.data.experience import (DataError, Dataset, Experience, image_size, read_image,
                                         write_image)
from selfsup_jax.data.folder import DatasetWriter, read_folder, write_dataset
from selfsup_jax.data.kitti import read_kitti
from selfsup_jax.data.loading import detect_format, load_dataset, register_reader
from selfsup_jax.data.utias import read_utias

__all__ = [
    "CalibrationError", "DataError", "Dataset", "DatasetWriter", "DisparityCache", "DisparityParams",
    "Experience", "StereoCalibration", "compute_disparity", "default_T_sv", "detect_format",
    "experience_disparity", "image_size", "load_dataset", "params_for_width", "read_euroc",
    "read_folder", "read_image", "read_kitti", "read_utias", "register_reader", "write_dataset",
    "write_image",
]
