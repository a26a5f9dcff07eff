"""Sampling training and validation image pairs from the experience graph.

Every ordered pair of distinct experiences (a, b) contributes candidate pairs (a, f, b, M_ab[f]) where
M_ab is the graph correspondence (direct for neighbours, composed along the minimum-cost path
otherwise). Candidates are stratified by the experience gap |a − b| and every gap gets an equal share
of the pairs, so that far-apart experiences (dawn vs night) are represented as well as neighbours.

Training and validation use disjoint parts of the route: the route is cut into `num_blocks` blocks by
each frame's place, measured as its corresponding frame in experience 0 (from the graph, no ground
truth), and a few evenly spread blocks are held out for validation. A pair belongs to a split only when
both its source and its target lie in that split's blocks, so no image is shared between the splits.
Frames within `skip_frames` of either end of an experience are never used as sources, and frames
that the data-quality gate marks unusable (`usable`) are neither sources nor targets.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from selfsup_jax.data.pairs import Pairs
from selfsup_jax.place_recognition.graph import Correspondence, ExperienceGraph


def _validation_blocks(num_blocks: int, val_fraction: float) -> np.ndarray:
    """(num_blocks,) bool: held-out blocks, evenly spread along the route, none at either end."""
    count = int(round(val_fraction * num_blocks))
    if val_fraction > 0:
        count = max(1, count)
    if count >= num_blocks:
        raise ValueError(f"val_fraction={val_fraction} leaves no training blocks out of {num_blocks}")
    held = np.zeros(num_blocks, bool)
    if count:
        held[np.floor((np.arange(count) + 0.5) * num_blocks / count).astype(int)] = True
    return held


def _allocate(quota: int, sizes: np.ndarray) -> np.ndarray:
    """Splits `quota` as evenly as possible over strata of the given sizes (water filling)."""
    take = np.zeros(len(sizes), np.int64)
    remaining = quota
    open_ = sizes > 0
    while remaining > 0 and open_.any():
        share = max(1, remaining // int(open_.sum()))
        for s in np.flatnonzero(open_):
            extra = min(share, sizes[s] - take[s], remaining)
            take[s] += extra
            remaining -= extra
            if take[s] == sizes[s]:
                open_[s] = False
            if remaining == 0:
                break
    return take


def candidate_pairs(graph: ExperienceGraph, skip_frames: int = 5, num_blocks: int = 20,
                    val_fraction: float = 0.1, usable: Sequence[np.ndarray] | None = None
                    ) -> dict[str, dict[str, np.ndarray]]:
    """All candidate pairs of each split, as columns.

    `usable`: optional per experience (N,) bool; a pair needs both its frames usable (all are when None).

    Returns:
      {'train' | 'val': {'source', 'source_frame', 'target', 'target_frame', 'hops': (P,) int64,
      'path_cost': (P,) float64}} with experience indices.
    """
    num = len(graph.lengths)
    if num < 2:
        raise ValueError("pair sampling needs at least two experiences")
    held = _validation_blocks(num_blocks, val_fraction)
    if usable is None:
        usable = [np.ones(n, bool) for n in graph.lengths]
    usable = [np.asarray(u, bool) for u in usable]
    if [u.shape for u in usable] != [(n,) for n in graph.lengths]:
        raise ValueError(f"usable masks have shapes {[u.shape for u in usable]}, the experiences "
                         f"{[(n,) for n in graph.lengths]} frames")
    correspondences: dict[tuple[int, int], Correspondence] = {}
    for a in range(num):
        for b in range(num):
            if a != b:
                correspondences[(a, b)] = graph.correspondence(a, b)
    # Place of a frame = its corresponding frame in experience 0, as a fraction of the route.
    n0 = graph.lengths[0]
    place = [np.arange(n0)] + [correspondences[(e, 0)].frames for e in range(1, num)]
    block = [np.minimum((p + 0.5) * num_blocks // n0, num_blocks - 1).astype(int) for p in place]
    in_val = [held[b] for b in block]

    columns = {split: {k: [] for k in ("source", "source_frame", "target", "target_frame", "hops",
                                       "path_cost")} for split in ("train", "val")}
    for (a, b), corr in correspondences.items():
        n_a = graph.lengths[a]
        frames = np.arange(skip_frames, n_a - skip_frames)
        frames = frames[usable[a][frames]]
        if frames.size == 0:
            continue
        targets = corr.frames[frames]
        for split, want in (("train", False), ("val", True)):
            keep = (in_val[a][frames] == want) & (in_val[b][targets] == want) & usable[b][targets]
            cols = columns[split]
            cols["source"].append(np.full(keep.sum(), a))
            cols["source_frame"].append(frames[keep])
            cols["target"].append(np.full(keep.sum(), b))
            cols["target_frame"].append(targets[keep])
            cols["hops"].append(np.full(keep.sum(), corr.hops))
            cols["path_cost"].append(np.full(keep.sum(), corr.cost))
    out = {}
    for split, cols in columns.items():
        out[split] = {k: (np.concatenate(v) if v else np.zeros(0)).astype(
            np.float64 if k == "path_cost" else np.int64) for k, v in cols.items()}
    return out


def sample_pairs(graph: ExperienceGraph, num_train: int = 10_000, num_val: int = 1_000, *, seed: int = 0,
                 skip_frames: int = 5, num_blocks: int = 20, val_fraction: float = 0.1,
                 usable: Sequence[np.ndarray] | None = None) -> tuple[Pairs, Pairs, dict]:
    """Samples training and validation pairs, stratified by experience gap, without repetition.

    Args:
      graph: experience graph with direct correspondences.
      num_train, num_val: pairs wanted; fewer are returned when there are fewer candidates (the info
        dict says how many were available).
      seed: sampling seed.
      skip_frames: frames at each end of an experience never used as sources.
      num_blocks, val_fraction: the route split into blocks, of which about val_fraction are held out.
      usable: optional per experience (N,) bool frames that may be in a pair (the data-quality gate's).
    Returns:
      (train, val, info): manifests with experience names, and {'train'|'val': {'available', 'sampled',
      'per_gap': {gap: sampled}, 'available_per_gap': {gap: candidates}}}.
    """
    rng = np.random.default_rng(seed)
    candidates = candidate_pairs(graph, skip_frames, num_blocks, val_fraction, usable)
    names = np.asarray(graph.names)
    manifests, info = [], {}
    for split, wanted in (("train", num_train), ("val", num_val)):
        cols = candidates[split]
        gap = np.abs(cols["source"] - cols["target"])
        gaps = np.unique(gap)
        sizes = np.array([np.sum(gap == g) for g in gaps], np.int64)
        take = _allocate(int(wanted), sizes)
        chosen = np.concatenate([rng.choice(np.flatnonzero(gap == g), size=t, replace=False)
                                 for g, t in zip(gaps, take)] or [np.zeros(0, np.int64)]).astype(np.int64)
        chosen = rng.permutation(chosen)
        manifests.append(Pairs(names[cols["source"][chosen]], cols["source_frame"][chosen],
                               names[cols["target"][chosen]], cols["target_frame"][chosen],
                               cols["path_cost"][chosen], cols["hops"][chosen]))
        info[split] = {"available": int(len(gap)), "sampled": int(len(chosen)),
                       "per_gap": {int(g): int(t) for g, t in zip(gaps, take)},
                       "available_per_gap": {int(g): int(n) for g, n in zip(gaps, sizes)}}
    return manifests[0], manifests[1], info
