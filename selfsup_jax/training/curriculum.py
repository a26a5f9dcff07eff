"""A curriculum over the lighting gap: training pairs of similar light first, night pairs last.

EM learns only where the network already matches, and a randomly initialised one matches only across
small changes of light. So the curriculum orders the stage-1 manifest by the lighting gap between a
pair's two experiences, |log(1 + b_s) − log(1 + b_t)| with b the experience's mean left-image
brightness (a few evenly spaced frames; no pose, no label), and draws each batch from the easiest
share of it. The share grows linearly from `start_share` at step 0 to the whole manifest at
`ramp_steps`; after that training draws as without a curriculum. Pairs between neighbouring hours
(the experience graph's own edges) have the smallest gaps; pairs that touch the night drive have the
largest and come last. Temporal pairs (one drive) are drawn apart from the manifest and are not
affected.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from selfsup_jax.data.experience import Dataset, mean_brightness
from selfsup_jax.data.pairs import Pairs


def lighting_gap(pairs: Pairs, brightness: dict[str, float]) -> np.ndarray:
    """(N,) |log(1 + b_source) − log(1 + b_target)| of each manifest row."""
    log_b = {name: math.log1p(b) for name, b in brightness.items()}
    return np.array([abs(log_b[str(s)] - log_b[str(t)]) for s, t in zip(pairs.source_experience,
                                                                         pairs.target_experience)], np.float64)


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """order: (N,) manifest rows, easiest first; start_share: share of them drawn from at step 0, in
    (0, 1]; ramp_steps: the step from which every row is drawn (> 0)."""
    order: np.ndarray
    start_share: float
    ramp_steps: int

    def __post_init__(self):
        if not 0.0 < self.start_share <= 1.0 or self.ramp_steps <= 0:
            raise ValueError(f"a curriculum needs 0 < start_share <= 1 and ramp_steps > 0, got start_share="
                             f"{self.start_share}, ramp_steps={self.ramp_steps}")

    @classmethod
    def from_pairs(cls, pairs: Pairs, dataset: Dataset, start_share: float, ramp_steps: int) -> "Curriculum":
        gap = lighting_gap(pairs, mean_brightness(dataset))
        return cls(np.argsort(gap, kind="stable"), float(start_share), int(ramp_steps))

    def share(self, step: int) -> float:
        """The share of the manifest (easiest first) that the batch taken at `step` is drawn from."""
        return self.start_share + (1.0 - self.start_share) * min(1.0, step / self.ramp_steps)

    def admitted(self, step: int) -> int:
        """How many of the easiest manifest rows the batch at `step` is drawn from: the whole rows
        within its share (at least one)."""
        return max(1, min(len(self.order), math.floor(self.share(step) * len(self.order) + 1e-9)))
