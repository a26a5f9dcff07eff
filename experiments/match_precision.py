"""Where a trained network's localization matches land, against ground truth (analysis only).

    python -m experiments.match_precision --workdir=runs/default/train --data=runs/default/world \
        --teach=exp04_1000 --repeat=exp02_0700 [--cache_dir=runs/default/cache] [--checkpoint=best]

For repeat frames of one teach/repeat pair (keyframes by ground truth), every live keypoint with a
3-D point is searched densely over its keyframe's descriptor maps (`matching.dense_match`, the
`learned` localization path) and its match is compared with the ground-truth projection of its 3-D
point into the keyframe. Prints the median error and the share within 1, 2 and 5 px, by ZNCC of the
match, and the distance from the true location to the nearest map keypoint (the floor of sparse
matching). Reads ground-truth poses: it measures, it never feeds training or matching.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from selfsup_jax import geometry
from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.evaluation import associations
from selfsup_jax.extractor import inference
from selfsup_jax.features import matching
from selfsup_jax.localization.localize import keypoint_points
from selfsup_jax.training.checkpoints import load_trained

_WORKDIR = flags.DEFINE_string("workdir", None, "Training work directory.", required=True)
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_TEACH = flags.DEFINE_string("teach", None, "Teach (map) experience name.", required=True)
_REPEAT = flags.DEFINE_string("repeat", None, "Repeat (live) experience name.", required=True)
_CACHE = flags.DEFINE_string("cache_dir", "", "Cache root (its disparity/ folder is used).")
_CHECKPOINT = flags.DEFINE_enum("checkpoint", "best", ["best", "latest"], "Which checkpoint.")
_FRAMES = flags.DEFINE_integer("num_frames", 10, "Repeat frames, evenly spaced.")


def main(argv):
    del argv
    dataset = load_dataset(_DATA.value)
    cache = DisparityCache(f"{_CACHE.value}/disparity" if _CACHE.value else None)
    trained = load_trained(_WORKDIR.value, _CHECKPOINT.value)
    model = trained.config.model
    dense = jax.jit(lambda x: inference.extract_dense_features(trained.params, x, model))
    teach, repeat = dataset[_TEACH.value], dataset[_REPEAT.value]
    keyframes = associations.ground_truth_association(teach, repeat)
    T_world_teach, T_world_repeat = teach.ground_truth(), repeat.ground_truth()
    calib = teach.calibration
    camera = geometry.StereoCamera.from_calibration(calib)
    height, width = calib.image_shape
    errors, nearest, similarity = [], [], []
    for k in np.linspace(5, len(repeat) - 6, _FRAMES.value).astype(int).tolist():
        m = int(keyframes[k])
        live, live_right = repeat.stereo(k)
        key, key_right = teach.stereo(m)
        d_live = cache.get(live, live_right, calibration=calib)
        d_map = cache.get(key, key_right, calibration=calib)
        f_live, f_map = dense(jnp.asarray(live)), dense(jnp.asarray(key))
        known = np.isfinite(d_map) & (d_map > 0)
        match = matching.dense_match(f_live.features.descriptors, f_map.descriptor_maps,
                                     float(model.matching_temperature), 2, 2, trg_valid=jnp.asarray(known))
        p, has_point = keypoint_points(f_live.features.keypoints, d_live, camera)
        T_map_live = np.linalg.inv(T_world_teach[m]) @ T_world_repeat[k]
        p_map = np.asarray(p) @ T_map_live[:3, :3].T + T_map_live[:3, 3]
        truth = np.asarray(geometry.points_to_stereo(jnp.asarray(p_map, jnp.float32), camera))[:, :2]
        seen = (np.asarray(has_point) & (p_map[:, 2] > 0.5) & (truth[:, 0] >= 0) & (truth[:, 0] <= width - 1)
                & (truth[:, 1] >= 0) & (truth[:, 1] <= height - 1))
        errors.append(np.linalg.norm(np.asarray(match.uv) - truth, axis=1)[seen])
        similarity.append(np.asarray(match.similarity)[seen])
        map_keypoints = np.asarray(f_map.features.keypoints)
        nearest.append(np.linalg.norm(map_keypoints[None] - truth[:, None], axis=-1).min(axis=1)[seen])
    e, s, n = np.concatenate(errors), np.concatenate(similarity), np.concatenate(nearest)
    print(f"{trained.path} on {teach.name} (map) <- {repeat.name} (live), {e.size} live keypoints in view")
    print(f"dense match error: median {np.median(e):.2f} px, within 1 / 2 / 5 px "
          f"{np.mean(e < 1):.0%} / {np.mean(e < 2):.0%} / {np.mean(e < 5):.0%}")
    print(f"nearest map keypoint to the true location: median {np.median(n):.2f} px (the sparse floor)")
    for lo, hi in ((-1.0, 0.5), (0.5, 0.8), (0.8, 0.9), (0.9, 1.01)):
        sel = (s >= lo) & (s < hi)
        if sel.any():
            print(f"  ZNCC in [{lo:.1f}, {min(hi, 1.0):.1f}): {sel.sum()} matches, median error "
                  f"{np.median(e[sel]):.2f} px, {np.mean(e[sel] < 2):.0%} within 2 px")


if __name__ == "__main__":
    app.run(main)
