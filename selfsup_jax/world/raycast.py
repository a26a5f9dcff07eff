"""Exact ray casting against the ground plane z = 0, oriented boxes and vertical cylinders.

Rays are `o + t d`. Origins and directions are given per component and broadcast against each other,
so the same code serves camera rays (one origin, many directions) and shadow rays (many origins, one
direction). Primitives are culled per view with the screen-space bounding rectangle of a convex hull
(`screen_rectangles`), which is conservative and exact: only pixels inside it can see the hull.
`rectangle_pairs` lists the (primitive, pixel) pairs to test, so that one vectorised call tests them all.
"""

from __future__ import annotations

import dataclasses
import itertools

import cv2
import numpy as np

from selfsup_jax.world.scene import BOX, CYLINDER, Primitives

# Nearest depth (camera z, metres) that a camera ray can hit.
NEAR = 0.05


def ground_hit(oz, dz) -> np.ndarray:
    """Ray parameter of the hit with the plane z = 0 from above; inf where the ray does not descend."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -oz / dz
    return np.where((dz < 0) & (np.asarray(oz) > 0), t, np.inf)


def _box_hit(prims, j, ox, oy, oz, dx, dy, dz):
    c, s = np.cos(prims.yaw[j]), np.sin(prims.yaw[j])
    hx, hy = prims.half[j, 0], prims.half[j, 1]
    rx, ry = ox - prims.centre[j, 0], oy - prims.centre[j, 1]
    lox, loy = c * rx + s * ry, c * ry - s * rx
    ix = 1.0 / (c * dx + s * dy)
    iy = 1.0 / (c * dy - s * dx)
    iz = 1.0 / dz
    xa, xb = (-hx - lox) * ix, (hx - lox) * ix
    ya, yb = (-hy - loy) * iy, (hy - loy) * iy
    za, zb = (prims.z0[j] - oz) * iz, (prims.z1[j] - oz) * iz
    tx_near, ty_near, tz_near = np.minimum(xa, xb), np.minimum(ya, yb), np.minimum(za, zb)
    t_far = np.minimum(np.minimum(np.maximum(xa, xb), np.maximum(ya, yb)), np.maximum(za, zb))
    t_near = np.maximum(np.maximum(tx_near, ty_near), tz_near)
    face = np.where(tx_near >= np.maximum(ty_near, tz_near), 0, np.where(ty_near >= tz_near, 1, 2))
    return t_near, t_far, face


def _cylinder_hit(prims, j, ox, oy, oz, dx, dy, dz):
    r = prims.half[j, 0]
    rx, ry = ox - prims.centre[j, 0], oy - prims.centre[j, 1]
    a = dx * dx + dy * dy
    b = rx * dx + ry * dy
    cc = rx * rx + ry * ry - r * r
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    vertical = a <= 1e-18
    inside = cc <= 0
    t1 = np.where(vertical, np.where(inside, -np.inf, np.inf), np.where(disc >= 0, (-b - sq) / a, np.inf))
    t2 = np.where(vertical, np.where(inside, np.inf, -np.inf), np.where(disc >= 0, (-b + sq) / a, -np.inf))
    iz = 1.0 / dz
    za, zb = (prims.z0[j] - oz) * iz, (prims.z1[j] - oz) * iz
    tz_near, tz_far = np.minimum(za, zb), np.maximum(za, zb)
    t_near = np.maximum(t1, tz_near)
    t_far = np.minimum(t2, tz_far)
    face = np.where(t1 >= tz_near, 0, 2)
    return t_near, t_far, face


def primitive_hit(prims: Primitives, j, ox, oy, oz, dx, dy, dz, t_min: float = 0.0):
    """First intersection of rays with primitives (entry into the solid).

    Args:
      prims: the primitives.
      j: index of the primitive each ray is tested against: an int, or an int array broadcastable
        with the ray components.
      ox, oy, oz, dx, dy, dz: ray origin and direction components (world frame), broadcastable.
      t_min: hits with a ray parameter ≤ t_min are ignored.
    Returns:
      t: float64 ray parameter of the entry point, inf where there is none.
      face: int8 code of the entered face: box 0/1/2 = local x / y / z slab; cylinder 0 = side, 2 = cap.
    """
    rays = [np.asarray(a, np.float64) for a in (ox, oy, oz, dx, dy, dz)]
    j = np.asarray(j, np.int64)
    shape = np.broadcast_shapes(j.shape, *(a.shape for a in rays))
    # Scalars stay scalars (one camera origin, one sun direction); only arrays are flattened.
    j = np.broadcast_to(j, shape).ravel()
    rays = [a if a.ndim == 0 else np.broadcast_to(a, shape).ravel() for a in rays]
    t = np.full(j.shape, np.inf)
    face = np.zeros(j.shape, np.int8)
    kinds = prims.kind[j]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for kind, fn in ((BOX, _box_hit), (CYLINDER, _cylinder_hit)):
            chosen = kinds == kind
            if chosen.all():
                sel = slice(None)
            else:
                sel = np.nonzero(chosen)[0]
                if len(sel) == 0:
                    continue
            t_near, t_far, f = fn(prims, j[sel], *(a if a.ndim == 0 else a[sel] for a in rays))
            # NaN (a ray exactly on a slab boundary and parallel to it) compares False: no hit.
            hit = (t_near <= t_far) & (t_near > t_min)
            t[sel] = np.where(hit, t_near, np.inf)
            face[sel] = f
    return t.reshape(shape), face.reshape(shape)


def _pair_indices(count: int) -> tuple[np.ndarray, np.ndarray]:
    return tuple(np.array(list(itertools.combinations(range(count), 2))).T)


def screen_rectangles(points_cam: np.ndarray, fu: float, fv: float, cu: float, cv: float,
                      width: int, height: int, near: float = NEAR) -> np.ndarray:
    """Pixel rectangles that contain the projection of each convex hull's part in front of `near`.

    Args:
      points_cam: (N, K, 3) vertices of N convex hulls in the camera frame (z forward).
    Returns:
      (N, 4) int64 inclusive (u0, u1, v0, v1), clipped to the image; u0 > u1 marks an invisible hull.
    """
    p = np.asarray(points_cam, np.float64)
    z = p[..., 2]
    z_min, z_max = z.min(axis=1), z.max(axis=1)
    rect = np.tile(np.array([1, 0, 1, 0], np.int64), (len(p), 1))
    bounds = np.zeros((len(p), 4))

    front = np.nonzero(z_min >= near)[0]
    if len(front):
        pf = p[front]
        u = fu * pf[..., 0] / pf[..., 2] + cu
        v = fv * pf[..., 1] / pf[..., 2] + cv
        bounds[front] = np.stack([u.min(1), u.max(1), v.min(1), v.max(1)], axis=1)
    # Hulls across the near plane: the clipped hull is the hull of the vertices in front and of the
    # points where segments between two vertices cross the plane.
    across = np.nonzero((z_min < near) & (z_max >= near))[0]
    if len(across):
        pa = p[across]
        za = z[across]
        ii, jj = _pair_indices(p.shape[1])
        crossing = (za[:, ii] - near) * (za[:, jj] - near) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(crossing, (near - za[:, ii]) / (za[:, jj] - za[:, ii]), 0.0)
        cross = pa[:, ii] + s[..., None] * (pa[:, jj] - pa[:, ii])
        cand = np.concatenate([pa, cross], axis=1)
        ok = np.concatenate([za >= near, crossing], axis=1)
        cz = np.where(ok, np.maximum(cand[..., 2], near), 1.0)
        u = fu * cand[..., 0] / cz + cu
        v = fv * cand[..., 1] / cz + cv
        big = 1e9
        bounds[across] = np.stack([np.min(np.where(ok, u, big), 1), np.max(np.where(ok, u, -big), 1),
                                   np.min(np.where(ok, v, big), 1), np.max(np.where(ok, v, -big), 1)], 1)
    seen = np.concatenate([front, across])
    if len(seen):
        b = bounds[seen]
        lo_u = np.floor(np.clip(b[:, 0], -2, width + 1)) - 1
        hi_u = np.ceil(np.clip(b[:, 1], -2, width + 1)) + 1
        lo_v = np.floor(np.clip(b[:, 2], -2, height + 1)) - 1
        hi_v = np.ceil(np.clip(b[:, 3], -2, height + 1)) + 1
        r = np.stack([np.maximum(lo_u, 0), np.minimum(hi_u, width - 1),
                      np.maximum(lo_v, 0), np.minimum(hi_v, height - 1)], axis=1).astype(np.int64)
        empty = (r[:, 0] > r[:, 1]) | (r[:, 2] > r[:, 3])
        r[empty] = (1, 0, 1, 0)
        rect[seen] = r
    return rect


def rectangle_pairs(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (hull, pixel) pair of a set of rectangles.

    Args:
      rects: (N, 4) inclusive (u0, u1, v0, v1) from `screen_rectangles`.
      width: image width (flat pixel index = v · width + u).
    Returns:
      hull: (M,) int64 row of `rects`; pixel: (M,) int64 flat pixel index.
    """
    w = np.maximum(rects[:, 1] - rects[:, 0] + 1, 0)
    h = np.maximum(rects[:, 3] - rects[:, 2] + 1, 0)
    area = w * h
    hull = np.repeat(np.arange(len(rects)), area)
    start = np.cumsum(area) - area
    local = np.arange(int(area.sum())) - np.repeat(start, area)
    wr = np.repeat(w, area)
    pixel = (np.repeat(rects[:, 2], area) + local // wr) * width + np.repeat(rects[:, 0], area) + local % wr
    return hull, pixel


@dataclasses.dataclass(frozen=True)
class CasterGrid:
    """Uniform grid over the ground plane listing, per cell, the primitives that can shadow a point
    above that cell for one sun direction (CSR layout).

    Attributes:
      origin: (2,) world (x, y) of the corner of cell (0, 0); cell: cell side in metres.
      shape: (ny, nx) cells.
      offsets: (ny·nx + 1,) int64; the casters of flat cell c are items[offsets[c]:offsets[c + 1]].
      items: (M,) int64 primitive indices.
    """

    origin: np.ndarray
    cell: float
    shape: tuple[int, int]
    offsets: np.ndarray
    items: np.ndarray

    def pairs(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) points → (point index (M,), primitive index (M,)) of every candidate caster."""
        ny, nx = self.shape
        cx = np.floor((xy[:, 0] - self.origin[0]) / self.cell).astype(np.int64)
        cy = np.floor((xy[:, 1] - self.origin[1]) / self.cell).astype(np.int64)
        inside = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
        flat = np.where(inside, cy * nx + cx, 0)
        count = np.where(inside, self.offsets[flat + 1] - self.offsets[flat], 0)
        point = np.repeat(np.arange(len(xy)), count)
        start = np.repeat(self.offsets[flat], count)
        local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        return point, self.items[start + local]


def caster_grid(prims: Primitives, sun_direction: np.ndarray, cell: float = 0.5) -> CasterGrid:
    """The `CasterGrid` of a sun direction (unit vector towards the sun, z > 0).

    A point above the ground can be shadowed by a primitive only if its (x, y) lies in the
    primitive's footprint swept away from the sun until the sweep reaches the ground from the
    primitive's top, a convex polygon, which is filled into the grid.
    """
    L = np.asarray(sun_direction, np.float64)
    if L[2] <= 0:
        raise ValueError("caster_grid: the sun must be above the horizon")
    if len(prims) == 0:
        return CasterGrid(origin=np.zeros(2), cell=float(cell), shape=(1, 1), offsets=np.zeros(2, np.int64),
                          items=np.zeros(0, np.int64))
    footprint = prims.corners[:, :4, :2]
    shift = -(prims.z1[:, None, None] / L[2]) * L[None, None, :2]
    swept = np.concatenate([footprint, footprint + shift], axis=1)  # (N, 8, 2)
    # Grow by a whole cell in x and y (a Minkowski sum with a square), so that filling the cells whose
    # centres lie inside marks every cell that the swept polygon touches.
    square = cell * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    polygons = (swept[:, :, None, :] + square[None, None]).reshape(len(swept), -1, 2)
    lo = polygons.reshape(-1, 2).min(axis=0) - cell
    hi = polygons.reshape(-1, 2).max(axis=0) + cell
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1)
    cells_of = []
    for j, poly in enumerate(polygons):
        grid_pts = (poly - lo) / cell - 0.5  # cell centres at integers
        hull = cv2.convexHull(np.round(grid_pts * 16).astype(np.int32))
        x0, y0 = np.floor(grid_pts.min(axis=0)).astype(int)
        x1, y1 = np.ceil(grid_pts.max(axis=0)).astype(int)
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
        cv2.fillConvexPoly(mask, hull - np.array([x0 * 16, y0 * 16], np.int32), 1, cv2.LINE_8, 4)
        ys, xs = np.nonzero(mask)
        cells_of.append(((ys + y0) * nx + (xs + x0)).astype(np.int64))
    cells = np.concatenate(cells_of)
    owner = np.repeat(np.arange(len(polygons)), [len(c) for c in cells_of])
    order = np.argsort(cells, kind="stable")
    counts = np.bincount(cells, minlength=nx * ny)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return CasterGrid(origin=lo, cell=float(cell), shape=(int(ny), int(nx)), offsets=offsets,
                      items=owner[order].astype(np.int64))
