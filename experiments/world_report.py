"""Report on a generated world: does it pose the paper's problem? (uses ground truth: evaluation only)

    python -m experiments.world_report --data=/tmp/world_default --out=/tmp/world_default_report

Writes, in --out: contact_sheet.png (the same places across every experience), disparity.png
(SGBM vs exact disparity, day and night), orb_inliers.png (inlier matrix), report.json, report.md,
and prints a summary. Checks: SGBM median error ≤ 0.5 px by day; ORB inliers between neighbouring
experiences at least 3× those between the brightest (noon) and the darkest (night) experience.
"""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
from absl import app, flags

from selfsup_jax import atomic, plotting
from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import compute_disparity
from selfsup_jax.data.folder import staged_folder
from selfsup_jax.evaluation import world_inliers
from selfsup_jax.progress import track
from selfsup_jax.world import exact_disparity, render_depth, world_from_metadata
from selfsup_jax.world import report as wr

_DATA = flags.DEFINE_string("data", None, "World dataset folder (from experiments.make_world).", required=True)
_OUT = flags.DEFINE_string("out", None, "Report folder (created).", required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing report folder.")
_SHEET_PLACES = flags.DEFINE_integer("sheet_places", 5, "Places (columns) in the contact sheet.")
_ORB_PLACES = flags.DEFINE_integer("orb_places", 30, "Places per experience pair for ORB inliers.")
_DISPARITY_FRAMES = flags.DEFINE_integer("disparity_frames", 6, "Frames per experience for SGBM error.")
_PHOTO_FRAMES = flags.DEFINE_integer("photometric_frames", 6, "Frames for photometric consistency.")
_MIN_RATIO = 3.0
_MAX_MEDIAN_ERROR = 0.5


def _colour_disparity(d: np.ndarray, d_max: float) -> np.ndarray:
    scaled = np.clip(np.nan_to_num(d, nan=0.0) / d_max, 0, 1)
    image = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    image[~(np.nan_to_num(d, nan=0.0) > 0)] = 0
    return image


def build_report(data: str, out: pathlib.Path) -> dict:
    dataset = load_dataset(data)
    world, config = world_from_metadata(dataset.metadata)
    calib = dataset[0].calibration
    poses = [e.ground_truth() for e in dataset]
    names = [e.name for e in dataset]
    meta = [e.metadata for e in dataset]
    labels = [f"{n} {m.get('label', '')}" for n, m in zip(names, meta)]
    ambient = np.array([m["ambient"] for m in meta])
    elevation = np.array([m["sun_elevation"] for m in meta])
    noon = int(np.argmax(elevation))
    night = int(len(meta) - 1 - np.argmin(ambient[::-1]))

    # (a) the same places in every experience.
    sheet_frames = wr.place_frames(poses, wr.reference_places(poses, _SHEET_PLACES.value, margin=5))
    rows = [[dataset[e].left(int(k)) for k in sheet_frames[e]] for e in range(len(dataset))]
    plotting.save_png(out / "contact_sheet.png", plotting.image_grid(
        rows, row_labels=labels, col_labels=[f"place {p}" for p in range(_SHEET_PLACES.value)]))

    # (b) SGBM against the exact disparity.
    disparity_rows, per_exp = [], []
    for e in track(range(len(dataset)), "SGBM vs exact", unit="experiences"):
        n = len(dataset[e])
        stats = []
        for k in np.linspace(2, n - 3, _DISPARITY_FRAMES.value).round().astype(int):
            left, right = dataset[e].stereo(int(k))
            depth = render_depth(world, poses[e][k], calib)
            stats.append(wr.disparity_accuracy(left, right, depth, calib))
            if e in (noon, night) and len(stats) == 2:
                exact = exact_disparity(depth, calib)
                sgbm = compute_disparity(left, right, calibration=calib)
                d_max = float(np.nanmax(exact))
                err = np.abs(np.nan_to_num(sgbm, nan=0) - exact)
                err_img = cv2.applyColorMap(np.clip(err / 2.0 * 255, 0, 255).astype(np.uint8),
                                            cv2.COLORMAP_INFERNO)[:, :, ::-1].copy()
                err_img[~np.isfinite(sgbm) | ~(exact > 0)] = 0
                disparity_rows.append((labels[e], [left, _colour_disparity(sgbm, d_max),
                                                   _colour_disparity(exact, d_max), err_img]))
        per_exp.append({"experience": names[e], "label": meta[e].get("label"),
                        **{key: float(np.nanmean([s[key] for s in stats])) for key in stats[0]}})
    plotting.save_png(out / "disparity.png", plotting.image_grid(
        [r for _, r in disparity_rows], row_labels=[lab for lab, _ in disparity_rows],
        col_labels=["left", "SGBM", "exact", "|error| (0-2 px)"]))
    day = [r for r, m in zip(per_exp, meta) if m["sun_elevation"] > 0]

    # (c) photometric consistency under the exact disparity.
    photo_frames = np.linspace(5, len(dataset[0]) - 6, _PHOTO_FRAMES.value).round().astype(int)
    photometric = {which: wr.photometric_report(world, dataset, e, photo_frames, calib)
                   for which, e in (("day", noon), ("night", night))}

    # (d) ORB across experiences at the same places.
    orb_frames = wr.place_frames(poses, wr.reference_places(poses, _ORB_PLACES.value))
    matrix = world_inliers.orb_inlier_matrix(dataset, orb_frames, calib)
    per_pair = world_inliers.pair_means(matrix)
    by_gap = world_inliers.inliers_by_gap(matrix)
    noon_night = float(per_pair[noon, night])
    ratio = by_gap[1] / max(noon_night, 1e-9)
    cell = max(1, 480 // len(per_pair))  # heatmap draws one pixel per entry: enlarge the cells
    heat = plotting.heatmap(np.kron(np.nan_to_num(per_pair, nan=np.nanmax(per_pair)), np.ones((cell, cell))),
                            title="mean ORB RANSAC inliers (row: map, col: live; diagonal: max)",
                            xlabel="experience index (0 = first)", ylabel="experience index")
    plotting.save_png(out / "orb_inliers.png", heat)

    counts = [world_inliers.feature_counts([dataset[e].left(int(k)) for k in orb_frames[e][::3]])
              for e in range(len(dataset))]
    report = {
        "dataset": str(data),
        "experiences": [{"name": n, "label": m.get("label"), "hour": m.get("hour"),
                         "sun_elevation_deg": float(np.degrees(m["sun_elevation"])),
                         "ambient": m["ambient"], "gain": m["gain"], "noise_sigma": m["noise_sigma"],
                         "frames": len(dataset[i]), "orb_keypoints": c["orb"], "sift_keypoints": c["sift"]}
                        for i, (n, m, c) in enumerate(zip(names, meta, counts))],
        "disparity": {"per_experience": per_exp,
                      "day_median_abs_error_px": float(np.mean([r["median_abs_error_px"] for r in day])),
                      "day_coverage": float(np.mean([r["coverage"] for r in day])),
                      "day_bad_1px": float(np.mean([r["bad_1px"] for r in day]))},
        "photometric": photometric,
        "orb_inliers": {"places": int(matrix.shape[2]), "matrix": per_pair.tolist(),
                        "by_gap": {str(g): v for g, v in by_gap.items()},
                        "gap1_mean": by_gap[1], "noon_experience": names[noon],
                        "night_experience": names[night], "noon_vs_night": noon_night,
                        "gap1_over_noon_night": ratio},
        "checks": {"sgbm_day_median_le_0.5px": bool(np.mean([r["median_abs_error_px"] for r in day])
                                                    <= _MAX_MEDIAN_ERROR),
                   "orb_gap1_at_least_3x_noon_night": bool(ratio >= _MIN_RATIO)},
    }
    return report


def _markdown(r: dict) -> str:
    lines = [f"# World report: `{r['dataset']}`", "",
             "![contact sheet](contact_sheet.png)", "",
             "| experience | label | sun elev. (deg) | ambient | gain | noise σ | ORB kp | SIFT kp | SGBM median err (px) | coverage |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e, d in zip(r["experiences"], r["disparity"]["per_experience"]):
        lines.append(f"| {e['name']} | {e['label']} | {e['sun_elevation_deg']:.1f} | {e['ambient']:.4f} | "
                     f"{e['gain']:.1f} | {e['noise_sigma']:.4f} | {e['orb_keypoints']:.0f} | "
                     f"{e['sift_keypoints']:.0f} | {d['median_abs_error_px']:.3f} | {d['coverage']:.2f} |")
    dsp, ph, orb = r["disparity"], r["photometric"], r["orb_inliers"]
    lines += ["", "## SGBM disparity vs exact", "",
              f"Daylight experiences: median |error| {dsp['day_median_abs_error_px']:.3f} px, "
              f"coverage {dsp['day_coverage']:.2f}, > 1 px {100 * dsp['day_bad_1px']:.1f} %.", "",
              "![disparity](disparity.png)", "",
              "## Photometric consistency (right warped to left by the exact disparity, grey 0–255)", "",
              "| | experience | stored (noisy) mean / median | noise-free mean / median | visible |",
              "|---|---|---|---|---|"]
    for which in ("day", "night"):
        p = ph[which]
        lines.append(f"| {which} | {p['experience']} | {p['stored_mean_abs_diff']:.2f} / "
                     f"{p['stored_median_abs_diff']:.2f} | {p['noise_free_mean_abs_diff']:.2f} / "
                     f"{p['noise_free_median_abs_diff']:.2f} | {p['visible_fraction']:.2f} |")
    lines += ["", f"## ORB RANSAC inliers between experiences ({orb['places']} places, ground-truth picked)", "",
              "| index gap | " + " | ".join(orb["by_gap"]) + " |",
              "|---|" + "---|" * len(orb["by_gap"]),
              "| mean inliers | " + " | ".join(f"{v:.1f}" for v in orb["by_gap"].values()) + " |", "",
              f"Neighbours (gap 1): {orb['gap1_mean']:.1f}; {orb['noon_experience']} vs "
              f"{orb['night_experience']}: {orb['noon_vs_night']:.1f}; ratio {orb['gap1_over_noon_night']:.1f}×.",
              "", "![ORB inliers](orb_inliers.png)", "", "## Checks", ""]
    lines += [f"- {k}: {'PASS' if v else 'FAIL'}" for k, v in r["checks"].items()]
    return "\n".join(lines) + "\n"


def main(argv):
    del argv
    out = pathlib.Path(_OUT.value)
    # Built in a temporary folder, renamed into place when complete.
    with staged_folder(out, _OVERWRITE.value) as tmp:
        report = build_report(_DATA.value, tmp)
        (tmp / "report.json").write_text(json.dumps(report, indent=1))
        atomic.atomic_write_text(tmp / "report.md", _markdown(report))
    orb, dsp, ph = report["orb_inliers"], report["disparity"], report["photometric"]
    print(f"SGBM vs exact (daylight): median |error| {dsp['day_median_abs_error_px']:.3f} px, "
          f"coverage {dsp['day_coverage']:.2f}")
    print(f"photometric |left - warped right| (stored / noise-free): day "
          f"{ph['day']['stored_mean_abs_diff']:.2f} / {ph['day']['noise_free_mean_abs_diff']:.2f}, night "
          f"{ph['night']['stored_mean_abs_diff']:.2f} / {ph['night']['noise_free_mean_abs_diff']:.2f}")
    print(f"ORB inliers: gap 1 {orb['gap1_mean']:.1f}, {orb['noon_experience']} vs {orb['night_experience']} "
          f"{orb['noon_vs_night']:.1f}, ratio {orb['gap1_over_noon_night']:.1f}x")
    print("checks: " + ", ".join(f"{k}={'PASS' if v else 'FAIL'}" for k, v in report["checks"].items()))
    print(f"report in {out}")


if __name__ == "__main__":
    app.run(main)
