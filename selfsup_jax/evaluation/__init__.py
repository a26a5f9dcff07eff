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
the same disparity, 3-D points and `ransac_pose` settings; 'orb:500' sets a keypoint budget;
'superpoint' (the published SuperPoint network from the weights file `superpoint.weights`, unavailable
without it) through the same pipeline as the classical ones.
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

Tracking (`config.tracking.window` > 0, off by default, on in the main job; needs the stage-1 folder):
each repeat run is localized frame after frame, each frame searched around the last accepted
localization of the previous `window` frames carried along both drives' VO (`localization.tracking`);
frames.npz records '<assoc>/<pair>/<method>/tracked' and '.../track_attempted'. The identity is not tracked.

Temporal consistency (`config.consistency.window` > 0, off by default; needs the stage-1 folder for
both drives' VO): a method's success on a frame then also needs an earlier successful localization
within the window, carried along both drives' VO, to agree with it (`localization.consistency`);
frames.npz keeps RANSAC's own verdict as '<assoc>/<pair>/<method>/ransac_success'. The identity is not
checked.

Outputs in OUT (written to a temporary folder, then renamed): report.md, report.json, frames.npz (per
frame results), inliers_<assoc>_<teach>_<repeat>.png, errors_<assoc>_{lateral,heading}.png,
offsets_<assoc>_<teach>_<repeat>_<method>.png (estimated against true lateral offset).

Modules, in the order of a run:
  `associations`  pairs of experiences, keyframe association, held-out frames
  `methods`       the identity, the learned features and the classical baselines, batched
  `report`        per-frame errors, Table I metrics, report.md / report.json / frames.npz
  `plots`         the figures of the report
  `runner`        `run_evaluation` and the `experiments.evaluate` command (`evaluate`)
  `world_inliers` ORB inliers between experiences at the same place (the world report's check)
Trained networks are read by `training.checkpoints.load_learned`.
"""
