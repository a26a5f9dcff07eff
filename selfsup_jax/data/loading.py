"""`load_dataset`: one entry point for every supported on-disk format."""

from __future__ import annotations

import pathlib
from collections.abc import Callable

from selfsup_jax.data.experience import DataError, Dataset
from selfsup_jax.data.folder import read_folder

Reader = Callable[..., Dataset]

_READERS: dict[str, Reader] = {"folder": read_folder}


def register_reader(name: str, reader: Reader) -> None:
    _READERS[name] = reader


def detect_format(path: pathlib.Path) -> str:
    if (path / "dataset.json").is_file():
        return "folder"
    raise DataError(f"{path}: cannot tell the dataset format; pass format= one of {sorted(_READERS)}")


def load_dataset(path: str | pathlib.Path, format: str = "auto", **options) -> Dataset:
    """Reads a dataset; `format` is 'auto' or one of the registered readers."""
    path = pathlib.Path(path)
    if not path.exists():
        raise DataError(f"{path}: dataset not found")
    if format == "auto":
        format = detect_format(path)
    if format not in _READERS:
        raise DataError(f"{path}: unknown dataset format '{format}' (known: {sorted(_READERS)})")
    return _READERS[format](path, **options)
