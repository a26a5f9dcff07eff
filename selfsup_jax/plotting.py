"""Small OpenCV-only plotting: heat maps, line plots, scatter plots, histograms, image grids and graphs.

Every function returns an (H, W, 3) uint8 RGB image; `save_png` writes one atomically. The aim is
figures a person can read at a glance, not publication quality.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from selfsup_jax import atomic

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE, _BLACK, _GREY = (255, 255, 255), (0, 0, 0), (200, 200, 200)


def save_png(path: str | pathlib.Path, image: np.ndarray) -> pathlib.Path:
    """Writes an RGB uint8 image as PNG via a temporary file and a rename (`atomic.atomic_path`)."""
    path = pathlib.Path(path)
    with atomic.atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(np.asarray(image, np.uint8)[:, :, ::-1])):
            raise atomic.WriteError(path, OSError(None, "OpenCV could not write the PNG (disk full?)"),
                                    path.exists())
    return path


def text(image: np.ndarray, label: str, org: tuple[int, int], scale: float = 0.4,
         color=_BLACK, thickness: int = 1) -> None:
    cv2.putText(image, label, (int(org[0]), int(org[1])), _FONT, scale, color, thickness, cv2.LINE_AA)


def _text_width(label: str, scale: float = 0.4) -> int:
    return cv2.getTextSize(label, _FONT, scale, 1)[0][0]


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    if not math.isfinite(lo) or not math.isfinite(hi) or hi <= lo:
        return np.array([lo])
    step = 10 ** math.floor(math.log10((hi - lo) / count))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= count:
            step *= m
            break
    ticks = np.arange(math.ceil(lo / step) * step, hi + 1e-9 * step, step)
    return np.where(np.abs(ticks) < 1e-9 * step, 0.0, ticks)  # 0, not a rounding residue such as 7e-18


def _format_tick(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1e4 else f"{x:.1e}"


class _Axes:
    """Maps data coordinates into a plotting rectangle of a white canvas and draws the frame."""

    def __init__(self, size, xlim, ylim, title="", xlabel="", ylabel=""):
        self.height, self.width = size
        self.image = np.full((self.height, self.width, 3), 255, np.uint8)
        self.left, self.right, self.top, self.bottom = 60, self.width - 15, 28, self.height - 40
        self.xlim = self._pad(xlim)
        self.ylim = self._pad(ylim)
        text(self.image, title, (self.left, 18), 0.5)
        text(self.image, xlabel, ((self.left + self.right - _text_width(xlabel)) // 2, self.height - 8))
        if ylabel:
            label = np.full((20, _text_width(ylabel) + 4, 3), 255, np.uint8)
            text(label, ylabel, (2, 14))
            label = np.rot90(label)
            y0 = max(0, (self.top + self.bottom - label.shape[0]) // 2)
            h = min(label.shape[0], self.height - y0)
            self.image[y0:y0 + h, 2:2 + label.shape[1]] = label[:h]
        for tick in _nice_ticks(*self.xlim):
            x = int(self.x(tick))
            cv2.line(self.image, (x, self.top), (x, self.bottom), _GREY, 1)
            s = _format_tick(tick)
            text(self.image, s, (x - _text_width(s) // 2, self.bottom + 14), 0.35)
        for tick in _nice_ticks(*self.ylim):
            y = int(self.y(tick))
            cv2.line(self.image, (self.left, y), (self.right, y), _GREY, 1)
            s = _format_tick(tick)
            text(self.image, s, (self.left - 4 - _text_width(s, 0.35), y + 4), 0.35)
        cv2.rectangle(self.image, (self.left, self.top), (self.right, self.bottom), _BLACK, 1)

    @staticmethod
    def _pad(lim):
        lo, hi = float(lim[0]), float(lim[1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = 0.0, 1.0
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        return lo, hi

    def x(self, value):
        return self.left + (np.asarray(value, float) - self.xlim[0]) / (
            self.xlim[1] - self.xlim[0]) * (self.right - self.left)

    def y(self, value):
        return self.bottom - (np.asarray(value, float) - self.ylim[0]) / (
            self.ylim[1] - self.ylim[0]) * (self.bottom - self.top)

    def legend(self, labels: Sequence[str]) -> None:
        y = self.top + 14
        for i, label in enumerate(labels):
            color = PALETTE[i % len(PALETTE)]
            x = self.right - _text_width(label) - 30
            cv2.line(self.image, (x, y - 4), (x + 18, y - 4), color, 2)
            text(self.image, label, (x + 22, y))
            y += 15


def _finite_range(arrays) -> tuple[float, float]:
    values = np.concatenate([np.ravel(np.asarray(a, float)) for a in arrays] or [np.zeros(1)])
    values = values[np.isfinite(values)]
    return (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)


def line_plot(series: Mapping[str, tuple[Sequence[float], Sequence[float]]], title: str = "",
              xlabel: str = "", ylabel: str = "", size: tuple[int, int] = (360, 560),
              ylim: tuple[float, float] | None = None, markers: bool = False) -> np.ndarray:
    """One polyline per named (x, y) series; non-finite points break the line."""
    xs = [s[0] for s in series.values()]
    ys = [s[1] for s in series.values()]
    axes = _Axes(size, _finite_range(xs), ylim or _finite_range(ys), title, xlabel, ylabel)
    for i, (x, y) in enumerate(zip(xs, ys)):
        color = PALETTE[i % len(PALETTE)]
        px, py = axes.x(x), axes.y(y)
        ok = np.isfinite(px) & np.isfinite(py)
        for run in np.split(np.arange(len(ok)), np.flatnonzero(~ok)):
            run = run[ok[run]]
            if run.size > 1:
                pts = np.stack([px[run], py[run]], 1).round().astype(np.int32)
                cv2.polylines(axes.image, [pts], False, color, 1, cv2.LINE_AA)
            if markers or run.size == 1:
                for j in run:
                    cv2.circle(axes.image, (int(px[j]), int(py[j])), 2, color, -1)
    axes.legend(list(series))
    return axes.image


def scatter_plot(series: Mapping[str, tuple[Sequence[float], Sequence[float]]], title: str = "",
                 xlabel: str = "", ylabel: str = "", size: tuple[int, int] = (480, 560),
                 diagonal: bool = False) -> np.ndarray:
    """One dot per finite (x, y) point of each named series; `diagonal` draws the line y = x on equal axes.

    With `diagonal` both axes share one range (the union of x and y, and 0), so the line is the
    square's diagonal and a point's distance from it reads the same along either axis.
    """
    xs = [np.asarray(s[0], float) for s in series.values()]
    ys = [np.asarray(s[1], float) for s in series.values()]
    xlim, ylim = _finite_range(xs), _finite_range(ys)
    if diagonal:
        lo, hi = min(xlim[0], ylim[0], 0.0), max(xlim[1], ylim[1], 0.0)
        pad = 0.05 * (hi - lo)
        xlim = ylim = (lo - pad, hi + pad)
    axes = _Axes(size, xlim, ylim, title, xlabel, ylabel)
    if diagonal:
        lo, hi = axes.xlim[0], axes.xlim[1]
        cv2.line(axes.image, (int(axes.x(lo)), int(axes.y(lo))), (int(axes.x(hi)), int(axes.y(hi))),
                 PALETTE[len(xs) % len(PALETTE)], 1, cv2.LINE_AA)  # the legend's colour for its entry
    for i, (x, y) in enumerate(zip(xs, ys)):
        color = PALETTE[i % len(PALETTE)]
        px, py = axes.x(x), axes.y(y)
        for j in np.flatnonzero(np.isfinite(px) & np.isfinite(py)):
            cv2.circle(axes.image, (int(round(px[j])), int(round(py[j]))), 2, color, -1, cv2.LINE_AA)
    axes.legend(list(series) + (["y = x"] if diagonal else []))
    return axes.image


def histogram(values: Mapping[str, Sequence[float]] | Sequence[float], bins: int | Sequence[float] = 30,
              title: str = "", xlabel: str = "", size: tuple[int, int] = (360, 560),
              vline: float | None = None) -> np.ndarray:
    """Histogram(s) of finite values, drawn as step outlines; `vline` marks a threshold."""
    groups = values if isinstance(values, Mapping) else {"": values}
    groups = {k: np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for k, v in groups.items()}
    edges = np.histogram_bin_edges(np.concatenate(list(groups.values()) or [np.zeros(1)]), bins)
    counts = {k: np.histogram(v, edges)[0] for k, v in groups.items()}
    top = max([c.max() for c in counts.values()] + [1])
    axes = _Axes(size, (edges[0], edges[-1]), (0, top * 1.05), title, xlabel, "count")
    for i, c in enumerate(counts.values()):
        color = PALETTE[i % len(PALETTE)]
        for j, n in enumerate(c):
            x0, x1 = int(axes.x(edges[j])), int(axes.x(edges[j + 1]))
            y = int(axes.y(n))
            if len(counts) == 1:
                cv2.rectangle(axes.image, (x0, y), (max(x0, x1 - 1), axes.bottom), color, -1)
            else:
                cv2.line(axes.image, (x0, y), (x1, y), color, 2)
    if vline is not None:
        x = int(axes.x(vline))
        cv2.line(axes.image, (x, axes.top), (x, axes.bottom), (214, 39, 40), 1)
    if len(counts) > 1 or next(iter(counts)):
        axes.legend(list(counts))
    return axes.image


def heatmap(matrix: np.ndarray, title: str = "", xlabel: str = "", ylabel: str = "",
            overlays: Mapping[str, np.ndarray] | None = None, max_size: int = 800,
            colormap: int = cv2.COLORMAP_VIRIDIS) -> np.ndarray:
    """A matrix as a colour image (rows down), robustly scaled; overlays are (K, 2) (row, col) points."""
    m = np.asarray(matrix, float)
    finite = np.isfinite(m)
    lo, hi = (np.percentile(m[finite], [1, 99]) if finite.any() else (0.0, 1.0))
    scaled = np.clip((m - lo) / max(hi - lo, 1e-12), 0, 1)
    scaled[~finite] = 0
    grey = (scaled * 255).astype(np.uint8)
    scale = min(1.0, max_size / max(m.shape))
    shape = (max(1, round(m.shape[1] * scale)), max(1, round(m.shape[0] * scale)))
    grey = cv2.resize(grey, shape, interpolation=cv2.INTER_AREA)
    body = cv2.applyColorMap(grey, colormap)[:, :, ::-1].copy()
    for i, (label, points) in enumerate((overlays or {}).items()):
        color = [(255, 60, 60), (255, 255, 255), (255, 200, 0)][i % 3]
        for r, c in np.asarray(points, float).reshape(-1, 2):
            if np.isfinite(r) and np.isfinite(c):
                cv2.circle(body, (int((c + 0.5) * scale), int((r + 0.5) * scale)), 1, color, -1)
    pad_top, pad_left, pad_bottom = 28, 24, 24
    image = np.full((body.shape[0] + pad_top + pad_bottom, body.shape[1] + pad_left + 10, 3), 255,
                    np.uint8)
    image[pad_top:pad_top + body.shape[0], pad_left:pad_left + body.shape[1]] = body
    text(image, title, (pad_left, 18), 0.45)
    text(image, xlabel, (pad_left, image.shape[0] - 7), 0.4)
    if ylabel:
        label = np.full((18, _text_width(ylabel) + 4, 3), 255, np.uint8)
        text(label, ylabel, (2, 13))
        label = np.rot90(label)
        h = min(label.shape[0], body.shape[0])
        image[pad_top:pad_top + h, 2:2 + label.shape[1]] = label[:h]
    x = image.shape[1] - 170
    for i, label in enumerate(overlays or {}):
        color = [(255, 60, 60), (255, 255, 255), (255, 200, 0)][i % 3]
        cv2.circle(image, (x + i * 80, 14), 4, color, -1)
        cv2.circle(image, (x + i * 80, 14), 4, _BLACK, 1)
        text(image, label, (x + i * 80 + 7, 18), 0.35)
    return image


def image_grid(images: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str] = (),
               col_labels: Sequence[str] = (), gap: int = 2) -> np.ndarray:
    """Tiles rows of equally sized RGB (or grey) images, with optional labels left and on top."""
    rows = [[np.repeat(im[:, :, None], 3, 2) if im.ndim == 2 else im for im in row] for row in images]
    h, w = rows[0][0].shape[:2]
    label_w = max([_text_width(s) for s in row_labels] + [0]) + (8 if row_labels else 0)
    label_h = 16 if col_labels else 0
    ncols = max(len(r) for r in rows)
    grid = np.full((label_h + len(rows) * (h + gap), label_w + ncols * (w + gap), 3), 255, np.uint8)
    for j, s in enumerate(col_labels):
        text(grid, s, (label_w + j * (w + gap) + 2, 12))
    for i, row in enumerate(rows):
        y = label_h + i * (h + gap)
        if i < len(row_labels):
            text(grid, row_labels[i], (2, y + h // 2 + 4))
        for j, im in enumerate(row):
            grid[y:y + h, label_w + j * (w + gap):label_w + j * (w + gap) + w] = im[:h, :w]
    return grid


def graph_plot(positions: Mapping[str, tuple[float, float]], edges: Mapping[tuple[str, str], str],
               title: str = "", size: tuple[int, int] = (480, 640),
               highlight: Sequence[tuple[str, str]] = ()) -> np.ndarray:
    """Nodes at 2-D positions, edges labelled (e.g. with costs); `highlight` edges drawn in red."""
    height, width = size
    image = np.full((height, width, 3), 255, np.uint8)
    text(image, title, (10, 18), 0.5)
    pts = np.array(list(positions.values()), float).reshape(-1, 2)
    lo, hi = pts.min(0), pts.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)

    def at(name):
        p = (np.asarray(positions[name], float) - lo) / span
        return int(40 + p[0] * (width - 80)), int(40 + p[1] * (height - 80))

    marked = {tuple(e) for e in highlight} | {tuple(reversed(e)) for e in highlight}
    for (a, b), label in edges.items():
        pa, pb = at(a), at(b)
        cv2.line(image, pa, pb, (214, 39, 40) if (a, b) in marked else (120, 120, 120),
                 2 if (a, b) in marked else 1, cv2.LINE_AA)
        text(image, label, ((pa[0] + pb[0]) // 2 + 3, (pa[1] + pb[1]) // 2 - 3), 0.33, (0, 0, 160))
    for name in positions:
        p = at(name)
        cv2.circle(image, p, 10, (31, 119, 180), -1)
        text(image, name, (p[0] - _text_width(name, 0.35) // 2, p[1] + 24), 0.35)
    return image
