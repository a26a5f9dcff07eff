"""Training-pair manifests: which source frame is paired with which target frame.

A manifest is a CSV file with the header
  source_experience,source_frame,target_experience,target_frame,path_cost,hops
where experiences are named as in the dataset, `path_cost` is the cost of the experience-graph path
the correspondence came from and `hops` its number of edges (0 for pairs inside one experience).
Stage 1 writes `pairs_train.csv` and `pairs_val.csv`; training reads them.

`write_pairs` puts one comment line before the header,
  # selfsup_jax pairs rows=<P> blake2b=<digest of the rest of the file>
so that a manifest cut short or changed after it was written is refused (`read_pairs`), not read in
part. A manifest without that line (written by hand or by another tool) is read as it is; it must
end with a newline. Other CSV readers skip the line with their comment option (pandas:
`comment="#"`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import pathlib
import re

import numpy as np

from selfsup_jax.atomic import atomic_write_text
from selfsup_jax.data.experience import DataError, Dataset, read_text_file

COLUMNS = ("source_experience", "source_frame", "target_experience", "target_frame", "path_cost", "hops")
TRAIN_FILE, VAL_FILE = "pairs_train.csv", "pairs_val.csv"
_INTEGRITY = re.compile(r"^# selfsup_jax pairs rows=(\d+) blake2b=([0-9a-f]{32})$")


def _digest(body: str) -> str:
    return hashlib.blake2b(body.encode("utf-8"), digest_size=16).hexdigest()


@dataclasses.dataclass(frozen=True)
class Pairs:
    """A manifest as columns; all arrays have shape (P,)."""

    source_experience: np.ndarray  # str
    source_frame: np.ndarray  # int64
    target_experience: np.ndarray  # str
    target_frame: np.ndarray  # int64
    path_cost: np.ndarray  # float64
    hops: np.ndarray  # int64

    def __post_init__(self):
        n = len(self.source_experience)
        for field in COLUMNS:
            if len(getattr(self, field)) != n:
                raise DataError(f"pairs: column '{field}' has {len(getattr(self, field))} rows, expected {n}")

    def __len__(self) -> int:
        return len(self.source_experience)

    @classmethod
    def from_rows(cls, rows) -> "Pairs":
        rows = list(rows)
        cols = list(zip(*rows)) if rows else [[] for _ in COLUMNS]
        return cls(np.asarray(cols[0], dtype=str), np.asarray(cols[1], dtype=np.int64),
                   np.asarray(cols[2], dtype=str), np.asarray(cols[3], dtype=np.int64),
                   np.asarray(cols[4], dtype=np.float64), np.asarray(cols[5], dtype=np.int64))

    def rows(self):
        for i in range(len(self)):
            yield (str(self.source_experience[i]), int(self.source_frame[i]), str(self.target_experience[i]),
                   int(self.target_frame[i]), float(self.path_cost[i]), int(self.hops[i]))

    def subset(self, index) -> "Pairs":
        return Pairs(*(np.asarray(getattr(self, f))[index] for f in COLUMNS))

    def validate(self, dataset: Dataset, source: str = "pairs") -> None:
        """Checks that every experience exists and every frame index is in range."""
        lengths = {e.name: len(e) for e in dataset}
        for side in ("source", "target"):
            names = getattr(self, f"{side}_experience")
            frames = getattr(self, f"{side}_frame")
            unknown = sorted(set(names.tolist()) - set(lengths))
            if unknown:
                raise DataError(f"{source}: column '{side}_experience' names unknown experience(s) {unknown[:5]}")
            limits = np.array([lengths[n] for n in names.tolist()], dtype=np.int64)
            bad = np.flatnonzero((frames < 0) | (frames >= limits))
            if bad.size:
                i = int(bad[0])
                raise DataError(f"{source}: row {i + 2} column '{side}_frame' = {frames[i]} is out of range "
                                f"for experience '{names[i]}' ({limits[i]} frames)")


def write_pairs(path: str | pathlib.Path, pairs: Pairs, overwrite: bool = False) -> pathlib.Path:
    """Writes a manifest atomically; refuses to replace an existing file unless `overwrite`."""
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in pairs.rows():
        writer.writerow(row[:4] + (f"{row[4]:.6g}", row[5]))
    body = buffer.getvalue()
    atomic_write_text(path, f"# selfsup_jax pairs rows={len(pairs)} blake2b={_digest(body)}\n" + body)
    return path


def read_pairs(path: str | pathlib.Path) -> Pairs:
    """Reads a manifest; errors name the file, the row and the column."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: pair manifest not found")
    text = read_text_file(path, complete_lines=True)
    expected_rows = None
    first, newline, body = text.partition("\n")
    line_offset = 0
    if first.startswith("#"):
        match = _INTEGRITY.match(first.rstrip("\r"))
        if not match:
            raise DataError(f"{path}: first line {first[:80]!r} is not this project's manifest check line "
                            f"('# selfsup_jax pairs rows=<P> blake2b=<digest>')")
        expected_rows = int(match.group(1))
        if _digest(body) != match.group(2):
            raise DataError(f"{path}: the manifest does not match its check line (it was cut short or "
                            f"changed after it was written); write it again (e.g. rerun stage 1), or delete "
                            f"the first line to use it as it is now")
        text, line_offset = body, 1
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != COLUMNS:
            raise DataError(f"{path}: header must be {','.join(COLUMNS)}")
        rows = []
        for line_no, row in enumerate(reader, start=2 + line_offset):
            if len(row) != len(COLUMNS):
                raise DataError(f"{path}: row {line_no} has {len(row)} fields, expected {len(COLUMNS)}")
            parsed = []
            for column, value, kind in zip(COLUMNS, row, (str, int, str, int, float, int)):
                try:
                    parsed.append(kind(value))
                except ValueError:
                    raise DataError(f"{path}: row {line_no} column '{column}' = {value!r} is not "
                                    f"a valid {kind.__name__}") from None
            rows.append(tuple(parsed))
    except csv.Error as e:
        raise DataError(f"{path}: not a valid CSV file ({e})") from None
    if not rows:
        raise DataError(f"{path}: manifest has no pairs")
    if expected_rows is not None and len(rows) != expected_rows:
        raise DataError(f"{path}: {len(rows)} pairs, but its check line says {expected_rows}")
    return Pairs.from_rows(rows)


def ground_truth_pairs(dataset: Dataset, num_pairs: int, seed: int = 0,
                       max_distance: float = 3.0) -> Pairs:
    """Pairs chosen with ground-truth poses: for the ablation "ground-truth pairs vs stage-1 pairs".

    Each pair takes a random frame of a random experience and the frame of another random experience
    whose camera centre is nearest to it, kept when that distance is at most `max_distance` metres.
    This reads ground truth by design; the self-supervised pipeline never calls it.
    """
    rng = np.random.default_rng(seed)
    centres = [e.ground_truth()[:, :3, 3] for e in dataset]
    names = dataset.names
    if len(names) < 2:
        raise DataError(f"dataset '{dataset.name}': ground-truth pairs need at least two experiences")
    rows = []
    attempts = 0
    while len(rows) < num_pairs:
        attempts += 1
        if attempts > 50 * num_pairs + 1000:
            raise DataError(f"dataset '{dataset.name}': found only {len(rows)} of {num_pairs} pairs within "
                            f"{max_distance} m")
        a, b = rng.choice(len(names), size=2, replace=False)
        i = int(rng.integers(len(centres[a])))
        distances = np.linalg.norm(centres[b] - centres[a][i], axis=1)
        j = int(np.argmin(distances))
        if distances[j] <= max_distance:
            rows.append((names[a], i, names[b], j, 0.0, 1))
    return Pairs.from_rows(rows)
