"""Procedural, tileable texture tiles (noise, asphalt, gravel, grass, bricks, facade, foliage, bark)
and their trilinear (mip-mapped) sampling from one texture atlas.

Every tile is periodic, so a tile can be sampled at any coordinate, and its mip pyramid (2× box
downsampling of a periodic tile stays periodic) filters the texture to the pixel footprint: without
it, distant surfaces alias into view-dependent noise that no stereo matcher could explain.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import cv2
import numpy as np

# Row width of the maps handed to cv2.remap; any length of sample list is reshaped to it.
_REMAP_COLS = 1024


def mip_pyramid(tile: np.ndarray) -> tuple[np.ndarray, ...]:
    """(S, S, C) periodic tile, S a power of two → levels down to 1×1, each a 2×2 box average."""
    tile = np.asarray(tile, np.float32)
    size = tile.shape[0]
    if tile.ndim != 3 or tile.shape[1] != size or size & (size - 1):
        raise ValueError(f"texture tile must be (S, S, C) with S a power of two, got {tile.shape}")
    levels = [tile]
    while levels[-1].shape[0] > 1:
        a = levels[-1]
        levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    return tuple(levels)


@dataclasses.dataclass(frozen=True)
class TextureAtlas:
    """Mip pyramids of equally sized periodic tiles packed into one image, so that a single
    `cv2.remap` serves any mix of textures and levels.

    Texture i occupies a column strip of width S + 2; its level l is stored with one texel of
    periodic padding on every side at (column_width · i + level_x[l], level_y[l]), so that bilinear
    interpolation wraps around the tile.

    Attributes:
      image: (Ha, Wa, 3) float32 linear albedo.
      names: texture names, in strip order.
      texel_size: (T,) float64 metres per level-0 texel of each texture at mapping scale 1.
      size: S, the tile side (a power of two).
      level_y: (L,) int64 top row of each level's padded block.
    """

    image: np.ndarray
    names: tuple[str, ...]
    texel_size: np.ndarray
    size: int
    level_y: np.ndarray

    @classmethod
    def build(cls, tiles: dict[str, np.ndarray], texel_size: dict[str, float]) -> "TextureAtlas":
        """Packs (S, S, 3) periodic tiles (all the same S) and their pyramids."""
        names = tuple(tiles)
        pyramids = [mip_pyramid(tiles[n]) for n in names]
        size = pyramids[0][0].shape[0]
        if any(p[0].shape != pyramids[0][0].shape for p in pyramids):
            raise ValueError("texture atlas: all tiles must have the same shape")
        heights = [level.shape[0] + 2 for level in pyramids[0]]
        level_y = np.concatenate([[0], np.cumsum(heights)[:-1]]).astype(np.int64)
        width = size + 2
        image = np.zeros((int(sum(heights)), width * len(names), 3), np.float32)
        for i, levels in enumerate(pyramids):
            for l, level in enumerate(levels):
                block = np.pad(level, ((1, 1), (1, 1), (0, 0)), mode="wrap")
                y0, x0 = level_y[l], width * i
                image[y0:y0 + block.shape[0], x0:x0 + block.shape[1]] = block
        return cls(image=image, names=names,
                   texel_size=np.array([float(texel_size[n]) for n in names]), size=size,
                   level_y=level_y)

    @property
    def num_levels(self) -> int:
        return len(self.level_y)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def period(self, texture: np.ndarray | int) -> np.ndarray:
        """Metres after which texture(s) repeat at mapping scale 1."""
        return self.size * self.texel_size[texture]

    def sample(self, texture: np.ndarray | int, x: np.ndarray, y: np.ndarray,
               footprint: np.ndarray) -> np.ndarray:
        """Trilinear (mip-mapped) lookups, wrapping around each tile.

        Args:
          texture: (N,) int texture indices (or one index for all).
          x, y: (N,) level-0 texel coordinates, texel centres at integers (any real value).
          footprint: (N,) pixel footprint on the surface in level-0 texels (selects the level).
        Returns:
          (N, 3) float32.
        """
        size = self.size
        # Reduce by the level-0 period (a multiple of every level's period); then every level's
        # coordinate lies within one texel of its tile, which the padding covers: no further wrap.
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        inv = np.float32(1.0 / size)
        x = x - np.floor(x * inv) * np.float32(size)
        y = y - np.floor(y * inv) * np.float32(size)
        n = x.shape[0]
        top = self.num_levels - 1
        lod = np.clip(np.log2(np.maximum(np.asarray(footprint, np.float32), np.float32(1e-6))), 0.0, top)
        base = np.minimum(lod.astype(np.int32), max(top - 1, 0))
        frac = (lod - base)[:, None]
        column = np.float32(0.5) + np.asarray(texture, np.float32) * np.float32(size + 2)
        scales = np.exp2(-np.arange(self.num_levels + 1, dtype=np.float32))
        row = self.level_y.astype(np.float32) + np.float32(0.5)
        map_x = np.empty(2 * n, np.float32)
        map_y = np.empty(2 * n, np.float32)
        for half, level in ((slice(0, n), base), (slice(n, 2 * n), np.minimum(base + 1, top))):
            # Texel centre j of level l sits at level-0 coordinate (j + 0.5) 2^l - 0.5; +1 for the padding.
            scale = scales[level]
            shift = np.float32(0.5) * scale
            map_x[half] = x * scale + (shift + column)
            map_y[half] = y * scale + (shift + row[level])
        values = bilinear_samples(self.image, map_x, map_y)
        lo, hi = values[:n], values[n:]
        return lo + frac * (hi - lo)


def bilinear_samples(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W, C) float32 image at (N,) pixel coordinates (centres at integers;
    outside, the border is repeated) → (N, C)."""
    n = map_x.shape[0]
    rows = max(1, -(-n // _REMAP_COLS))
    mx = np.zeros(rows * _REMAP_COLS, np.float32)
    my = np.zeros(rows * _REMAP_COLS, np.float32)
    mx[:n] = map_x
    my[:n] = map_y
    out = cv2.remap(image, mx.reshape(rows, _REMAP_COLS), my.reshape(rows, _REMAP_COLS),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * _REMAP_COLS, -1)[:n]


# --------------------------------------------------------------------------------------------------
# Tile generators. Each takes a numpy Generator and the tile side, returns (S, S, 3) float32 in [0, 1].
# --------------------------------------------------------------------------------------------------

def periodic_noise(rng: np.random.Generator, size: int, cells: int, aspect: float = 1.0) -> np.ndarray:
    """(S, S) smooth periodic noise in about [-1, 1] from a random `cells` grid (cubic interpolation).

    `aspect` > 1 stretches features along y (fewer cells vertically), e.g. for bark.
    """
    cx = max(1, int(cells))
    cy = max(1, int(round(cells / aspect)))
    grid = rng.uniform(-1.0, 1.0, (cy, cx)).astype(np.float32)
    pad = 2
    padded = np.pad(grid, pad, mode="wrap")
    sx = size / cx
    sy = size / cy
    big = cv2.resize(padded, (int(round((cx + 2 * pad) * sx)), int(round((cy + 2 * pad) * sy))),
                     interpolation=cv2.INTER_CUBIC)
    ox, oy = int(round(pad * sx)), int(round(pad * sy))
    return big[oy:oy + size, ox:ox + size]


def fractal_noise(rng: np.random.Generator, size: int, base_cells: int = 4, octaves: int = 6,
                  persistence: float = 0.6, aspect: float = 1.0) -> np.ndarray:
    """(S, S) multi-octave periodic noise normalised to zero mean, unit standard deviation."""
    total = np.zeros((size, size), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = base_cells * 2 ** octave
        if cells > size:
            break
        total += amplitude * periodic_noise(rng, size, cells, aspect)
        amplitude *= persistence
    total -= total.mean()
    return total / max(float(total.std()), 1e-6)


def _colourise(value: np.ndarray, colour: tuple[float, float, float], contrast: float) -> np.ndarray:
    """Grey pattern (zero mean) → RGB albedo colour · (1 + contrast · value), clipped to [0, 1]."""
    scale = np.clip(1.0 + contrast * value, 0.05, None)
    return np.clip(scale[:, :, None] * np.asarray(colour, np.float32), 0.0, 1.0).astype(np.float32)


def _wrapped_draw(image: np.ndarray, draw: Callable[[np.ndarray, int, int], None],
                  cx: float, cy: float, radius: float) -> None:
    """Calls draw(image, dx, dy) for every period shift at which a shape of bounding circle
    (cx, cy, radius) overlaps the tile, so that shapes wrap across tile edges."""
    size = image.shape[0]
    for dx in (-size, 0, size):
        if not -radius <= cx + dx <= size + radius:
            continue
        for dy in (-size, 0, size):
            if -radius <= cy + dy <= size + radius:
                draw(image, dx, dy)


def _scatter_blobs(rng, image, count, radius_range, colour_fn, elongation=(1.0, 1.0), shift=4):
    """Draws `count` wrapped filled ellipses with random centres, radii, angles and colours."""
    size = image.shape[0]
    factor = 1 << shift
    for _ in range(count):
        cx, cy = rng.uniform(0, size, 2)
        r = rng.uniform(*radius_range)
        axes = (max(1, int(r * factor)), max(1, int(r * rng.uniform(*elongation) * factor)))
        angle = float(rng.uniform(0, 180))
        colour = tuple(float(c) for c in colour_fn())

        def draw(img, dx, dy, cx=cx, cy=cy, axes=axes, angle=angle, colour=colour):
            centre = (int((cx + dx) * factor), int((cy + dy) * factor))
            cv2.ellipse(img, centre, axes, angle, 0, 360, colour, -1, cv2.LINE_AA, shift)

        _wrapped_draw(image, draw, cx, cy, r * max(elongation) + 1)


def asphalt_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    grain = fractal_noise(rng, size, base_cells=8, octaves=6, persistence=0.75)
    tile = _colourise(grain, (0.16, 0.16, 0.17), 0.4)
    _scatter_blobs(rng, tile, size * size // 60, (0.6, 2.2),
                   lambda: np.full(3, rng.choice([rng.uniform(0.03, 0.08), rng.uniform(0.3, 0.5)])),
                   elongation=(0.5, 1.0))
    for _ in range(size // 24):  # tar-filled cracks
        points = np.cumsum(rng.normal(0, 4, (12, 2)), axis=0) + rng.uniform(0, size, 2)

        def draw(img, dx, dy, points=points):
            pts = np.round((points + (dx, dy)) * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, (0.04, 0.04, 0.045), 1, cv2.LINE_AA, 4)

        centre = points.mean(axis=0)
        _wrapped_draw(tile, draw, centre[0], centre[1], float(np.max(np.abs(points - centre))) + 2)
    return np.clip(tile, 0, 1)


def gravel_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    base = fractal_noise(rng, size, base_cells=8, octaves=5, persistence=0.6)
    tile = _colourise(base, (0.28, 0.26, 0.23), 0.2)
    _scatter_blobs(rng, tile, size * size // 18, (1.0, 3.2),
                   lambda: np.array([0.42, 0.39, 0.34]) * rng.uniform(0.35, 1.4) +
                   rng.uniform(-0.03, 0.03, 3), elongation=(0.55, 1.0))
    return np.clip(tile, 0, 1)


def grass_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    clumps = fractal_noise(rng, size, base_cells=4, octaves=6, persistence=0.65)
    tile = _colourise(clumps, (0.12, 0.20, 0.06), 0.3)
    for _ in range(size * size // 10):
        x0, y0 = rng.uniform(0, size, 2)
        length = rng.uniform(2.5, 8.0)
        angle = rng.uniform(0, math.pi)
        x1, y1 = x0 + length * math.cos(angle), y0 + length * math.sin(angle)
        colour = tuple(float(c) for c in np.array([0.14, 0.25, 0.06]) * rng.uniform(0.35, 1.7) +
                       np.array([rng.uniform(0, 0.06), rng.uniform(0, 0.04), 0.0]))

        def draw(img, dx, dy, p=(x0, y0, x1, y1), colour=colour):
            cv2.line(img, (int((p[0] + dx) * 16), int((p[1] + dy) * 16)),
                     (int((p[2] + dx) * 16), int((p[3] + dy) * 16)), colour, 1, cv2.LINE_AA, 4)

        _wrapped_draw(tile, draw, x0, y0, length + 1)
    return np.clip(tile, 0, 1)


def brick_tile(rng: np.random.Generator, size: int, brick: tuple[int, int] = (32, 16),
               mortar: int = 2) -> np.ndarray:
    """Running-bond bricks (`brick` = (length, height) texels, dividing the tile side)."""
    length, height = brick
    grain = fractal_noise(rng, size, base_cells=16, octaves=4, persistence=0.7)
    tile = np.empty((size, size, 3), np.float32)
    tile[:] = np.array([0.45, 0.43, 0.40], np.float32)  # mortar
    for row in range(size // height):
        offset = (length // 2) * (row % 2)
        for col in range(size // length + 1):
            colour = np.array([0.42, 0.17, 0.11]) * rng.uniform(0.6, 1.35) + rng.uniform(-0.04, 0.04, 3)
            x0 = col * length + offset
            y0 = row * height
            for shift in (0, -size):
                xa, xb = max(x0 + shift, 0), min(x0 + shift + length - mortar, size)
                if xb > xa:
                    tile[y0:y0 + height - mortar, xa:xb] = colour
    return np.clip(tile * (1.0 + 0.22 * grain[:, :, None]), 0, 1).astype(np.float32)


def facade_tile(rng: np.random.Generator, size: int, cell: tuple[int, int] = (32, 32)) -> np.ndarray:
    """Concrete panels with a jittered grid of dark windows and light frames."""
    grain = fractal_noise(rng, size, base_cells=8, octaves=6, persistence=0.65)
    tile = _colourise(grain, (0.50, 0.47, 0.42), 0.18)
    cw, ch = cell
    for gy in range(size // ch):
        for gx in range(size // cw):
            x0, y0 = gx * cw, gy * ch
            tile[y0:y0 + 1, x0:x0 + cw] *= 0.55  # panel seams
            tile[y0:y0 + ch, x0:x0 + 1] *= 0.55
            if rng.random() < 0.15:
                continue
            ww, wh = int(rng.integers(cw // 3, cw - 8)), int(rng.integers(ch // 3, ch - 8))
            wx = x0 + int(rng.integers(3, cw - ww - 2))
            wy = y0 + int(rng.integers(3, ch - wh - 2))
            tile[wy - 2:wy + wh + 2, wx - 2:wx + ww + 2] = np.array([0.75, 0.74, 0.70]) * rng.uniform(0.8, 1.1)
            glass = np.array([0.05, 0.07, 0.09]) * rng.uniform(0.5, 2.5)
            tile[wy:wy + wh, wx:wx + ww] = glass
            if rng.random() < 0.5:  # mullion
                tile[wy:wy + wh, wx + ww // 2:wx + ww // 2 + 1] = 0.6
    return np.clip(tile, 0, 1).astype(np.float32)


def foliage_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    shade = fractal_noise(rng, size, base_cells=4, octaves=5, persistence=0.6)
    tile = _colourise(shade, (0.03, 0.06, 0.02), 0.4)
    _scatter_blobs(rng, tile, size * size // 14, (1.5, 4.5),
                   lambda: np.array([0.10, 0.20, 0.05]) * rng.uniform(0.4, 1.8) +
                   np.array([rng.uniform(0, 0.05), rng.uniform(0, 0.05), 0.0]), elongation=(0.35, 0.7))
    return np.clip(tile, 0, 1)


def bark_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    streaks = fractal_noise(rng, size, base_cells=16, octaves=4, persistence=0.7, aspect=8.0)
    fine = fractal_noise(rng, size, base_cells=32, octaves=3, persistence=0.7)
    return _colourise(0.8 * streaks + 0.4 * fine, (0.22, 0.16, 0.11), 0.4)


def paint_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    """Painted metal: fine grain, rust and dirt spots (poles, containers)."""
    grain = fractal_noise(rng, size, base_cells=8, octaves=6, persistence=0.65)
    tile = _colourise(grain, (0.40, 0.42, 0.44), 0.15)
    _scatter_blobs(rng, tile, size * size // 150, (1.0, 5.0),
                   lambda: np.array([0.35, 0.18, 0.08]) * rng.uniform(0.5, 1.3), elongation=(0.4, 1.0))
    for _ in range(size // 16):  # weld seams / ribs
        x = int(rng.integers(0, size))
        tile[:, x:x + 1] *= 0.6
    return np.clip(tile, 0, 1)


def macro_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    """Modulation layers in about [-1, 1]: two smooth noise channels (brightness, band edges) and a
    third of sharp-edged spots (stains, patches, pebbles) on faint noise, which gives every surface
    salient, non-repeating detail."""
    smooth = [fractal_noise(rng, size, base_cells=2, octaves=6, persistence=0.55) / 2.5 for _ in range(2)]
    spots = (0.12 * fractal_noise(rng, size, base_cells=16, octaves=5, persistence=0.6))[:, :, None]
    spots = np.repeat(spots, 3, axis=2).astype(np.float32)
    _scatter_blobs(rng, spots, size * size // 30, (0.8, 4.2),
                   lambda: np.full(3, rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.6)),
                   elongation=(0.4, 1.0))
    return np.clip(np.stack(smooth + [spots[:, :, 0]], axis=-1), -1, 1).astype(np.float32)


TILE_GENERATORS: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "asphalt": asphalt_tile,
    "gravel": gravel_tile,
    "grass": grass_tile,
    "brick": brick_tile,
    "facade": facade_tile,
    "foliage": foliage_tile,
    "bark": bark_tile,
    "paint": paint_tile,
}
