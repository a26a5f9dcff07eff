"""Where a trained network's localization matches land, against ground truth (analysis only).

    python -m experiments.match_precision --workdir=runs/default/train --data=runs/default/world \
        --teach=exp05_1200 --repeat=exp11_2200 [--cache_dir=runs/default/cache] [--checkpoint=best] \
        [--search_radius=12 --exact_depth]

For repeat frames of one teach/repeat pair (keyframes by ground truth), every live keypoint with a
3-D point is searched densely over its keyframe's descriptor maps (`matching.dense_match`, the
`learned` localization path) and its match is compared with the ground-truth projection of its 3-D
point into the keyframe. Prints the median error and the share within 1, 2 and 5 px, by ZNCC of the
match, the distance from the true location to the nearest map keypoint (the floor of sparse
matching), and the signed mean error (du, dv) of the matches within 3 px by depth: a bias that a
pose fit turns into a rotation (0.3 px at the 128 px focal length of the default world is 0.13°),
which no amount of averaging over matches or frames removes.

`--search_radius` searches each keypoint within that many pixels of its true projection (a perfect
tracking prior; 0 = the whole image). `--exact_depth` (generated worlds only) takes the live 3-D
points from the renderer's depth instead of stereo and keeps only those the keyframe sees (the
renderer's keyframe depth agrees within 5 %), so the errors are the matcher's alone. Reads
ground-truth poses and depths: it measures, it never feeds training or matching.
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
from selfsup_jax.evaluation.offsets import DEPTH_BINS, BiasRow, signed_bias  # noqa: F401 (re-exported)
from selfsup_jax.extractor import inference
from selfsup_jax.features import matching
from selfsup_jax.localization.localize import LocalizationSettings, keypoint_points
from selfsup_jax.training.checkpoints import load_trained

_WORKDIR = flags.DEFINE_string("workdir", None, "Training work directory.", required=True)
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_TEACH = flags.DEFINE_string("teach", None, "Teach (map) experience name.", required=True)
_REPEAT = flags.DEFINE_string("repeat", None, "Repeat (live) experience name.", required=True)
_CACHE = flags.DEFINE_string("cache_dir", "", "Cache root (its disparity/ folder is used).")
_CHECKPOINT = flags.DEFINE_enum("checkpoint", "best", ["best", "latest"], "Which checkpoint.")
_FRAMES = flags.DEFINE_integer("num_frames", 10, "Repeat frames, evenly spaced.")
_RADIUS = flags.DEFINE_float("search_radius", 0.0, "Search window around the true projection (px, max "
                             "norm; 0 = whole image).")
_EXACT = flags.DEFINE_bool("exact_depth", False, "Live 3-D points and visibility from the renderer's depth "
                           "(generated worlds only).")

def true_projections(points_live: np.ndarray, T_map_live: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels of live-camera points in the map camera, and (N,) their map-camera depths."""
    p_map = np.asarray(points_live, np.float64) @ T_map_live[:3, :3].T + T_map_live[:3, 3]
    uvd = np.asarray(geometry.points_to_stereo(jnp.asarray(p_map, jnp.float32), camera))
    return uvd[:, :2].astype(np.float64), p_map[:, 2]


def main(argv):
    del argv
    dataset = load_dataset(_DATA.value)
    world = None
    if _EXACT.value:
        from selfsup_jax.world import exact_disparity, render_depth, world_from_metadata
        world, _ = world_from_metadata(dataset.metadata)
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
    settings = LocalizationSettings(depth_edge_px=1.0)
    radius = _RADIUS.value
    errors, signed, depths, nearest, similarity = [], [], [], [], []
    for k in np.linspace(5, len(repeat) - 6, _FRAMES.value).astype(int).tolist():
        m = int(keyframes[k])
        live, live_right = repeat.stereo(k)
        key, key_right = teach.stereo(m)
        d_map = cache.get(key, key_right, calibration=calib)
        if world is not None:
            d_live = exact_disparity(render_depth(world, T_world_repeat[k], calib), calib)
        else:
            d_live = cache.get(live, live_right, calibration=calib)
        f_live, f_map = dense(jnp.asarray(live)), dense(jnp.asarray(key))
        known = np.isfinite(d_map) & (d_map > 0)
        p, has_point = keypoint_points(f_live.features.keypoints, jnp.asarray(d_live), camera, settings)
        T_map_live = np.linalg.inv(T_world_teach[m]) @ T_world_repeat[k]
        truth, z_map = true_projections(np.asarray(p), T_map_live, camera)
        seen = (np.asarray(has_point) & (z_map > 0.5) & (truth[:, 0] >= 0) & (truth[:, 0] <= width - 1)
                & (truth[:, 1] >= 0) & (truth[:, 1] <= height - 1))
        if world is not None:  # not hidden in the keyframe behind another surface
            depth_map = render_depth(world, T_world_teach[m], calib)
            pixel = np.clip(np.round(truth).astype(int), 0, [width - 1, height - 1])
            seen &= np.abs(depth_map[pixel[:, 1], pixel[:, 0]] - z_map) < 0.05 * np.abs(z_map)
        match = matching.dense_match(f_live.features.descriptors, f_map.descriptor_maps,
                                     float(model.matching_temperature), 2, 2, trg_valid=jnp.asarray(known),
                                     src_uv=jnp.asarray(truth, jnp.float32) if radius > 0 else None,
                                     search_radius=radius)
        seen &= np.asarray(match.valid)
        delta = np.asarray(match.uv, np.float64) - truth
        errors.append(np.linalg.norm(delta, axis=1)[seen])
        signed.append(delta[seen])
        depths.append(np.asarray(p)[seen, 2])
        similarity.append(np.asarray(match.similarity)[seen])
        map_keypoints = np.asarray(f_map.features.keypoints)
        nearest.append(np.linalg.norm(map_keypoints[None] - truth[:, None], axis=-1).min(axis=1)[seen])
    e, s, n = np.concatenate(errors), np.concatenate(similarity), np.concatenate(nearest)
    window = f"within {radius:g} px of the true projection" if radius > 0 else "over the whole keyframe"
    print(f"{trained.path} on {teach.name} (map) <- {repeat.name} (live), {e.size} live keypoints in view, "
          f"searched {window}, live depth from {'the renderer' if world is not None else 'stereo'}")
    print(f"dense match error: median {np.median(e):.2f} px, within 1 / 2 / 5 px "
          f"{np.mean(e < 1):.0%} / {np.mean(e < 2):.0%} / {np.mean(e < 5):.0%}")
    print(f"nearest map keypoint to the true location: median {np.median(n):.2f} px (the sparse floor)")
    for lo, hi in ((-1.0, 0.5), (0.5, 0.8), (0.8, 0.9), (0.9, 1.01)):
        sel = (s >= lo) & (s < hi)
        if sel.any():
            print(f"  ZNCC in [{lo:.1f}, {min(hi, 1.0):.1f}): {sel.sum()} matches, median error "
                  f"{np.median(e[sel]):.2f} px, {np.mean(e[sel] < 2):.0%} within 2 px")
    print("signed error (match - truth) of the matches within 3 px, by live depth:")
    print("  depth (m)     matches  within 3 px  mean du  mean dv  median |error|")
    for row in signed_bias(np.concatenate(signed), np.concatenate(depths)):
        if row.count:
            print(f"  [{row.lo:>4.0f}, {row.hi:>4.0f})  {row.count:7d}  {row.within:11d}  {row.mean_du:+7.3f}  "
                  f"{row.mean_dv:+7.3f}  {row.median_error:6.2f}")


if __name__ == "__main__":
    app.run(main)
