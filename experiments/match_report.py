"""How well does a network's soft assignment match? (uses ground truth: evaluation only)

    python -m experiments.match_report --config=experiments/configs/cpu.py --data=/tmp/world \
        --pairs=/tmp/pairs [--workdir=/tmp/train] [--config.model.matching_temperature=0.002]

For neighbouring frames of one drive and for stage-1 validation pairs, runs the training step's
correspondences and E-step (no gradients) with the config's network — untrained, or the best
checkpoint of --workdir — and prints, per set: the median distance in pixels between each soft-assigned
target point and the ground-truth projection of its source point, the fraction within 2 and 5 pixels,
the median RANSAC inlier count and the RANSAC success rate. This is the figure that decides whether
EM can start from a network: RANSAC needs inliers at its pixel threshold before any loss exists.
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
from selfsup_jax.training import checkpoints, losses
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import step as step_lib
from selfsup_jax.training import train as train_lib

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/cpu.py", "Training config file.")
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_PAIRS = flags.DEFINE_string("pairs", None, "Stage-1 output folder (pairs_val.csv).", required=True)
_WORKDIR = flags.DEFINE_string("workdir", "", "Training workdir whose best checkpoint is used ('' = untrained).")
_NUM_PAIRS = flags.DEFINE_integer("num_pairs", 16, "Pairs per set.")
_BETWEEN = flags.DEFINE_list("between", [], "Experiences: add a set of training pairs joining them to others.")
_JSON = flags.DEFINE_string("json", "", "Also write the figures to this JSON file.")


def _pair_figures(fwd, params, loader, dataset, rows) -> dict:
    errors, inliers, success, pose_error = [], [], [], []
    for start in range(0, len(rows), 2):
        chunk = rows[start:start + 2]
        batch = loader.load_rows(chunk)
        T_gt = data_lib.relative_ground_truth(dataset, chunk)
        corr, estimate = jax.device_get(fwd(params, batch, jax.random.key(start)))
        for b in range(len(chunk)):
            camera = jax.tree.map(lambda x: x[b], batch.camera)
            projected = geometry.points_to_stereo(
                geometry.transform_points(jnp.asarray(T_gt[b], jnp.float32), corr.p_src[b]), camera)
            error = np.linalg.norm(np.asarray(projected)[:, :2] - corr.uv_trg[b], axis=-1)
            errors.append(error[corr.valid[b]])
            inliers.append(int(estimate.num_inliers[b]))
            success.append(bool(estimate.success[b]))
            T_err = np.linalg.inv(T_gt[b]) @ np.asarray(estimate.T_ts[b], np.float64)
            pose_error.append(np.linalg.norm(T_err[:3, 3]) if success[-1] else np.inf)
    e, pose_error = np.concatenate(errors), np.array(pose_error)
    return {"pairs": len(rows), "median_error_px": float(np.median(e)), "within_2px": float(np.mean(e < 2)),
            "within_5px": float(np.mean(e < 5)), "median_inliers": float(np.median(inliers)),
            "success_rate": float(np.mean(success)),
            "pose_within_0.5m": float(np.mean(pose_error < 0.5)), "pose_within_2m": float(np.mean(pose_error < 2.0))}


def main(argv):
    del argv
    config = _CONFIG.value
    dataset = load_dataset(_DATA.value)
    val_pairs = read_pairs(pathlib.Path(_PAIRS.value) / VAL_FILE)
    cache = DisparityCache(pathlib.Path(config.cache_dir) / "disparity" if config.cache_dir else None)
    loader = data_lib.PairLoader(dataset, val_pairs, cache, source=str(pathlib.Path(_PAIRS.value) / VAL_FILE))
    # The initialisation `experiments.train` starts from.
    init_key = jax.random.fold_in(jax.random.key(int(config.train.seed)), 0)
    state, model, _ = train_lib.create_state(config, init_key)
    if _WORKDIR.value:
        manager = checkpoints.checkpoint_manager(pathlib.Path(_WORKDIR.value))
        step = manager.best_step() or manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"--workdir={_WORKDIR.value}: no checkpoint in its 'checkpoints' folder")
        state = checkpoints.restore(manager, step, state)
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
        report[name] = _pair_figures(fwd, state.params, loader, dataset, rows)
        r = report[name]
        print(f"{name}: soft-assignment error median {r['median_error_px']:.1f} px, within 2 px "
              f"{r['within_2px']:.0%}, within 5 px {r['within_5px']:.0%}; RANSAC inliers median "
              f"{r['median_inliers']:.1f}, success {r['success_rate']:.0%}; pose within 0.5 m {r['pose_within_0.5m']:.0%}, "
              f"within 2 m {r['pose_within_2m']:.0%} ({r['pairs']} pairs)", flush=True)
    if _JSON.value:
        pathlib.Path(_JSON.value).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    app.run(main)
