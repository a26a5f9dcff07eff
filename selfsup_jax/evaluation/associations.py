"""Which experiences are compared and which teach frame each repeat frame is localized against.

Pairs (`select_pairs`): Table I's collection times mapped to the nearest experience by 'hour'
metadata, or explicit 'teach:repeat' entries. Keyframes (`keyframes`): 'ground_truth' (nearest true
camera centre; a pure metric test) or 'stage1' (the stage-1 experience graph, or SeqSLAM + VO
validation of the pair alone; no ground truth). `held_out_frames`: frames in no training pair.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from selfsup_jax.data.experience import Dataset, Experience
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.place_recognition.graph import ExperienceGraph
from selfsup_jax.place_recognition.pipeline import match_experiences
from selfsup_jax.place_recognition.validation import DirectCorrespondences

# (teach, repeat) collection hours of the six pairs of the paper's Table I (UTIAS In-the-Dark test set):
# 2-28 09:42-06:44, 4-17 12:29-21:58, 11-4 20:44-12:29, 16-17 21:48-21:58, 17-23 21:58-05:34,
# 28-35 06:44-11:26.
TABLE_I_HOURS = ((9.7, 6.73), (12.48, 21.97), (20.73, 12.48), (21.8, 21.97), (21.97, 5.57), (6.73, 11.43))
ASSOCIATIONS = ("ground_truth", "stage1")


def hour_of(experience: Experience, index: int, count: int) -> float:
    hour = experience.metadata.get("hour")
    if hour is None:
        return 5.0 + 17.0 * index / max(count - 1, 1)
    return float(hour)


def _resolve(dataset: Dataset, token: str, field: str) -> int:
    token = token.strip()
    if token in dataset.names:
        return dataset.index(token)
    try:
        index = int(token)
    except ValueError:
        raise EvaluationError(f"config field '{field}': no experience named {token!r} "
                              f"(known: {dataset.names})") from None
    if not 0 <= index < len(dataset):
        raise EvaluationError(f"config field '{field}': experience index {index} out of range [0, {len(dataset)})")
    return index


def select_pairs(dataset: Dataset, pairs: Any = (), num_pairs: int = 6) -> list[tuple[int, int]]:
    """(teach, repeat) experience indices to evaluate (see module docstring); `pairs` () or 'auto' = Table I."""
    if len(dataset) < 2:
        raise EvaluationError(f"dataset '{dataset.name}': teach & repeat needs two experiences, has {len(dataset)}")
    if pairs == "auto" or len(pairs) == 0:
        hours = np.array([hour_of(e, i, len(dataset)) for i, e in enumerate(dataset)])
        chosen = []
        for teach_hour, repeat_hour in TABLE_I_HOURS:
            teach = int(np.argmin(np.abs(hours - teach_hour)))
            gap = np.abs(hours - repeat_hour)
            gap[teach] = np.inf
            pair = (teach, int(np.argmin(gap)))
            if pair not in chosen:
                chosen.append(pair)
    else:
        chosen = []
        for i, entry in enumerate(pairs):
            parts = str(entry).split(":")
            if len(parts) != 2:
                raise EvaluationError(f"config field 'pairs[{i}]' = {entry!r}: expected 'teach:repeat'")
            teach, repeat = (_resolve(dataset, p, f"pairs[{i}]") for p in parts)
            if teach == repeat:
                raise EvaluationError(f"config field 'pairs[{i}]' = {entry!r}: teach and repeat are the same")
            chosen.append((teach, repeat))
    if num_pairs > 0:
        chosen = chosen[:num_pairs]
    return chosen


def ground_truth_association(teach: Experience, repeat: Experience) -> np.ndarray:
    """(N_repeat,) int64: the teach frame with the nearest camera centre (ground truth; evaluation only)."""
    c_teach = teach.ground_truth()[:, :3, 3]
    c_repeat = repeat.ground_truth()[:, :3, 3]
    return np.argmin(np.linalg.norm(c_repeat[:, None] - c_teach[None], axis=-1), axis=1).astype(np.int64)


def load_stage1_graph(path: str | pathlib.Path, dataset: Dataset) -> ExperienceGraph:
    """The experience graph stored by build_pairs (`correspondences.npz`), over the experiences that
    stage 1 kept: those its data-quality gate left out are not in it (`keyframes` skips them)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: stage-1 correspondences not found (run experiments.build_pairs first, "
                              f"or leave stage1.dir empty to run SeqSLAM + VO validation on each pair)")
    with np.load(path) as data:
        names = [str(n) for n in data["names"]]
        # The kept experiences, in the dataset's order.
        if [n for n in dataset.names if n in names] != names:
            raise EvaluationError(f"{path}: experiences {names} are not among the dataset's {dataset.names} "
                                  f"in its order (stage 1 of another dataset?)")
        direct = {}
        for q, r in data["edges"]:
            tag = f"{q}_{r}"
            direct[(int(q), int(r))] = DirectCorrespondences(
                data[f"reference_{tag}"], data[f"status_{tag}"], data[f"distance_{tag}"],
                data[f"candidate_{tag}"], data[f"candidate_distance_{tag}"])
    return ExperienceGraph([len(e) for e in dataset], direct, names)


def stage1_association_direct(teach: Experience, repeat: Experience, matching_config: Any,
                              cache_root: pathlib.Path) -> np.ndarray:
    """(N_repeat,) teach frame per repeat frame from SeqSLAM + VO validation of this pair alone."""
    config = matching_config.copy_and_resolve_references() if hasattr(matching_config, "copy_and_resolve_references") \
        else matching_config
    # Temporal order does not matter for one pair: the repeat is the query, the teach the reference.
    result = match_experiences(Dataset((teach, repeat), name=f"{teach.name}-{repeat.name}"), config, cache_root)
    return np.asarray(result.direct[(1, 0)].reference, np.int64)


def left_out_by_stage1(graph: ExperienceGraph | None, *experiences: Experience) -> list[str]:
    """Names of the experiences that the stage-1 graph lacks (its data-quality gate left them out)."""
    return [] if graph is None else [e.name for e in experiences if e.name not in graph.names]


def keyframes(associations, dataset: Dataset, teach_index: int, repeat_index: int, live_frames: np.ndarray,
               graph, config: Any, cache_root: pathlib.Path) -> dict[str, np.ndarray]:
    """{association: (F,) teach frame of each evaluated repeat frame}; 'stage1' is missing when the
    stage-1 graph lacks the teach or the repeat experience (`left_out_by_stage1`)."""
    teach, repeat = dataset[teach_index], dataset[repeat_index]
    keyframes = {}
    for association in associations:
        if association == "ground_truth":
            frames = ground_truth_association(teach, repeat)
        elif graph is not None:
            if left_out_by_stage1(graph, teach, repeat):
                continue
            frames = graph.correspondence(graph.names.index(repeat.name), graph.names.index(teach.name)).frames
        else:
            frames = stage1_association_direct(teach, repeat, config.stage1.matching, cache_root)
        keyframes[association] = np.asarray(frames, np.int64)[live_frames]
    return keyframes


def held_out_frames(path: pathlib.Path, dataset: Dataset) -> dict[str, np.ndarray]:
    """Per experience, (N,) bool: frames that appear in no training pair (as source or target)."""
    pairs = read_pairs(path)
    used = {e.name: np.zeros(len(e), bool) for e in dataset}
    for names, frames in ((pairs.source_experience, pairs.source_frame),
                          (pairs.target_experience, pairs.target_frame)):
        for name in np.unique(names):
            if name not in used:
                raise EvaluationError(f"{path}: names experience '{name}', which is not in the dataset")
            used[name][frames[names == name]] = True
    return {name: ~mask for name, mask in used.items()}
