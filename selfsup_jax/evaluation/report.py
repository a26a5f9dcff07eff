"""Per-frame errors, the Table I metrics of a pair and method, and the report files.

`frame_errors` / `true_offsets` compare estimates T_map_live with ground truth in the vehicle frame
(`geometry.path_errors`, `localization.metrics`); `summarize` gives one pair and method's metrics
next to the identity's; `format_tables` / `format_report` write report.md; `write_outputs` writes
report.md, report.json, frames.npz and the figures (`evaluation.plots`) into a folder atomically.
"""

from __future__ import annotations

import json
import pathlib

import jax.numpy as jnp
import numpy as np

from selfsup_jax import atomic
from selfsup_jax.data.folder import staged_folder
from selfsup_jax.data.transforms import invert
from selfsup_jax.evaluation import plots as plots_lib
from selfsup_jax.evaluation.methods import IDENTITY, IDENTITY_LABEL
from selfsup_jax.geometry import path_errors
from selfsup_jax.localization import metrics

REPORT_MD, REPORT_JSON, FRAMES_NPZ = "report.md", "report.json", "frames.npz"
MIN_IDENTITY_RMSE_M = 1e-3  # the smallest identity RMSE a method's RMSE is divided by


def frame_errors(T_map_live: np.ndarray, T_world_map: np.ndarray, T_world_live: np.ndarray,
                 T_sv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Path-following errors of estimated live-in-map poses against ground truth.

    Args:
      T_map_live: (F, 4, 4) estimates (live camera → map camera).
      T_world_map, T_world_live: (F, 4, 4) true camera poses of the map keyframes and live frames.
      T_sv: (4, 4) vehicle → sensor.
    Returns:
      (longitudinal, lateral, heading), each (F,) float64: metres, metres, radians (vehicle frame).
    """
    T_gt = invert(T_world_map) @ T_world_live
    errors = path_errors(jnp.asarray(T_map_live, jnp.float32), jnp.asarray(T_gt, jnp.float32),
                         jnp.asarray(T_sv, jnp.float32))
    return tuple(np.asarray(x, np.float64) for x in errors)


def true_offsets(T_world_map: np.ndarray, T_world_live: np.ndarray,
                 T_sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset (m) and yaw (rad) of the true T_map_live = T_world_map⁻¹ T_world_live, vehicle frame.

    Args:
      T_world_map, T_world_live: (F, 4, 4) true camera poses of the map keyframes and live frames.
      T_sv: (4, 4) vehicle → sensor.
    Returns:
      (lateral, yaw), each (F,) float64 (`metrics.vehicle_offsets`).
    """
    _, lateral, yaw = metrics.vehicle_offsets(invert(T_world_map) @ T_world_live, T_sv)
    return lateral, yaw


def record_method(frames_out: dict, results: dict, held_out_mask: np.ndarray | None, prefix: str,
                  name: str, T_est: np.ndarray, success: np.ndarray, num_inliers: np.ndarray,
                  T_world_map: np.ndarray | None, T_world_live: np.ndarray | None, T_sv: np.ndarray) -> None:
    """Errors, offsets and summaries of one method's estimates on one pair and association.

    Writes '<prefix>/<name>/<field>' into `frames_out` (T_map_live, success, num_inliers, longitudinal,
    lateral, heading, estimated_lateral, estimated_heading) and the summaries into
    `results[subset][pair][name]`. Needs '<prefix>/true_lateral' and '<prefix>/true_heading' in
    `frames_out`, and the identity's lateral errors there unless `name` is the identity itself.
    Without ground truth (T_world_map / T_world_live None) only what needs none is recorded: the
    estimates, success, inliers and the estimated offsets; the error metrics are None.
    """
    pair = prefix.split("/", 1)[1]
    _, estimated_lateral, estimated_heading = metrics.vehicle_offsets(T_est, T_sv)
    fields = {"T_map_live": T_est, "success": success, "num_inliers": num_inliers,
              "estimated_lateral": estimated_lateral, "estimated_heading": estimated_heading}
    with_gt = T_world_map is not None and T_world_live is not None
    if with_gt:
        fields["longitudinal"], fields["lateral"], fields["heading"] = frame_errors(
            T_est, T_world_map, T_world_live, T_sv)
        true = (frames_out[f"{prefix}/true_lateral"], frames_out[f"{prefix}/true_heading"])
        identity_lateral = fields["lateral"] if name == IDENTITY else frames_out[f"{prefix}/{IDENTITY}/lateral"]
    for field, value in fields.items():
        frames_out[f"{prefix}/{name}/{field}"] = value

    def summary(m):
        """The summary over the frames m selects (slice(None): all of them)."""
        if not with_gt:
            return summarize(success[m], num_inliers[m], None, None)
        return summarize(success[m], num_inliers[m], fields["lateral"][m], fields["heading"][m],
                         true_offset=(true[0][m], true[1][m]),
                         estimated_offset=(estimated_lateral[m], estimated_heading[m]),
                         identity_lateral=identity_lateral[m])

    results["all"].setdefault(pair, {})[name] = summary(slice(None))
    if held_out_mask is not None:
        results["held_out"].setdefault(pair, {})[name] = summary(held_out_mask)


def summarize(success: np.ndarray, num_inliers: np.ndarray, lateral: np.ndarray | None,
              heading: np.ndarray | None, *,
              true_offset: tuple[np.ndarray, np.ndarray] | None = None,
              estimated_offset: tuple[np.ndarray, np.ndarray] | None = None,
              identity_lateral: np.ndarray | None = None) -> dict:
    """Table I metrics of one pair and method from per-frame results (heading in radians).

    Args:
      success, num_inliers: (F,) per-frame RANSAC success and inlier count.
      lateral, heading: (F,) path errors (`frame_errors`), metres and radians; None without ground
        truth (every error metric is then None).
      true_offset: optional ((F,) lateral m, (F,) yaw rad) of the true relative poses in the vehicle
        frame (`metrics.vehicle_offsets`); with `estimated_offset`, gives the slopes.
      estimated_offset: optional, the same of the estimates.
      identity_lateral: optional (F,) lateral errors of the identity estimate on the same frames; gives
        the share of frames better than the identity and the RMSE ratio (both RMSEs over the successes).
    Returns:
      dict of frames, successes, success_rate, median_inliers, lateral_rmse_m, heading_rmse_deg,
      lateral_median_abs_m, heading_median_abs_deg and (None where undefined or not given)
      lateral_slope / heading_slope (least squares through the origin of estimated against true
      lateral offset / yaw over the successful frames: 1 is perfect, 0 is the identity),
      share_lateral_below_identity (share of all frames, failed ones counting as not below, whose
      |lateral error| is below the identity's) and lateral_rmse_over_identity (lateral_rmse_m ÷ the
      identity's lateral RMSE over the same successful frames; None where that is below
      `MIN_IDENTITY_RMSE_M`).
    """
    n = int(success.size)
    ok = success.astype(bool)
    if lateral is None or heading is None:  # no ground truth: no errors, nor anything made of them
        lat = head = np.empty(0)
        true_offset = estimated_offset = identity_lateral = None
    else:
        lat, head = lateral[ok], np.degrees(heading[ok])

    def rmse(x):
        return float(np.sqrt(np.mean(x * x))) if x.size else None

    def median_abs(x):
        return float(np.median(np.abs(x))) if x.size else None

    lateral_slope = heading_slope = share = ratio = None
    if true_offset is not None and estimated_offset is not None:
        lateral_slope = metrics.slope_through_origin(estimated_offset[0], true_offset[0], ok)
        heading_slope = metrics.slope_through_origin(estimated_offset[1], true_offset[1], ok)
    if identity_lateral is not None:
        share = metrics.share_below(lateral, identity_lateral, ok)
        # On the same (successful) frames as the method's RMSE, so that succeeding only on easy frames
        # does not flatter the ratio.
        identity_rmse = rmse(np.asarray(identity_lateral, np.float64)[ok])
        # Below a millimetre the identity is right on those frames and a ratio to it says nothing (a
        # method that succeeded once where the drives coincide gave 0.44 m "= 7e8 × the identity").
        if rmse(lat) is not None and identity_rmse is not None and identity_rmse >= MIN_IDENTITY_RMSE_M:
            ratio = rmse(lat) / identity_rmse
    return {
        "frames": n,
        "successes": int(ok.sum()),
        "success_rate": float(ok.mean()) if n else None,
        "median_inliers": float(np.median(num_inliers)) if n else None,
        "lateral_rmse_m": rmse(lat),
        "heading_rmse_deg": rmse(head),
        "lateral_median_abs_m": median_abs(lat),
        "heading_median_abs_deg": median_abs(head),
        "lateral_slope": lateral_slope,
        "heading_slope": heading_slope,
        "share_lateral_below_identity": share,
        "lateral_rmse_over_identity": ratio,
    }


def _fmt(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def format_tables(report: dict, association: str, subset: str = "all") -> str:
    """Markdown: a Table I layout (methods × pairs) and a long layout (one row per pair and method)."""
    results = report["results"][association][subset]
    pairs = report["pairs"]
    # The reference rows (the identity) first, under their labels; reports written before them have none.
    labels = dict(report.get("reference_methods", {})) | {m: m for m in report["methods"]}
    header = "| method | " + " | ".join(
        f"{p['teach']}→{p['repeat']} ({p['teach_label']}→{p['repeat_label']}) Δy / Δθ / inliers / success"
        for p in pairs) + " |"
    lines = [header, "|" + "---|" * (len(pairs) + 1)]
    for m, label in labels.items():
        cells = []
        for p in pairs:
            r = results.get(p["key"], {}).get(m)  # none: e.g. stage 1 left the pair's experience out
            if r is None:
                cells.append("n/a")
                continue
            succ = None if r["success_rate"] is None else 100 * r["success_rate"]
            cells.append(f"{_fmt(r['lateral_rmse_m'], '.3f')} / {_fmt(r['heading_rmse_deg'], '.2f')} / "
                         f"{_fmt(r['median_inliers'], '.0f')} / {_fmt(succ, '.0f')}%")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    long = ["| pair | method | frames | Δy RMSE (m) | Δy RMSE ÷ identity's | Δθ RMSE (deg) | Δy slope | "
            "Δθ slope | share Δy below identity | median inliers | success |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in pairs:
        for m, label in labels.items():
            r = results.get(p["key"], {}).get(m)
            if r is None:
                long.append(f"| {p['teach']}→{p['repeat']} | {label} | – |" + " n/a |" * 8)
                continue
            succ = None if r["success_rate"] is None else 100 * r["success_rate"]
            share = r.get("share_lateral_below_identity")
            share = "–" if share is None else f"{100 * share:.0f}%"
            long.append(f"| {p['teach']}→{p['repeat']} | {label} | {r['frames']} | "
                        f"{_fmt(r['lateral_rmse_m'], '.3f')} | "
                        f"{_fmt(r.get('lateral_rmse_over_identity'), '.2f')} | {_fmt(r['heading_rmse_deg'], '.2f')} | "
                        f"{_fmt(r.get('lateral_slope'), '.2f')} | {_fmt(r.get('heading_slope'), '.2f')} | "
                        f"{share} | "
                        f"{_fmt(r['median_inliers'], '.0f')} | {_fmt(succ, '.1f')}% |")
    return "\n".join(lines) + "\n\n" + "\n".join(long) + "\n"


def format_report(report: dict) -> str:
    """The whole report.md text."""
    out = ["# Teach & repeat localization", "",
           f"Data: `{report['data']}`; checkpoint: `{report.get('checkpoint') or 'none'}`; "
           f"frames per repeat: every {report['frame_stride']}. Δy, Δθ: RMSE over successful frames; "
           "inliers: median inliers over all frames; success: RANSAC success rate. "
           f"'{IDENTITY_LABEL}' is the trivial estimate T_map_live = I on every frame: a figure it also "
           "reaches says nothing about a method. Δy / Δθ slope: least squares through the origin of the "
           "estimated against the true lateral offset / heading of T_map_live in the vehicle frame, over the "
           "successful frames (1 = right, 0 = the identity's answer); share Δy below identity: frames, out of "
           "all (failures count as not below), whose |Δy| is below the identity's on the same frame; Δy RMSE ÷ "
           "identity's: both over the method's successful frames.", ""]
    if report.get("ground_truth") is False:
        out += ["Without ground truth: success, inliers and the stage-1 association only; every error is '–'.", ""]
    for note in report.get("notes", []):
        out.append(f"- {note}")
    if report.get("notes"):
        out.append("")
    for association in report["associations"]:
        for subset in report["results"][association]:
            title = {"all": "all evaluated frames",
                     "held_out": "held-out frames (teach and repeat images in no training pair)"}[subset]
            out += [f"## Association: {association} — {title}", "", format_tables(report, association, subset)]
    return "\n".join(out)


def write_outputs(out_dir: str | pathlib.Path, report: dict, frames: dict[str, np.ndarray],
                  min_inliers: int, plots: bool = True, overwrite: bool = False) -> pathlib.Path:
    """Writes report.md, report.json, frames.npz and the plots atomically into out_dir."""
    out_dir = pathlib.Path(out_dir)
    with staged_folder(out_dir, overwrite, hint="pass overwrite=True / --overwrite to replace it") as tmp:
        atomic.write_text(tmp / REPORT_JSON, json.dumps(report, indent=2) + "\n")
        atomic.write_text(tmp / REPORT_MD, format_report(report))
        with atomic.naming(tmp / FRAMES_NPZ):
            np.savez_compressed(tmp / FRAMES_NPZ, **frames)
        if plots:
            plots_lib.write_plots(tmp, frames, report, min_inliers)
    return out_dir
