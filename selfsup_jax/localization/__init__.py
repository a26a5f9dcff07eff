"""Metric localization of a live stereo frame against a map keyframe.

- `localize`: the stereo + RANSAC pipeline shared by every method: `keypoint_points`,
  `pose_from_matches`, `localize` (mutual nearest neighbours) and `localize_dense` (each live keypoint
  searched over the map frame's descriptor maps), `LocalizationSettings`. Import it from the module.
- `classical`: OpenCV ORB / SIFT / AKAZE keypoints and matching, the baselines fed to the same pipeline.
- `metrics`: pose errors and offsets of relative poses next to the identity ("no motion") estimate.
- `tracking`: teach & repeat tracking, each frame localized with the prior of the last accepted one
  carried along both drives' VO (`track`, `TrackingSettings`); `consistency`: the agreement check
  along the same VO.

The features come from `selfsup_jax.extractor` (the network) or `classical`; the teach & repeat
evaluation that runs all of this on pairs of experiences is `selfsup_jax.evaluation`.
"""
