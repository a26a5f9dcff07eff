"""The figures of the teach & repeat report (OpenCV drawing through `selfsup_jax.plotting`).

inliers_<assoc>_<pair>.png (inliers along the route), errors_<assoc>_{lateral,heading}.png (error
histograms) and offsets_<assoc>_<pair>_<method>.png (estimated against true lateral offset).
"""

from __future__ import annotations

import pathlib

import numpy as np

from selfsup_jax import plotting


def _file_part(name: str) -> str:
    """A method name as part of a file name ('orb:500' → 'orb_500')."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _offset_plot(out: pathlib.Path, frames: dict, report: dict, association: str, pair: dict, method: str) -> None:
    """offsets_<assoc>_<pair>_<method>.png: estimated against true lateral offset of the successful frames."""
    prefix = f"{association}/{pair['key']}"
    if f"{prefix}/true_lateral" not in frames or f"{prefix}/{method}/estimated_lateral" not in frames:
        return  # frames.npz from before the offsets were stored
    ok = frames[f"{prefix}/{method}/success"].astype(bool)
    result = report["results"][association]["all"].get(pair["key"], {}).get(method, {})
    slope = result.get("lateral_slope")
    label = f"successes {int(ok.sum())}/{ok.size}, slope {'–' if slope is None else format(slope, '.2f')}"
    plotting.save_png(out / f"offsets_{association}_{pair['key']}_{_file_part(method)}.png", plotting.scatter_plot(
        {label: (frames[f"{prefix}/true_lateral"][ok], frames[f"{prefix}/{method}/estimated_lateral"][ok])},
        f"lateral offset: {method}, {pair['teach']}->{pair['repeat']} ({association})",
        "true lateral offset (m, vehicle y)", "estimated lateral offset (m)", diagonal=True))


def write_plots(out: pathlib.Path, frames: dict, report: dict, min_inliers: int) -> None:
    """Every figure of a report into the folder `out`."""
    methods = report["methods"]
    references = list(report.get("reference_methods", {}))
    for association in report["associations"]:
        lateral, heading = {}, {}
        for p in report["pairs"]:
            series = {}
            for m in references + methods:
                key = f"{association}/{p['key']}/{m}"
                if f"{key}/num_inliers" not in frames:
                    continue
                ok = frames[f"{key}/success"]
                label = report["reference_methods"][m] if m in references else m
                with_gt = f"{key}/lateral" in frames  # errors and offsets need ground truth
                if with_gt:
                    lateral.setdefault(label, []).append(np.abs(frames[f"{key}/lateral"][ok]))
                    heading.setdefault(label, []).append(np.abs(np.degrees(frames[f"{key}/heading"][ok])))
                if m in references:
                    continue  # no inliers and its offsets are 0
                x = frames[f"{association}/{p['key']}/frames"]
                series[m] = (x, frames[f"{key}/num_inliers"])
                if with_gt:
                    _offset_plot(out, frames, report, association, p, m)
            if series:
                x = frames[f"{association}/{p['key']}/frames"]
                series["min inliers"] = (x, np.full(len(x), float(min_inliers)))
                plotting.save_png(out / f"inliers_{association}_{p['key']}.png", plotting.line_plot(
                    series, f"inliers: teach {p['teach']}, repeat {p['repeat']} ({association})",
                    "repeat frame", "inliers"))
        for name, values, unit, clip in (("lateral", lateral, "m", 0.5), ("heading", heading, "deg", 5.0)):
            if values:
                groups = {m: np.clip(np.concatenate(v), 0, clip) for m, v in values.items()}
                plotting.save_png(out / f"errors_{association}_{name}.png", plotting.histogram(
                    groups, bins=25, title=f"|{name} error|, successes, all pairs ({association})",
                    xlabel=f"{unit} (clipped at {clip})"))
