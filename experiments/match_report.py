"""How well does a network's soft assignment match? (uses ground truth: evaluation only)

    python -m experiments.match_report --config=experiments/configs/cpu.py --data=/tmp/world \
        --pairs=/tmp/pairs [--workdir=/tmp/train] [--config.model.matching_temperature=0.002]

For neighbouring frames of one drive and for stage-1 validation pairs, runs the training step's
correspondences and E-step (no gradients) with the config's network — untrained, or the best
checkpoint of --workdir — and prints, per set: the median distance in pixels between each soft-assigned
target point and the ground-truth projection of its source point, the fraction within 2 and 5 pixels,
the median RANSAC inlier count and the RANSAC success rate. This is the figure that decides whether
EM can start from a network: RANSAC needs inliers at its pixel threshold before any loss exists.

Source points without a true match are left out of the pixel error, and counted: those whose
projection leaves the target image (or lies behind the camera), and those occluded in the target
(projected depth more than 5 % + 0.1 m beyond the target's own stereo depth at that pixel;
`localization.metrics.target_visibility`). Against the trivial "no motion" answer it also prints the
E-step pose's lateral slope against the true lateral offset over the pairs (least squares through
the origin over the successful pairs, vehicle frame; 1 = right, 0 = the identity's answer) and the
share of pairs whose E-step translation error is below the identity's, |t_true| (failures count as
not below), over all pairs and over the day pairs (neither experience labelled night).
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import geometry
from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import TRAIN_FILE, VAL_FILE, read_pairs
from selfsup_jax.localization import metrics
from selfsup_jax.training import checkpoints, losses
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import step as step_lib
from selfsup_jax.training import state as state_lib

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/cpu.py", "Training config file.")
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_PAIRS = flags.DEFINE_string("pairs", None, "Stage-1 output folder (pairs_val.csv).", required=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Training workdir whose best checkpoint is used ('' = untrained).")
_NUM_PAIRS = flags.DEFINE_integer("num_pairs", 16, "Pairs per set.")
_BETWEEN = flags.DEFINE_list("between", [], "Experiences: add a set of training pairs joining them to others.")
_JSON = flags.DEFINE_string("json", "", "Also write the figures to this JSON file.")
# A source point is hidden in the target when it lies more than 5 % + 0.1 m beyond the target's own depth.
_OCCLUSION_TOLERANCE, _OCCLUSION_MARGIN_M = 0.05, 0.1


def _pair_figures(fwd, params, loader, dataset, rows) -> dict:
    errors, inliers, success, pose_error = [], [], [], []
    T_est, T_true, T_sv = [], [], []
    counts = {"points": 0, "outside_view": 0, "occluded": 0}
    for start in range(0, len(rows), 2):
        chunk = rows[start:start + 2]
        batch = loader.load_rows(chunk)
        T_gt = data_lib.relative_ground_truth(dataset, chunk)
        corr, estimate = jax.device_get(fwd(params, batch, jax.random.key(start)))
        for b in range(len(chunk)):
            camera = jax.tree.map(lambda x: x[b], batch.camera)
            p_trg = geometry.transform_points(jnp.asarray(T_gt[b], jnp.float32), corr.p_src[b])
            projected = np.asarray(geometry.points_to_stereo(p_trg, camera))
            # Source points the target cannot see have no true match: leave them out of the error.
            in_view, occluded = metrics.target_visibility(
                projected[:, :2], np.asarray(p_trg)[:, 2], batch.target_disparity[b], batch.target_valid[b],
                float(camera.fu), float(camera.baseline), _OCCLUSION_TOLERANCE, _OCCLUSION_MARGIN_M)
            valid = np.asarray(corr.valid[b], bool)
            counts["points"] += int(valid.sum())
            counts["outside_view"] += int((valid & ~in_view).sum())
            counts["occluded"] += int((valid & occluded).sum())
            error = np.linalg.norm(projected[:, :2] - corr.uv_trg[b], axis=-1)
            errors.append(error[valid & in_view & ~occluded])
            inliers.append(int(estimate.num_inliers[b]))
            success.append(bool(estimate.success[b]))
            T_err = np.linalg.inv(T_gt[b]) @ np.asarray(estimate.T_ts[b], np.float64)
            pose_error.append(np.linalg.norm(T_err[:3, 3]) if success[-1] else np.inf)
            T_est.append(np.asarray(estimate.T_ts[b], np.float64))
            T_true.append(T_gt[b])
            T_sv.append(dataset[chunk[b][0]].calibration.T_sv)
    e, pose_error = np.concatenate(errors), np.array(pose_error)
    T_est, T_true, T_sv, ok = np.stack(T_est), np.stack(T_true), np.stack(T_sv), np.array(success)
    night = {e.name for e in dataset if str(e.metadata.get("label", "")).lower() == "night"}
    day = np.array([s not in night and t not in night for s, _, t, _ in rows], bool)
    _, true_lateral, _ = metrics.vehicle_offsets(T_true, T_sv)
    _, estimated_lateral, _ = metrics.vehicle_offsets(T_est, T_sv)
    median = lambda x: float(np.median(x)) if x.size else None
    return {"pairs": len(rows), "median_error_px": median(e),
            "within_2px": float(np.mean(e < 2)) if e.size else None,
            "within_5px": float(np.mean(e < 5)) if e.size else None,
            "points": counts["points"], "points_measured": int(e.size),
            "left_out_outside_view": counts["outside_view"], "left_out_occluded": counts["occluded"],
            "median_inliers": float(np.median(inliers)), "success_rate": float(np.mean(success)),
            "pose_within_0.5m": float(np.mean(pose_error < 0.5)), "pose_within_2m": float(np.mean(pose_error < 2.0)),
            "lateral_slope": metrics.slope_through_origin(estimated_lateral, true_lateral, ok),
            **metrics.identity_comparison(T_est, T_true, ok),
            "day_pairs": int(day.sum()),
            "day_share_beats_identity": metrics.identity_comparison(T_est[day], T_true[day], ok[day])[
                "share_beats_identity"]}


def main(argv):
    del argv
    config = _CONFIG.value
    dataset = load_dataset(_DATA.value)
    val_pairs = read_pairs(pathlib.Path(_PAIRS.value) / VAL_FILE)
    cache = DisparityCache(pathlib.Path(config.cache_dir) / "disparity" if config.cache_dir else None)
    loader = data_lib.PairLoader(dataset, val_pairs, cache, source=str(pathlib.Path(_PAIRS.value) / VAL_FILE))
    # The initialisation `experiments.train` starts from.
    init_key = jax.random.fold_in(jax.random.key(int(config.train.seed)), 0)
    state, model, _ = state_lib.create_state(config, init_key)
    params = state.params
    if _WORKDIR.value:
        # The best checkpoint (the latest when none was validated), as the evaluation reads it.
        params = checkpoints.load_learned(_WORKDIR.value, "best").params
    settings = losses.settings_from_config(config)
    fwd = jax.jit(lambda p, batch, key: step_lib.forward(model, p, batch, step_lib.pair_keys(key, batch.size),
                                                          settings))
    n = _NUM_PAIRS.value
    sets = {
        "neighbouring_frames": data_lib.temporal_rows(np.random.default_rng(0), dataset, n, 1),
        "stage1_validation": data_lib.manifest_rows(val_pairs, range(min(n, len(val_pairs)))),
    }
    if _BETWEEN.value:
        train_pairs = read_pairs(pathlib.Path(_PAIRS.value) / TRAIN_FILE)
        chosen = set(_BETWEEN.value)
        unknown = chosen - {e.name for e in dataset}
        if unknown:
            raise ValueError(f"--between: no experience named {sorted(unknown)} in {_DATA.value}")
        joins = [i for i in range(len(train_pairs))
                 if (train_pairs.source_experience[i] in chosen) != (train_pairs.target_experience[i] in chosen)]
        picked = np.random.default_rng(0).choice(joins, min(n, len(joins)), replace=False) if joins else []
        sets["train_pairs_between"] = data_lib.manifest_rows(train_pairs, sorted(int(i) for i in picked))
    report = {"network": _WORKDIR.value or "untrained", "matching_temperature": settings.match_temperature,
              "cell_size": settings.cell_size}
    for name, rows in sets.items():
        if not rows:
            print(f"{name}: no pairs", flush=True)
            continue
        report[name] = _pair_figures(fwd, params, loader, dataset, rows)
        r = report[name]
        fmt = lambda x, spec: "n/a" if x is None else format(x, spec)
        print(f"{name}: soft-assignment error median {fmt(r['median_error_px'], '.1f')} px, within 2 px "
              f"{fmt(r['within_2px'], '.0%')}, within 5 px {fmt(r['within_5px'], '.0%')} over "
              f"{r['points_measured']} of {r['points']} source points (left out: {r['left_out_outside_view']} "
              f"outside the target view, {r['left_out_occluded']} occluded in the target); RANSAC inliers median "
              f"{r['median_inliers']:.1f}, success {r['success_rate']:.0%}; pose within 0.5 m {r['pose_within_0.5m']:.0%}, "
              f"within 2 m {r['pose_within_2m']:.0%}; E-step lateral slope against the true lateral offset "
              f"{fmt(r['lateral_slope'], '.2f')} (1 = right, 0 = no motion), beats the identity (translation error "
              f"below |t_true|, median {fmt(r['median_identity_translation_error_m'], '.2f')} m) on "
              f"{fmt(r['share_beats_identity'], '.0%')} of the pairs ({r['pairs']} pairs; "
              f"{fmt(r['day_share_beats_identity'], '.0%')} of the {r['day_pairs']} day pairs)", flush=True)
    if _JSON.value:
        pathlib.Path(_JSON.value).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    app.run(main)
