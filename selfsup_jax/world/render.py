"""Exact ray-cast rendering of the world from a pinhole camera: depth, shading, cast shadows.

Per pixel the camera ray is intersected with the ground plane and every primitive whose screen
rectangle contains the pixel; the nearest hit gives depth, normal and world point, the texture is
looked up at the world point, and the sun's contribution is removed where a shadow ray towards the
sun hits a primitive. Left and right images come from the same function with the right camera at
+baseline along the camera x axis, so that depth, disparity and the right image are geometrically exact.

Camera rays are scaled to unit camera z, so the ray parameter of a hit is its depth. Internally every
per-pixel array is flat, P = H · W pixels in row-major order.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from selfsup_jax.data import StereoCalibration
from selfsup_jax.world import lighting, sensor
from selfsup_jax.world.raycast import (NEAR, CasterGrid, caster_grid, ground_hit, primitive_hit,
                                      rectangle_pairs, screen_rectangles)
from selfsup_jax.world.scene import BOX, CYLINDER, GROUND, SKY, World

# Shadow rays start this far off the surface (metres) so that they do not hit their own surface.
_SHADOW_OFFSET = 1e-4
# Grazing views are filtered as if at this cosine at most (keeps the mip level finite).
_MIN_COS = 0.05
# Texture filter width ∝ cos^-_OBLIQUE_EXPONENT (0: across-slope footprint only, 1: along-slope).
_OBLIQUE_EXPONENT = 0.3


@dataclasses.dataclass(frozen=True)
class Hits:
    """What each pixel's ray hits; arrays are flat over the P = H · W pixels (row-major).

    Attributes:
      shape: (H, W).
      depth: (P,) float64 camera-z depth in metres; inf for the sky.
      prim: (P,) int32 primitive index, GROUND or SKY.
      face: (P,) int8 face code (see raycast.primitive_hit; 2 for the ground).
      point: (P, 3) world points (zero for the sky).
      normal: (P, 3) float32 unit outward normals (zero for the sky).
      uv: (P, 2) float32 surface texture coordinates in metres.
      footprint: (P,) float32 pixel footprint on the surface in metres (the texture filter width).
      direction: (P, 3) world ray directions, scaled to unit camera z.
    """

    shape: tuple[int, int]
    depth: np.ndarray
    prim: np.ndarray
    face: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    uv: np.ndarray
    footprint: np.ndarray
    direction: np.ndarray


@functools.lru_cache(maxsize=8)
def _rays(fu: float, fv: float, cu: float, cv: float, width: int, height: int) -> np.ndarray:
    u = (np.arange(width) - cu) / fu
    v = (np.arange(height) - cv) / fv
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=-1)
    rays.setflags(write=False)
    return rays


def camera_rays(calib: StereoCalibration) -> np.ndarray:
    """(H·W, 3) float64 camera-frame rays ((u − cu)/fu, (v − cv)/fv, 1), row-major, pixel centres at
    integer (u, v)."""
    return _rays(calib.fu, calib.fv, calib.cu, calib.cv, calib.width, calib.height)


def T_left_right(calib: StereoCalibration) -> np.ndarray:
    """(4, 4) pose of the right camera in the left camera frame: +baseline along x."""
    T = np.eye(4)
    T[0, 3] = calib.baseline
    return T


def _to_camera(points_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    return (points_world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]


def _rectangles(hulls_world: np.ndarray, T_world_cam: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    return screen_rectangles(_to_camera(hulls_world, T_world_cam), calib.fu, calib.fv, calib.cu,
                             calib.cv, calib.width, calib.height)


def cast(world: World, T_world_cam: np.ndarray, calib: StereoCalibration) -> Hits:
    """Casts every pixel's ray of a camera at pose T_world_cam (camera → world) into the world."""
    T_world_cam = np.asarray(T_world_cam, np.float64)
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    direction = camera_rays(calib) @ R.T
    depth = ground_hit(o[2], direction[:, 2])
    prim = np.where(np.isfinite(depth), GROUND, SKY).astype(np.int32)
    face = np.full(depth.shape, 2, np.int8)

    prims = world.primitives
    rects = _rectangles(prims.corners, T_world_cam, calib)
    j, pix = rectangle_pairs(rects, calib.width)
    if len(j):
        d = direction[pix]
        t, f = primitive_hit(prims, j, o[0], o[1], o[2], d[:, 0], d[:, 1], d[:, 2], NEAR)
        np.minimum.at(depth, pix, t)
        win = np.isfinite(t) & (t == depth[pix])
        prim[pix[win]] = j[win]
        face[pix[win]] = f[win]

    sky = prim == SKY
    point = o + np.where(sky, 0.0, depth)[:, None] * direction
    point[sky] = 0.0
    # Shading quantities need no more than float32; points stay float64 for the shadow rays.
    normal = np.zeros(point.shape, np.float32)
    normal[:, 2] = prim == GROUND
    uv = point[:, :2].astype(np.float32)  # the ground's; primitives overwrite theirs
    stretch = np.ones(len(depth), np.float32)
    hit = np.nonzero(prim >= 0)[0]
    if len(hit):
        normal[hit], uv[hit], stretch[hit] = _surface_frames(world, prim[hit], face[hit], point[hit])
    direction32 = direction.astype(np.float32)
    ray_len = np.sqrt(np.einsum("ij,ij->i", direction32, direction32))
    cos = np.abs(np.einsum("ij,ij->i", normal, direction32)) / ray_len
    # The footprint is anisotropic on oblique surfaces (1 across, 1/cos along the slope); a
    # compromise below the geometric mean keeps oblique ground sharp without visible aliasing.
    footprint = (np.where(np.isfinite(depth), depth, 0.0).astype(np.float32) * (ray_len / np.float32(calib.fu))
                 * np.maximum(cos, np.float32(_MIN_COS)) ** np.float32(-_OBLIQUE_EXPONENT) * stretch)
    return Hits(shape=(calib.height, calib.width), depth=depth, prim=prim, face=face, point=point,
                normal=normal, uv=uv, footprint=footprint, direction=direction)


def _surface_frames(world: World, prim: np.ndarray, face: np.ndarray, point: np.ndarray):
    """Normals (N, 3), texture coordinates (N, 2, metres) and texture stretch (N,) at primitive hits."""
    prims = world.primitives
    rel = point[:, :2] - prims.centre[prim]
    normal = np.zeros((len(prim), 3))
    uv = np.zeros((len(prim), 2))
    stretch = np.ones(len(prim))
    mid = 0.5 * (prims.z0[prim] + prims.z1[prim])
    cap_sign = np.sign(point[:, 2] - mid)
    b = np.nonzero(prims.kind[prim] == BOX)[0]
    if len(b):
        c, s = np.cos(prims.yaw[prim[b]]), np.sin(prims.yaw[prim[b]])
        lx = c * rel[b, 0] + s * rel[b, 1]
        ly = c * rel[b, 1] - s * rel[b, 0]
        f = face[b]
        nlx = np.where(f == 0, np.sign(lx), 0.0)
        nly = np.where(f == 1, np.sign(ly), 0.0)
        normal[b, 0] = c * nlx - s * nly
        normal[b, 1] = s * nlx + c * nly
        normal[b, 2] = np.where(f == 2, cap_sign[b], 0.0)
        uv[b, 0] = np.where(f == 0, ly, lx)
        uv[b, 1] = np.where(f == 2, ly, point[b, 2])
    k = np.nonzero(prims.kind[prim] == CYLINDER)[0]
    if len(k):
        r = prims.half[prim[k], 0]
        side = face[k] == 0
        radial = rel[k] / r[:, None]
        normal[k, 0] = np.where(side, radial[:, 0], 0.0)
        normal[k, 1] = np.where(side, radial[:, 1], 0.0)
        normal[k, 2] = np.where(side, 0.0, cap_sign[k])
        # Wrap a whole number of texture periods around the circumference, so that there is no seam.
        period = world.atlas.period(prims.material[prim[k]])
        reps = np.maximum(1.0, np.round(2 * np.pi * r / period))
        angle = np.arctan2(rel[k, 1], rel[k, 0])
        uv[k, 0] = np.where(side, angle / (2 * np.pi) * reps * period, point[k, 0])
        uv[k, 1] = np.where(side, point[k, 2], point[k, 1])
        stretch[k] = np.where(side, np.maximum(1.0, reps * period / (2 * np.pi * r)), 1.0)
    return normal, uv, stretch


# The caster grids of the last few (world, sun direction) pairs: one per experience, reused per frame.
_GRIDS: list[tuple[World, tuple[float, ...], CasterGrid]] = []


def _caster_grid(world: World, sun_direction: np.ndarray) -> CasterGrid:
    key = tuple(float(x) for x in sun_direction)
    for cached_world, cached_key, grid in _GRIDS:
        if cached_world is world and cached_key == key:
            return grid
    grid = caster_grid(world.primitives, sun_direction)
    _GRIDS.insert(0, (world, key, grid))
    del _GRIDS[4:]
    return grid


def shadow_mask(world: World, hits: Hits, sun_direction: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(P,) bool: candidate pixels whose surface point cannot see the sun.

    Each candidate's shadow ray is tested against the primitives that the `CasterGrid` lists for the
    point's ground cell (those that can shadow anything above that cell).
    """
    L = np.asarray(sun_direction, np.float64)
    shadowed = np.zeros(len(hits.depth), bool)
    index = np.nonzero(candidates)[0]
    if L[2] <= 1e-6 or len(index) == 0:
        return shadowed
    point, j = _caster_grid(world, L).pairs(hits.point[index, :2])
    if len(j):
        pix = index[point]
        o = hits.point[pix] + _SHADOW_OFFSET * hits.normal[pix]
        t, _ = primitive_hit(world.primitives, j, o[:, 0], o[:, 1], o[:, 2], L[0], L[1], L[2], 0.0)
        shadowed[pix[np.isfinite(t)]] = True
    return shadowed


def shade(world: World, hits: Hits, conditions: Mapping[str, Any], T_world_cam: np.ndarray,
          calib: StereoCalibration, T_world_vehicle: np.ndarray, shadows: bool = True) -> np.ndarray:
    """(H, W, 3) float32 linear scene radiance of a cast view under `conditions`."""
    radiance = np.empty((len(hits.depth), 3), np.float32)
    sky = hits.prim == SKY
    if np.any(sky):
        radiance[sky] = lighting.sky_radiance(hits.direction[sky], conditions)
    surface = np.nonzero(~sky)[0]
    if len(surface):
        normal = hits.normal[surface]
        point = hits.point[surface]
        sun = np.asarray(conditions["sun_direction"], np.float64)
        shadowed = np.zeros(len(hits.depth), bool)
        if shadows and max(conditions["sun_rgb"]) > 0:
            lit = np.zeros(len(hits.depth), bool)
            lit[surface] = normal @ sun > 0
            shadowed = shadow_mask(world, hits, sun, lit)
        albedo = world.albedo(hits.prim[surface], hits.face[surface], point, hits.uv[surface],
                              hits.footprint[surface], conditions.get("seasonal"))
        e = lighting.irradiance(normal, point, shadowed[surface], conditions, T_world_vehicle)
        radiance[surface] = albedo * e
    return radiance.reshape(hits.shape + (3,))


def render_frame(world: World, T_world_cam: np.ndarray, calib: StereoCalibration,
                 conditions: Mapping[str, Any], noise_seed: int | Sequence[int] | None = None,
                 T_world_vehicle: np.ndarray | None = None,
                 shadows: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Renders one camera image.

    Args:
      world: the scene; T_world_cam: (4, 4) camera → world pose; calib: the camera.
      conditions: a `lighting.conditions_for_hour` dict (light and camera response).
      noise_seed: seed of the sensor noise; None renders without noise.
      T_world_vehicle: pose of the vehicle carrying the headlight; default T_world_cam · T_sv (right
        for a left camera; pass it explicitly for the right camera).
      shadows: cast sun shadows (False only for tests and diagnostics).
    Returns:
      image: (H, W, 3) uint8 RGB.
      depth: (H, W) float32 camera-z depth in metres, inf for the sky.
    """
    T_world_cam = np.asarray(T_world_cam, np.float64)
    if T_world_vehicle is None:
        T_world_vehicle = T_world_cam @ calib.T_sv
    hits = cast(world, T_world_cam, calib)
    radiance = shade(world, hits, conditions, T_world_cam, calib, T_world_vehicle, shadows)
    rng = None if noise_seed is None else np.random.default_rng(noise_seed)
    return sensor.capture(radiance, conditions, rng), hits.depth.reshape(hits.shape).astype(np.float32)


def render_stereo(world: World, T_world_cam: np.ndarray, calib: StereoCalibration,
                  conditions: Mapping[str, Any], noise_seed: Sequence[int] | None = None,
                  shadows: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left and right images ((H, W, 3) uint8 each) and the left depth ((H, W) float32) of a rig
    whose left camera is at T_world_cam; left and right noise are independent draws."""
    T_world_cam = np.asarray(T_world_cam, np.float64)
    T_world_vehicle = T_world_cam @ calib.T_sv
    seeds = (None, None) if noise_seed is None else (list(noise_seed) + [0], list(noise_seed) + [1])
    left, depth = render_frame(world, T_world_cam, calib, conditions, seeds[0], T_world_vehicle, shadows)
    right, _ = render_frame(world, T_world_cam @ T_left_right(calib), calib, conditions, seeds[1],
                            T_world_vehicle, shadows)
    return left, right, depth


def render_depth(world: World, T_world_cam: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """(H, W) float32 exact camera-z depth in metres (inf for the sky), without shading."""
    hits = cast(world, T_world_cam, calib)
    return hits.depth.reshape(hits.shape).astype(np.float32)


def exact_disparity(depth: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """(H, W) float32 disparity fu · b / depth in pixels; 0 where the depth is infinite (sky)."""
    depth = np.asarray(depth, np.float64)
    with np.errstate(divide="ignore"):
        d = calib.fu * calib.baseline / depth
    return np.where(np.isfinite(depth) & (depth > 0), d, 0.0).astype(np.float32)
