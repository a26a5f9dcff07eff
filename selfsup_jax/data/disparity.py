"""Dense stereo disparity with OpenCV StereoSGBM and an on-disk cache.

Convention: left[v, u] shows the same point as right[v, u - d]; d in pixels, NaN where invalid (no match,
d <= 0, or depth fu b / d outside [min_depth, max_depth] when a calibration is given).

The cache key hashes the pixel bytes of both images, the SGBM parameters and the depth-range
inputs, so it does not depend on file names and changes whenever anything that shapes the result
does. Disparity is computed once per frame and reused by training and odometry.

An entry is a `.npz` file whose members carry CRC-32 checksums (checked as they are read) and a
BLAKE2 digest of the disparity bytes; an entry that cannot be read for any reason (truncated, a
damaged zip directory, not an .npz at all), fails its checksum or has the wrong shape is reported on
stderr, removed and recomputed, never used. Entries are written through a temporary file and a
rename; one that cannot be written (a full disk) is reported and skipped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import sys
from typing import Any

import cv2
import numpy as np

from selfsup_jax import atomic
from selfsup_jax.data.calibration import StereoCalibration
from selfsup_jax.data.experience import DataError, Experience

REFERENCE_WIDTH = 512  # image width the predecessor's SGBM values were chosen for
CACHE_ENV = "SELFSUP_JAX_CACHE"
_CACHE_VERSION = 2  # 2: .npz entries with a digest

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclasses.dataclass(frozen=True)
class DisparityParams:
    """cv2.StereoSGBM settings (the predecessor's at 512 px width) and the valid depth range (m).

    disp12_max_diff < 0 disables OpenCV's left-right check, as in the predecessor.
    """

    min_disparity: int = 0
    num_disparities: int = 48
    block_size: int = 5
    pre_filter_cap: int = 30
    uniqueness_ratio: int = 20
    p1: int = 200
    p2: int = 800
    speckle_window_size: int = 200
    speckle_range: int = 1
    disp12_max_diff: int = -1
    mode: str = "sgbm"
    min_depth: float = 0.1
    max_depth: float = 400.0

    def __post_init__(self):
        def fail(field: str, why: str):
            raise ValueError(f"DisparityParams: field '{field}' {why}")

        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                if isinstance(value, bool) or not isinstance(value, (int, float, np.integer)) \
                        or int(value) != value:
                    fail(f.name, f"must be an integer, got {value!r}")
                object.__setattr__(self, f.name, int(value))
        if self.num_disparities < 16 or self.num_disparities % 16:
            fail("num_disparities", f"must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            fail("block_size", f"must be odd and >= 1, got {self.block_size}")
        if not 0 <= self.p1 < self.p2:
            fail("p2", f"must exceed p1 >= 0, got p1={self.p1}, p2={self.p2}")
        if self.mode not in _MODES:
            fail("mode", f"must be one of {sorted(_MODES)}, got {self.mode!r}")
        if not (np.isfinite(self.min_depth) and np.isfinite(self.max_depth)
                and 0 < self.min_depth < self.max_depth):
            fail("min_depth", f"needs 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        for name in ("pre_filter_cap", "uniqueness_ratio", "speckle_window_size", "speckle_range"):
            if getattr(self, name) < 0:
                fail(name, f"must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def matcher(self) -> cv2.StereoSGBM:
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity, numDisparities=self.num_disparities,
            blockSize=self.block_size, P1=self.p1, P2=self.p2, disp12MaxDiff=self.disp12_max_diff,
            preFilterCap=self.pre_filter_cap, uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size, speckleRange=self.speckle_range,
            mode=_MODES[self.mode])


def params_for_width(width: int, **overrides: Any) -> DisparityParams:
    """Predecessor parameters with num_disparities scaled to `width` (nearest multiple of 16, >= 16).

    A disparity in pixels grows linearly with image width for the same scene and camera.
    """
    base = DisparityParams()
    scaled = base.num_disparities * int(width) / REFERENCE_WIDTH
    num = max(16, 16 * int(round(scaled / 16)))
    return dataclasses.replace(base, num_disparities=num, **overrides)


def _grey(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise DataError(f"{name} image must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    raise DataError(f"{name} image must be (H, W, 3) RGB or (H, W) grey, got shape {image.shape}")


def _check_pair(left: np.ndarray, right: np.ndarray,
                calibration: StereoCalibration | None) -> None:
    if np.shape(left)[:2] != np.shape(right)[:2]:
        raise DataError(f"stereo pair sizes differ: left {np.shape(left)}, right {np.shape(right)}")
    if calibration is not None and np.shape(left)[:2] != calibration.image_shape:
        raise DataError(f"images are {np.shape(left)[1]}x{np.shape(left)[0]} but {calibration.source} "
                        f"is for {calibration.width}x{calibration.height}")


def compute_disparity(left: np.ndarray, right: np.ndarray, params: DisparityParams | None = None,
                      calibration: StereoCalibration | None = None, **overrides: Any) -> np.ndarray:
    """SGBM disparity of a rectified pair.

    Args:
      left, right: (H, W, 3) uint8 RGB or (H, W) uint8 grey; colour is converted to grey.
      params: SGBM settings; default `params_for_width(W)`. `overrides` replace single fields.
      calibration: enables the depth-range check (needs fu and baseline).

    Returns:
      (H, W) float32 disparity in pixels; NaN where invalid.
    """
    _check_pair(left, right, calibration)
    if params is None:
        params = params_for_width(np.shape(left)[1])
    if overrides:
        params = dataclasses.replace(params, **overrides)
    raw = params.matcher().compute(_grey(left, "left"), _grey(right, "right"))
    disparity = raw.astype(np.float32) / 16.0
    invalid = ~(disparity > 0)
    if calibration is not None:
        fb = calibration.fu * calibration.baseline
        invalid |= (disparity < fb / params.max_depth) | (disparity > fb / params.min_depth)
    disparity[invalid] = np.nan
    return disparity


def default_cache_dir() -> pathlib.Path:
    """`$SELFSUP_JAX_CACHE/disparity`, else ~/.cache/selfsup_jax/disparity."""
    root = os.environ.get(CACHE_ENV)
    base = pathlib.Path(root).expanduser() if root else pathlib.Path.home() / ".cache" / "selfsup_jax"
    return base / "disparity"


class CacheEntryError(ValueError):
    """A cache entry is unreadable or fails its checksum."""


def _digest(array: np.ndarray) -> np.ndarray:
    return np.frombuffer(hashlib.blake2b(np.ascontiguousarray(array).data, digest_size=16).digest(), np.uint8)


def _unreadable(error: BaseException) -> CacheEntryError:
    text = " ".join(str(error).split())
    return CacheEntryError(f"unreadable ({type(error).__name__}: {text[:300]}{'…' if len(text) > 300 else ''})")


def read_entry(path: pathlib.Path) -> dict[str, np.ndarray]:
    """Every member of a cache entry (an .npz), read in full so that each CRC-32 is checked.

    Any failure to read it is a CacheEntryError: a damaged archive raises many types (BadZipFile,
    EOFError, NotImplementedError for a garbled compression method, MemoryError for a garbled array
    header, ...), and an entry can always be computed again.
    """
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 (see above)
        raise _unreadable(e) from None
    if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy loads as an array
        raise CacheEntryError(f"not an .npz archive (it holds a single {type(data).__name__})")
    try:
        with data:
            return {name: data[name] for name in data.files}
    except Exception as e:  # noqa: BLE001 (see above)
        raise _unreadable(e) from None


def read_disparity_entry(path: pathlib.Path, shape: tuple[int, int]) -> np.ndarray:
    """The disparity map of a cache entry; CacheEntryError saying why when it cannot be trusted."""
    members = read_entry(path)
    missing = [name for name in ("disparity", "digest") if name not in members]
    if missing:
        raise CacheEntryError(f"member '{missing[0]}' is missing")
    disparity, digest = members["disparity"], members["digest"]
    if disparity.dtype != np.float32 or disparity.shape != tuple(shape):
        raise CacheEntryError(f"holds a {disparity.dtype} {disparity.shape} array, expected float32 {shape}")
    if not np.array_equal(digest, _digest(disparity)):
        raise CacheEntryError("checksum mismatch")
    return disparity


def discard_entry(path: pathlib.Path, reason: str, what: str = "cache entry") -> None:
    """Reports a corrupt cache entry on stderr and removes it (one that cannot be removed stays: the
    next write of the entry replaces it)."""
    try:
        path.unlink()
        outcome = "removed"
    except FileNotFoundError:
        outcome = "removed"
    except OSError as e:
        outcome = f"could not be removed ({e.strerror or e})"
    print(f"{path}: corrupt {what} ({reason}); {outcome}, recomputing", file=sys.stderr, flush=True)


_CLEANED: set[pathlib.Path] = set()
_WRITE_FAILED: set[pathlib.Path] = set()


def store_entry(path: pathlib.Path, what: str = "cache entry", **arrays: np.ndarray) -> bool:
    """Writes a cache entry atomically; a write failure (full disk) is reported and skipped.

    The first write into a folder removes the temporaries that killed writers left there. Only the
    first failure per folder is reported.
    """
    folder = path.parent
    if folder not in _CLEANED:
        _CLEANED.add(folder)
        atomic.remove_stale_temporaries_in(folder)
    try:
        with atomic.atomic_path(path, suffix=".npz", clean=False) as tmp:
            np.savez(tmp, **arrays)
    except atomic.WriteError as e:
        if folder not in _WRITE_FAILED:
            _WRITE_FAILED.add(folder)
            print(f"{e} (the {what} is not cached and the run goes on; later failures in {folder} are "
                  f"not reported)", file=sys.stderr, flush=True)
        return False
    return True


class DisparityCache:
    """Disparity maps stored as DIRECTORY/<key>.npz, computed on a miss.

    `hits`, `computes` and `discarded` count how each `get` was served (`discarded`: corrupt
    entries removed and recomputed). Writes are atomic (a temporary file in the same folder, then a
    rename), so concurrent readers never see a partial file.
    """

    def __init__(self, directory: str | pathlib.Path | None = None,
                 params: DisparityParams | None = None):
        self.directory = pathlib.Path(directory) if directory is not None else default_cache_dir()
        self.params = params
        self.hits = 0
        self.computes = 0
        self.discarded = 0

    def _params_for(self, left: np.ndarray, params: DisparityParams | None) -> DisparityParams:
        return params or self.params or params_for_width(np.shape(left)[1])

    def key(self, left: np.ndarray, right: np.ndarray, params: DisparityParams | None = None,
            calibration: StereoCalibration | None = None) -> str:
        """Hex digest of the pixels, the parameters and the depth-range inputs."""
        params = self._params_for(left, params)
        h = hashlib.blake2b(digest_size=20)
        settings = {"version": _CACHE_VERSION, "params": params.to_dict(),
                    "fu_b": None if calibration is None else
                    [calibration.fu, calibration.baseline]}
        h.update(json.dumps(settings, sort_keys=True).encode())
        for image in (left, right):
            image = np.ascontiguousarray(image)
            h.update(f"{image.shape}{image.dtype}".encode())
            h.update(image.data)
        return h.hexdigest()

    def path(self, key: str) -> pathlib.Path:
        return self.directory / f"{key}.npz"

    def get(self, left: np.ndarray, right: np.ndarray, calibration: StereoCalibration | None = None,
            params: DisparityParams | None = None) -> np.ndarray:
        """(H, W) float32 disparity of the pair (see `compute_disparity`), from disk when cached."""
        _check_pair(left, right, calibration)
        params = self._params_for(left, params)
        path = self.path(self.key(left, right, params, calibration))
        if path.is_file():
            try:
                disparity = read_disparity_entry(path, np.shape(left)[:2])
                self.hits += 1
                return disparity
            except CacheEntryError as e:
                discard_entry(path, str(e), "disparity cache entry")
                self.discarded += 1
        disparity = compute_disparity(left, right, params, calibration)
        self.computes += 1
        store_entry(path, "disparity", disparity=disparity, digest=_digest(disparity))
        return disparity


def experience_disparity(experience: Experience, k: int, cache: DisparityCache | None = None,
                         params: DisparityParams | None = None) -> np.ndarray:
    """(H, W) float32 disparity of frame k of a (rectified) experience, depth-checked, via the cache."""
    cache = cache if cache is not None else DisparityCache()
    left, right = experience.stereo(k)
    return cache.get(left, right, calibration=experience.calibration, params=params)
