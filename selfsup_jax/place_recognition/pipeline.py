"""Stage 1 end to end: VO, SeqSLAM, VO validation, experience graph, pair sampling, report.

`match_experiences` is the matching path and never reads ground truth; `evaluate` is the only function
here that does, and `build_pairs` calls it only when `config.evaluate_with_ground_truth` is set and
every experience has ground truth.

Outputs of `build_pairs` (written to a temporary folder next to OUT, then renamed):
  pairs_train.csv, pairs_val.csv   manifests (`selfsup_jax.data.pairs`)
  correspondences.npz              names; edges (E, 2) (query, reference); per edge q_r:
                                   reference_q_r, status_q_r, distance_q_r, candidate_q_r, ratio_q_r,
                                   candidate_distance_q_r, reanchored_q_r (Nq,); per experience
                                   vo_i (N−1, 4, 4)
  report.json                      settings, per-edge statistics, sampling, VO, the data-quality
                                   gate ("quality") and (optionally) ground-truth accuracy
  difference_*.png, graph.png, pair_distances.png (with ground truth)

Inputs the matching handles: experiences of different image sizes are an error (`check_dataset`);
an experience shorter than the SeqSLAM window gets no SeqSLAM candidates, so all its matches come
from VO alone (status NO_CANDIDATE); featureless (constant) images make every SeqSLAM score tie
(uniqueness ratio 1), those candidates are dropped and VO places the frames, without NaN; k larger
than the number of earlier experiences matches an experience with all earlier ones.

The data-quality gate (`quality`, `config.quality`) runs first: experiences without usable texture
(a capped lens, a blind or saturated camera) are left out before their VO, experiences whose VO falls
back on more than `max_vo_fallback_share` of its steps after it, and unusable frames of the kept
experiences are never part of a pair.
Each exclusion is warned about on stderr and recorded in report.json with the measured figures; the
matching, the graph, correspondences.npz and the manifests cover the kept experiences only.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Any

import ml_collections
import numpy as np

from selfsup_jax import atomic, locking, plotting
from selfsup_jax.data.disparity import DisparityCache, default_cache_dir
from selfsup_jax.data.experience import DataError, Dataset, mean_brightness
from selfsup_jax.data.folder import refuse_existing, staged_folder
from selfsup_jax.data.loading import load_dataset
from selfsup_jax.data.pairs import TRAIN_FILE, VAL_FILE, Pairs, write_pairs
from selfsup_jax.odometry.evaluation import odometry_drift, per_frame_errors
from selfsup_jax.odometry.parallel import estimate_odometry_all
from selfsup_jax.place_recognition import quality
from selfsup_jax.place_recognition.graph import ExperienceGraph
from selfsup_jax.place_recognition.pairs import sample_pairs
from selfsup_jax.place_recognition.preprocess import preprocess_experience
from selfsup_jax.place_recognition.seqslam import seqslam_preprocessed
from selfsup_jax.place_recognition.validation import DirectCorrespondences, validate_matches
from selfsup_jax.plain import json_ready
from selfsup_jax.progress import Progress

CORRESPONDENCES_FILE, REPORT_FILE = "correspondences.npz", "report.json"


@dataclasses.dataclass
class Stage1Result:
    """Everything the matching produced (no ground truth involved).

    Attributes:
      dataset: the experiences the data-quality gate kept, in temporal order (the input may have more).
      vo: per experience (N−1, 4, 4) odometry used for validation.
      vo_info: per experience the VO diagnostics, None where the dataset's odometry was used.
      seqslam: {(query, reference): (matches (Nq,) int64 with −1, ratios (Nq,) float32)} raw SeqSLAM.
      direct: {(query, reference): DirectCorrespondences}.
      graph: the experience-association graph.
      train, val: sampled manifests.
      sampling_info: see `sample_pairs`.
      differences: {(query, reference): (Nr, Nq) difference matrix} of the pairs kept for plots.
      images: per experience the (N, h, w) SeqSLAM-preprocessed images.
      timings: seconds per step.
      quality: the data-quality gate's record (`_quality_record`): thresholds, per input experience its
        texture figures, VO fallback share and whether and why it was left out, and the left-out frames.
      usable: per kept experience (N,) bool, the frames pairs may use.
    """

    dataset: Dataset
    vo: list[np.ndarray]
    vo_info: list[dict[str, Any] | None]
    seqslam: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
    direct: dict[tuple[int, int], DirectCorrespondences]
    graph: ExperienceGraph
    train: Pairs
    val: Pairs
    sampling_info: dict[str, Any]
    differences: dict[tuple[int, int], np.ndarray]
    images: list[np.ndarray]
    timings: dict[str, float]
    quality: dict[str, Any] = dataclasses.field(default_factory=dict)
    usable: list[np.ndarray] | None = None


def check_dataset(dataset: Dataset) -> None:
    """Rejects inputs the matching cannot use, naming the experience."""
    if len(dataset) < 2:
        raise DataError(f"dataset '{dataset.name}': stage 1 needs at least two experiences, got {len(dataset)}")
    shape = dataset[0].calibration.image_shape
    for e in dataset:
        if e.calibration.image_shape != shape:
            raise DataError(f"experience '{e.name}': images are {e.calibration.width}x{e.calibration.height} but "
                            f"experience '{dataset[0].name}' has {shape[1]}x{shape[0]}; all experiences "
                            f"must share one image size")
        if len(e) < 2:
            raise DataError(f"experience '{e.name}': needs at least 2 frames for odometry, has {len(e)}")


def plotted_pairs(num_experiences: int, k: int) -> list[tuple[int, int]]:
    """Direct pairs whose difference matrices are kept: the first neighbours and the last, widest one."""
    pairs = [(1, 0)]
    last = (num_experiences - 1, max(0, num_experiences - 1 - k))
    if last not in pairs:
        pairs.append(last)
    return pairs


def direct_pairs(num_experiences: int, k: int) -> list[tuple[int, int]]:
    """(query, reference) pairs: each experience against its k previous ones (all, if fewer exist)."""
    if k < 1:
        raise ValueError(f"validation.k must be at least 1, got {k}")
    return [(q, r) for q in range(1, num_experiences) for r in range(max(0, q - k), q)]


def match_experiences(dataset: Dataset, config: ml_collections.ConfigDict,
                      cache_root: str | pathlib.Path | None = None) -> Stage1Result:
    """Data-quality gate, VO, SeqSLAM, VO validation, graph and pair sampling; never reads ground truth."""
    check_dataset(dataset)
    show = bool(config.progress)
    timings: dict[str, float] = {}
    root = pathlib.Path(cache_root) if cache_root else default_cache_dir().parent
    cache = DisparityCache(root / "disparity")
    gate = quality.QualitySettings.from_config(config.get("quality"))

    # Texture of every frame; experiences without enough usable frames get no VO.
    start = time.perf_counter()
    shares, usable, reasons = [], [], []
    progress = Progress("texture", total=len(dataset), unit="experiences") if show and gate.enabled else None
    for e in dataset:
        if gate.enabled:
            share = quality.frame_texture(e, gate)
            ok, reason = quality.texture_verdict(share, gate)
        else:
            share, ok, reason = None, np.ones(len(e), bool), None
        shares.append(share)
        usable.append(ok)
        reasons.append(reason)
        if progress:
            progress.update()
    if progress:
        progress.close()
    timings["quality"] = time.perf_counter() - start

    start = time.perf_counter()
    vo, vo_info = [None] * len(dataset), [None] * len(dataset)
    needed = []
    for i, e in enumerate(dataset):
        if reasons[i] is None and e.vo is not None and not config.vo.recompute:
            vo[i] = e.vo
        elif reasons[i] is None:
            needed.append(i)
    options = {k: v for k, v in config.vo.items() if k not in ("recompute", "detector", "workers")}

    # Experiences are independent: `workers` of them run at once (one process per core), each with
    # the same result as alone.
    estimates = estimate_odometry_all([dataset[i] for i in needed], cache, int(config.vo.get("workers", 1)),
                                      detector=config.vo.detector, result_dir=root / "vo", progress=show, **options)
    for i, (estimate, info) in zip(needed, estimates):
        vo[i], vo_info[i] = estimate, info
        if gate.enabled:
            reasons[i] = quality.fallback_verdict(info["fallback"], gate)[1]
    timings["vo"] = time.perf_counter() - start

    record = _quality_record(dataset, gate, shares, usable, reasons, vo_info)
    kept = [i for i in range(len(dataset)) if reasons[i] is None]
    if len(kept) < 2:
        left_out = "; ".join(f"'{dataset[i].name}': {reasons[i]}" for i in range(len(dataset)) if reasons[i])
        raise DataError(f"dataset '{dataset.name}': the data-quality gate leaves {len(kept)} of {len(dataset)} "
                        f"experiences, stage 1 needs at least two ({left_out}; thresholds: config.quality)")
    if len(kept) < len(dataset):
        dataset = Dataset(tuple(dataset[i] for i in kept), name=dataset.name, root=dataset.root,
                          metadata=dataset.metadata)
    vo, vo_info, usable = [vo[i] for i in kept], [vo_info[i] for i in kept], [usable[i] for i in kept]

    start = time.perf_counter()
    s = config.seqslam
    progress = Progress("SeqSLAM preprocessing", total=len(dataset), unit="experiences") if show else None
    images = []
    for e in dataset:
        images.append(preprocess_experience(e, tuple(s.size), s.patch_size))
        if progress:
            progress.update()
    if progress:
        progress.close()
    pairs = direct_pairs(len(dataset), config.validation.k)
    keep = set(plotted_pairs(len(dataset), config.validation.k)) if config.plots else set()
    raw, direct, differences = {}, {}, {}
    progress = Progress("SeqSLAM + VO validation", total=len(pairs), unit="pairs") if show else None
    for q, r in pairs:
        result = run_seqslam(images[q], images[r], s)
        matches = np.asarray(result.matches, np.int64)
        ratios = np.asarray(result.ratios, np.float32)
        raw[(q, r)] = (matches, ratios)
        candidates = np.where(ratios < s.max_ratio, matches, -1)
        direct[(q, r)] = validate_matches(vo[q], vo[r], candidates, threshold=config.validation.threshold,
                                          search_radius=config.validation.search_radius,
                                          search_rate=config.validation.search_rate,
                                          reanchor_window=config.validation.reanchor_window)
        if (q, r) in keep:
            differences[(q, r)] = np.asarray(result.difference)
        if progress:
            progress.update(extra=f"{dataset[q].name}→{dataset[r].name} cost {direct[(q, r)].cost:.2f}")
    if progress:
        progress.close()
    timings["seqslam_validation"] = time.perf_counter() - start

    start = time.perf_counter()
    graph = ExperienceGraph([len(e) for e in dataset], direct, dataset.names)
    c = config.sampling
    train, val, sampling_info = sample_pairs(graph, c.num_train, c.num_val, seed=config.seed,
                                             skip_frames=c.skip_frames, num_blocks=c.num_blocks,
                                             val_fraction=c.val_fraction, usable=usable)
    timings["graph_sampling"] = time.perf_counter() - start
    return Stage1Result(dataset, vo, vo_info, raw, direct, graph, train, val, sampling_info, differences, images,
                        timings, record, usable)


def _quality_record(dataset: Dataset, gate: quality.QualitySettings, shares: list[np.ndarray | None],
                    usable: list[np.ndarray], reasons: list[str | None],
                    vo_info: list[dict[str, Any] | None]) -> dict[str, Any]:
    """report.json's "quality": what the gate measured and left out; warns on stderr about each exclusion.

    {"settings": thresholds, "experiences": {name: {"frames", "usable_frames", textured_share_min / _p5 /
    _median, "vo_fallback_share" (None: VO from the dataset or not run), "left_out", "reason"}},
    "left_out_experiences": [names], "left_out_frames": {name: [{"frame", "textured_share"}]}} (the
    unusable frames of kept experiences).
    """
    record: dict[str, Any] = {"settings": dataclasses.asdict(gate), "experiences": {},
                              "left_out_experiences": [], "left_out_frames": {}}
    for e, share, ok, reason, info in zip(dataset, shares, usable, reasons, vo_info):
        fallback_share = quality.fallback_verdict(None if info is None else info["fallback"], gate)[0]
        entry: dict[str, Any] = {"frames": len(e), "usable_frames": int(ok.sum()),
                                 **(quality.summary(share) if share is not None else {}),
                                 "vo_fallback_share": fallback_share, "left_out": reason is not None,
                                 "reason": reason}
        record["experiences"][e.name] = entry
        if reason is not None:
            record["left_out_experiences"].append(e.name)
            quality.warn(f"experience '{e.name}' is left out of the pairs: {reason}")
        elif not ok.all():
            bad = np.flatnonzero(~ok)
            record["left_out_frames"][e.name] = [{"frame": int(k), "textured_share": float(share[k])} for k in bad]
            quality.warn(f"{bad.size} of {len(e)} frames of experience '{e.name}' are left out of the pairs, "
                         f"too little texture (textured share at most {share[bad].max():.3f} < "
                         f"{gate.min_textured_share:g}): frames {quality.frame_ranges(bad)}")
    return record


def run_seqslam(query: np.ndarray, reference: np.ndarray, settings: ml_collections.ConfigDict):
    """SeqSLAM of preprocessed (Nq, h, w) query against (Nr, h, w) reference images (config.seqslam)."""
    return seqslam_preprocessed(reference, query, ds=settings.ds, contrast_window=settings.contrast_window,
                                velocities=tuple(settings.velocities), rwindow=settings.rwindow,
                                return_enhanced=False)


def darkest_experience(dataset: Dataset, samples: int = 8) -> int:
    """Index of the experience whose left images are darkest on average (a few evenly spaced frames)."""
    return int(np.argmin(list(mean_brightness(dataset, samples).values())))


def _precision(distances: np.ndarray, thresholds) -> dict[str, float]:
    d = distances[np.isfinite(distances)]
    out = {f"within_{t:g}m": (float(np.mean(d <= t)) if d.size else float("nan")) for t in thresholds}
    out["median_m"] = float(np.median(d)) if d.size else float("nan")
    out["count"] = int(d.size)
    return out


def evaluate(result: Stage1Result, thresholds=(1.0, 3.0, 5.0), darkest: int | None = None,
             darkest_seqslam: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy of every stage against ground-truth camera centres (evaluation only).

    Returns a dict with the precision (fraction within each threshold, median distance) of raw SeqSLAM
    matches, of VO-validated matches (validated and replaced, and each status alone), of indirect
    matches between the first and the darkest experience (and of raw SeqSLAM between the two,
    `darkest_seqslam` (N_darkest,) with −1 where unmatched), of the sampled pairs, and VO drift.
    """
    dataset = result.dataset
    poses = [e.ground_truth() for e in dataset]
    centres = [T[:, :3, 3] for T in poses]
    name_index = {n: i for i, n in enumerate(dataset.names)}

    def dist(a, fa, b, fb):
        return np.linalg.norm(centres[a][fa] - centres[b][fb], axis=-1)

    raw_d, val_d, status_d = [], [], {"validated": [], "replaced": []}
    per_edge = {}
    for (q, r), corr in result.direct.items():
        frames = np.arange(len(corr))
        matches = result.seqslam[(q, r)][0]
        has = matches >= 0
        d_raw = dist(q, frames[has], r, matches[has])
        d_val = dist(q, frames, r, corr.reference)
        raw_d.append(d_raw)
        val_d.append(d_val)
        status_d["validated"].append(d_val[~corr.replaced])
        status_d["replaced"].append(d_val[corr.replaced])
        per_edge[f"{dataset[q].name}->{dataset[r].name}"] = {
            "raw_within_3m": _precision(d_raw, (3.0,))["within_3m"],
            "validated_within_3m": _precision(d_val, (3.0,))["within_3m"]}
    report: dict[str, Any] = {
        "raw_seqslam": _precision(np.concatenate(raw_d), thresholds),
        "vo_validated": _precision(np.concatenate(val_d), thresholds),
        "vo_validated_status_validated": _precision(np.concatenate(status_d["validated"]), thresholds),
        "vo_validated_status_replaced": _precision(np.concatenate(status_d["replaced"]), thresholds),
        "per_edge": per_edge,
    }
    darkest = darkest_experience(dataset) if darkest is None else darkest
    if darkest != 0:
        corr = result.graph.correspondence(darkest, 0)
        report["indirect_darkest_to_first"] = {
            "source": dataset[darkest].name, "target": dataset[0].name, "path": [dataset[i].name for i in corr.path],
            "path_cost": corr.cost, **_precision(dist(darkest, np.arange(len(corr.frames)), 0, corr.frames), thresholds)}
        if darkest_seqslam is not None:
            has = darkest_seqslam >= 0
            report["raw_seqslam_darkest_to_first"] = _precision(
                dist(darkest, np.flatnonzero(has), 0, darkest_seqslam[has]), thresholds)
    for split, pairs in (("train", result.train), ("val", result.val)):
        if len(pairs) == 0:
            continue
        src = np.array([name_index[n] for n in pairs.source_experience])
        trg = np.array([name_index[n] for n in pairs.target_experience])
        d = np.array([dist(a, fa, b, fb) for a, fa, b, fb in zip(src, pairs.source_frame, trg, pairs.target_frame)])
        report[f"{split}_pairs"] = _precision(d, thresholds)
        report[f"{split}_pairs"]["per_hops"] = {
            int(h): _precision(d[pairs.hops == h], (3.0,))["within_3m"] for h in np.unique(pairs.hops)}
        report[f"_{split}_distances"] = d
    report["vo_drift"] = {dataset[i].name: _vo_errors(result.vo[i], poses[i])
                          for i in range(len(dataset)) if np.all(np.isfinite(poses[i]))}
    return report


def _vo_errors(vo: np.ndarray, T_world_cam: np.ndarray) -> dict[str, float]:
    """`odometry_drift` plus medians of the per-frame errors (`per_frame_errors`)."""
    steps = per_frame_errors(vo, T_world_cam)
    return {**odometry_drift(vo, T_world_cam),
            "median_step_rotation_error_deg": float(np.median(steps["rotation_deg"])),
            "median_step_translation_error_m": float(np.median(steps["translation_m"])),
            "median_step_scale": (float(np.nanmedian(steps["scale"])) if np.isfinite(steps["scale"]).any()
                                  else float("nan"))}


def _write_correspondences(path: pathlib.Path, result: Stage1Result) -> None:
    arrays: dict[str, np.ndarray] = {"names": np.asarray(result.dataset.names),
                                     "edges": np.array(sorted(result.direct), np.int64).reshape(-1, 2)}
    for (q, r), corr in result.direct.items():
        tag = f"{q}_{r}"
        arrays[f"reference_{tag}"] = corr.reference
        arrays[f"status_{tag}"] = corr.status
        arrays[f"distance_{tag}"] = corr.distance
        arrays[f"candidate_{tag}"] = corr.candidate
        arrays[f"candidate_distance_{tag}"] = corr.candidate_distance
        arrays[f"reanchored_{tag}"] = corr.reanchored
        arrays[f"ratio_{tag}"] = result.seqslam[(q, r)][1]
    for i, vo in enumerate(result.vo):
        arrays[f"vo_{i}"] = vo
    with atomic.naming(path):
        np.savez_compressed(path, **arrays)


def _difference_plot(difference: np.ndarray, title: str, xlabel: str, ylabel: str,
                     overlays: dict[str, np.ndarray]) -> np.ndarray:
    """Heat map of a difference matrix, enlarged by an integer factor when small so it stays readable."""
    factor = max(1, 600 // max(difference.shape))
    matrix = np.kron(difference, np.ones((factor, factor)))
    scaled = {k: v * factor + (factor - 1) / 2 for k, v in overlays.items()}
    return plotting.heatmap(matrix, title, xlabel=xlabel, ylabel=ylabel, overlays=scaled)


def _plots(out: pathlib.Path, result: Stage1Result, evaluation: dict[str, Any] | None,
           darkest: int, darkest_seqslam) -> None:
    names = result.dataset.names
    if darkest != 0:
        indirect = result.graph.correspondence(darkest, 0).frames
        frames = np.arange(len(indirect))
        matches = np.asarray(darkest_seqslam.matches)
        has = matches >= 0
        image = _difference_plot(np.asarray(darkest_seqslam.difference),
                                 f"{names[0]} (rows) vs darkest {names[darkest]}",
                                 f"query {names[darkest]} frame", f"reference {names[0]} frame",
                                 {"SeqSLAM": np.stack([matches[has], frames[has]], 1),
                                  "graph": np.stack([indirect, frames], 1)})
        plotting.save_png(out / f"difference_{names[darkest]}_{names[0]}_indirect.png", image)
    for (q, r), difference in result.differences.items():
        corr = result.direct[(q, r)]
        frames = np.arange(len(corr))
        matches = result.seqslam[(q, r)][0]
        has = matches >= 0
        overlays = {"SeqSLAM": np.stack([matches[has], frames[has]], 1),
                    "validated": np.stack([corr.reference, frames], 1)}
        image = _difference_plot(difference, f"{names[r]} (rows) vs {names[q]}, cost {corr.cost:.2f}",
                                 f"query {names[q]} frame", f"reference {names[r]} frame", overlays)
        plotting.save_png(out / f"difference_{names[q]}_{names[r]}.png", image)

    num = len(names)
    angles = 2 * np.pi * np.arange(num) / num  # on a circle: the k-nearest edges become spread chords
    positions = {n: (float(np.sin(a)), float(-np.cos(a))) for n, a in zip(names, angles)}
    edges = {(names[q], names[r]): f"{cost:.2f}" for (q, r), cost in result.graph.edge_costs().items()}
    highlight = []
    if darkest != 0:
        path = result.graph.path(darkest, 0)
        highlight = [(names[a], names[b]) for a, b in zip(path[:-1], path[1:])]
    plotting.save_png(out / "graph.png", plotting.graph_plot(
        positions, edges, "experience graph: edge cost = replaced / all frames (red: darkest -> first)",
        highlight=highlight))
    if evaluation is not None and "_train_distances" in evaluation:
        plotting.save_png(out / "pair_distances.png", plotting.histogram(
            np.clip(evaluation["_train_distances"], 0, 10), bins=40,
            title="true distance of sampled training pairs (clipped at 10 m)", xlabel="metres", vline=3.0))


def build_pairs(config: ml_collections.ConfigDict, data_dir: str | pathlib.Path, out_dir: str | pathlib.Path,
                overwrite: bool = False) -> dict[str, Any]:
    """Runs stage 1 on a dataset and writes its outputs to out_dir; returns the report dict.

    One run per output folder: a second one while the first runs is refused (`locking.WorkdirInUse`;
    the lock file is .NAME.lock beside out_dir, and a killed run's lock blocks nothing).
    """
    out_dir = pathlib.Path(out_dir)
    with locking.WorkdirLock(out_dir, "build_pairs", inside=False):
        return _build_pairs(config, data_dir, out_dir, overwrite)


def _build_pairs(config: ml_collections.ConfigDict, data_dir: str | pathlib.Path, out_dir: pathlib.Path,
                 overwrite: bool) -> dict[str, Any]:
    data_dir, out_dir = pathlib.Path(data_dir), pathlib.Path(out_dir)
    refuse_existing(out_dir, overwrite)  # before the long computation, not only at the end
    dataset = load_dataset(data_dir)
    result = match_experiences(dataset, config, config.cache_dir or None)
    kept = result.dataset  # what the data-quality gate kept

    # The darkest experience (by image brightness, no ground truth) is the hardest partner of the first.
    darkest = darkest_experience(kept)
    # Raw SeqSLAM between the two: the baseline that the graph's indirect correspondences replace.
    darkest_seqslam = (run_seqslam(result.images[darkest], result.images[0], config.seqslam)
                       if darkest != 0 else None)
    evaluation = None
    with_gt = all(e.has_ground_truth for e in kept)
    if config.evaluate_with_ground_truth and with_gt:
        start = time.perf_counter()
        evaluation = evaluate(result, tuple(config.eval_thresholds), darkest,
                              None if darkest_seqslam is None else np.asarray(darkest_seqslam.matches))
        result.timings["evaluation"] = time.perf_counter() - start

    report: dict[str, Any] = {
        "data": str(data_dir), "experiences": dataset.names, "frames": [len(e) for e in dataset],
        "darkest_experience": kept[darkest].name,
        "config": config.to_dict(),
        "quality": result.quality,
        "edges": {f"{kept[q].name}->{kept[r].name}": {"cost": corr.cost, **corr.counts()}
                  for (q, r), corr in result.direct.items()},
        "vo": {kept[i].name: ({"source": "dataset"} if info is None else
                                  {"source": "stereo_vo", "fallbacks": int(info["fallback"].sum()),
                                   "median_inliers": float(np.median(info["num_inliers"])),
                                   "cached": bool(info["cached"])})
               for i, info in enumerate(result.vo_info)},
        "sampling": result.sampling_info,
        "ground_truth_evaluation": evaluation if evaluation is not None else
        ("disabled" if not config.evaluate_with_ground_truth else "no ground truth"),
        "timings_s": result.timings,
    }

    with staged_folder(out_dir, overwrite) as tmp:
        write_pairs(tmp / TRAIN_FILE, result.train)
        write_pairs(tmp / VAL_FILE, result.val)
        _write_correspondences(tmp / CORRESPONDENCES_FILE, result)
        if config.plots:
            _plots(tmp, result, evaluation, darkest, darkest_seqslam)
        report = json_ready(report)
        atomic.write_text(tmp / REPORT_FILE, json.dumps(report, indent=2) + "\n")
    return report
