"""Rectified stereo calibration."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import numpy as np

from selfsup_jax.data import textfile


class CalibrationError(ValueError):
    """A calibration value is missing, non-finite or out of range."""


MAX_IMAGE_SIDE = 2**31 - 1  # pixels; beyond any camera (and OpenCV's int sizes)


def _shown(value: Any, limit: int = 60) -> str:
    """repr of a value for a message, shortened (a damaged file may hold a 4000-digit number)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


@dataclasses.dataclass(frozen=True)
class StereoCalibration:
    """Rectified stereo pinhole camera.

    Attributes:
      fu, fv: focal lengths in pixels.
      cu, cv: principal point in pixels, (u, v) = (column, row), pixel centres at integers.
      baseline: distance between the optical centres in metres (right camera at +x).
      width, height: image size in pixels.
      T_sv: (4, 4) float64, maps vehicle-frame points into the (left) sensor frame.
      source: where the values came from, used in error messages.
    """

    fu: float
    fv: float
    cu: float
    cv: float
    baseline: float
    width: int
    height: int
    T_sv: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    source: str = dataclasses.field(default="<calibration>", compare=False)

    def __post_init__(self):
        def fail(field: str, why: str):
            raise CalibrationError(f"{self.source}: field '{field}' {why}")

        for name in ("fu", "fv", "cu", "cv", "baseline"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float's range
                fail(name, f"must be a finite number, got {_shown(value)}")
            if not math.isfinite(value):
                fail(name, f"must be finite, got {value}")
            object.__setattr__(self, name, value)
        for name in ("width", "height"):
            value = getattr(self, name)
            try:
                whole = int(value) == value and 0 < int(value) <= MAX_IMAGE_SIDE
            except (TypeError, ValueError, OverflowError):
                whole = False
            if isinstance(value, bool) or not whole:
                fail(name, f"must be a positive integer (at most {MAX_IMAGE_SIDE}), got {_shown(value)}")
            object.__setattr__(self, name, int(value))
        for name in ("fu", "fv", "baseline"):
            if getattr(self, name) <= 0:
                fail(name, f"must be positive, got {getattr(self, name)}")
        if not -0.5 <= self.cu <= self.width - 0.5:
            fail("cu", f"principal point {self.cu} lies outside the image width {self.width}")
        if not -0.5 <= self.cv <= self.height - 0.5:
            fail("cv", f"principal point {self.cv} lies outside the image height {self.height}")
        try:
            T_sv = np.array(self.T_sv, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            fail("T_sv", "must be a 4x4 matrix of numbers")
        if T_sv.shape != (4, 4):
            fail("T_sv", f"must be a 4x4 matrix, got shape {T_sv.shape}")
        if not np.all(np.isfinite(T_sv)):
            fail("T_sv", "must be finite")
        C = T_sv[:3, :3]
        if not np.allclose(C @ C.T, np.eye(3), atol=1e-6) or np.linalg.det(C) < 0:
            fail("T_sv", "rotation block is not a proper rotation")
        if not np.allclose(T_sv[3], [0, 0, 0, 1]):
            fail("T_sv", "last row must be [0, 0, 0, 1]")
        T_sv.setflags(write=False)
        object.__setattr__(self, "T_sv", T_sv)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width)."""
        return self.height, self.width

    def scaled(self, factor: float) -> "StereoCalibration":
        """Calibration of the same camera with images resized by `factor` (centre convention kept)."""
        return dataclasses.replace(
            self,
            fu=self.fu * factor,
            fv=self.fv * factor,
            cu=(self.cu + 0.5) * factor - 0.5,
            cv=(self.cv + 0.5) * factor - 0.5,
            width=round(self.width * factor),
            height=round(self.height * factor),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "fu": self.fu,
            "fv": self.fv,
            "cu": self.cu,
            "cv": self.cv,
            "baseline": self.baseline,
            "width": self.width,
            "height": self.height,
            "T_sv": np.asarray(self.T_sv).tolist(),
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "<calibration>") -> "StereoCalibration":
        if not isinstance(values, dict):
            raise CalibrationError(f"{source}: expected a JSON object, got {type(values).__name__}")
        required = ("fu", "fv", "cu", "cv", "baseline", "width", "height")
        missing = [k for k in required if k not in values]
        if missing:
            raise CalibrationError(f"{source}: missing field(s) {', '.join(missing)}")
        return cls(**{k: values[k] for k in required}, T_sv=values.get("T_sv", np.eye(4)), source=source)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "StereoCalibration":
        path = pathlib.Path(path)
        text = textfile.read_text(path, CalibrationError, what="calibration file")
        try:
            values = json.loads(text)
        except (ValueError, RecursionError) as e:  # ValueError: also an integer of over 4300 digits
            raise CalibrationError(f"{path}: not valid JSON ({e})") from None
        return cls.from_dict(values, source=str(path))


def default_T_sv(height: float = 0.0, pitch_down_deg: float = 0.0) -> np.ndarray:
    """T_sv for a forward-looking camera: vehicle (x fwd, y left, z up) -> camera (x right, y down, z fwd).

    The camera sits `height` metres above the vehicle origin, pitched down by `pitch_down_deg`.
    """
    # Camera axes expressed in the vehicle frame, before pitch.
    C_vs = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.deg2rad(pitch_down_deg)
    # Pitch down = rotation about the vehicle y (left) axis by +a.
    C_pitch = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    T_vs = np.eye(4)
    T_vs[:3, :3] = C_pitch @ C_vs
    T_vs[:3, 3] = [0.0, 0.0, height]
    T_sv = np.eye(4)
    T_sv[:3, :3] = T_vs[:3, :3].T
    T_sv[:3, 3] = -T_vs[:3, :3].T @ T_vs[:3, 3]
    return T_sv
