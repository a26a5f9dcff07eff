"""Scene of the procedural world: the route, a textured ground plane and textured vertical structures.

Everything is a deterministic function of the world config (`build_world`): the route, the structures
(walls, buildings, containers, hedges, poles, trees) placed at varied lateral distances on both sides,
and the texture tiles. Appearance change between experiences (light, seasons) is applied later, on top
of the albedo returned by `World.albedo`; the geometry and the albedo never change.

World frame: x east, y north, z up, ground plane z = 0.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from selfsup_jax.world import textures as tex
from selfsup_jax.world.route import Route, make_route

BOX, CYLINDER = 0, 1
# Ids of the pixels that hit no primitive.
GROUND, SKY = -1, -2

# Material name → metres per texel (tile generators in textures.TILE_GENERATORS, `tile_size` square).
MATERIALS: dict[str, float] = {
    "asphalt": 0.010,
    "gravel": 0.008,
    "grass": 0.008,
    "brick": 0.009,
    "facade": 0.040,
    "foliage": 0.012,
    "bark": 0.010,
    "paint": 0.012,
}
MATERIAL_IDS = {name: i for i, name in enumerate(MATERIALS)}
# The modulation layers ("macro", a tile twice the materials' side) at this texel size, rotated by
# MACRO_ANGLE against the world axes so that they never line up with the material tiles.
MACRO_TEXEL = 0.05
MACRO_ANGLE = 0.61
# Ground bands blend over this distance either side of an edge (metres).
BAND_BLEND = 0.08


@dataclasses.dataclass(frozen=True)
class Primitives:
    """Vertical structures as a structure of arrays, N primitives.

    Boxes are oriented about the vertical axis; cylinders are vertical.

    Attributes:
      kind: (N,) int8, BOX or CYLINDER.
      centre: (N, 2) float64 footprint centre (x, y), metres.
      half: (N, 2) float64 box half extents along its local x, y axes; (radius, radius) for cylinders.
      yaw: (N,) float64 rotation of the box's local x axis from the world x axis, radians.
      z0, z1: (N,) float64 bottom and top heights, metres (z0 > 0 for a tree crown).
      material: (N,) int32 index into MATERIALS.
      tint: (N, 3) float32 albedo multiplier, so that equal materials differ per structure.
      uv_offset: (N, 2) float64 texture offset in metres.
    """

    kind: np.ndarray
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    material: np.ndarray
    tint: np.ndarray
    uv_offset: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @classmethod
    def from_lists(cls, kind, centre, half, yaw, z0, z1, material, tint=None, uv_offset=None) -> "Primitives":
        """Primitives from per-primitive sequences (material as names or ids); defaults: no tint, no offset."""
        n = len(kind)
        material = [MATERIAL_IDS[m] if isinstance(m, str) else int(m) for m in material]
        return cls(kind=np.asarray(kind, np.int8).reshape(n), centre=np.asarray(centre, np.float64).reshape(n, 2),
                   half=np.asarray(half, np.float64).reshape(n, 2), yaw=np.asarray(yaw, np.float64).reshape(n),
                   z0=np.asarray(z0, np.float64).reshape(n), z1=np.asarray(z1, np.float64).reshape(n),
                   material=np.asarray(material, np.int32).reshape(n),
                   tint=np.ones((n, 3), np.float32) if tint is None else np.asarray(tint, np.float32).reshape(n, 3),
                   uv_offset=np.zeros((n, 2)) if uv_offset is None else np.asarray(uv_offset, np.float64).reshape(n, 2))

    @functools.cached_property
    def corners(self) -> np.ndarray:
        """(N, 8, 3) corners of each primitive's bounding box (a cylinder's circumscribed prism)."""
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1], np.float64)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], np.float64)
        top = np.array([0, 0, 0, 0, 1, 1, 1, 1], bool)
        lx = sx[None] * self.half[:, :1]
        ly = sy[None] * self.half[:, 1:]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = self.centre[:, :1] + c * lx - s * ly
        y = self.centre[:, 1:] + s * lx + c * ly
        z = np.where(top[None], self.z1[:, None], self.z0[:, None])
        return np.stack([x, y, z], axis=-1)


@dataclasses.dataclass(frozen=True)
class World:
    """Everything needed to render any view of the world.

    Attributes:
      route: the taught centreline.
      primitives: the vertical structures.
      atlas: texture atlas of MATERIALS (atlas index = MATERIAL_IDS).
      macro: one-texture atlas of the modulation layers (brightness, band-edge noise, spots).
      distance_origin: (2,) world (x, y) of the distance raster's pixel (0, 0), metres.
      distance_resolution: metres per raster pixel.
      distance_map: (Hd, Wd) float32 distance from the (extended) centreline, metres.
      road_half_width, shoulder_width: ground band layout, metres.
      config: the config the world was built from (a plain dict).
    """

    route: Route
    primitives: Primitives
    atlas: tex.TextureAtlas
    macro: tex.TextureAtlas
    distance_origin: np.ndarray
    distance_resolution: float
    distance_map: np.ndarray
    road_half_width: float
    shoulder_width: float
    config: Mapping[str, Any]

    def distance_to_route(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world points → (N,) distance to the centreline in metres (bilinear in the raster)."""
        xy = np.asarray(xy, np.float64)
        px = (xy[:, 0] - self.distance_origin[0]) / self.distance_resolution
        py = (xy[:, 1] - self.distance_origin[1]) / self.distance_resolution
        return tex.bilinear_samples(self.distance_map[:, :, None], px, py)[:, 0].astype(np.float64)

    def albedo(self, prim: np.ndarray, face: np.ndarray, point: np.ndarray, uv: np.ndarray,
               footprint: np.ndarray, seasonal: Mapping[str, float] | None = None) -> np.ndarray:
        """Linear RGB albedo of surface points.

        Args:
          prim: (N,) int primitive index, or GROUND (no SKY entries).
          face: (N,) int face code of the hit (box: 0/1/2 = local x/y/z slab; cylinder: 0 side, 2 cap).
          point: (N, 3) world points on the surfaces.
          uv: (N, 2) surface coordinates in metres (world x, y on the ground).
          footprint: (N,) pixel footprint on the surface, metres.
          seasonal: optional {'autumn': a, 'snow': s}, each in [0, 1] (see `apply_season`).
        Returns:
          (N, 3) float32 albedo in [0, 1].
        """
        atlas = self.atlas
        n = len(prim)
        ground = prim == GROUND
        struct = np.nonzero(~ground)[0]
        g = np.nonzero(ground)[0]
        p = prim[struct]
        coords = np.array(uv, np.float32)
        coords[struct] += self.primitives.uv_offset[p] + np.float32(17.0) * face[struct, None]

        # The modulation layers (a large, rotated tile) break the material tiles' periodicity.
        c, s = np.float32(np.cos(MACRO_ANGLE)), np.float32(np.sin(MACRO_ANGLE))
        layers = self.macro.sample(0, (c * coords[:, 0] - s * coords[:, 1]) * (1 / MACRO_TEXEL),
                                   (s * coords[:, 0] + c * coords[:, 1]) * (1 / MACRO_TEXEL),
                                   footprint * (1 / MACRO_TEXEL))
        modulation = (1.0 + 0.35 * layers[:, 0]) * (1.0 + layers[:, 2])

        material = np.empty(n, np.int64)
        material[struct] = self.primitives.material[p]
        # Ground bands by distance to the centreline; their edges wander by ~±0.5 m along the route.
        d = self.distance_to_route(point[g, :2]) + 1.2 * layers[g, 1]
        road_edge = self.road_half_width
        verge_edge = self.road_half_width + self.shoulder_width
        band = np.where(d < road_edge, 0, np.where(d < verge_edge, 1, 2))
        material[g] = np.array([MATERIAL_IDS["asphalt"], MATERIAL_IDS["gravel"], MATERIAL_IDS["grass"]])[band]
        inv_ts = (1.0 / atlas.texel_size[material]).astype(np.float32)
        out = atlas.sample(material, coords[:, 0] * inv_ts, coords[:, 1] * inv_ts, footprint * inv_ts)

        # Blend across band edges over ±BAND_BLEND metres.
        to_edge = np.where(np.abs(d - road_edge) < np.abs(d - verge_edge), d - road_edge, d - verge_edge)
        blend = np.nonzero(np.abs(to_edge) < BAND_BLEND)[0]
        if len(blend):
            other_band = np.where(to_edge[blend] < 0, band[blend] + 1, band[blend] - 1)
            other = np.array([MATERIAL_IDS["asphalt"], MATERIAL_IDS["gravel"], MATERIAL_IDS["grass"]])[other_band]
            gb = g[blend]
            inv_o = (1.0 / atlas.texel_size[other]).astype(np.float32)
            second = atlas.sample(other, coords[gb, 0] * inv_o, coords[gb, 1] * inv_o, footprint[gb] * inv_o)
            w = (0.5 - 0.5 * np.abs(to_edge[blend]) / BAND_BLEND).astype(np.float32)[:, None]
            out[gb] = (1 - w) * out[gb] + w * second
        out[struct] *= self.primitives.tint[p]
        out *= modulation[:, None].astype(np.float32)
        if seasonal:
            out = apply_season(out, material, ground | (face == 2), point, seasonal)
        return np.clip(out, 0.0, 1.0)


def apply_season(albedo: np.ndarray, material: np.ndarray, upward: np.ndarray, point: np.ndarray,
                 seasonal: Mapping[str, float]) -> np.ndarray:
    """Seasonal albedo change: grass and foliage turn towards autumn colours, snow on upward faces.

    Args:
      albedo: (N, 3) summer albedo; material: (N,) material id of each point (ground: its band);
      upward: (N,) bool, the surface faces up (ground, box tops, cylinder caps); point: (N, 3) world.
      seasonal: {'autumn': a in [0, 1], 'snow': s in [0, 1]}; s is the fraction of upward-facing
        surfaces covered (a smooth pattern of the world position decides which ones).
    """
    out = albedo.copy()
    autumn = float(seasonal.get("autumn", 0.0))
    snow = float(seasonal.get("snow", 0.0))
    green = (material == MATERIAL_IDS["grass"]) | (material == MATERIAL_IDS["foliage"])
    if autumn > 0:
        lum = out[green].mean(axis=1, keepdims=True)
        autumn_colour = lum * np.array([2.2, 1.1, 0.35], np.float32)
        out[green] = (1 - autumn) * out[green] + autumn * autumn_colour
    if snow > 0:
        # A smooth, fixed pattern decides where snow lies first as `snow` grows.
        pattern = 0.5 + 0.25 * (np.sin(0.9 * point[:, 0]) * np.cos(0.7 * point[:, 1])
                                + np.sin(2.3 * point[:, 0] + 1.7 * point[:, 1]))
        cover = upward & (pattern < snow)
        out[cover] = 0.15 * out[cover] + 0.85 * np.array([0.82, 0.84, 0.88], np.float32)
    return np.clip(out, 0.0, 1.0)


# --------------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------------

def _distance_raster(route: Route, margin: float, resolution: float):
    lo = route.xy.min(axis=0) - margin
    hi = route.xy.max(axis=0) + margin
    shape = np.ceil((hi - lo) / resolution).astype(int) + 1
    canvas = np.full((shape[1], shape[0]), 255, np.uint8)
    pts = np.round((route.xy - lo) / resolution * 16).astype(np.int32)
    cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8, 4)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return lo, (dist * resolution).astype(np.float32)


class _Placer:
    """Accumulates primitives, refusing any that come too close to the route or to each other."""

    def __init__(self, world_stub, clearance: float, rng: np.random.Generator):
        self.world, self.clearance, self.rng = world_stub, clearance, rng
        self.rows: list[tuple] = []
        self.footprints: list[tuple[float, float, float]] = []

    def _clear(self, centre, half, yaw, kind, extra_radius: float) -> bool:
        if kind == BOX:
            n = np.maximum(2, np.ceil(2 * half / 0.5).astype(int) + 1)
            gx, gy = np.meshgrid(np.linspace(-half[0], half[0], n[0]), np.linspace(-half[1], half[1], n[1]))
            c, s = np.cos(yaw), np.sin(yaw)
            pts = np.stack([centre[0] + c * gx.ravel() - s * gy.ravel(),
                            centre[1] + s * gx.ravel() + c * gy.ravel()], axis=-1)
            radius = float(np.hypot(*half))
        else:
            pts = np.asarray(centre, np.float64)[None]
            radius = float(half[0])
        need = self.clearance + (extra_radius if kind == CYLINDER else 0.0)
        if np.min(self.world.distance_to_route(pts)) < need:
            return False
        r_fp = max(radius, extra_radius)
        for (x, y, r) in self.footprints:
            if np.hypot(centre[0] - x, centre[1] - y) < r + r_fp + 0.3:
                return False
        return True

    def add(self, kind, centre, half, yaw, z0, z1, material, tint, footprint_radius=0.0,
            check=True) -> bool:
        centre = np.asarray(centre, np.float64)
        half = np.asarray(half, np.float64)
        if check and not self._clear(centre, half, yaw, kind, footprint_radius):
            return False
        self.rows.append((kind, centre, half, yaw, z0, z1, MATERIAL_IDS[material],
                          np.asarray(tint, np.float32), self.rng.uniform(0, 200, 2)))
        if check:
            r = max(float(np.hypot(*half)) if kind == BOX else float(half[0]), footprint_radius)
            self.footprints.append((float(centre[0]), float(centre[1]), r))
        return True

    def primitives(self) -> Primitives:
        if not self.rows:
            return Primitives.from_lists(*([[]] * 7))
        kind, centre, half, yaw, z0, z1, material, tint, offset = (list(c) for c in zip(*self.rows))
        return Primitives.from_lists(kind, centre, half, yaw, z0, z1, material, tint, offset)


def _tint(rng, spread=0.15, base=(1.0, 1.0, 1.0)):
    return np.clip(np.asarray(base) * rng.uniform(1 - spread, 1 + spread) *
                   rng.uniform(1 - spread / 2, 1 + spread / 2, 3), 0.05, 3.0)


_CONTAINER_COLOURS = ((1.6, 0.55, 0.45), (0.55, 0.8, 1.5), (0.6, 1.3, 0.7), (1.6, 1.2, 0.5),
                      (1.1, 1.1, 1.1), (1.3, 0.7, 1.2))


def _place_structure(placer: _Placer, rng, kind: str, base_xy, normal, heading, side) -> bool:
    """Tries to place one structure of `kind` near the route point `base_xy` on `side` (+1 left)."""
    def at(lateral):
        return base_xy + side * lateral * normal

    if kind == "wall":
        half = (rng.uniform(3.0, 10.0), rng.uniform(0.12, 0.2))
        lateral = rng.uniform(4.0, 9.0)
        z1 = rng.uniform(1.2, 3.5)
        for _ in range(3):
            if placer.add(BOX, at(lateral), half, heading + rng.normal(0, 0.08), 0.0, z1,
                          "brick", _tint(rng)):
                return True
            half = (half[0] * 0.6, half[1])
        return False
    if kind == "building":
        half = (rng.uniform(3.0, 9.0), rng.uniform(2.5, 6.0))
        lateral = half[1] + rng.uniform(6.0, 18.0)
        return placer.add(BOX, at(lateral), half, heading + rng.normal(0, 0.25), 0.0,
                          rng.uniform(4.0, 11.0), "facade", _tint(rng, 0.2))
    if kind == "container":
        half = (rng.uniform(1.0, 3.0), rng.uniform(1.0, 1.3))
        lateral = rng.uniform(4.5, 12.0)
        colour = _CONTAINER_COLOURS[rng.integers(len(_CONTAINER_COLOURS))]
        return placer.add(BOX, at(lateral), half, heading + rng.uniform(-np.pi, np.pi), 0.0,
                          rng.uniform(2.2, 2.9), "paint", _tint(rng, 0.15, colour))
    if kind == "hedge":
        half = (rng.uniform(1.5, 5.0), rng.uniform(0.4, 0.8))
        lateral = rng.uniform(3.8, 7.0)
        return placer.add(BOX, at(lateral), half, heading + rng.normal(0, 0.1), 0.0,
                          rng.uniform(0.7, 1.6), "foliage", _tint(rng))
    if kind == "pole":
        r = rng.uniform(0.07, 0.14)
        return placer.add(CYLINDER, at(rng.uniform(3.3, 4.5)), (r, r), 0.0, 0.0,
                          rng.uniform(3.5, 7.0), "paint", _tint(rng, 0.3))
    if kind == "tree":
        crown = rng.uniform(1.0, 2.4)
        trunk_r = rng.uniform(0.12, 0.28)
        trunk_h = rng.uniform(1.8, 3.2)
        centre = at(rng.uniform(3.6, 14.0) + crown)
        if not placer.add(CYLINDER, centre, (trunk_r, trunk_r), 0.0, 0.0, trunk_h + 0.3, "bark",
                          _tint(rng), footprint_radius=crown):
            return False
        placer.add(CYLINDER, centre, (crown, crown), 0.0, trunk_h,
                   trunk_h + rng.uniform(1.8, 4.5), "foliage", _tint(rng, 0.2), check=False)
        return True
    raise ValueError(f"unknown structure kind {kind!r}")


def build_route(config: Mapping[str, Any]) -> Route:
    """The taught route of a world config (deterministic from its seed)."""
    route_cfg = config["route"]
    return make_route(np.random.default_rng([int(config["seed"]), 0]), float(route_cfg["length"]),
                      float(route_cfg["lead_in"]), float(route_cfg["run_out"]),
                      tuple(route_cfg["wavelengths"]), float(route_cfg["max_curvature"]))


def build_world(config: Mapping[str, Any]) -> World:
    """The world of a config (see experiments/configs/world.py): route, structures, textures.

    Deterministic: the same config gives the same world, bit for bit.
    """
    seed = int(config["seed"])
    scene_cfg = config["scene"]
    rng_place = np.random.default_rng([seed, 1])
    route = build_route(config)
    size = int(scene_cfg["tile_size"])
    tiles = {name: tex.TILE_GENERATORS[name](np.random.default_rng([seed, 100 + i]), size)
             for i, name in enumerate(MATERIALS)}
    atlas = tex.TextureAtlas.build(tiles, MATERIALS)
    macro_tile = tex.macro_tile(np.random.default_rng([seed, 100 + len(MATERIALS)]), 2 * size)
    macro = tex.TextureAtlas.build({"macro": macro_tile}, {"macro": MACRO_TEXEL})

    resolution = 0.2
    margin = float(scene_cfg["far_lateral"]) + 30.0
    origin, dist = _distance_raster(route, margin, resolution)
    stub = World(route=route, primitives=None, atlas=atlas, macro=macro, distance_origin=origin,
                 distance_resolution=resolution, distance_map=dist,
                 road_half_width=float(scene_cfg["road_half_width"]),
                 shoulder_width=float(scene_cfg["shoulder_width"]), config=dict(config))

    placer = _Placer(stub, float(scene_cfg["clearance"]), rng_place)
    kinds = list(scene_cfg["structure_mix"].keys())
    probs = np.asarray([float(scene_cfg["structure_mix"][k]) for k in kinds])
    probs = probs / probs.sum()
    s_lo = route.s[0] + 2.0
    s_hi = route.s[-1] - 2.0
    for side in (1.0, -1.0):
        s = s_lo + rng_place.uniform(0, float(scene_cfg["near_spacing"]))
        while s < s_hi:
            kind = kinds[rng_place.choice(len(kinds), p=probs)]
            _place_structure(placer, rng_place, kind, route.position([s])[0],
                             route.left_normal([s])[0], float(route.heading_at([s])[0]), side)
            s += float(scene_cfg["near_spacing"]) * rng_place.uniform(0.4, 1.6)
        # Distant buildings, so that the skyline changes along the route.
        s = s_lo + rng_place.uniform(0, float(scene_cfg["far_spacing"]))
        while s < s_hi:
            half = (rng_place.uniform(5.0, 14.0), rng_place.uniform(4.0, 10.0))
            lateral = rng_place.uniform(float(scene_cfg["far_lateral"]) * 0.5, float(scene_cfg["far_lateral"]))
            xy = route.position([s])[0] + side * lateral * route.left_normal([s])[0]
            placer.add(BOX, xy, half, float(route.heading_at([s])[0]) + rng_place.normal(0, 0.3), 0.0,
                       rng_place.uniform(8.0, 22.0), "facade", _tint(rng_place, 0.25))
            s += float(scene_cfg["far_spacing"]) * rng_place.uniform(0.5, 1.5)
    return dataclasses.replace(stub, primitives=placer.primitives())
