"""The teach & repeat evaluation: `run_evaluation` and the `experiments.evaluate` command.

For each (teach, repeat) pair, the frames are loaded once, the identity is recorded first, then each
method extracts the features of the pair's frames and localizes every live frame against its keyframe
under each association (see the package docstring for the settings and outputs).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.data.disparity import DisparityCache, default_cache_dir
from selfsup_jax.data.experience import Dataset, Experience
from selfsup_jax.data.loading import load_dataset
from selfsup_jax.evaluation import associations, methods as methods_lib, report as report_lib
from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization import consistency as consistency_lib
from selfsup_jax.localization import tracking as tracking_lib
from selfsup_jax.localization.localize import Correspondences, LocalizationSettings
from selfsup_jax.plain import json_ready, plain_config
from selfsup_jax.progress import Progress
from selfsup_jax.training import checkpoints
from selfsup_jax.training.data import read_drive_poses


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


def _track_frames(method, map_features: dict, live_features: list, map_disparity: dict, live_disparity: dict,
                  keyframes: np.ndarray, live_frames: np.ndarray, camera: StereoCamera, keys: np.ndarray,
                  teach_poses: np.ndarray, repeat_poses: np.ndarray, settings: tracking_lib.TrackingSettings,
                  label: str) -> tracking_lib.Track:
    """Every live frame in order, each with the prior of the last accepted one (`tracking.track`)."""
    tracked_settings = settings.tracked(method.settings)
    progress = Progress(label, total=len(live_frames), unit="frames")
    seen = set()  # a fallback localizes a frame twice; progress counts frames

    def localize_one(i, prior):
        k = int(keyframes[i])
        # Without a prior: the keyframe prior and the untracked settings. One frame a call: each
        # frame's prior depends on the one before.
        est, c = method.localize([map_features[k]], [live_features[i]], [map_disparity[k]],
                                 [live_disparity[int(live_frames[i])]], camera, [keys[i]],
                                 priors=None if prior is None else [prior],
                                 settings=method.settings if prior is None else tracked_settings, batch_size=1,
                                 with_correspondences=True)
        if i not in seen:
            seen.add(i)
            progress.update()
        inliers = np.asarray(est.inliers)[0]
        support = Correspondences(np.asarray(c.live_points)[0], np.asarray(c.map_points)[0],
                                  np.where(inliers, np.asarray(c.weights)[0], 0.0), inliers,
                                  None if c.information is None else np.asarray(c.information)[0])
        return np.asarray(est.T_ts)[0], bool(np.asarray(est.success)[0]), int(np.asarray(est.num_inliers)[0]), support

    result = tracking_lib.track(localize_one, keyframes, live_frames, teach_poses, repeat_poses, settings, camera)
    progress.close()
    return result


@dataclasses.dataclass
class _Setup:
    """What every pair of one evaluation shares (inputs resolved from the config)."""

    config: Any
    dataset: Dataset
    associations: tuple[str, ...]
    cache: DisparityCache
    cache_root: pathlib.Path
    graph: Any  # the stage-1 ExperienceGraph, or None (association by SeqSLAM + VO per pair)
    held_out: dict[str, np.ndarray] | None
    camera: StereoCamera
    T_sv: np.ndarray
    base_key: jax.Array
    consistency: consistency_lib.ConsistencySettings
    tracking: tracking_lib.TrackingSettings
    drive_poses: dict[str, np.ndarray] | None  # stage-1 VO as T_{k,0} per experience (consistency, tracking)
    observe: Any = None  # run_evaluation's observe(association, pair key, method, Track), or None


def _check_inputs(config: Any, dataset: Dataset) -> tuple[tuple[str, ...], list[tuple[int, int]], list[str]]:
    """(associations, pairs, notes) of the config, after checking that the pairs' experiences can be
    evaluated. Where an evaluated experience has no ground truth, the errors are left out and so is the
    ground-truth association (a note says so); the stage-1 association, success and inliers remain."""
    names = tuple(config.associations)
    if not names or set(names) - set(associations.ASSOCIATIONS):
        raise EvaluationError(f"config field 'associations': {list(names)} must be a non-empty subset of "
                              f"{list(associations.ASSOCIATIONS)}")
    pairs = associations.select_pairs(dataset, tuple(config.pairs), int(config.num_pairs))
    evaluated = {dataset[i].name: dataset[i] for pair in pairs for i in pair}.values()
    for e in evaluated:
        if e.calibration.image_shape != dataset[pairs[0][0]].calibration.image_shape:
            raise EvaluationError(f"experience '{e.name}': image size differs from '{dataset[pairs[0][0]].name}'")
    notes = []
    without = [e.name for e in evaluated if not e.has_ground_truth]
    if without:
        if "ground_truth" in names:
            names = tuple(n for n in names if n != "ground_truth")
            if not names:
                raise EvaluationError(f"experiences {without} have no ground-truth poses: the 'ground_truth' "
                                      "association needs them; use associations=('stage1',)")
            notes.append(f"no ground truth for {', '.join(without)}: the ground-truth association is left out")
        notes.append("no errors: without ground truth the table holds success and inliers only")
    return names, pairs, notes


def _pair_info(dataset: Dataset, t: int, r: int) -> dict:
    teach, repeat = dataset[t], dataset[r]
    return {"key": f"{teach.name}_{repeat.name}", "teach": teach.name, "repeat": repeat.name,
            "teach_hour": associations.hour_of(teach, t, len(dataset)),
            "repeat_hour": associations.hour_of(repeat, r, len(dataset)),
            "teach_label": teach.metadata.get("label", ""), "repeat_label": repeat.metadata.get("label", "")}


def _evaluate_pair(setup: _Setup, t: int, r: int, methods: dict, frames_out: dict, results: dict) -> dict:
    """Every association and method on the pair (teach t, repeat r), recorded into `frames_out` and
    `results`; returns the pair's timings {'<pair>/<part>': seconds}."""
    config, dataset = setup.config, setup.dataset
    teach, repeat = dataset[t], dataset[r]
    key = f"{teach.name}_{repeat.name}"
    timings = {}
    live_frames = np.arange(0, len(repeat), int(config.frame_stride))
    if int(config.max_frames) > 0:
        live_frames = live_frames[: int(config.max_frames)]
    tick = time.perf_counter()
    keyframes = associations.keyframes(setup.associations, dataset, t, r, live_frames, setup.graph, config,
                                       setup.cache_root)
    timings[f"{key}/association"] = time.perf_counter() - tick

    tick = time.perf_counter()
    map_frames = np.unique(np.concatenate(list(keyframes.values())))
    progress = Progress(f"load {key}", total=len(map_frames) + len(live_frames), unit="frames")
    map_images, map_disparity = _load_frames(teach, map_frames, setup.cache, progress)
    live_images, live_disparity = _load_frames(repeat, live_frames, setup.cache, progress)
    progress.close()
    timings[f"{key}/load"] = time.perf_counter() - tick

    # Ground truth from here on: the errors of the estimates, never their inputs (none without it).
    with_gt = teach.has_ground_truth and repeat.has_ground_truth
    T_world_map, T_world_live = (teach.ground_truth(), repeat.ground_truth()) if with_gt else (None, None)

    def truth(poses, frames):
        return None if poses is None else poses[frames]

    keys = np.asarray(jax.vmap(lambda k: jax.random.fold_in(setup.base_key, k))(jnp.asarray(live_frames)))
    for association, assoc in keyframes.items():
        frames_out[f"{association}/{key}/frames"] = live_frames
        frames_out[f"{association}/{key}/teach_frames"] = assoc
        if with_gt:
            frames_out[f"{association}/{key}/distance"] = np.linalg.norm(
                T_world_map[assoc, :3, 3] - T_world_live[live_frames, :3, 3], axis=-1)
    held_out_masks = {a: setup.held_out[repeat.name][live_frames] & setup.held_out[teach.name][assoc]
                      for a, assoc in keyframes.items()} if setup.held_out is not None else {}
    # The trivial reference first: every method's share of frames better than it needs its errors.
    tick = time.perf_counter()
    for association, assoc in keyframes.items():
        prefix = f"{association}/{key}"
        if with_gt:
            frames_out[f"{prefix}/true_lateral"], frames_out[f"{prefix}/true_heading"] = report_lib.true_offsets(
                T_world_map[assoc], T_world_live[live_frames], setup.T_sv)
        report_lib.record_method(frames_out, results[association], held_out_masks.get(association), prefix,
                                 methods_lib.IDENTITY, *methods_lib.identity_estimates(len(live_frames)),
                                 truth(T_world_map, assoc), truth(T_world_live, live_frames), setup.T_sv)
    timings[f"{key}/{methods_lib.IDENTITY}"] = time.perf_counter() - tick
    have_vo = setup.drive_poses is not None and all(n in setup.drive_poses for n in (teach.name, repeat.name))
    checked = setup.consistency.window > 0 and have_vo
    tracked = setup.tracking.window > 0 and have_vo
    for name, method in methods.items():
        if isinstance(method, str):
            continue
        tick = time.perf_counter()
        map_features = dict(zip(map_frames.tolist(), method.features(
            [map_images[k] for k in map_frames.tolist()], [("map", k) for k in map_frames.tolist()])))
        live_features = method.features([live_images[k] for k in live_frames.tolist()],
                                        [("live", k) for k in live_frames.tolist()])
        for association, assoc in keyframes.items():
            label = f"localize {key} {name} ({association})"
            if tracked:
                result = _track_frames(method, map_features, live_features, map_disparity, live_disparity, assoc,
                                       live_frames, setup.camera, keys, setup.drive_poses[teach.name],
                                       setup.drive_poses[repeat.name], setup.tracking, label)
                T_est, success, num_inliers = result.T_map_live, result.success, result.num_inliers
                frames_out[f"{association}/{key}/{name}/tracked"] = result.tracked
                frames_out[f"{association}/{key}/{name}/track_attempted"] = result.attempted
                if setup.observe is not None:
                    setup.observe(association, key, name, result)
            else:
                T_est, success, num_inliers = _localize_frames(
                    method, map_features, live_features, map_disparity, live_disparity, assoc, live_frames,
                    setup.camera, keys, int(config.batch_size), label)
            if checked:
                frames_out[f"{association}/{key}/{name}/ransac_success"] = success
                success = consistency_lib.confirmed(T_est, success, assoc, live_frames,
                                                    setup.drive_poses[teach.name], setup.drive_poses[repeat.name],
                                                    setup.consistency)
            report_lib.record_method(frames_out, results[association], held_out_masks.get(association),
                                     f"{association}/{key}", name, T_est, success, num_inliers,
                                     truth(T_world_map, assoc), truth(T_world_live, live_frames), setup.T_sv)
        timings[f"{key}/{name}"] = time.perf_counter() - tick
    return timings


def run_evaluation(config: Any, dataset: Dataset, learned: dict[str, tuple[Any, Any]] | None = None, *,
                   stage1_dir: str | pathlib.Path | None = None, train_pairs: str | pathlib.Path | None = None,
                   cache_root: str | pathlib.Path | None = None, checkpoint: str | None = None,
                   data_label: str = "", observe=None) -> tuple[dict, dict[str, np.ndarray]]:
    """Evaluates every configured pair, association and method; returns (report, per-frame arrays).

    Args:
      config: evaluation config (experiments/configs/evaluate.py).
      dataset: the experiences; those with ground truth get errors, the others success and inliers only.
      learned: {table name: (params, model config)} of the networks that 'learned' in config.methods
        stands for (e.g. the main model and ablations).
      stage1_dir: build_pairs output with correspondences.npz; None runs SeqSLAM + VO validation per pair.
      train_pairs: the training manifest, for the held-out subset.
      cache_root: root of the disparity / VO caches.
      checkpoint, data_label: recorded in the report.
      observe: optional `observe(association, pair key, method name, tracking.Track)`, called after each
        tracked localization of a pair (analysis: `experiments.inlier_residuals` reads the inliers).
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
    names, pairs, notes = _check_inputs(config, dataset)
    cache_root = pathlib.Path(cache_root) if cache_root else default_cache_dir().parent
    graph = associations.load_stage1_graph(pathlib.Path(stage1_dir) / "correspondences.npz", dataset) \
        if ("stage1" in names and stage1_dir) else None
    held_out = associations.held_out_frames(pathlib.Path(train_pairs), dataset) if train_pairs else None
    consistency = consistency_lib.ConsistencySettings.from_config(config.consistency) \
        if "consistency" in config else consistency_lib.ConsistencySettings()
    tracking = tracking_lib.TrackingSettings.from_config(config.tracking) \
        if "tracking" in config else tracking_lib.TrackingSettings()
    drive_poses = None
    for field, window in (("consistency.window", consistency.window), ("tracking.window", tracking.window)):
        if window > 0 and not stage1_dir:
            raise EvaluationError(f"config field '{field}' > 0 needs the stage-1 VO of both drives: "
                                  "set 'stage1.dir' to the build_pairs output")
    if tracking.refit_frames > 0 and tracking.window == 0:
        raise EvaluationError("config field 'tracking.refit_frames' > 0 needs tracking on ('tracking.window' > 0)")
    if consistency.window > 0 or tracking.window > 0:
        drive_poses = read_drive_poses(pathlib.Path(stage1_dir) / "correspondences.npz")
    if tracking.window > 0:
        notes.append(f"tracking: each live frame is searched within {tracking.search_radius_px:g} px of its "
                     f"points' positions predicted by the last accepted localization of the previous "
                     f"{tracking.window} repeat frames, carried along both drives' stage-1 VO, and its pose "
                     f"bounded to {tracking.max_translation:g} m / {tracking.max_rotation_deg:g}° from that "
                     f"prediction (tracking.window)")
        if tracking.refit_frames > 0:
            notes.append(f"refit: each success is refit in (u, v, d) with its own RANSAC inliers and those of "
                         f"up to {tracking.refit_frames} earlier accepted localizations within the window, "
                         f"carried along the same VO, keeping those within {tracking.refit_threshold_px:g} px "
                         f"(tracking.refit_frames)")
            if settings.match_information and settings.matcher == "dense":
                notes.append("refit weights: each learned match's (u, v) residual is weighted by the curvature of "
                             "its ZNCC window, scaled by the frame's median match (localization.match_information; "
                             "classical matches count alike)")
    if consistency.window > 0:
        notes.append(f"success = RANSAC's success confirmed by an earlier successful localization within "
                     f"{consistency.window} repeat frames, carried along both drives' stage-1 VO, within "
                     f"{consistency.max_translation:g} m and {consistency.max_rotation_deg:g}° (consistency.window)")
    methods, detections = methods_lib.build_methods(config, settings, learned or {})
    calib = dataset[pairs[0][0]].calibration
    setup = _Setup(
        config=config, dataset=dataset, associations=names, cache=DisparityCache(cache_root / "disparity"),
        cache_root=cache_root, graph=graph, held_out=held_out,
        camera=StereoCamera(*(jnp.float32(getattr(calib, f)) for f in StereoCamera._fields)), T_sv=calib.T_sv,
        # Legacy uint32 keys stack and slice like any array; each live frame's key depends on its index only.
        base_key=jax.random.PRNGKey(int(config.seed)), consistency=consistency, tracking=tracking,
        drive_poses=drive_poses, observe=observe)

    frames_out: dict[str, np.ndarray] = {}
    results = {a: {"all": {}} | ({"held_out": {}} if held_out is not None else {}) for a in names}
    timings = {}
    for t, r in pairs:
        missing = associations.left_out_by_stage1(graph, dataset[t], dataset[r])
        if missing:
            notes.append(f"{dataset[t].name}→{dataset[r].name}: no stage-1 association, stage 1 left "
                         f"{', '.join(missing)} out (data-quality gate: the pairs stage's report.json 'quality')")
        no_vo = [] if drive_poses is None else [dataset[i].name for i in (t, r) if dataset[i].name not in drive_poses]
        if no_vo:
            skipped = " and ".join(name for name, on in (("no tracking", tracking.window > 0),
                                                         ("no consistency check", consistency.window > 0)) if on)
            notes.append(f"{dataset[t].name}→{dataset[r].name}: {skipped}, stage 1 has no VO of "
                         f"{', '.join(no_vo)}")
        timings.update(_evaluate_pair(setup, t, r, methods, frames_out, results))
        for shared in detections.values():
            shared["cache"].clear()  # detections are per pair of experiences

    report = {
        "data": data_label or dataset.name,
        "checkpoint": checkpoint,
        "pairs": [_pair_info(dataset, t, r) for t, r in pairs],
        "methods": list(methods),
        # Evaluated on every pair and association next to `methods` (results and frames.npz hold them too).
        "reference_methods": {methods_lib.IDENTITY: methods_lib.IDENTITY_LABEL},
        "unavailable": {n: m for n, m in methods.items() if isinstance(m, str)},
        "associations": list(names),
        "frame_stride": int(config.frame_stride),
        "settings": dataclasses.asdict(settings),
        "consistency": dataclasses.asdict(consistency),
        "tracking": dataclasses.asdict(tracking),
        "config": plain_config(config),
        "results": results,
        "ground_truth": all(dataset[i].has_ground_truth for pair in pairs for i in pair),
        "notes": notes + [f"{name}: {reason}" for name, reason in methods.items() if isinstance(reason, str)],
        "timings_s": timings | {"total": time.perf_counter() - start_time},
    }
    return json_ready(report), frames_out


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
        trained = checkpoints.load_learned(workdir, config.checkpoint,
                                           averaged=bool(config.get("averaged_weights", True)))
        learned, checkpoint = {"learned": (trained.params, trained.config.model)}, str(trained.path)
        if config.export:
            checkpoints.export_next_to(trained)
    report, frames = run_evaluation(
        config, dataset, learned, stage1_dir=config.stage1.dir or None, train_pairs=config.train_pairs or None,
        cache_root=config.cache_dir or None, checkpoint=checkpoint, data_label=str(data_dir))
    report_lib.write_outputs(out_dir, report, frames, int(config.localization.min_inliers), bool(config.plots),
                             overwrite)
    for association in report["associations"]:
        print(f"\nTeach & repeat, association '{association}' (all frames):\n")
        print(report_lib.format_tables(report, association, "all"))
    print(f"report: {out_dir / report_lib.REPORT_MD}")
    return report
