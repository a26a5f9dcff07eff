"""Data model, readers and writers (SPEC §2)."""

from selfsup_jax.data.calibration import CalibrationError, StereoCalibration, default_T_sv
from selfsup_jax.data.experience import DataError, Dataset, Experience, read_image, write_image
from selfsup_jax.data.folder import DatasetWriter, read_folder, write_dataset
from selfsup_jax.data.loading import load_dataset

__all__ = [
    "CalibrationError", "DataError", "Dataset", "DatasetWriter", "Experience", "StereoCalibration",
    "default_T_sv", "load_dataset", "read_folder", "read_image", "write_dataset", "write_image",
]
