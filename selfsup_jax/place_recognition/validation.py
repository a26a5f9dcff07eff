"""VO-validated direct image correspondences between a query and a reference experience (paper §III-A.1).

Walking along the query experience, SeqSLAM suggests a reference frame for each query frame; visual
odometry checks it against the last validated match m = (q_m, r_m), which is taken as the same place:

    T̂_{r_c, q} ≈ T_{r_c, r_m} · T_{q, q_m}⁻¹,        d = ‖r̂_{r_c, q}‖  (translation norm, metres).

If d ≤ e the candidate is validated and becomes the new m; otherwise it is rejected and replaced by the
reference frame that minimises d, searched in a bounded window around r_m, and m is **not** updated.
Query frames without a SeqSLAM candidate get the VO replacement as well.

Decision: the threshold compares the plain Euclidean norm of the translation (metres), not the squared
norm that the paper's equation writes, so that `threshold` reads as a distance.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from selfsup_jax.odometry.trajectory import chain_odometry

VALIDATED, REJECTED, NO_CANDIDATE = 0, 1, 2
STATUS_NAMES = {VALIDATED: "validated", REJECTED: "replaced (rejected)", NO_CANDIDATE: "replaced (no candidate)"}


@dataclasses.dataclass(frozen=True)
class DirectCorrespondences:
    """Frame-level matches of one query experience against one reference experience.

    All arrays have shape (Nq,), one entry per query frame.

    Attributes:
      reference: int64 reference frame matched to each query frame (always valid, 0 … Nr−1).
      status: int8, VALIDATED (SeqSLAM candidate accepted by VO), REJECTED (candidate rejected and
        replaced by the VO estimate) or NO_CANDIDATE (no SeqSLAM match; VO replacement).
      distance: float64, VO distance d (metres) of the chosen reference frame.
      candidate: int64 SeqSLAM candidate, −1 where there was none.
      candidate_distance: float64 VO distance of the candidate from the match m it was checked
        against, NaN where there was none.
      reanchored: bool, frames validated by re-anchoring (see `validate_matches`).
    """

    reference: np.ndarray
    status: np.ndarray
    distance: np.ndarray
    candidate: np.ndarray
    candidate_distance: np.ndarray
    reanchored: np.ndarray | None = None

    def __post_init__(self):
        if self.reanchored is None:
            object.__setattr__(self, "reanchored", np.zeros(len(self.reference), bool))

    def __len__(self) -> int:
        return len(self.reference)

    @property
    def replaced(self) -> np.ndarray:
        """(Nq,) bool, frames whose reference does not come from a validated SeqSLAM match."""
        return self.status != VALIDATED

    @property
    def cost(self) -> float:
        """Edge cost of the experience graph: replaced frames ÷ all query frames, in [0, 1].

        Frames without a SeqSLAM candidate count as replaced: their match quality is unknown too.
        """
        return float(np.mean(self.replaced))

    def counts(self) -> dict[str, int]:
        counts = {name: int(np.sum(self.status == s)) for s, name in
                  ((VALIDATED, "validated"), (REJECTED, "rejected"), (NO_CANDIDATE, "no_candidate"))}
        counts["reanchored"] = int(self.reanchored.sum())
        return counts


def vo_distances(poses_query: np.ndarray, poses_reference: np.ndarray, q: int, match: tuple[int, int],
                 references: np.ndarray) -> np.ndarray:
    """VO distance between query frame q and each of `references`, given the validated match m.

    Args:
      poses_query, poses_reference: (Nq, 4, 4), (Nr, 4, 4) T_{k,0} of each experience (`chain_odometry`).
      q: query frame.
      match: (q_m, r_m), the last validated match, taken as the same place.
      references: (J,) int reference frames.
    Returns:
      (J,) float64 ‖translation of T_{r_j, r_m} · T_{q, q_m}⁻¹‖ in metres.
    """
    q_m, r_m = match
    T_qm_q = poses_query[q_m] @ np.linalg.inv(poses_query[q])
    T_rj_rm = poses_reference[references] @ np.linalg.inv(poses_reference[r_m])
    T_rj_q = T_rj_rm @ T_qm_q
    return np.linalg.norm(T_rj_q[:, :3, 3], axis=-1)


def validate_matches(vo_query: np.ndarray, vo_reference: np.ndarray, candidates: np.ndarray, *,
                     threshold: float = 2.0, search_radius: int = 20, search_rate: float = 2.0,
                     start: tuple[int, int] = (0, 0), reanchor_window: int = 0) -> DirectCorrespondences:
    """Validates SeqSLAM candidates with visual odometry (paper §III-A.1).

    Args:
      vo_query: (Nq−1, 4, 4) odometry of the query experience, vo[k] = T_{k+1,k}.
      vo_reference: (Nr−1, 4, 4) odometry of the reference experience.
      candidates: (Nq,) int SeqSLAM reference frame per query frame, −1 where SeqSLAM gave none.
      threshold: e, metres; a candidate with VO distance ≤ e is validated.
      search_radius, search_rate: a replacement is searched among reference frames
        r_m ± (search_radius + ceil(search_rate · (q − q_m))): the window grows with the number of query
        frames since the last validated match so that the true place stays inside it (speeds of the two
        traversals may differ), but stays bounded so that VO drift cannot pull the match far away.
      start: the first validated match (q₀, r₀); both experiences start at the same place.
      reanchor_window: W > 0 enables re-anchoring, an extension of the paper's rule (0, the default,
        is the paper's rule exactly). Once m is stale, because VO drifted or misjudged the first
        metres, every later candidate is rejected and m is never updated again. So when the last W
        query frames all had their candidate rejected, the candidates are checked against each other:
        taking the oldest of them as the same place, if VO validates all the others (distance ≤ e),
        the W candidates are accepted (status VALIDATED, flagged in `reanchored`) and the newest
        becomes m. A wrong SeqSLAM sequence would have to stay VO-consistent for W frames to pass.
    Returns:
      `DirectCorrespondences` for every query frame; frames before start[0] are left unmatched
      (reference −1, status NO_CANDIDATE, distance NaN) and never occur with the default start.
    """
    poses_q = chain_odometry(vo_query)
    poses_r = chain_odometry(vo_reference)
    n_q, n_r = len(poses_q), len(poses_r)
    candidates = np.asarray(candidates)
    if candidates.shape != (n_q,):
        raise ValueError(f"candidates must have shape ({n_q},) (one per query frame), got {candidates.shape}")
    if not np.issubdtype(candidates.dtype, np.integer):
        raise ValueError(f"candidates must be integer frame indices, got dtype {candidates.dtype}")
    bad = np.flatnonzero((candidates < -1) | (candidates >= n_r))
    if bad.size:
        raise ValueError(f"candidates[{bad[0]}] = {candidates[bad[0]]} is not a reference frame "
                         f"(0 … {n_r - 1}) or −1")
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    q0, r0 = int(start[0]), int(start[1])
    if not (0 <= q0 < n_q and 0 <= r0 < n_r):
        raise ValueError(f"start {start} is outside the experiences ({n_q} and {n_r} frames)")

    reference = np.full(n_q, -1, np.int64)
    status = np.full(n_q, NO_CANDIDATE, np.int8)
    distance = np.full(n_q, np.nan)
    candidate_distance = np.full(n_q, np.nan)
    reanchored = np.zeros(n_q, bool)
    reference[q0], status[q0], distance[q0] = r0, VALIDATED, 0.0
    match = (q0, r0)
    rejected_run: list[int] = []  # consecutive query frames whose candidate was rejected
    for q in range(q0 + 1, n_q):
        r_c = int(candidates[q])
        if r_c >= 0:
            d_c = float(vo_distances(poses_q, poses_r, q, match, np.array([r_c]))[0])
            candidate_distance[q] = d_c
            if d_c <= threshold:
                reference[q], status[q], distance[q] = r_c, VALIDATED, d_c
                match = (q, r_c)
                rejected_run = []
                continue
        radius = search_radius + math.ceil(search_rate * (q - match[0]))
        window = np.arange(max(0, match[1] - radius), min(n_r, match[1] + radius + 1))
        d = vo_distances(poses_q, poses_r, q, match, window)
        best = int(np.argmin(d))
        reference[q], distance[q] = window[best], d[best]
        status[q] = REJECTED if r_c >= 0 else NO_CANDIDATE
        rejected_run = rejected_run + [q] if r_c >= 0 else []
        if reanchor_window > 0 and len(rejected_run) >= reanchor_window:
            frames = rejected_run[-reanchor_window:]
            anchor = (frames[0], int(candidates[frames[0]]))
            d_run = np.array([0.0] + [float(vo_distances(poses_q, poses_r, f, anchor,
                                                          np.array([candidates[f]]))[0]) for f in frames[1:]])
            if d_run.max() <= threshold:
                reference[frames], status[frames], distance[frames] = candidates[frames], VALIDATED, d_run
                reanchored[frames] = True
                match = (frames[-1], int(candidates[frames[-1]]))
                rejected_run = []
    return DirectCorrespondences(reference, status, distance, candidates.astype(np.int64), candidate_distance,
                                 reanchored)
