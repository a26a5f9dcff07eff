"""The training curves of a work directory, drawn from its metrics lines (metrics.jsonl).

loss.png (training loss and its running mean), val_inliers.png (validation inliers, with the
training inliers' running mean) and val_pose_error.png (validation pose errors next to the
identity's, when the validation pairs have ground truth).
"""

from __future__ import annotations

import pathlib

import numpy as np

from selfsup_jax import plotting


_LOSS_UNITS = {"metric": "m^2", "stereo": "px^2 in (u, v, d)", "image": "px^2"}


def _running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` finite values up to each point (NaN until one is seen)."""
    out = np.full(len(x), np.nan)
    for i in range(len(x)):
        recent = x[max(0, i - window + 1):i + 1]
        recent = recent[np.isfinite(recent)]
        if recent.size:
            out[i] = recent.mean()
    return out


def write_curves(workdir: pathlib.Path, records: list[dict], loss_space: str = "metric") -> list[pathlib.Path]:
    """loss.png, val_inliers.png and val_pose_error.png from the metrics lines."""
    train = [r for r in records if r.get("split") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    paths = []
    if train:
        train_steps = np.array([r["step"] for r in train], float)
        # A step where no pair reached min_inliers has loss 0 by construction; it is left out.
        loss = np.array([r["loss"] if r.get("pairs_in_loss", 1) > 0 else np.nan for r in train], float)
        window = max(1, len(loss) // 10)
        image = plotting.line_plot(
            {"loss": (train_steps, loss),
             f"running mean ({window} logs)": (train_steps, _running_mean(loss, window))},
            title=f"training keypoint loss ({_LOSS_UNITS.get(loss_space, '')}), steps with pairs in the loss",
            xlabel="step", ylabel="loss")
        paths.append(plotting.save_png(workdir / "loss.png", image))
    if val:
        steps = np.array([r["step"] for r in val], float)
        series = {"val median inliers": (steps, np.array([r["median_inliers"] for r in val], float)),
                  "val mean inliers": (steps, np.array([r["mean_inliers"] for r in val], float))}
        if train:
            inliers = np.array([r["num_inliers"] for r in train], float)
            series[f"train inliers (running mean, {window} logs)"] = (train_steps,
                                                                      _running_mean(inliers, window))
        image = plotting.line_plot(series, title="RANSAC inliers per pair", xlabel="step", ylabel="inliers")
        paths.append(plotting.save_png(workdir / "val_inliers.png", image))
        if "median_translation_error_m" in val[0]:
            series = {"translation (m)": (steps, np.array([r["median_translation_error_m"] for r in val], float)),
                      "rotation (deg)": (steps, np.array([r["median_rotation_error_deg"] for r in val], float))}
            # The "no motion" answer on the same pairs: a flat reference (the pairs do not change).
            identity = [r["median_identity_translation_error_m"] for r in val
                        if r.get("median_identity_translation_error_m") is not None]
            if identity:
                series["identity translation (m)"] = (steps, np.full(len(steps), float(identity[-1])))
            image = plotting.line_plot(
                series, title="validation median pose error (all pairs)", xlabel="step", ylabel="error",
                markers=True)
            paths.append(plotting.save_png(workdir / "val_pose_error.png", image))
    return paths
