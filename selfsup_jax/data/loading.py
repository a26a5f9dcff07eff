"""`load_dataset`: one entry point for every supported on-disk format (docs/CONVENTIONS.md §4).

Formats, tried in this order by `format='auto'`:
  folder  the project's own format (`dataset.json` at the root), see `folder.py`
  utias   UTIAS In-the-Dark / Multiseason (`run_000000/...`), see `utias.py`
  kitti   KITTI odometry (`sequences/XX/...` or one sequence folder), see `kitti.py`
  euroc   EuRoC MAV raw stereo (`mav0/cam0|cam1` or `cam0|cam1`), see `euroc.py`
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable

from selfsup_jax.data import euroc, kitti, utias
from selfsup_jax.data.experience import DataError, Dataset
from selfsup_jax.data.folder import read_folder

Reader = Callable[..., Dataset]
Detector = Callable[[pathlib.Path], bool]

_READERS: dict[str, Reader] = {}
_DETECTORS: dict[str, Detector] = {}


def register_reader(name: str, reader: Reader, detect: Detector | None = None) -> None:
    """Makes `reader(path, **options)` available as `load_dataset(path, format=name)`.

    `detect(path) -> bool` lets `format='auto'` pick it; detectors run in registration order.
    """
    _READERS[name] = reader
    if detect is not None:
        _DETECTORS[name] = detect


def detect_format(path: pathlib.Path) -> str:
    path = pathlib.Path(path)
    for name, detect in _DETECTORS.items():
        if detect(path):
            return name
    raise DataError(f"{path}: cannot tell the dataset format; pass format= one of {sorted(_READERS)}")


def load_dataset(path: str | pathlib.Path, format: str = "auto", **options) -> Dataset:
    """Reads a dataset; `format` is 'auto' or one of the registered readers.

    `options` go to the reader (e.g. `calibration='multiseason'` for UTIAS, `camera='grey'` for
    KITTI, `output_size=(w, h)` for EuRoC). Images stay on disk; frames are read when asked for.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise DataError(f"{path}: dataset not found")
    if format == "auto":
        format = detect_format(path)
    if format not in _READERS:
        raise DataError(f"{path}: unknown dataset format '{format}' (known: {sorted(_READERS)})")
    return _READERS[format](path, **options)


register_reader("folder", read_folder, lambda path: (path / "dataset.json").is_file())
register_reader("utias", utias.read_utias, utias.is_utias)
register_reader("kitti", kitti.read_kitti, kitti.is_kitti)
register_reader("euroc", euroc.read_euroc, euroc.is_euroc)
