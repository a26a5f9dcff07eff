"""Stereo VO drift of every drive of a dataset with ground truth, fresh results (no VO cache).

    python -m experiments.vo_drift --data=DIR [--workers=2]

Runs stage 1's VO (`odometry.parallel.estimate_odometry_all`, default `VOParams`) on every experience
into a temporary result folder (disparities are cached in DIR_dispcache) and prints per drive the
segment translation drift (%) and rotation drift (°/m) of `odometry_drift` (the goals: 2 %, 0.05 °/m),
the end drift, the constant-velocity fallbacks and the median / p90 per-step rotation error. Ground
truth only scores.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np
from absl import app, flags

from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.odometry.evaluation import odometry_drift, per_frame_errors
from selfsup_jax.odometry.parallel import estimate_odometry_all

_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_WORKERS = flags.DEFINE_integer("workers", 2, "VO worker processes (as stage 1's vo.workers).")


def main(argv):
    del argv
    dataset = load_dataset(_DATA.value)
    cache = DisparityCache(_DATA.value.rstrip("/") + "_dispcache")
    with tempfile.TemporaryDirectory() as results:
        start = time.perf_counter()
        estimates = estimate_odometry_all(list(dataset), cache, _WORKERS.value, result_dir=results, progress=False)
        seconds = time.perf_counter() - start
    print(f"{'drive':14s} {'segment %':>9s} {'deg/m':>7s} {'end %':>6s} {'fallbacks':>9s} "
          f"{'step rot med':>12s} {'p90':>6s}")
    for e, (vo, info) in zip(dataset, estimates):
        drift, steps = odometry_drift(vo, e.ground_truth()), per_frame_errors(vo, e.ground_truth())
        print(f"{e.name:14s} {drift['segment_translation_drift_pct']:9.2f} "
              f"{drift['segment_rotation_drift_deg_per_m']:7.4f} {drift['end_translation_drift_pct']:6.2f} "
              f"{int(info['fallback'].sum()):9d} {np.median(steps['rotation_deg']):11.3f}° "
              f"{np.percentile(steps['rotation_deg'], 90):5.3f}°")
    frames = sum(len(e) for e in dataset)
    print(f"\n{frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s, {_WORKERS.value} workers)")


if __name__ == "__main__":
    app.run(main)
