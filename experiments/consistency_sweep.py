r"""The temporal consistency check (`localization.consistency`) replayed on a finished evaluation.

    python -m experiments.consistency_sweep --eval=runs/default/eval --pairs=runs/default/pairs \
        --windows=0,3,6,9 --tolerances=0.15:1.5,0.10:1.0,0.30:3.0

Reads the evaluation's frames.npz and report.json (estimates, RANSAC's verdicts, ground-truth errors)
and the stage-1 VO, applies `consistency.confirmed` with each window and tolerance, and prints per
pair and method the report's metrics (`evaluation.report.summarize`): success, median inliers over
all frames, Δy RMSE (m) and its ratio to the identity's over the same frames, Δθ RMSE (°), median
|Δy|. No localization is rerun; ground truth only scores.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
from absl import app, flags

from selfsup_jax.evaluation import report as report_lib
from selfsup_jax.evaluation.methods import IDENTITY
from selfsup_jax.localization import consistency
from selfsup_jax.training.data import read_drive_poses

_EVAL = flags.DEFINE_string("eval", None, "evaluation output folder (frames.npz, report.json)", required=True)
_PAIRS = flags.DEFINE_string("pairs", None, "build_pairs output folder (correspondences.npz)", required=True)
_WINDOWS = flags.DEFINE_list("windows", ["0", "3", "6", "9"], "consistency windows, repeat frames (0 = off)")
_TOLERANCES = flags.DEFINE_list("tolerances", ["0.15:1.5"], "metres:degrees pairs")
_ASSOCIATION = flags.DEFINE_string("association", "ground_truth", "association to replay")


def _row(success, inliers, lateral, heading, identity_lateral):
    m = report_lib.summarize(success, inliers, lateral, heading, identity_lateral=identity_lateral)
    if not m["successes"]:
        return f"{0:4.0%}  –"
    ratio = "–" if m["lateral_rmse_over_identity"] is None else f"{m['lateral_rmse_over_identity']:.2f}×"
    return (f"{m['success_rate']:4.0%}  {m['median_inliers']:5.1f}  Δy {m['lateral_rmse_m']:.3f} ({ratio})  "
            f"Δθ {m['heading_rmse_deg']:.2f}°  median |Δy| {m['lateral_median_abs_m']:.3f}")


def main(argv):
    del argv
    folder = pathlib.Path(_EVAL.value)
    report = json.loads((folder / "report.json").read_text())
    frames = dict(np.load(folder / "frames.npz"))
    poses = read_drive_poses(pathlib.Path(_PAIRS.value) / "correspondences.npz")
    methods = [m for m in report["methods"] if m not in report.get("unavailable", {})]
    a = _ASSOCIATION.value
    for pair in report["pairs"]:
        prefix = f"{a}/{pair['key']}"
        if f"{prefix}/frames" not in frames:
            continue
        live, teach = frames[f"{prefix}/frames"], frames[f"{prefix}/teach_frames"]
        identity = frames[f"{prefix}/{IDENTITY}/lateral"]
        print(f"\n{pair['teach']} → {pair['repeat']} ({a}, {len(live)} frames)")
        for method in methods:
            p = f"{prefix}/{method}"
            raw = frames.get(f"{p}/ransac_success", frames[f"{p}/success"])
            for window in [int(w) for w in _WINDOWS.value]:
                for tolerance in (_TOLERANCES.value if window else _TOLERANCES.value[:1]):
                    metres, degrees = (float(x) for x in tolerance.split(":"))
                    settings = consistency.ConsistencySettings(window, metres, degrees)
                    kept = consistency.confirmed(frames[f"{p}/T_map_live"], raw, teach, live,
                                                 poses[pair["teach"]], poses[pair["repeat"]], settings)
                    label = f"window {window:2d}" + (f", {metres:g} m {degrees:g}°" if window else " (RANSAC)")
                    print(f"  {method:10s} {label:22s} " + _row(kept, frames[f"{p}/num_inliers"],
                                                                 frames[f"{p}/lateral"], frames[f"{p}/heading"],
                                                                 identity))


if __name__ == "__main__":
    app.run(main)
