"""Feature shifts that come from the light alone: one pose rendered under two experiences' conditions
(analysis only, generated worlds).

    python -m experiments.same_pose --data=runs/default/world --map=exp05_1200 --live=exp11_2200 \
        [--method=sift | --method=learned --workdir=runs/default/train] [--map_sun=False] \
        [--live_noise=False] [--map_noise=False] [--num_frames=40]

Every `num_frames`-th pose of the live drive's ground truth is rendered twice, from the same camera:
under the map experience's conditions and under the live one's. Nothing differs between the two
images but the light (sun, sky, headlight, exposure, noise), so a live keypoint's match in the map
render should land on the keypoint's own pixel. The signed mean offset (match − keypoint) of the
matches within 3 px, by depth (`match_precision.signed_bias`), is what the light alone moves a
feature by. A horizontal offset of far points turns a pose fit's heading (0.3 px at the 128 px focal
length of the default world is 0.13°).

- `--method=sift`: OpenCV SIFT on both renders, ratio test 0.8 (the evaluation's classical matching).
- `--method=learned`: the network's keypoints in the live render, searched densely over the map
  render's descriptor maps within 12 px of their own pixel (`matching.dense_match`, the `learned`
  localization path), over pixels with a depth.
- `--map_sun=False` renders the map without direct sunlight (sky light only): the test of whether a
  shift comes from the sun's shading. `--live_noise` / `--map_noise` switch each render's sensor
  noise.

Reads the world's geometry and ground-truth poses: it measures, it never feeds training or matching.
"""

from __future__ import annotations

import jax
import numpy as np
from absl import app, flags

from selfsup_jax.data import load_dataset
from selfsup_jax.evaluation.offsets import learned_offsets, sift_offsets, signed_bias

_DATA = flags.DEFINE_string("data", None, "Generated dataset folder.", required=True)
_MAP = flags.DEFINE_string("map", None, "Experience whose conditions light the map render.", required=True)
_LIVE = flags.DEFINE_string("live", None, "Experience whose poses and conditions give the live render.",
                            required=True)
_METHOD = flags.DEFINE_enum("method", "sift", ["sift", "learned"], "Which features are matched.")
_WORKDIR = flags.DEFINE_string("workdir", "", "Training work directory (--method=learned).")
_CHECKPOINT = flags.DEFINE_enum("checkpoint", "best", ["best", "latest"], "Which checkpoint.")
_FRAMES = flags.DEFINE_integer("num_frames", 40, "Live poses, evenly spaced.")
_MAP_SUN = flags.DEFINE_bool("map_sun", True, "Direct sunlight in the map render.")
_LIVE_NOISE = flags.DEFINE_bool("live_noise", True, "Sensor noise in the live render.")
_MAP_NOISE = flags.DEFINE_bool("map_noise", True, "Sensor noise in the map render.")

# Depths from here on are the sky's bin (metres).
SKY = 1e9


def main(argv):
    del argv
    from selfsup_jax.world import render_frame, world_from_metadata

    dataset = load_dataset(_DATA.value)
    try:
        world, _ = world_from_metadata(dataset.metadata)
    except ValueError as e:
        raise app.UsageError(f"--data={_DATA.value}: {e}") from e
    live, map_ = dataset[_LIVE.value], dataset[_MAP.value]
    map_conditions, live_conditions = dict(map_.metadata), dict(live.metadata)
    if not _MAP_SUN.value:
        map_conditions["sun_rgb"] = [0.0, 0.0, 0.0]
    if _METHOD.value == "learned":
        if not _WORKDIR.value:
            raise app.UsageError("--method=learned needs --workdir (a training work directory)")
        from selfsup_jax.extractor import inference
        from selfsup_jax.training.checkpoints import load_trained

        trained = load_trained(_WORKDIR.value, _CHECKPOINT.value)
        model = trained.config.model
        dense = jax.jit(lambda x: inference.extract_dense_features(trained.params, x, model))
        offsets = lambda a, b, z: learned_offsets(dense, float(model.matching_temperature), a, b, z)  # noqa: E731
    else:
        offsets = sift_offsets
    poses, calib = live.ground_truth(), live.calibration
    errors, depths = [], []
    for k in np.linspace(0, len(live) - 1, _FRAMES.value).astype(int).tolist():
        image_map, depth = render_frame(world, poses[k], calib, map_conditions,
                                        [k, 1, 0] if _MAP_NOISE.value else None)
        image_live, _ = render_frame(world, poses[k], calib, live_conditions, [k, 2, 0] if _LIVE_NOISE.value else None)
        e, z = offsets(image_map, image_live, depth)
        errors.append(e)
        depths.append(z)
    e, z = np.concatenate(errors), np.concatenate(depths)
    z = np.where(np.isfinite(z), z, 2 * SKY)  # keypoints on sky pixels (silhouettes): their own bin
    print(f"{_METHOD.value}: {map_.name} (map{'' if _MAP_SUN.value else ', no sun'}"
          f"{'' if _MAP_NOISE.value else ', no noise'}) <- {live.name} (live"
          f"{'' if _LIVE_NOISE.value else ', no noise'}), same pose, {_FRAMES.value} poses, {len(e)} matches, "
          f"{np.mean(np.linalg.norm(e, axis=1) < 3):.0%} within 3 px")
    print("signed offset (match - keypoint) of the matches within 3 px, by depth at the keypoint:")
    print("  depth (m)     matches  within 3 px  mean du  mean dv  median |offset|")
    for row in signed_bias(e, z, bins=(0.0, 5.0, 10.0, 15.0, 30.0, SKY, np.inf)):
        if row.count:
            name = "sky" if row.lo >= SKY else f"[{row.lo:.0f}, {row.hi:.0f})" if row.hi < SKY else f"[{row.lo:.0f}, inf)"
            print(f"  {name:12s}  {row.count:7d}  {row.within:11d}  {row.mean_du:+7.3f}  {row.mean_dv:+7.3f}  "
                  f"{row.median_error:6.2f}")


if __name__ == "__main__":
    app.run(main)
