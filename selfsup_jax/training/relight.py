"""Re-lighting a day image towards night from its own stereo depth (a training augmentation).

Neighbouring frames of one drive have a known relative pose without ground truth (the stage-1 VO).
Re-lighting one image of such a pair as a night camera would see it gives a cross-lighting pair whose
pose is known, which the network can learn night matching from before its own E-step works at night.

The model, in linear light (the 8-bit image is sRGB-decoded first):
- the day image stands in for albedo × daylight; at night the daylight is replaced by a dim ambient
  term and a vehicle headlight: a spotlight at the camera, pitched down, with a smooth cone edge and
  inverse-square fall-off over the distance that the disparity gives (d = fu · b / z);
- pixels without disparity (the sky, far background, the border that stereo cannot match) get the
  ambient term and a small share of their day brightness (a dark sky), no headlight;
- optionally, the light falls on surfaces as it would: the headlight by the cosine between each
  surface normal and the ray (`incidence`; normals from the disparity's 3-D points), and the day
  radiance re-shaded by a Lambertian term of a random sun-like direction (`shading`). The day image keeps its
  own sun shading, which differs from face to face of a building and vanishes at night; without this
  no re-lit pair shows the network a change of that shading;
- auto exposure raises the exposure towards the day image's mean level, up to a limit, time first,
  then gain; the noise is shot noise (variance ∝ signal · gain) plus read noise amplified by the
  gain, so dark images are noisy as real night images are; the result is sRGB-encoded to 8 bits.
Every parameter is drawn per image from a range, so the network sees many nights, not one.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

# sRGB-decoded value of each 8-bit code.
_DECODE = np.where(np.arange(256) / 255.0 <= 0.04045, np.arange(256) / 255.0 / 12.92,
                   ((np.arange(256) / 255.0 + 0.055) / 1.055) ** 2.4).astype(np.float32)
_WARM = np.array([1.0, 0.9, 0.72], np.float32)  # halogen-like headlight colour


def _srgb_encode(linear: np.ndarray) -> np.ndarray:
    c = np.clip(linear, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], log: bool = False) -> float:
    lo, hi = bounds
    if log:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    return float(rng.uniform(lo, hi))


@dataclasses.dataclass(frozen=True)
class NightRelight:
    """Ranges of the night model's parameters (each drawn per image; log-uniform for the levels).

    ambient: ambient irradiance relative to the day's.
    headlight: headlight irradiance at 1 m on its axis, relative to the day's.
    pitch_deg: downward pitch of the beam; inner_deg / outer_deg: half-angles of the full-intensity
      cone and of its edge.
    sky: share of the day brightness added to the ambient term where there is no disparity.
    max_exposure: largest exposure increase (time × gain) of the auto exposure; max_exposure_time:
      the part of it that is exposure time, beyond which the gain rises.
    read_noise: σ of the read noise at gain 1 (linear units); full_well: shot noise variance =
      signal · gain / full_well.
    incidence: weight the headlight by max(0, cos) of its incidence on each surface (off by default).
    shading: range of the strength a of a re-shading of the day radiance by (1 − a) + a · L / mean(L),
      L = max(0, n · l) for a direction l drawn `shading_elevation_deg` above the camera's horizon at
      any azimuth ((0, 0) = off, the default); pixels without a normal keep a factor of 1. With
      both off no normals are computed and no parameter is drawn for them, so the night is that of
      the model without them, draw for draw. With `incidence`, a pixel with a disparity but no normal
      (a depth edge, the border) takes the image's median incidence.
    """

    ambient: tuple[float, float] = (1e-4, 3e-3)
    headlight: tuple[float, float] = (0.04, 0.25)
    pitch_deg: tuple[float, float] = (4.0, 12.0)
    inner_deg: tuple[float, float] = (10.0, 18.0)
    outer_deg: tuple[float, float] = (25.0, 40.0)
    sky: tuple[float, float] = (0.0, 0.003)
    max_exposure: tuple[float, float] = (30.0, 100.0)
    max_exposure_time: tuple[float, float] = (4.0, 10.0)
    read_noise: tuple[float, float] = (0.0006, 0.002)
    full_well: tuple[float, float] = (3000.0, 10000.0)
    incidence: bool = False
    shading: tuple[float, float] = (0.0, 0.0)
    shading_elevation_deg: tuple[float, float] = (10.0, 70.0)

    def __post_init__(self):
        lo, hi = self.shading
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"NightRelight: shading must be a range 0 <= lo <= hi <= 1, got {self.shading!r}")

    def __call__(self, image: np.ndarray, disparity: np.ndarray, fu: float, fv: float, cu: float, cv: float,
                 baseline: float, rng: np.random.Generator) -> np.ndarray:
        """Night version of an (H, W, 3) uint8 RGB day image whose (H, W) disparity (pixels, NaN or
        ≤ 0 unknown) and intrinsics are given; returns (H, W, 3) uint8."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"relight: image must be (H, W, 3) uint8, got {image.dtype} {image.shape}")
        disparity = np.asarray(disparity, np.float32)
        if disparity.shape != image.shape[:2]:
            raise ValueError(f"relight: disparity {disparity.shape} does not match the image {image.shape[:2]}")
        day = _DECODE[image]
        height, width = disparity.shape
        v, u = np.mgrid[:height, :width].astype(np.float32)
        ray = np.stack([(u - cu) / fu, (v - cv) / fv, np.ones_like(u)], axis=-1)
        ray_norm = np.linalg.norm(ray, axis=-1)
        known = np.isfinite(disparity) & (disparity > 0)
        depth = np.where(known, fu * baseline / np.where(known, disparity, 1.0), np.inf)
        distance = depth * ray_norm
        if self.incidence or self.shading[1] > 0:
            normal, has_normal = surface_normals(disparity, fu, fv, cu, cv, baseline)
        if self.shading[1] > 0:
            strength = _uniform(rng, self.shading)
            elevation = math.radians(_uniform(rng, self.shading_elevation_deg))
            azimuth = rng.uniform(0.0, 2.0 * math.pi)
            # Camera frame: x right, y down, z forward; the light comes from above the horizon.
            towards = np.array([math.cos(elevation) * math.sin(azimuth), -math.sin(elevation),
                                math.cos(elevation) * math.cos(azimuth)], np.float32)
            lambert = np.maximum(normal @ towards, 0.0)
            mean = float(lambert[has_normal].mean()) if has_normal.any() else 1.0
            reshade = np.where(has_normal, (1.0 - strength) + strength * lambert / max(mean, 0.05), 1.0)
            day = day * reshade[..., None].astype(np.float32)
        pitch = math.radians(_uniform(rng, self.pitch_deg))
        beam = np.array([0.0, math.sin(pitch), math.cos(pitch)], np.float32)  # camera y points down
        cos_angle = (ray @ beam) / ray_norm
        inner = math.cos(math.radians(_uniform(rng, self.inner_deg)))
        outer = math.cos(math.radians(_uniform(rng, self.outer_deg)))
        edge = np.clip((cos_angle - outer) / max(inner - outer, 1e-6), 0.0, 1.0)
        spot = edge * edge * (3.0 - 2.0 * edge)  # smoothstep
        with np.errstate(divide="ignore", invalid="ignore"):
            head = np.where(known, _uniform(rng, self.headlight, log=True) * spot / np.maximum(distance, 0.3) ** 2, 0.0)
        if self.incidence:
            cosine = np.maximum(-(normal * ray).sum(-1) / ray_norm, 0.0)
            # A pixel without a normal (depth edges, the border) gets the image's median incidence, not a
            # bright outline at full light.
            typical = float(np.median(cosine[has_normal])) if has_normal.any() else 1.0
            head = head * np.where(has_normal, cosine, typical)
        ambient = _uniform(rng, self.ambient, log=True)
        light = ambient + head[..., None] * _WARM
        # Without a disparity (the sky, the left border stereo cannot match) there is no headlight.
        radiance = np.where(known[..., None], day * light, day * (ambient + _uniform(rng, self.sky)))
        # Auto exposure towards the day image's mean level, limited.
        level = float(radiance.mean())
        exposure = min(float(day.mean()) / max(level, 1e-9), _uniform(rng, self.max_exposure, log=True))
        signal = radiance * exposure
        # The exposure time is used up first; beyond it the gain amplifies both noise terms.
        gain = max(1.0, exposure / _uniform(rng, self.max_exposure_time))
        variance = (np.maximum(signal, 0.0) * gain / _uniform(rng, self.full_well)
                    + (_uniform(rng, self.read_noise, log=True) * gain) ** 2)
        signal = signal + np.sqrt(variance) * rng.standard_normal(signal.shape).astype(np.float32)
        return np.round(_srgb_encode(signal) * 255.0).astype(np.uint8)


def surface_normals(disparity: np.ndarray, fu: float, fv: float, cu: float, cv: float, baseline: float,
                    step: int = 2, smooth: int = 5, max_bend_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Unit surface normals of a disparity map's 3-D points (camera frame), facing the camera.

    The normal at a pixel is the cross product of the 3-D point differences `step` pixels to either
    side along v and along u, summed over a `smooth` × `smooth` box before normalising (stereo depth is
    noisy; a plane's normal is the same at every pixel). A plane's disparity is affine in (u, v), so a
    difference counts only where its two points and the pixel between them are known and the
    disparity bends there by at most `max_bend_px` (|d₋ + d₊ − 2 d₀|): no normal spans a depth edge,
    and a ground plane seen at a grazing angle keeps its normals.

    Returns: (normals (H, W, 3) float32, known (H, W) bool); unknown normals are 0.
    """
    disparity = np.asarray(disparity, np.float32)
    height, width = disparity.shape
    known = np.isfinite(disparity) & (disparity > 0)
    disp = np.where(known, disparity, np.nan)
    z = np.where(known, fu * baseline / np.where(known, disparity, 1.0), np.nan).astype(np.float32)
    v, u = np.mgrid[:height, :width].astype(np.float32)
    points = np.stack([(u - cu) / fu * z, (v - cv) / fv * z, z], axis=-1)

    def difference(axis: int):
        d = np.zeros_like(points)
        ok = np.zeros((height, width), bool)
        if axis == 0:
            a, b = points[2 * step:], points[:-2 * step]
            da, db, dc = disp[2 * step:], disp[:-2 * step], disp[step:height - step]
            inner = (slice(step, height - step), slice(None))
        else:
            a, b = points[:, 2 * step:], points[:, :-2 * step]
            da, db, dc = disp[:, 2 * step:], disp[:, :-2 * step], disp[:, step:width - step]
            inner = (slice(None), slice(step, width - step))
        with np.errstate(invalid="ignore"):
            good = np.abs(da + db - 2.0 * dc) <= max_bend_px  # False where any of the three is unknown
        d[inner] = np.where(good[..., None], a - b, 0.0)
        ok[inner] = good
        return d, ok

    dv, ok_v = difference(0)
    du, ok_u = difference(1)
    cross = np.cross(dv, du) * (ok_u & ok_v)[..., None]  # (dP/dv) × (dP/du) faces the camera
    summed = cv2.boxFilter(cross.astype(np.float32), -1, (smooth, smooth), normalize=False,
                           borderType=cv2.BORDER_CONSTANT)
    norm = np.linalg.norm(summed, axis=-1)
    has = (ok_u & ok_v) & (norm > 0)
    normal = np.where(has[..., None], summed / np.where(has, norm, 1.0)[..., None], 0.0)
    # Orient towards the camera: n · p < 0 for the pixel's own point.
    flip = (normal * np.nan_to_num(points)).sum(-1) > 0
    normal = np.where(flip[..., None], -normal, normal)
    return normal.astype(np.float32), has


def rotation_matrix(rotation_vector) -> np.ndarray:
    """(3, 3) rotation of an axis-angle vector (radians), Rodrigues' formula."""
    w = np.asarray(rotation_vector, np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def rotate_view(image: np.ndarray, disparity: np.ndarray, R: np.ndarray, fu: float, fv: float, cu: float,
                cv: float, baseline: float) -> tuple[np.ndarray, np.ndarray]:
    """The frame as the stereo rig would record it rotated by R about its left camera centre.

    A pure rotation moves no point relative to the camera centre, so the new view is the homography
    H = K R K⁻¹ of the old one and the pose of the new camera is T_new,old = (R, 0) exactly: a point
    p of the old camera frame is R p in the new one. Each new pixel x samples the old image at H⁻¹ x
    (bilinear); its disparity is fu · b / z' with z' the depth of R p, p back-projected from the old
    disparity sampled there (bilinear where all four pixels are known, NaN otherwise). Pixels whose
    source lies outside the old image are black with NaN disparity.

    Args:
      image: (H, W, 3) uint8; disparity: (H, W) float pixels, NaN or <= 0 unknown.
      R: (3, 3) rotation; fu, fv, cu, cv, baseline: the rig's intrinsics.
    Returns: (image (H, W, 3) uint8, disparity (H, W) float32, NaN unknown).
    """
    image = np.asarray(image)
    disparity = np.asarray(disparity, np.float32)
    if image.ndim != 3 or image.shape[:2] != disparity.shape:
        raise ValueError(f"rotate_view: image {image.shape} and disparity {disparity.shape} do not match")
    height, width = disparity.shape
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    H_inv = K @ np.asarray(R, np.float64).T @ np.linalg.inv(K)  # new pixel -> old pixel
    v, u = np.mgrid[:height, :width].astype(np.float64)
    x = np.stack([u, v, np.ones_like(u)], axis=-1) @ H_inv.T
    map_u = (x[..., 0] / x[..., 2]).astype(np.float32)
    map_v = (x[..., 1] / x[..., 2]).astype(np.float32)
    warped = cv2.remap(image, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    known = np.isfinite(disparity) & (disparity > 0)
    # Bilinear disparity only where all four neighbours are known (no mixing across a depth edge or
    # into the unknown): sample the disparity with unknown set to 0 and the known mask, keep mask == 1.
    d = cv2.remap(np.where(known, disparity, 0.0).astype(np.float32), map_u, map_v, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    k = cv2.remap(known.astype(np.float32), map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0)
    inside = (map_u >= 0) & (map_u <= width - 1) & (map_v >= 0) & (map_v <= height - 1)
    warped[~inside] = 0  # not the half-blended border that bilinear sampling leaves
    ok = inside & (k > 1.0 - 1e-4) & (d > 0)
    # Old-frame point of each new pixel: depth z = fu b / d along the old ray through H⁻¹ x.
    z = np.where(ok, fu * baseline / np.where(ok, d, 1.0), 1.0)
    p = np.stack([(map_u - cu) / fu * z, (map_v - cv) / fv * z, z], axis=-1)
    z_new = p @ np.asarray(R, np.float64)[2]
    ok &= z_new > 1e-3
    new_disparity = np.where(ok, fu * baseline / np.where(ok, z_new, 1.0), np.nan).astype(np.float32)
    return warped, new_disparity
