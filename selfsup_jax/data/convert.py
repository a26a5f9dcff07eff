"""Converts KITTI, EuRoC, UTIAS (or folder-format) data into the folder format at the network's size.

Every frame goes through the same geometry: resize by `scale`, remove `crop = (top, bottom, left,
right)` pixels, then, when `size = (width, height)` is given, centre-crop what is left to that size
(an odd margin puts the extra pixel at the bottom / right). Both sides of the result must be a
multiple of `size_multiple` (16 for the U-Net: four 2x poolings and 16-pixel keypoint cells).

The calibration follows the images (pixel centres at integers, SPEC §1):
  resize to (W', H') from (W, H):  sx = W'/W, sy = H'/H,  fu' = sx fu,  fv' = sy fv,
                                   cu' = sx (cu + 0.5) - 0.5,  cv' = sy (cv + 0.5) - 0.5
  crop by (top, left):             cu' -= left,  cv' -= top
The baseline, T_sv, the odometry and the ground-truth poses do not change (same cameras, fewer pixels).
`W' = floor(scale W + 0.5)`, so sx and sy are the exact ratios OpenCV's resize uses, which may differ
from `scale` by under half a pixel over the image.

Readers: `kitti` (`read_kitti`: `camera`, `sequences`), `euroc` (`read_euroc` / `read_sequence`:
rectified from sensor.yaml with `alpha`, `sequences`), `utias` (`read_utias`: `calibration`, `runs`),
`folder` (`read_folder`). The source is always named; no layout is guessed. The output is written by
`DatasetWriter` (staged in a hidden folder and renamed into place: an error leaves nothing behind), and
the geometry of every experience is checked before the first frame is written.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from selfsup_jax.data import euroc, kitti, utias
from selfsup_jax.data.calibration import CalibrationError, StereoCalibration
from selfsup_jax.data.experience import DataError, Dataset, Experience
from selfsup_jax.data.folder import DatasetWriter, read_folder
from selfsup_jax.progress import Progress

SOURCES = ("kitti", "euroc", "utias", "folder")


@dataclasses.dataclass(frozen=True)
class Geometry:
    """How an image of `input_size` becomes one of `output_size`: resize to `resized_size`, then keep
    the `output_size` window whose top-left pixel is (`left`, `top`) of the resized image."""

    input_size: tuple[int, int]  # (width, height)
    resized_size: tuple[int, int]
    left: int
    top: int
    output_size: tuple[int, int]

    @property
    def is_identity(self) -> bool:
        return self.input_size == self.resized_size == self.output_size

    def apply(self, image: np.ndarray) -> np.ndarray:
        """(H, W, C) image at `input_size` -> (h, w, C) at `output_size`."""
        if (image.shape[1], image.shape[0]) != self.input_size:
            raise DataError(f"image is {image.shape[1]}x{image.shape[0]}, expected "
                            f"{self.input_size[0]}x{self.input_size[1]}")
        if self.resized_size != self.input_size:
            shrink = self.resized_size[0] * self.resized_size[1] < self.input_size[0] * self.input_size[1]
            image = cv2.resize(image, self.resized_size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        w, h = self.output_size
        return np.ascontiguousarray(image[self.top:self.top + h, self.left:self.left + w])

    def calibration(self, calib: StereoCalibration) -> StereoCalibration:
        """The calibration of the output images (see the module docstring)."""
        sx = self.resized_size[0] / self.input_size[0]
        sy = self.resized_size[1] / self.input_size[1]
        try:
            return dataclasses.replace(
                calib,
                fu=calib.fu * sx, fv=calib.fv * sy,
                cu=sx * (calib.cu + 0.5) - 0.5 - self.left,
                cv=sy * (calib.cv + 0.5) - 0.5 - self.top,
                width=self.output_size[0], height=self.output_size[1],
                source=f"{calib.source} (scaled and cropped to {self.output_size[0]}x{self.output_size[1]})")
        except CalibrationError as e:
            raise DataError(f"{e}: the crop removes the principal point; crop less on that side") from None


def _ints(value: Any, count: int, field: str) -> tuple[int, ...]:
    try:
        values = tuple(value)
        ok = len(values) == count and all(not isinstance(v, bool) and int(v) == v for v in values)
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise DataError(f"field '{field}' must be {count} whole numbers, got {value!r}")
    return tuple(int(v) for v in values)


def plan_geometry(input_size: tuple[int, int], scale: float = 1.0,
                  crop: Sequence[int] = (0, 0, 0, 0), size: Sequence[int] = (0, 0),
                  size_multiple: int = 16, where: str = "image") -> Geometry:
    """The `Geometry` of one image size; a `DataError` naming the field that cannot be met.

    Args:
      input_size: (width, height) of the (rectified) source images.
      scale: resize factor, > 0.
      crop: (top, bottom, left, right) pixels removed from the resized image, each >= 0.
      size: (width, height) of the output, centre-cropped from what the crop leaves; (0, 0) keeps that.
      size_multiple: both output sides must be a multiple of it (1 = any size).
      where: what the images belong to, for messages.
    """
    width, height = input_size
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise DataError(f"field 'scale' must be a number, got {scale!r}") from None
    if not math.isfinite(scale) or scale <= 0:
        raise DataError(f"field 'scale' must be positive and finite, got {scale}")
    top, bottom, left, right = _ints(crop, 4, "crop")
    if min(top, bottom, left, right) < 0:
        raise DataError(f"field 'crop' (top, bottom, left, right) must not be negative, got {(top, bottom, left, right)}")
    out_w, out_h = _ints(size, 2, "size")
    if (out_w == 0) != (out_h == 0) or out_w < 0 or out_h < 0:
        raise DataError(f"field 'size' (width, height) must be two positive numbers or (0, 0), got {(out_w, out_h)}")
    multiple = int(size_multiple)
    if multiple < 1:
        raise DataError(f"field 'size_multiple' must be at least 1, got {size_multiple}")
    rw, rh = math.floor(width * scale + 0.5), math.floor(height * scale + 0.5)
    if rw < 1 or rh < 1:
        raise DataError(f"{where}: field 'scale' {scale} shrinks the {width}x{height} images to nothing")
    cw, ch = rw - left - right, rh - top - bottom
    scaled = f"the {rw}x{rh} image" + (f" (the {width}x{height} images after scale {scale})" if scale != 1 else "")
    if cw < 1 or ch < 1:
        raise DataError(f"{where}: field 'crop' (top, bottom, left, right) = {(top, bottom, left, right)} "
                        f"is larger than {scaled}")
    if out_w == 0:
        out_w, out_h = cw, ch
    elif out_w > cw or out_h > ch:
        raise DataError(f"{where}: field 'size' {out_w}x{out_h} is larger than the {cw}x{ch} image that crop "
                        f"{(top, bottom, left, right)} leaves of {scaled}")
    if out_w % multiple or out_h % multiple:
        hint = f"{cw // multiple * multiple}x{ch // multiple * multiple}"
        raise DataError(f"{where}: the output images would be {out_w}x{out_h}, not a multiple of {multiple} "
                        f"on both sides (field 'size_multiple'); set field 'size' to e.g. "
                        f"({hint.replace('x', ', ')}) or change 'scale' / 'crop'")
    return Geometry(input_size=(width, height), resized_size=(rw, rh),
                    left=left + (cw - out_w) // 2, top=top + (ch - out_h) // 2, output_size=(out_w, out_h))


def _names(values: Sequence[Any] | None) -> list[Any] | None:
    if values is None:
        return None
    if isinstance(values, (str, int)):
        values = (values,)
    values = list(values)
    return values or None


def read_source(source: str, path: str | pathlib.Path, options: Mapping[str, Any] | None = None) -> Dataset:
    """Reads `path` with the reader of `source` (one of SOURCES) and its options.

    Options (config keys of experiments/configs/convert.py):
      kitti: camera ('auto', 'colour', 'grey'), sequences (names or numbers; empty = all).
      euroc: sequences (sub-folder names; empty = `path` itself or every sequence folder in it, ordered
             by their first timestamp), alpha (stereoRectify free scaling, 0 = valid pixels only).
      utias: calibration ('multiseason' or 'inthedark'; '' = from the folder name), runs (empty = all).
      folder: none.
    """
    options = dict(options or {})
    path = pathlib.Path(path)
    if source not in SOURCES:
        raise DataError(f"field 'source' must be one of {', '.join(SOURCES)}, got {source!r}")
    if not str(path) or str(path) == ".":
        raise DataError("field 'input' must name the source dataset folder")
    if not path.is_dir():
        raise DataError(f"{path}: input folder not found (field 'input')")
    if source == "kitti":
        return kitti.read_kitti(path, camera=str(options.get("camera", "auto")),
                                sequences=_names(options.get("sequences")))
    if source == "euroc":
        alpha = float(options.get("alpha", 0.0))
        sequences = _names(options.get("sequences"))
        if sequences is None:
            return euroc.read_euroc(path, alpha=alpha)
        folders = [path / str(s) for s in sequences]
        for folder in folders:
            if not folder.is_dir():
                raise DataError(f"{folder}: EuRoC sequence folder not found (field 'euroc.sequences')")
        experiences = sorted((euroc.read_sequence(f, alpha=alpha) for f in folders), key=lambda e: e.timestamps[0])
        return Dataset(tuple(experiences), name=path.name, root=path, metadata={"format": "euroc"})
    if source == "utias":
        calibration = str(options.get("calibration", "") or "") or None
        try:
            return utias.read_utias(path, calibration=calibration, runs=_names(options.get("runs")))
        except DataError as e:
            if calibration is None and "needs calibration" in str(e):
                raise DataError(f"{e}; set field 'utias.calibration'") from None
            raise
    return read_folder(path)


def _compose_vo(vo: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """vo[k] = T_{k+1,k} of all frames -> the odometry between consecutive kept `frames`."""
    out = []
    for a, b in zip(frames[:-1], frames[1:]):
        T = np.eye(4)
        for k in range(a, b):
            T = vo[k] @ T
        out.append(T)
    return np.stack(out) if out else np.zeros((0, 4, 4))


def kept_frames(n: int, frame_step: int = 1, max_frames: int = 0) -> np.ndarray:
    """Indices of the frames kept: every `frame_step`-th, at most `max_frames` (0 = all)."""
    if int(frame_step) < 1:
        raise DataError(f"field 'frame_step' must be at least 1, got {frame_step}")
    if int(max_frames) < 0:
        raise DataError(f"field 'max_frames' must not be negative, got {max_frames}")
    frames = np.arange(0, n, int(frame_step))
    return frames[: int(max_frames) or None]


def convert_dataset(dataset: Dataset, out: str | pathlib.Path, *, scale: float = 1.0,
                    crop: Sequence[int] = (0, 0, 0, 0), size: Sequence[int] = (0, 0), size_multiple: int = 16,
                    frame_step: int = 1, max_frames: int = 0, ground_truth: bool = True,
                    name: str | None = None, metadata: Mapping[str, Any] | None = None,
                    overwrite: bool = False, progress: bool = False) -> dict[str, Any]:
    """Writes `dataset` (rectified frames, odometry, optional ground truth) to `out` in the folder format,
    resized and cropped (see the module docstring). Returns a summary: path, experiences, frames, size.
    """
    plans: list[tuple[Experience, Geometry, StereoCalibration, np.ndarray]] = []
    for e in dataset:  # every geometry is checked before anything is written
        where = f"experience '{e.name}' ({e.left_paths[0].parent})"
        geometry = plan_geometry((e.calibration.width, e.calibration.height), scale, crop, size, size_multiple, where)
        try:
            calib = geometry.calibration(e.calibration)
        except DataError as error:
            raise DataError(f"{where}: {error}") from None
        plans.append((e, geometry, calib, kept_frames(len(e), frame_step, max_frames)))
    sizes = {p[1].output_size for p in plans}
    total = sum(len(p[3]) for p in plans)
    meta = dict(dataset.metadata)
    meta.update(metadata or {})
    shown = Progress("convert", total=total, unit="frames", interval=10.0) if progress else None
    with DatasetWriter(out, name=name or None, metadata=meta, overwrite=overwrite) as writer:
        for e, geometry, calib, frames in plans:
            poses = e.ground_truth() if ground_truth and e.has_ground_truth else None
            info = dict(e.metadata)
            info["converted"] = {"input_size": list(geometry.input_size), "resized_size": list(geometry.resized_size),
                                 "crop_left_top": [geometry.left, geometry.top],
                                 "frames": [int(frames[0]), int(frames[-1]) + 1, int(frame_step)]}
            with writer.experience(e.name, calib, info) as ew:
                for k in frames:
                    left, right = e.stereo(int(k))
                    ew.add_frame(geometry.apply(left), geometry.apply(right), e.timestamps[k],
                                 None if poses is None else poses[k])
                    if shown is not None:
                        shown.update()
                if e.vo is not None:
                    ew.set_vo(_compose_vo(e.vo, frames))
    if shown is not None:
        shown.close()
    return {"path": str(out), "experiences": len(plans), "frames": total,
            "size": [list(s) for s in sorted(sizes)]}


def convert(config: Any, out: str | pathlib.Path, overwrite: bool = False) -> dict[str, Any]:
    """`read_source` + `convert_dataset` with the keys of experiments/configs/convert.py."""
    source = str(config.source)
    options = dict(config[source]) if source in SOURCES and source in config else {}
    dataset = read_source(source, str(config.input), options)
    metadata = {"converted_from": {"source": source, "input": str(pathlib.Path(str(config.input)).resolve()),
                                   "scale": float(config.scale), "crop": list(config.crop),
                                   "size": list(config.size)}}
    return convert_dataset(dataset, out, scale=config.scale, crop=config.crop, size=config.size,
                           size_multiple=config.size_multiple, frame_step=config.frame_step,
                           max_frames=config.max_frames, ground_truth=config.ground_truth,
                           name=str(config.name) or None, metadata=metadata, overwrite=overwrite,
                           progress=bool(config.get("progress", False)))
