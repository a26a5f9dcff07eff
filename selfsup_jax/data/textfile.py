"""Reading a text data file with errors that name it (shared by the calibration and dataset readers)."""

from __future__ import annotations

import pathlib


def read_text(path: str | pathlib.Path, error: type[Exception], complete_lines: bool = False,
              what: str = "file") -> str:
    """The UTF-8 text of a data file; `error` naming it when it is missing, unreadable or not text.

    With `complete_lines`, a non-empty file must end with a newline: a line-based file cut short (a
    full disk, an interrupted copy) almost always ends mid-line, and its last number would otherwise
    be read, shortened, as if it were whole. `what` names the file's kind in the not-found message.
    """
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as e:
        raise error(f"{path}: cannot be read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte {e.start}: {data[e.start:e.start + 1]!r}); "
                    f"the file is corrupt or not the expected file") from None
    if "\x00" in text:
        raise error(f"{path}: contains NUL bytes; the file is corrupt or not the expected file")
    if complete_lines and text.strip() and not text.endswith("\n"):
        raise error(f"{path}: the last line does not end with a newline, so the file looks truncated "
                    f"(cut short while it was written or copied); if it is complete, end it with a "
                    f"newline")
    return text
