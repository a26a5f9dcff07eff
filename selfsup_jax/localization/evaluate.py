"""Teach & repeat evaluation across lighting change: the paper's Table I on a multi-experience dataset.

For each (teach, repeat) pair of experiences, every evaluated repeat (live) frame is localized against
its teach (map) keyframe with each method; the estimate T_map_live is compared with ground truth
through `geometry.path_errors` in the vehicle frame.

Pairs (`config.pairs`): empty (or 'auto') takes the collection times of Table I's six teach-repeat pairs
(`TABLE_I_HOURS`) and maps each to the experience whose metadata 'hour' is nearest (a repeat never
equals its teach; without 'hour' metadata the experience index is spread over 05:00–22:00 as a proxy).
An explicit list of 'teach:repeat' entries (names or indices) overrides it.

Keyframe association (`config.associations`):
  'ground_truth' — the teach frame whose camera centre is nearest to the repeat frame's (a pure metric
                   test of the features);
  'stage1'       — the frame map of the experience graph from stage 1 (`correspondences.npz` of
                   build_pairs, composed along the minimum-cost path), or, when no stage-1 folder is
                   given, SeqSLAM + VO validation run on the pair itself: no ground truth at all.

Methods: 'learned' (the workdir's checkpoint), 'orb', 'sift', 'akaze' — the classical ones through
the same disparity, 3-D points and `ransac_pose` settings; 'orb:500' sets a keypoint budget.
Always evaluated next to them, with no configuration, features or OpenCV: 'identity' ("identity (no
motion)" in the tables), the trivial estimate T_map_live = I on every frame (success on every frame,
0 inliers). A figure the identity also reaches shows nothing about a method. It is listed under
report.json's `reference_methods`, not `methods`.

Metrics per pair and method: lateral error Δy (m) and heading error Δθ (deg) as RMSE over the
successfully localized frames (median absolute values are in report.json too), median inlier count
over all evaluated frames, success rate (RANSAC success: at least `min_inliers` inliers), and against
the identity: the slopes of estimated against true lateral offset and heading (least squares through
the origin over the successful frames; offsets of T_map_live in the vehicle frame, `metrics`; 1 is
perfect, 0 is the identity), the share of all frames whose |Δy| is below the identity's on the same
frame, and Δy RMSE ÷ the identity's Δy RMSE on the same successful frames. When the training manifest is given, the same metrics are
also reported on the frames whose teach and repeat images never appeared in a training pair
('held-out').

Outputs in OUT (written to a temporary folder, then renamed): report.md, report.json, frames.npz (per
frame results), inliers_<assoc>_<teach>_<repeat>.png, errors_<assoc>_{lateral,heading}.png,
offsets_<assoc>_<teach>_<repeat>_<method>.png (estimated against true lateral offset).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax import atomic, plotting
from selfsup_jax.data.disparity import DisparityCache, default_cache_dir
from selfsup_jax.data.experience import Dataset, Experience
from selfsup_jax.data.folder import staged_folder
from selfsup_jax.data.loading import load_dataset
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.data.transforms import invert
from selfsup_jax.geometry import StereoCamera, path_errors
from selfsup_jax.localization import classical, metrics
from selfsup_jax.localization.localize import (
    LocalizationSettings,
    keypoint_points,
    localize,
    localize_dense,
    pose_from_matches,
)
from selfsup_jax.progress import Progress

# (teach, repeat) collection hours of the six pairs of the paper's Table I (UTIAS In-the-Dark test set):
# 2-28 09:42-06:44, 4-17 12:29-21:58, 11-4 20:44-12:29, 16-17 21:48-21:58, 17-23 21:58-05:34,
# 28-35 06:44-11:26.
TABLE_I_HOURS = ((9.7, 6.73), (12.48, 21.97), (20.73, 12.48), (21.8, 21.97), (21.97, 5.57), (6.73, 11.43))
ASSOCIATIONS = ("ground_truth", "stage1")
REPORT_MD, REPORT_JSON, FRAMES_NPZ = "report.md", "report.json", "frames.npz"
# The trivial "no motion" answer, evaluated on every pair and association next to the methods.
IDENTITY, IDENTITY_LABEL = "identity", "identity (no motion)"


class EvaluationError(ValueError):
    """A missing input or an inconsistent evaluation setting, naming the file or field."""


# --------------------------------------------------------------------------------------------------
# Pairs and keyframe association


def _hour(experience: Experience, index: int, count: int) -> float:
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
        hours = np.array([_hour(e, i, len(dataset)) for i, e in enumerate(dataset)])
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


def load_stage1_graph(path: str | pathlib.Path, dataset: Dataset):
    """The experience graph stored by build_pairs (`correspondences.npz`)."""
    from selfsup_jax.place_recognition.graph import ExperienceGraph
    from selfsup_jax.place_recognition.validation import DirectCorrespondences

    path = pathlib.Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: stage-1 correspondences not found (run experiments.build_pairs first, "
                              f"or leave stage1.dir empty to run SeqSLAM + VO validation on each pair)")
    with np.load(path) as data:
        names = [str(n) for n in data["names"]]
        if names != dataset.names:
            raise EvaluationError(f"{path}: experiences {names} do not match the dataset's {dataset.names}")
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
    from selfsup_jax.place_recognition.pipeline import match_experiences

    config = matching_config.copy_and_resolve_references() if hasattr(matching_config, "copy_and_resolve_references") \
        else matching_config
    # Temporal order does not matter for one pair: the repeat is the query, the teach the reference.
    result = match_experiences(Dataset((teach, repeat), name=f"{teach.name}-{repeat.name}"), config, cache_root)
    return np.asarray(result.direct[(1, 0)].reference, np.int64)


# --------------------------------------------------------------------------------------------------
# Methods


def _pad_batch(arrays: Sequence[np.ndarray], size: int) -> np.ndarray:
    """Stacks up to `size` arrays, repeating the last so every batch has one shape (one compile)."""
    items = list(arrays) + [arrays[-1]] * (size - len(arrays))
    return np.stack(items)


@functools.partial(jax.jit, static_argnames=("settings",))
def _localize_batch(map_f, live_f, map_d, live_d, camera, keys, *, settings):
    """`localize` over a batch of (map, live) frames: every argument but camera has a leading (B,)."""
    one = lambda m, l, md, ld, k: localize(m, l, md, ld, camera, k, settings)
    return jax.vmap(one)(map_f, live_f, map_d, live_d, keys)


@functools.partial(jax.jit, static_argnames=("settings", "temperature", "eps"))
def _localize_dense_batch(map_f, live_f, map_d, live_d, camera, keys, *, settings, temperature, eps):
    """`localize_dense` over a batch of (map, live) frames (leading (B,) on all but camera)."""
    one = lambda m, l, md, ld, k: localize_dense(m, l, md, ld, camera, k, settings, temperature, eps)
    return jax.vmap(one)(map_f, live_f, map_d, live_d, keys)


@functools.partial(jax.jit, static_argnames=("settings",))
def _classical_batch(map_kp, live_kp, matches, map_d, live_d, camera, keys, *, settings):
    """Classical matches through the shared pipeline, batched: (B, K, 2) keypoints, (B, K) matches."""

    def one(map_kp, live_kp, matches, map_d, live_d, key):
        live_pts, live_valid = keypoint_points(live_kp, live_d, camera, settings)
        map_pts, map_valid = keypoint_points(map_kp, map_d, camera, settings)
        weights = jnp.ones(live_kp.shape[:1], jnp.float32)
        return pose_from_matches(live_pts, live_valid, map_pts, map_valid, matches, weights, camera, key, settings)

    return jax.vmap(one)(map_kp, live_kp, matches, map_d, live_d, keys)


LEARNED_SPECS = ("learned", "learned_sparse")


class LearnedMethod:
    """The network's features (`inference.make_extractor`), matched by `settings.matcher`.

    'dense' (`localize.localize_dense`): map frames keep their descriptor block maps
    (`inference.DenseFeatures`) and every live keypoint is searched over them; 'sparse'
    (`localize.localize`): mutual nearest neighbours between the two frames' keypoints.
    """

    name = "learned"

    def __init__(self, params: Any, model_config: Any, settings: LocalizationSettings, batch_size: int):
        from selfsup_jax.extractor.inference import make_extractor

        self.dense = settings.matcher == "dense"
        self.extractor = make_extractor(params, model_config)
        self.dense_extractor = make_extractor(params, model_config, dense=True) if self.dense else None
        self.temperature = float(settings.dense_temperature or model_config.get("matching_temperature", 0.01))
        self.eps = float(model_config.get("descriptor_eps", 1e-6))
        self.settings, self.batch_size = settings, batch_size

    def features(self, images: Sequence[np.ndarray], keys: Sequence[Any] = ()) -> list:
        # Map keyframes (keys ('map', k)) keep their block maps for dense matching; live frames too when
        # the cycle check searches back over them.
        keep_maps = self.dense and keys and (keys[0][0] == "map" or self.settings.cycle_check_px > 0)
        extractor = self.dense_extractor if keep_maps else self.extractor
        out = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start:start + self.batch_size]
            f = jax.device_get(extractor(_pad_batch(chunk, self.batch_size)))
            out.extend(jax.tree_util.tree_map(lambda x, i=i: x[i], f) for i in range(len(chunk)))
        return out

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys):
        b = self.batch_size
        stack = lambda fs: jax.tree_util.tree_map(lambda *xs: _pad_batch(xs, b), *fs)
        args = (stack(map_features), stack(live_features), _pad_batch(map_disp, b), _pad_batch(live_disp, b),
                camera, _pad_batch(keys, b))
        if self.dense:
            return jax.device_get(_localize_dense_batch(*args, settings=self.settings,
                                                        temperature=self.temperature, eps=self.eps))
        return jax.device_get(_localize_batch(*args, settings=self.settings))


class ClassicalMethod:
    """OpenCV keypoints and matching, then `keypoint_points` + `pose_from_matches`.

    Variants of one detector ('sift', 'sift:128') share its detections: the detector runs once per
    image with the largest budget and a variant keeps the strongest `max_keypoints` of them (OpenCV
    ranks its own `nfeatures` the same way, by response).
    """

    def __init__(self, spec: str, settings: LocalizationSettings, max_keypoints: int, ratio: float,
                 batch_size: int, shared: dict):
        method, _, budget = spec.partition(":")
        self.name, self.method = spec, method
        self.max_keypoints = int(budget) if budget else int(max_keypoints)
        self.shared = shared  # {'budget': int, 'detector': cv2.Feature2D, 'cache': {key: ClassicalFeatures}}
        self.settings, self.ratio, self.batch_size = settings, ratio, batch_size

    def features(self, images: Sequence[np.ndarray], keys: Sequence[Any]) -> list:
        cache, budget = self.shared["cache"], self.shared["budget"]
        if "detector" not in self.shared:
            self.shared["detector"] = classical.make_detector(self.method, budget)
        out = []
        for image, key in zip(images, keys):
            if key not in cache:
                cache[key] = classical.detect(self.method, self.shared["detector"], image, budget)
            full = cache[key]
            k = self.max_keypoints
            out.append(classical.ClassicalFeatures(full.keypoints[:k], full.descriptors[:k], min(full.count, k)))
        return out

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys):
        matches = [classical.match(self.method, live, map_, self.ratio)
                   for map_, live in zip(map_features, live_features)]
        b = self.batch_size
        return jax.device_get(_classical_batch(
            _pad_batch([f.keypoints for f in map_features], b), _pad_batch([f.keypoints for f in live_features], b),
            _pad_batch(matches, b), _pad_batch(map_disp, b), _pad_batch(live_disp, b), camera, _pad_batch(keys, b),
            settings=self.settings))


# --------------------------------------------------------------------------------------------------
# Metrics and report


def summarize(success: np.ndarray, num_inliers: np.ndarray, lateral: np.ndarray, heading: np.ndarray, *,
              true_offset: tuple[np.ndarray, np.ndarray] | None = None,
              estimated_offset: tuple[np.ndarray, np.ndarray] | None = None,
              identity_lateral: np.ndarray | None = None) -> dict:
    """Table I metrics of one pair and method from per-frame results (heading in radians).

    Args:
      success, num_inliers: (F,) per-frame RANSAC success and inlier count.
      lateral, heading: (F,) path errors (`frame_errors`), metres and radians.
      true_offset: optional ((F,) lateral m, (F,) yaw rad) of the true relative poses in the vehicle
        frame (`metrics.vehicle_offsets`); with `estimated_offset`, gives the slopes.
      estimated_offset: optional, the same of the estimates.
      identity_lateral: optional (F,) lateral errors of the identity estimate on the same frames; gives
        the share of frames better than the identity and the RMSE ratio (both RMSEs over the successes).
    Returns:
      dict of frames, successes, success_rate, median_inliers, lateral_rmse_m, heading_rmse_deg,
      lateral_median_abs_m, heading_median_abs_deg and (None where undefined or not given)
      lateral_slope / heading_slope (least squares through the origin of estimated against true
      lateral offset / yaw over the successful frames: 1 is perfect, 0 is the identity),
      share_lateral_below_identity (share of all frames, failed ones counting as not below, whose
      |lateral error| is below the identity's) and lateral_rmse_over_identity (lateral_rmse_m ÷ the
      identity's lateral RMSE over the same successful frames).
    """
    n = int(success.size)
    ok = success.astype(bool)
    lat, head = lateral[ok], np.degrees(heading[ok])

    def rmse(x):
        return float(np.sqrt(np.mean(x * x))) if x.size else None

    def median_abs(x):
        return float(np.median(np.abs(x))) if x.size else None

    lateral_slope = heading_slope = share = ratio = None
    if true_offset is not None and estimated_offset is not None:
        lateral_slope = metrics.slope_through_origin(estimated_offset[0], true_offset[0], ok)
        heading_slope = metrics.slope_through_origin(estimated_offset[1], true_offset[1], ok)
    if identity_lateral is not None:
        share = metrics.share_below(lateral, identity_lateral, ok)
        # On the same (successful) frames as the method's RMSE, so that succeeding only on easy frames
        # does not flatter the ratio.
        identity_rmse = rmse(np.asarray(identity_lateral, np.float64)[ok])
        if rmse(lat) is not None and identity_rmse:
            ratio = rmse(lat) / identity_rmse
    return {
        "frames": n,
        "successes": int(ok.sum()),
        "success_rate": float(ok.mean()) if n else None,
        "median_inliers": float(np.median(num_inliers)) if n else None,
        "lateral_rmse_m": rmse(lat),
        "heading_rmse_deg": rmse(head),
        "lateral_median_abs_m": median_abs(lat),
        "heading_median_abs_deg": median_abs(head),
        "lateral_slope": lateral_slope,
        "heading_slope": heading_slope,
        "share_lateral_below_identity": share,
        "lateral_rmse_over_identity": ratio,
    }


def _fmt(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def format_tables(report: dict, association: str, subset: str = "all") -> str:
    """Markdown: a Table I layout (methods × pairs) and a long layout (one row per pair and method)."""
    results = report["results"][association][subset]
    pairs = report["pairs"]
    # The reference rows (the identity) first, under their labels; reports written before them have none.
    labels = dict(report.get("reference_methods", {})) | {m: m for m in report["methods"]}
    header = "| method | " + " | ".join(
        f"{p['teach']}→{p['repeat']} ({p['teach_label']}→{p['repeat_label']}) Δy / Δθ / inliers / success"
        for p in pairs) + " |"
    lines = [header, "|" + "---|" * (len(pairs) + 1)]
    for m, label in labels.items():
        cells = []
        for p in pairs:
            r = results[p["key"]].get(m)
            if r is None:
                cells.append("n/a")
                continue
            succ = None if r["success_rate"] is None else 100 * r["success_rate"]
            cells.append(f"{_fmt(r['lateral_rmse_m'], '.3f')} / {_fmt(r['heading_rmse_deg'], '.2f')} / "
                         f"{_fmt(r['median_inliers'], '.0f')} / {_fmt(succ, '.0f')}%")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    long = ["| pair | method | frames | Δy RMSE (m) | Δy RMSE ÷ identity's | Δθ RMSE (deg) | Δy slope | "
            "Δθ slope | share Δy below identity | median inliers | success |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in pairs:
        for m, label in labels.items():
            r = results[p["key"]].get(m)
            if r is None:
                long.append(f"| {p['teach']}→{p['repeat']} | {label} | – |" + " n/a |" * 8)
                continue
            succ = None if r["success_rate"] is None else 100 * r["success_rate"]
            share = r.get("share_lateral_below_identity")
            share = "–" if share is None else f"{100 * share:.0f}%"
            long.append(f"| {p['teach']}→{p['repeat']} | {label} | {r['frames']} | "
                        f"{_fmt(r['lateral_rmse_m'], '.3f')} | "
                        f"{_fmt(r.get('lateral_rmse_over_identity'), '.2f')} | {_fmt(r['heading_rmse_deg'], '.2f')} | "
                        f"{_fmt(r.get('lateral_slope'), '.2f')} | {_fmt(r.get('heading_slope'), '.2f')} | "
                        f"{share} | "
                        f"{_fmt(r['median_inliers'], '.0f')} | {_fmt(succ, '.1f')}% |")
    return "\n".join(lines) + "\n\n" + "\n".join(long) + "\n"


def format_report(report: dict) -> str:
    """The whole report.md text."""
    out = ["# Teach & repeat localization", "",
           f"Data: `{report['data']}`; checkpoint: `{report.get('checkpoint') or 'none'}`; "
           f"frames per repeat: every {report['frame_stride']}. Δy, Δθ: RMSE over successful frames; "
           "inliers: median inliers over all frames; success: RANSAC success rate. "
           f"'{IDENTITY_LABEL}' is the trivial estimate T_map_live = I on every frame: a figure it also "
           "reaches says nothing about a method. Δy / Δθ slope: least squares through the origin of the "
           "estimated against the true lateral offset / heading of T_map_live in the vehicle frame, over the "
           "successful frames (1 = right, 0 = the identity's answer); share Δy below identity: frames, out of "
           "all (failures count as not below), whose |Δy| is below the identity's on the same frame; Δy RMSE ÷ "
           "identity's: both over the method's successful frames.", ""]
    for note in report.get("notes", []):
        out.append(f"- {note}")
    if report.get("notes"):
        out.append("")
    for association in report["associations"]:
        for subset in report["results"][association]:
            title = {"all": "all evaluated frames",
                     "held_out": "held-out frames (teach and repeat images in no training pair)"}[subset]
            out += [f"## Association: {association} — {title}", "", format_tables(report, association, subset)]
    return "\n".join(out)


def _file_part(name: str) -> str:
    """A method name as part of a file name ('orb:500' → 'orb_500')."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _offset_plot(out: pathlib.Path, frames: dict, report: dict, association: str, pair: dict, method: str) -> None:
    """offsets_<assoc>_<pair>_<method>.png: estimated against true lateral offset of the successful frames."""
    prefix = f"{association}/{pair['key']}"
    if f"{prefix}/true_lateral" not in frames or f"{prefix}/{method}/estimated_lateral" not in frames:
        return  # frames.npz from before the offsets were stored
    ok = frames[f"{prefix}/{method}/success"].astype(bool)
    result = report["results"][association]["all"].get(pair["key"], {}).get(method, {})
    label = f"successes {int(ok.sum())}/{ok.size}, slope {_fmt(result.get('lateral_slope'), '.2f')}"
    plotting.save_png(out / f"offsets_{association}_{pair['key']}_{_file_part(method)}.png", plotting.scatter_plot(
        {label: (frames[f"{prefix}/true_lateral"][ok], frames[f"{prefix}/{method}/estimated_lateral"][ok])},
        f"lateral offset: {method}, {pair['teach']}->{pair['repeat']} ({association})",
        "true lateral offset (m, vehicle y)", "estimated lateral offset (m)", diagonal=True))


def _plots(out: pathlib.Path, frames: dict, report: dict, min_inliers: int) -> None:
    methods = report["methods"]
    references = list(report.get("reference_methods", {}))
    for association in report["associations"]:
        lateral, heading = {}, {}
        for p in report["pairs"]:
            series = {}
            for m in references + methods:
                key = f"{association}/{p['key']}/{m}"
                if f"{key}/num_inliers" not in frames:
                    continue
                ok = frames[f"{key}/success"]
                label = report["reference_methods"][m] if m in references else m
                lateral.setdefault(label, []).append(np.abs(frames[f"{key}/lateral"][ok]))
                heading.setdefault(label, []).append(np.abs(np.degrees(frames[f"{key}/heading"][ok])))
                if m in references:
                    continue  # no inliers and its offsets are 0
                x = frames[f"{association}/{p['key']}/frames"]
                series[m] = (x, frames[f"{key}/num_inliers"])
                _offset_plot(out, frames, report, association, p, m)
            if series:
                x = frames[f"{association}/{p['key']}/frames"]
                series["min inliers"] = (x, np.full(len(x), float(min_inliers)))
                plotting.save_png(out / f"inliers_{association}_{p['key']}.png", plotting.line_plot(
                    series, f"inliers: teach {p['teach']}, repeat {p['repeat']} ({association})",
                    "repeat frame", "inliers"))
        for name, values, unit, clip in (("lateral", lateral, "m", 0.5), ("heading", heading, "deg", 5.0)):
            if values:
                groups = {m: np.clip(np.concatenate(v), 0, clip) for m, v in values.items()}
                plotting.save_png(out / f"errors_{association}_{name}.png", plotting.histogram(
                    groups, bins=25, title=f"|{name} error|, successes, all pairs ({association})",
                    xlabel=f"{unit} (clipped at {clip})"))


def _json_ready(value):
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------------------------------
# Trained networks


def config_differences(saved: Any, requested: Any, prefix: str = "") -> list[str]:
    """'field: saved → requested' for every leaf that differs between two (nested) configs."""
    as_dict = lambda c: c.to_dict() if hasattr(c, "to_dict") else dict(c)
    saved, requested = as_dict(saved), as_dict(requested)
    out = []
    for key in sorted(set(saved) | set(requested)):
        a, b = saved.get(key, "<missing>"), requested.get(key, "<missing>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{name}.")
        elif (list(a) if isinstance(a, (list, tuple)) else a) != (list(b) if isinstance(b, (list, tuple)) else b):
            out.append(f"{name}: {a!r} (saved) vs {b!r} (requested)")
    return out


def _shape_mismatches(checkpoint_dir: pathlib.Path, config: Any) -> list[str]:
    """Parameter arrays whose shape in the checkpoint differs from the network that `config` builds."""
    import orbax.checkpoint as ocp

    from selfsup_jax.training.state import create_state

    expected = jax.eval_shape(lambda: create_state(config, jax.random.key(0))[0]).params
    try:
        metadata = ocp.StandardCheckpointer().metadata(checkpoint_dir / "state")
        saved = metadata.item_metadata.tree["params"]
    except Exception:  # the metadata layout is Orbax's; without it only the original error remains
        return []
    flat_saved = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(saved)}
    out = []
    first = flat_saved.get("['encoder']['conv1_1']['kernel']")
    if first is not None and len(getattr(first, "shape", ())) == 4:
        # VGG16's first block has 64 channels at width 1: the saved count reveals the trained width.
        implied = first.shape[-1] / 64
        if abs(implied - float(config.model.width)) > 0.5 / 64:
            out.append(f"model.width: the checkpoint's conv1_1 has {first.shape[-1]} channels (width ≈ "
                       f"{implied:g}) but the config says {config.model.width}")
    for path, leaf in jax.tree_util.tree_leaves_with_path(expected):
        name = jax.tree_util.keystr(path)
        shape = tuple(getattr(flat_saved.get(name), "shape", ()) or ())
        if name not in flat_saved:
            out.append(f"{name}: missing in the checkpoint")
        elif shape != tuple(leaf.shape):
            out.append(f"{name}: {shape} in the checkpoint vs {tuple(leaf.shape)} from the config")
    return out


def load_learned(workdir: str | pathlib.Path, which: str = "best", requested_model: Any = None):
    """The trained network of a work directory (`training.checkpoints.Trained`), with clear errors.

    Args:
      workdir: training work directory (config.json, checkpoints/).
      which: 'best' or 'latest'.
      requested_model: optional model config the caller expects; any field that differs from the
        saved config.json's model section is an error naming it.
    """
    from selfsup_jax.training import checkpoints

    workdir = pathlib.Path(workdir)
    config_path = workdir / checkpoints.CONFIG_FILE
    if not config_path.is_file():
        raise EvaluationError(f"{config_path}: not found; {workdir} is not a training work directory "
                              f"(run experiments.train first)")
    saved = checkpoints.read_config(workdir)
    if requested_model is not None:
        differences = config_differences(saved.model, requested_model, "model.")
        if differences:
            raise EvaluationError(f"{config_path}: the checkpoint was trained with a different model config: "
                                  + "; ".join(differences))
    directory = workdir / checkpoints.CHECKPOINT_DIR
    if not directory.is_dir() or not any(p.name.isdigit() for p in directory.iterdir()):
        raise EvaluationError(f"{directory}: no checkpoint found (train first: python -m experiments.train "
                              f"--workdir={workdir} ...)")
    try:
        return checkpoints.load_trained(workdir, which)
    except (ValueError, TypeError, KeyError) as e:
        step_dirs = sorted((p for p in directory.iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
        mismatches = _shape_mismatches(step_dirs[-1], saved) if step_dirs else []
        if mismatches:
            raise EvaluationError(
                f"{step_dirs[-1]}: the checkpoint does not fit the network described by {config_path} "
                f"(model section {saved.model.to_dict()}): " + "; ".join(mismatches[:5])) from e
        raise


def export_next_to(trained) -> pathlib.Path:
    """The jax.export extractor in the folder of a loaded checkpoint (written if missing or damaged).

    Nothing else is written: the checkpoint's CHECKSUMS.json is the training's to write (a checkpoint
    without one stays unverified until the training resumes from it), so a read-only checkpoint with an
    intact extractor is never written to.
    """
    from selfsup_jax.extractor import export
    from selfsup_jax.training import checkpoints

    checkpoints.write_extractor(trained.path, trained.params, trained.config.model)
    return pathlib.Path(trained.path) / export.FILENAME


# --------------------------------------------------------------------------------------------------
# The evaluation


def _held_out_frames(path: pathlib.Path, dataset: Dataset) -> dict[str, np.ndarray]:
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


def build_methods(config: Any, settings: LocalizationSettings, learned: dict[str, tuple[Any, Any]]):
    """Method objects by name, in table order (unavailable ones map to the reason, a str), and the
    detection caches shared by the variants of each classical detector ({method: {...}}).

    'learned' in `config.methods` stands for every entry of `learned` ({name: (params, model config)}),
    matched with `settings.matcher`; 'learned_sparse' adds a row '<name>_sparse' per entry with
    mutual-nearest-neighbour matching of the two frames' own keypoints.
    """
    methods: dict[str, Any] = {}
    budgets: dict[str, int] = {}
    for spec in config.methods:
        method, _, budget = spec.partition(":")
        if spec not in LEARNED_SPECS:
            if method not in classical.METHODS:
                raise EvaluationError(f"config field 'methods': unknown method {spec!r} (known: learned, "
                                      f"{', '.join(classical.METHODS)}, optionally 'name:budget')")
            budgets[method] = max(budgets.get(method, 0), int(budget) if budget else int(config.classical.max_keypoints))
    shared = {method: {"budget": b, "cache": {}} for method, b in budgets.items()}
    for spec in config.methods:
        if spec in LEARNED_SPECS:
            if not learned:
                raise EvaluationError(f"method '{spec}' needs trained parameters (a workdir with a checkpoint)")
            sparse = spec == "learned_sparse"
            for name, (params, model_config) in learned.items():
                methods[f"{name}_sparse" if sparse else name] = LearnedMethod(
                    params, model_config, dataclasses.replace(settings, matcher="sparse") if sparse else settings,
                    int(config.batch_size))
            continue
        method = spec.partition(":")[0]
        if not classical.available(method):
            methods[spec] = f"not available in this OpenCV build (cv2 has no {method.upper()}_create)"
            continue
        methods[spec] = ClassicalMethod(spec, settings, int(config.classical.max_keypoints),
                                        float(config.classical.ratio), int(config.batch_size), shared[method])
    return methods, shared


def frame_errors(T_map_live: np.ndarray, T_world_map: np.ndarray, T_world_live: np.ndarray,
                 T_sv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Path-following errors of estimated live-in-map poses against ground truth.

    Args:
      T_map_live: (F, 4, 4) estimates (live camera → map camera).
      T_world_map, T_world_live: (F, 4, 4) true camera poses of the map keyframes and live frames.
      T_sv: (4, 4) vehicle → sensor.
    Returns:
      (longitudinal, lateral, heading), each (F,) float64: metres, metres, radians (vehicle frame).
    """
    T_gt = invert(T_world_map) @ T_world_live
    errors = path_errors(jnp.asarray(T_map_live, jnp.float32), jnp.asarray(T_gt, jnp.float32),
                         jnp.asarray(T_sv, jnp.float32))
    return tuple(np.asarray(x, np.float64) for x in errors)


def true_offsets(T_world_map: np.ndarray, T_world_live: np.ndarray,
                 T_sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset (m) and yaw (rad) of the true T_map_live = T_world_map⁻¹ T_world_live, vehicle frame.

    Args:
      T_world_map, T_world_live: (F, 4, 4) true camera poses of the map keyframes and live frames.
      T_sv: (4, 4) vehicle → sensor.
    Returns:
      (lateral, yaw), each (F,) float64 (`metrics.vehicle_offsets`).
    """
    _, lateral, yaw = metrics.vehicle_offsets(invert(T_world_map) @ T_world_live, T_sv)
    return lateral, yaw


def identity_estimates(num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The "no motion" answer for `num_frames` frames: (T_map_live = I (F, 4, 4), success (F,) True, inliers (F,) 0)."""
    return (np.tile(np.eye(4), (num_frames, 1, 1)), np.ones(num_frames, bool), np.zeros(num_frames, np.int64))


def _record_method(frames_out: dict, results: dict, held_out_mask: np.ndarray | None, prefix: str,
                   name: str, T_est: np.ndarray, success: np.ndarray, num_inliers: np.ndarray,
                   T_world_map: np.ndarray, T_world_live: np.ndarray, T_sv: np.ndarray) -> None:
    """Errors, offsets and summaries of one method's estimates on one pair and association.

    Writes '<prefix>/<name>/<field>' into `frames_out` (T_map_live, success, num_inliers, longitudinal,
    lateral, heading, estimated_lateral, estimated_heading) and the summaries into
    `results[subset][pair][name]`. Needs '<prefix>/true_lateral' and '<prefix>/true_heading' in
    `frames_out`, and the identity's lateral errors there unless `name` is the identity itself.
    """
    pair = prefix.split("/", 1)[1]
    longitudinal, lateral, heading = frame_errors(T_est, T_world_map, T_world_live, T_sv)
    _, estimated_lateral, estimated_heading = metrics.vehicle_offsets(T_est, T_sv)
    for field, value in (("T_map_live", T_est), ("success", success), ("num_inliers", num_inliers),
                         ("longitudinal", longitudinal), ("lateral", lateral), ("heading", heading),
                         ("estimated_lateral", estimated_lateral), ("estimated_heading", estimated_heading)):
        frames_out[f"{prefix}/{name}/{field}"] = value
    true = (frames_out[f"{prefix}/true_lateral"], frames_out[f"{prefix}/true_heading"])
    estimated = (estimated_lateral, estimated_heading)
    identity_lateral = lateral if name == IDENTITY else frames_out[f"{prefix}/{IDENTITY}/lateral"]
    results["all"].setdefault(pair, {})[name] = summarize(
        success, num_inliers, lateral, heading, true_offset=true, estimated_offset=estimated,
        identity_lateral=identity_lateral)
    if held_out_mask is not None:
        m = held_out_mask
        results["held_out"].setdefault(pair, {})[name] = summarize(
            success[m], num_inliers[m], lateral[m], heading[m], true_offset=(true[0][m], true[1][m]),
            estimated_offset=(estimated[0][m], estimated[1][m]), identity_lateral=identity_lateral[m])


def _keyframes(associations, dataset: Dataset, teach_index: int, repeat_index: int, live_frames: np.ndarray,
               graph, config: Any, cache_root: pathlib.Path) -> dict[str, np.ndarray]:
    """{association: (F,) teach frame of each evaluated repeat frame}."""
    teach, repeat = dataset[teach_index], dataset[repeat_index]
    keyframes = {}
    for association in associations:
        if association == "ground_truth":
            frames = ground_truth_association(teach, repeat)
        elif graph is not None:
            frames = graph.correspondence(repeat_index, teach_index).frames
        else:
            frames = stage1_association_direct(teach, repeat, config.stage1.matching, cache_root)
        keyframes[association] = np.asarray(frames, np.int64)[live_frames]
    return keyframes


def _load_frames(experience: Experience, frames: np.ndarray, cache: DisparityCache, progress: Progress):
    """{frame: left image (H, W, 3) uint8}, {frame: disparity (H, W) float32, NaN unknown}."""
    images, disparity = {}, {}
    for k in frames.tolist():
        left, right = experience.stereo(k)
        images[k] = left
        disparity[k] = cache.get(left, right, calibration=experience.calibration)
        progress.update()
    return images, disparity


def _localize_frames(method, map_features: dict, live_features: list, map_disparity: dict, live_disparity: dict,
                     keyframes: np.ndarray, live_frames: np.ndarray, camera: StereoCamera, keys: np.ndarray,
                     batch_size: int, label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every live frame against its keyframe, in batches: (T_map_live (F, 4, 4), success (F,), inliers (F,))."""
    T, success, inliers = [], [], []
    progress = Progress(label, total=len(live_frames), unit="frames")
    for s in range(0, len(live_frames), batch_size):
        idx = range(s, min(s + batch_size, len(live_frames)))
        est = method.localize([map_features[int(keyframes[i])] for i in idx], [live_features[i] for i in idx],
                              [map_disparity[int(keyframes[i])] for i in idx],
                              [live_disparity[int(live_frames[i])] for i in idx], camera, [keys[i] for i in idx])
        T.append(np.asarray(est.T_ts)[: len(idx)])
        success.append(np.asarray(est.success)[: len(idx)])
        inliers.append(np.asarray(est.num_inliers)[: len(idx)])
        progress.update(len(idx))
    progress.close()
    return (np.concatenate(T).astype(np.float64), np.concatenate(success).astype(bool),
            np.concatenate(inliers).astype(np.int64))


def run_evaluation(config: Any, dataset: Dataset, learned: dict[str, tuple[Any, Any]] | None = None, *,
                   stage1_dir: str | pathlib.Path | None = None, train_pairs: str | pathlib.Path | None = None,
                   cache_root: str | pathlib.Path | None = None, checkpoint: str | None = None,
                   data_label: str = "") -> tuple[dict, dict[str, np.ndarray]]:
    """Evaluates every configured pair, association and method; returns (report, per-frame arrays).

    Args:
      config: evaluation config (experiments/configs/evaluate.py).
      dataset: experiences with ground truth (for the errors).
      learned: {table name: (params, model config)} of the networks that 'learned' in config.methods
        stands for (e.g. the main model and ablations).
      stage1_dir: build_pairs output with correspondences.npz; None runs SeqSLAM + VO validation per pair.
      train_pairs: the training manifest, for the held-out subset.
      cache_root: root of the disparity / VO caches.
      checkpoint, data_label: recorded in the report.
    Returns:
      report: JSON-ready dict (pairs, methods, reference_methods, results[association][subset][pair][method]
        metrics (`summarize`; the identity under 'identity'), ...).
      frames: per-frame arrays keyed '<association>/<pair>/<field>' (frames, teach_frames, distance,
        true_lateral, true_heading) and '<association>/<pair>/<method>/<field>' (T_map_live, success,
        num_inliers, longitudinal, lateral, heading, estimated_lateral, estimated_heading), the identity
        included; angles in radians.
    """
    start_time = time.perf_counter()
    settings = LocalizationSettings.from_config(config.localization)
    associations = tuple(config.associations)
    if not associations or set(associations) - set(ASSOCIATIONS):
        raise EvaluationError(f"config field 'associations': {list(associations)} must be a non-empty subset of "
                              f"{list(ASSOCIATIONS)}")
    pairs = select_pairs(dataset, tuple(config.pairs), int(config.num_pairs))
    for e in {dataset[i].name: dataset[i] for pair in pairs for i in pair}.values():
        if not e.has_ground_truth:
            raise EvaluationError(f"experience '{e.name}': has no ground-truth poses, which the errors need")
        if e.calibration.image_shape != dataset[pairs[0][0]].calibration.image_shape:
            raise EvaluationError(f"experience '{e.name}': image size differs from '{dataset[pairs[0][0]].name}'")
    cache_root = pathlib.Path(cache_root) if cache_root else default_cache_dir().parent
    cache = DisparityCache(cache_root / "disparity")
    graph = load_stage1_graph(pathlib.Path(stage1_dir) / "correspondences.npz", dataset) \
        if ("stage1" in associations and stage1_dir) else None
    held_out = _held_out_frames(pathlib.Path(train_pairs), dataset) if train_pairs else None
    methods, detections = build_methods(config, settings, learned or {})
    calib = dataset[pairs[0][0]].calibration
    camera = StereoCamera(*(jnp.float32(getattr(calib, f)) for f in StereoCamera._fields))
    # Legacy uint32 keys stack and slice like any array; each live frame's key depends on its index only.
    base_key = jax.random.PRNGKey(int(config.seed))

    frames_out: dict[str, np.ndarray] = {}
    results = {a: {"all": {}} | ({"held_out": {}} if held_out is not None else {}) for a in associations}
    pair_info, timings = [], {}
    for t, r in pairs:
        teach, repeat = dataset[t], dataset[r]
        key = f"{teach.name}_{repeat.name}"
        pair_info.append({"key": key, "teach": teach.name, "repeat": repeat.name,
                          "teach_hour": _hour(teach, t, len(dataset)), "repeat_hour": _hour(repeat, r, len(dataset)),
                          "teach_label": teach.metadata.get("label", ""),
                          "repeat_label": repeat.metadata.get("label", "")})
        live_frames = np.arange(0, len(repeat), int(config.frame_stride))
        if int(config.max_frames) > 0:
            live_frames = live_frames[: int(config.max_frames)]
        tick = time.perf_counter()
        keyframes = _keyframes(associations, dataset, t, r, live_frames, graph, config, cache_root)
        timings[f"{key}/association"] = time.perf_counter() - tick

        tick = time.perf_counter()
        map_frames = np.unique(np.concatenate(list(keyframes.values())))
        progress = Progress(f"load {key}", total=len(map_frames) + len(live_frames), unit="frames")
        map_images, map_disparity = _load_frames(teach, map_frames, cache, progress)
        live_images, live_disparity = _load_frames(repeat, live_frames, cache, progress)
        progress.close()
        timings[f"{key}/load"] = time.perf_counter() - tick

        T_world_map, T_world_live = teach.ground_truth(), repeat.ground_truth()
        keys = np.asarray(jax.vmap(lambda k: jax.random.fold_in(base_key, k))(jnp.asarray(live_frames)))
        for association, assoc in keyframes.items():
            frames_out[f"{association}/{key}/frames"] = live_frames
            frames_out[f"{association}/{key}/teach_frames"] = assoc
            frames_out[f"{association}/{key}/distance"] = np.linalg.norm(
                T_world_map[assoc, :3, 3] - T_world_live[live_frames, :3, 3], axis=-1)
        held_out_masks = {a: held_out[repeat.name][live_frames] & held_out[teach.name][assoc]
                          for a, assoc in keyframes.items()} if held_out is not None else {}
        # The trivial reference first: every method's share of frames better than it needs its errors.
        tick = time.perf_counter()
        for association, assoc in keyframes.items():
            prefix = f"{association}/{key}"
            frames_out[f"{prefix}/true_lateral"], frames_out[f"{prefix}/true_heading"] = true_offsets(
                T_world_map[assoc], T_world_live[live_frames], calib.T_sv)
            _record_method(frames_out, results[association], held_out_masks.get(association), prefix, IDENTITY,
                           *identity_estimates(len(live_frames)), T_world_map[assoc], T_world_live[live_frames],
                           calib.T_sv)
        timings[f"{key}/{IDENTITY}"] = time.perf_counter() - tick
        for name, method in methods.items():
            if isinstance(method, str):
                continue
            tick = time.perf_counter()
            map_features = dict(zip(map_frames.tolist(), method.features(
                [map_images[k] for k in map_frames.tolist()], [("map", k) for k in map_frames.tolist()])))
            live_features = method.features([live_images[k] for k in live_frames.tolist()],
                                            [("live", k) for k in live_frames.tolist()])
            for association, assoc in keyframes.items():
                T_est, success, num_inliers = _localize_frames(
                    method, map_features, live_features, map_disparity, live_disparity, assoc, live_frames, camera,
                    keys, int(config.batch_size), f"localize {key} {name} ({association})")
                _record_method(frames_out, results[association], held_out_masks.get(association),
                               f"{association}/{key}", name, T_est, success, num_inliers, T_world_map[assoc],
                               T_world_live[live_frames], calib.T_sv)
            timings[f"{key}/{name}"] = time.perf_counter() - tick
        for shared in detections.values():
            shared["cache"].clear()  # detections are per pair of experiences

    report = {
        "data": data_label or dataset.name,
        "checkpoint": checkpoint,
        "pairs": pair_info,
        "methods": list(methods),
        # Evaluated on every pair and association next to `methods` (results and frames.npz hold them too).
        "reference_methods": {IDENTITY: IDENTITY_LABEL},
        "unavailable": {n: m for n, m in methods.items() if isinstance(m, str)},
        "associations": list(associations),
        "frame_stride": int(config.frame_stride),
        "settings": dataclasses.asdict(settings),
        "config": config.to_dict() if hasattr(config, "to_dict") else dict(config),
        "results": results,
        "notes": [f"{name}: {reason}" for name, reason in methods.items() if isinstance(reason, str)],
        "timings_s": timings | {"total": time.perf_counter() - start_time},
    }
    return _json_ready(report), frames_out


def write_outputs(out_dir: str | pathlib.Path, report: dict, frames: dict[str, np.ndarray],
                  min_inliers: int, plots: bool = True, overwrite: bool = False) -> pathlib.Path:
    """Writes report.md, report.json, frames.npz and the plots atomically into out_dir."""
    out_dir = pathlib.Path(out_dir)
    with staged_folder(out_dir, overwrite, hint="pass overwrite=True / --overwrite to replace it") as tmp:
        atomic.write_text(tmp / REPORT_JSON, json.dumps(report, indent=2) + "\n")
        atomic.write_text(tmp / REPORT_MD, format_report(report))
        with atomic.naming(tmp / FRAMES_NPZ):
            np.savez_compressed(tmp / FRAMES_NPZ, **frames)
        if plots:
            _plots(tmp, frames, report, min_inliers)
    return out_dir


def evaluate(config: Any, workdir: str | pathlib.Path | None, data_dir: str | pathlib.Path,
             out_dir: str | pathlib.Path, overwrite: bool = False) -> dict:
    """The `experiments.evaluate` command: loads data and checkpoint, evaluates, writes OUT; returns the report.

    Args:
      config: evaluation config; `stage1.dir`, `train_pairs`, `cache_dir`, `checkpoint` select the inputs.
      workdir: training work directory (checkpoints, config.json); None/'' evaluates only classical methods.
      data_dir: dataset folder.
      out_dir: output folder (refused if it exists unless `overwrite`).
    """
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists (pass --overwrite to replace it)")
    dataset = load_dataset(data_dir)
    learned, checkpoint = None, None
    if "learned" in config.methods:
        if not workdir:
            raise EvaluationError("method 'learned' needs --workdir (a training work directory)")
        trained = load_learned(workdir, config.checkpoint)
        learned, checkpoint = {"learned": (trained.params, trained.config.model)}, str(trained.path)
        if config.export:
            export_next_to(trained)
    report, frames = run_evaluation(
        config, dataset, learned, stage1_dir=config.stage1.dir or None, train_pairs=config.train_pairs or None,
        cache_root=config.cache_dir or None, checkpoint=checkpoint, data_label=str(data_dir))
    write_outputs(out_dir, report, frames, int(config.localization.min_inliers), bool(config.plots), overwrite)
    for association in report["associations"]:
        print(f"\nTeach & repeat, association '{association}' (all frames):\n")
        print(format_tables(report, association, "all"))
    print(f"report: {out_dir / REPORT_MD}")
    return report
