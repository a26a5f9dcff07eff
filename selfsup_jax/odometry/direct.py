"""Direct (photometric) refinement of a frame-to-frame stereo pose.

Sparse features see a dark, noisy image through a few hundred keypoints; the pose they give at night
is off by a degree or more, mostly a yaw traded against lateral translation, since only the lit road
close to the car has texture. Direct alignment uses every textured pixel with a stereo depth instead:
source pixels are back-projected with their disparity, moved by the pose, projected into the target
image, and the pose minimises the Huber norm of the intensity differences (Gauss–Newton, coarse to
fine on an image pyramid). Each pixel is warped by its own depth, so the strong perspective stretch of
the near road is modelled exactly, which patch trackers with a translation-only window cannot do, and
the noise of thousands of pixels averages out.

A last full-resolution stage also estimates each pixel's disparity from its appearance in the source
right image and in both target images (a two-frame photometric bundle adjustment, the disparities
eliminated per pixel by a Schur complement). With the stereo disparities held fixed, their noise and
bias shrink the estimated translation (errors in the variables).

Where the images are too noisy for that (at night), the stereo disparities stay noisy, and as
regressors of the pose fit they still shrink the translation. A last step therefore fits, with the
pose fixed, each pixel's disparity from the target left image alone (the "motion disparity", over a
small patch; the temporal baseline is several times the stereo one) and divides the translation by
the robust slope of the stereo disparities against these (`stereo_scale`), a fit in which the stereo
noise sits in the response and biases nothing.

At night dense stereo matches little more than the headlit road close to the car, and pixels from
one small patch of the image leave a roll or yaw of the camera hard to tell from a sideways
translation. In frames where few pixels have a stereo disparity, textured pixels without one (the
skyline against the night sky, lamp posts, the edges of the lit area) get their own by block matching
and Lucas–Kanade (`fill_pixels`) and are aligned with the others.

Intensities are those of illumination-normalised images (`stereo_vo.normalise_illumination`): with raw
night images the headlight pattern, which moves with the camera, pulls the estimate to zero motion.
An affine brightness change of each image is estimated with the pose.

The refinement starts from a pose close to the truth (a sparse estimate, or the previous motion) and
only improves it locally: callers keep the start when the photometric cost does not fall.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.features.sampling import bilinear_sample
from selfsup_jax.geometry import se3
from selfsup_jax.geometry.stereo import StereoCamera, stereo_to_points


@dataclasses.dataclass(frozen=True)
class DirectParams:
    """Parameters of `align_direct`.

    Attributes:
      max_pixels: source pixels used (those with the largest intensity gradient; fewer if fewer
        have a valid disparity and enough gradient).
      min_gradient: smallest intensity gradient magnitude (grey levels per pixel) of a used pixel.
      levels: pyramid levels (1 = full resolution only); each halves the image.
      iterations: Gauss–Newton steps per level.
      huber: Huber threshold of the intensity residual (grey levels).
      blur: Gaussian σ (pixels) applied to both images first, against sensor noise.
      border: pixels this close to the image border are not used as sources.
      min_depth, max_depth: depth range (metres) of used pixels.
      max_disparity_step, edge_radius: pixels whose valid disparities in their (2r + 1)² neighbourhood
        span more than this many pixels are depth edges and not used (0 = keep them); flat ground
        changes by baseline ÷ camera height per row, 0.16 px on the default rig.
      refine_depth: estimate each pixel's disparity with the pose, from its appearance in the source
        right and both target images (otherwise only the target left image is used and the stereo
        disparities are fixed; their noise then shrinks the estimated translation).
      disparity_prior_weight: weight (grey levels² per pixel² of disparity change) of the prior that
        holds each refined disparity to its stereo-matched value.
      rescale: correct the translation's length last, from a regression of the stereo disparities on
        the disparities that the temporal image motion alone implies (`_motion_disparity`, `stereo_scale`).
      rescale_radius: the motion disparity of a pixel is fitted over its (2r + 1)² neighbourhood.
      rescale_every: the motion disparities are fitted for every this-many-th aligned pixel only (the
        pixels are in raster order, so the subset covers the image as the whole set does).
      rescale_iterations: Gauss–Newton steps of each pixel's motion disparity.
      rescale_min_information: pixels whose motion disparity has less Gauss–Newton information
        (grey levels² per pixel² of disparity) than this are not used for the scale.
      rescale_min_pixels, max_rescale: the scale is corrected only with at least this many pixels
        (counted among the fitted ones, every `rescale_every`-th) and when the correction factor lies
        within [1 / max_rescale, max_rescale].
      fill_pixels: at most this many textured pixels that the dense stereo left without a disparity
        get one of their own (`fill_pixels`) and are aligned too, after the `max_pixels` ones
        (0 = never). At night SGBM covers little more than the headlit road close to the car, whose
        pixels all lie in one small patch of the image: a roll or yaw of the camera moves that patch
        much as a sideways translation does, and the per-step rotation error adds up as a random walk
        (22:00 on the 150 m routes of seeds 1 and 2: 0.054 and 0.061 °/m). The skyline against the
        night sky, lamp posts and the edges of the lit area lie elsewhere in the image and further
        away; with them the median per-step rotation error there fell from 0.150° / 0.128° to
        0.112° / 0.115° and the rotation drift to 0.039 / 0.047 °/m (BUILD_NOTES, "Decisions").
      fill_below_coverage: pixels are filled only in frames where fewer than this share of the
        pixels has a stereo disparity (a property of the image pair, not of its time of day: 0.29–0.34
        at night, 0.6–0.85 by day and at dawn on the generator's worlds). By day the aligned pixels
        already spread over the image, and filling would only cost time.
      fill_min_gradient: smallest intensity gradient magnitude (grey levels per pixel, of the raw
        image blurred by `blur`) of a filled pixel. The raw image, not the illumination-normalised one:
        normalising amplifies the noise of the dark areas, whose "texture" has no stereo match.
      fill_window: side (pixels) of the square window of the block matching that finds each filled
        pixel's integer disparity (sum of absolute differences over 0 … fill_max_disparity).
      fill_max_disparity: largest disparity searched (pixels).
      fill_uniqueness: the best block-matching cost must be below this times the best cost at least
        2 px away from it, otherwise the pixel is not filled (repetitive or flat neighbourhoods).
      fill_lk_window: the matched disparity is then refined by Lucas–Kanade from the left into the
        right image over a window of this side (pixels); pixels whose refinement fails, leaves the row
        or moves by more than 1 px are not filled.
    """

    max_pixels: int = 3000
    min_gradient: float = 4.0
    levels: int = 2
    iterations: int = 8
    huber: float = 8.0
    blur: float = 1.0
    border: int = 2
    min_depth: float = 0.5
    max_depth: float = 400.0
    max_disparity_step: float = 1.0
    edge_radius: int = 1
    refine_depth: bool = True
    disparity_prior_weight: float = 5.0
    rescale: bool = True
    rescale_radius: int = 1
    rescale_every: int = 2
    rescale_iterations: int = 10
    rescale_min_information: float = 100.0
    rescale_min_pixels: int = 100
    max_rescale: float = 1.25
    fill_pixels: int = 1500
    fill_below_coverage: float = 0.5
    fill_min_gradient: float = 2.0
    fill_window: int = 9
    fill_max_disparity: int = 16
    fill_uniqueness: float = 0.9
    fill_lk_window: int = 11

    def __post_init__(self):
        if self.rescale_every < 1:
            raise ValueError(f"rescale_every must be at least 1, got {self.rescale_every}")
        if self.fill_pixels < 0:
            raise ValueError(f"fill_pixels must be non-negative, got {self.fill_pixels}")
        if not 0.0 <= self.fill_below_coverage <= 1.0:
            raise ValueError(f"fill_below_coverage must be in [0, 1], got {self.fill_below_coverage}")
        if self.fill_min_gradient < 0:
            raise ValueError(f"fill_min_gradient must be non-negative, got {self.fill_min_gradient}")
        if self.fill_window < 1 or self.fill_window % 2 == 0:
            raise ValueError(f"fill_window must be a positive odd number, got {self.fill_window}")
        if self.fill_lk_window < 3:
            raise ValueError(f"fill_lk_window must be at least 3, got {self.fill_lk_window}")
        if self.fill_max_disparity < 2:
            raise ValueError(f"fill_max_disparity must be at least 2, got {self.fill_max_disparity}")
        if not 0.0 < self.fill_uniqueness <= 1.0:
            raise ValueError(f"fill_uniqueness must be in (0, 1], got {self.fill_uniqueness}")


@dataclasses.dataclass(frozen=True)
class DirectResult:
    """Outcome of `align_direct`.

    T_ts: (4, 4) refined source → target pose; cost_start / cost_end: mean Huber cost per pixel of
    the pixels that project inside the target at both poses, at full resolution; num_pixels: those
    pixels; disparity: (N,) refined disparities of the N source pixels given (their input values
    without depth refinement); scale_correction: the factor the translation was divided by
    (`stereo_scale`; 1 when not rescaled); improved: cost_end < cost_start.

    Rescaling leaves cost_end as it is: the warp of a pixel depends on its disparity and the
    translation only through their product, so (T with t ÷ s, disparities × s) moves every pixel as
    (T, disparities) does.
    """

    T_ts: np.ndarray
    cost_start: float
    cost_end: float
    num_pixels: int
    disparity: np.ndarray | None = None
    scale_correction: float = 1.0

    @property
    def improved(self) -> bool:
        return bool(np.isfinite(self.cost_end) and self.cost_end < self.cost_start)


def pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """[full, half, quarter, …] float32 images (Gaussian pyramid, `levels` entries)."""
    out = [np.asarray(image, np.float32)]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def _blurred(image: np.ndarray, sigma: float) -> np.ndarray:
    image = np.asarray(image, np.float32)
    return cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0 else image


def select_pixels(image: np.ndarray, disparity: np.ndarray, camera: StereoCamera,
                  params: DirectParams = DirectParams()) -> np.ndarray:
    """(N, 3) float32 (u, v, d) of the source pixels to align: valid depth, largest gradient.

    Args:
      image: (H, W) source intensities (blurred by params.blur here, as in `align_direct`).
      disparity: (H, W) disparity with NaN where invalid.
      camera: stereo intrinsics.
      params: direct alignment parameters.
    Returns:
      (N, 3) with N ≤ params.max_pixels, integer (u, v) pixel positions.
    """
    gy, gx = np.gradient(_blurred(image, params.blur))
    magnitude = np.hypot(gx, gy)
    disparity = np.asarray(disparity, np.float32)
    fu, baseline = float(camera.fu), float(camera.baseline)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = fu * baseline / disparity
    ok = np.isfinite(depth) & (disparity > 0) & (depth >= params.min_depth) & (depth <= params.max_depth)
    ok &= magnitude >= params.min_gradient
    if params.max_disparity_step > 0:
        # Depth edges: stereo matching fattens the nearer surface there, and a pixel whose neighbours
        # disagree is as likely to belong to either side. Invalid neighbours are ignored.
        size = 2 * params.edge_radius + 1
        kernel = np.ones((size, size), np.uint8)
        finite = np.isfinite(disparity)
        highest = cv2.dilate(np.where(finite, disparity, np.float32(-1e6)).astype(np.float32), kernel)
        lowest = cv2.erode(np.where(finite, disparity, np.float32(1e6)).astype(np.float32), kernel)
        ok &= highest - lowest <= params.max_disparity_step
    b = params.border
    ok[:b], ok[-b:], ok[:, :b], ok[:, -b:] = False, False, False, False
    rows, cols = np.nonzero(ok)
    if len(rows) > params.max_pixels:
        keep = np.sort(np.argpartition(-magnitude[rows, cols], params.max_pixels - 1)[:params.max_pixels])
        rows, cols = rows[keep], cols[keep]
    return np.stack([cols, rows, disparity[rows, cols]], axis=1).astype(np.float32)


def fill_pixels(grey_left: np.ndarray, grey_right: np.ndarray, disparity: np.ndarray, camera: StereoCamera,
                params: DirectParams = DirectParams()) -> np.ndarray:
    """(M, 3) float32 (u, v, d) of textured pixels without a dense stereo disparity, with one of their own.

    Only in frames where the dense disparity covers less than `params.fill_below_coverage` of the
    image (M = 0 otherwise, and when `params.fill_pixels` is 0). Candidates are pixels without a
    valid disparity whose gradient in the blurred raw left image is at least `fill_min_gradient`;
    each gets the integer disparity of least sum of absolute differences over a `fill_window` square
    (0 … `fill_max_disparity`) if that minimum is unique (`fill_uniqueness`) and the right pixel's best
    match in the left image lies within 1 px of it (left–right check), then a sub-pixel one by
    Lucas–Kanade into the right image started there, kept when it converges on the same row within
    1 px of the match and gives a depth within [min_depth, max_depth]. At most `fill_pixels` of them,
    those of largest gradient, in raster order (as `select_pixels`).

    Args:
      grey_left, grey_right: (H, W) uint8 rectified images.
      disparity: (H, W) dense disparity with NaN where invalid.
      camera: stereo intrinsics.
      params: direct alignment parameters.
    """
    empty = np.zeros((0, 3), np.float32)
    finite = np.isfinite(np.asarray(disparity, np.float32))
    if params.fill_pixels == 0 or finite.mean() >= params.fill_below_coverage:
        return empty
    left, right = (np.asarray(x, np.float32) for x in (grey_left, grey_right))
    gy, gx = np.gradient(_blurred(left, params.blur))
    magnitude = np.hypot(gx, gy)
    height, width = left.shape
    top = params.fill_max_disparity
    ok = ~finite & (magnitude >= params.fill_min_gradient)
    # Room for the block window and, on the left, for the whole disparity range.
    margin = max(params.border, params.fill_lk_window // 2 + 1, params.fill_window // 2 + 1)
    ok[:margin], ok[-margin:], ok[:, :margin + top], ok[:, -margin:] = False, False, False, False
    rows, cols = np.nonzero(ok)
    if len(rows) == 0:
        return empty
    # Block matching: cost[d] = window sum of |L(u, v) − R(u − d, v)|.
    volume = np.empty((top + 1, height, width), np.float32)
    window = (params.fill_window, params.fill_window)
    for d in range(top + 1):
        shifted = np.empty_like(right)
        shifted[:, d:] = right[:, :width - d]
        shifted[:, :d] = right[:, :1]
        volume[d] = cv2.boxFilter(np.abs(left - shifted), -1, window, normalize=False)
    costs = volume[:, rows, cols]
    steps = np.arange(top + 1)[:, None]
    best = np.argmin(costs, axis=0)
    index = np.arange(len(rows))
    lowest = costs[best, index]
    second = np.where(np.abs(steps - best[None, :]) >= 2, costs, np.inf).min(axis=0)
    # Left–right check: the right pixel's own best match in the left image (the same window sums,
    # volume[d, v, u_r + d]) must lie within 1 px of it.
    seen_from_right = np.minimum(cols - best + steps, width - 1)
    best_right = np.argmin(volume[steps, rows[None, :], seen_from_right], axis=0)
    keep = (lowest < params.fill_uniqueness * second) & (best < top) & (np.abs(best_right - best) <= 1)
    # Sub-pixel start from a parabola through the neighbouring costs (the integer one at d = 0).
    below = costs[np.maximum(best - 1, 0), index]
    above = costs[np.minimum(best + 1, top), index]
    curvature = below - 2 * lowest + above
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where((best > 0) & (curvature > 0), 0.5 * (below - above) / curvature, 0.0)
    start_d = best + np.clip(offset, -0.5, 0.5)
    rows, cols, start_d, magnitude_kept = rows[keep], cols[keep], start_d[keep], magnitude[rows[keep], cols[keep]]
    if len(rows) == 0:
        return empty
    start = np.stack([cols, rows], axis=1).astype(np.float32).reshape(-1, 1, 2)
    guess = start.copy()
    guess[:, 0, 0] -= start_d
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        np.ascontiguousarray(grey_left), np.ascontiguousarray(grey_right), start, guess,
        winSize=(params.fill_lk_window, params.fill_lk_window), maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    tracked = tracked.reshape(-1, 2)
    d = cols - tracked[:, 0]
    fb = float(camera.fu) * float(camera.baseline)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = fb / d
    good = ((status.reshape(-1) == 1) & np.isfinite(d) & (np.abs(tracked[:, 1] - rows) <= 0.5)
            & (np.abs(d - start_d) <= 1.0) & (d > 0) & (depth >= params.min_depth) & (depth <= params.max_depth))
    rows, cols, d, magnitude_kept = rows[good], cols[good], d[good], magnitude_kept[good]
    if len(rows) > params.fill_pixels:
        chosen = np.sort(np.argpartition(-magnitude_kept, params.fill_pixels - 1)[:params.fill_pixels])
        rows, cols, d = rows[chosen], cols[chosen], d[chosen]
    return np.stack([cols, rows, d], axis=1).astype(np.float32)


def _level_coordinates(uv: jax.Array, scale: float) -> jax.Array:
    """Full-resolution pixel coordinates → those of a pyramid level `scale` times smaller."""
    return (uv + 0.5) / scale - 0.5


def _warp(T_ts, disparity, uv, camera):
    """Source pixels (N, 2) with disparities (N,) moved into the target camera by T_ts.

    Returns the disparities as used (floored at 1e-3), the (N, 3) target-camera points q and their
    (N, 3) derivative with respect to the disparity.
    """
    fu, fv, cu, cv, b = camera.fu, camera.fv, camera.cu, camera.cv, camera.baseline
    d = jnp.maximum(disparity, 1e-3)
    z = fu * b / d
    p = jnp.stack([(uv[:, 0] - cu) * z / fu, (uv[:, 1] - cv) * z / fv, z], axis=-1)
    C, r_t = T_ts[:3, :3], T_ts[:3, 3]
    return d, se3.rotate_points(C, p) + r_t, se3.rotate_points(C, -p / d[:, None])


def _project_left(q, camera):
    """(N, 2) positions of target-camera points q in the target left image, (N, 2, 3) d position / d q,
    (N,) bool in front of the camera, and (N,) 1 / depth (1 behind it)."""
    fu, fv, cu, cv = camera.fu, camera.fv, camera.cu, camera.cv
    x, y, zq = q[:, 0], q[:, 1], q[:, 2]
    front = zq > 1e-2
    inv_z = 1.0 / jnp.where(front, zq, 1.0)
    zeros = jnp.zeros_like(x)
    left = jnp.stack([fu * x * inv_z + cu, fv * y * inv_z + cv], axis=-1)
    dl_dq = jnp.stack([jnp.stack([fu * inv_z, zeros, -fu * x * inv_z ** 2], axis=-1),
                       jnp.stack([zeros, fv * inv_z, -fv * y * inv_z ** 2], axis=-1)], axis=1)
    return left, dl_dq, front, inv_z


def _image_stack(images: jax.Array) -> jax.Array:
    """(..., h, w) images → (..., h, w, 3) of [intensity, d/du, d/dv] (central differences inside,
    one-sided at the border: `np.gradient`'s rule), so that one bilinear gather samples all three."""
    gv, gu = jnp.gradient(images, axis=(-2, -1))
    return jnp.stack([images, gu, gv], axis=-1)


# The images a source pixel is compared with, in this order (`_stereo_photometric`).
SOURCE_RIGHT, TARGET_LEFT, TARGET_RIGHT = 0, 1, 2
ALL_IMAGES = (SOURCE_RIGHT, TARGET_LEFT, TARGET_RIGHT)


def _stereo_photometric(T_ts, ab, disparity, uv, reference, stack, camera, scale, images=ALL_IMAGES):
    """Residuals and Jacobians of each source pixel in (some of) the three other images at one level.

    Image order: source right, target left, target right. A pixel (u, v) of the source left image
    with disparity d is seen at (u − d, v) in the source right image and, moved by T_ts, at its
    projection in the target pair. The brightness model of image k is I_k · (1 + a_k) + b_k; the pose
    is perturbed on the left, T ← exp(ξ) T.

    Args:
      T_ts: (4, 4); ab: (3, 2) brightness parameters; disparity: (N,) current source disparities.
      uv: (N, 2) source pixels (full resolution); reference: (N,) their source-left intensities.
      stack: (K, h, w, 3) level images with their d/du, d/dv (`_image_stack`), one per entry of
        `images`.
      camera: full-resolution intrinsics; scale: the level's downsampling factor.
      images: which of the three images (static; a sorted tuple of their indices) to compare with.
        The pose-only stages use the target left image alone: the others' residuals do not depend on
        the pose, so they would only add zero rows.
    Returns:
      r: (N, K) residuals; J_g: (N, K, 6 + 2K) w.r.t. (ξ, the brightness parameters of the K images,
      ab[images].ravel()); J_d: (N, K) w.r.t. disparity; inside: (N, K) bool.
    """
    fu, b = camera.fu, camera.baseline
    d, q, dq_dd = _warp(T_ts, disparity, uv, camera)
    left, dl_dq, front, inv_z = _project_left(q, camera)
    x = q[:, 0]
    zeros = jnp.zeros_like(x)
    # The target right image sees q shifted by the baseline along x.
    right = left - jnp.stack([fu * b * inv_z, zeros], axis=-1)
    dr_dq = dl_dq.at[:, 0, 2].set(-fu * (x - b) * inv_z ** 2)
    src_right = uv - jnp.stack([d, zeros], axis=-1)
    positions = jnp.stack([(src_right, left, right)[k] for k in images], axis=1)  # (N, K, 2)
    level_uv = _level_coordinates(positions, scale)
    height, width = stack.shape[1:3]
    inside = ((level_uv[..., 0] >= 1) & (level_uv[..., 0] <= width - 2) & (level_uv[..., 1] >= 1)
              & (level_uv[..., 1] <= height - 2))
    seen = {SOURCE_RIGHT: jnp.ones_like(front), TARGET_LEFT: front, TARGET_RIGHT: front}
    inside = inside & jnp.stack([seen[k] for k in images], axis=1)
    sampled = jax.vmap(bilinear_sample, in_axes=(0, 1), out_axes=1)(stack, level_uv)  # (N, K, 3)
    intensity, g = sampled[..., 0], sampled[..., 1:] / scale  # (N, K), (N, K, 2)
    gain = 1.0 + ab[jnp.asarray(images), 0]
    r = intensity * gain + ab[jnp.asarray(images), 1] - reference[:, None]
    def pose_jacobian(gq):  # d r / d ξ = gq · [I | −q^]
        return jnp.concatenate([gq, jnp.cross(q, gq)], axis=-1)
    J_pose, J_d = [], []
    for i, k in enumerate(images):
        if k == SOURCE_RIGHT:  # does not depend on the pose
            J_pose.append(jnp.zeros((len(x), 6), x.dtype))
            J_d.append(-g[:, i, 0] * gain[i])
        else:
            dp_dq = dl_dq if k == TARGET_LEFT else dr_dq  # (N, 2, 3); products written out, not a batched dot
            gq = (g[:, i, :1] * dp_dq[:, 0] + g[:, i, 1:] * dp_dq[:, 1]) * gain[i]  # d r / d q
            J_pose.append(pose_jacobian(gq))
            J_d.append(jnp.sum(gq * dq_dd, -1))
    # Image k's residual depends on its own (a_k, b_k) only: columns 2k, 2k + 1 hold (I_k, 1).
    count = len(images)
    own = jnp.stack([intensity, jnp.ones_like(intensity)], axis=-1)  # (N, K, 2)
    J_ab = (jnp.eye(count, dtype=x.dtype)[None, :, :, None] * own[:, :, None, :]).reshape(len(x), count, 2 * count)
    J_g = jnp.concatenate([jnp.stack(J_pose, axis=1), J_ab], axis=-1)
    return r, J_g, jnp.stack(J_d, axis=1), inside


def _huber_cost(r, delta):
    a = jnp.abs(r)
    return jnp.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


@functools.partial(jax.jit, static_argnames=("iterations", "refine_depth"))
def _align_level(T_ts, ab, disparity, disparity_prior, valid, uv, reference, stack, camera, scale,
                 huber, prior_weight, iterations: int, refine_depth: bool):
    """Gauss–Newton steps of one level on pose, brightness and (optionally) per-pixel disparity.

    With depth refinement the disparities are eliminated per pixel (Schur complement) so each step
    solves a 12 × 12 system. The disparities keep a prior towards their stereo-matched values, which
    holds them where the image has no texture along the epipolar line.
    """
    # Without depth refinement only the target left image is used (plain direct alignment).
    images = ALL_IMAGES if refine_depth else (TARGET_LEFT,)
    stack = stack[jnp.asarray(images)]
    unknowns = 6 + 2 * len(images)

    def step(_, state):
        T, ab, disp = state
        r, J_g, J_d, inside = _stereo_photometric(T, ab, disp, uv, reference, stack, camera, scale, images)
        use = valid[:, None] & inside
        w = jnp.where(use, jnp.minimum(1.0, huber / jnp.maximum(jnp.abs(r), 1e-6)), 0.0)
        H_gg = jnp.einsum("nk,nki,nkj->ij", w, J_g, J_g)
        b_g = jnp.einsum("nk,nki,nk->i", w, J_g, r)
        if refine_depth:
            H_dd = jnp.einsum("nk,nk->n", w, J_d * J_d) + prior_weight
            b_d = jnp.einsum("nk,nk->n", w, J_d * r) + prior_weight * (disp - disparity_prior)
            H_gd = jnp.sum((w * J_d)[..., None] * J_g, axis=1)
            H_gg = H_gg - jnp.einsum("ni,nj,n->ij", H_gd, H_gd, 1.0 / H_dd)
            b_g = b_g - jnp.einsum("ni,n->i", H_gd, b_d / H_dd)
        A = H_gg + 1e-4 * jnp.diag(jnp.diag(H_gg)) + 1e-6 * jnp.eye(unknowns, dtype=H_gg.dtype)
        delta = -jnp.linalg.solve(A, b_g)
        ok = jnp.all(jnp.isfinite(delta)) & (jnp.sum(use[:, images.index(TARGET_LEFT)]) >= 8)
        delta = jnp.where(ok, delta, 0.0)
        if refine_depth:
            step_d = -(b_d + H_gd @ delta) / H_dd
            disp = jnp.where(valid & ok, jnp.maximum(disp + jnp.clip(step_d, -1.0, 1.0), 0.05), disp)
        return se3.exp(delta[:6]) @ T, ab.at[jnp.asarray(images)].add(delta[6:].reshape(-1, 2)), disp

    return jax.lax.fori_loop(0, iterations, step, (T_ts, ab, disparity))


def _pattern(radius: int) -> np.ndarray:
    """(P, 2) float32 offsets of the (2 radius + 1)² neighbourhood of a pixel."""
    steps = np.arange(-radius, radius + 1, dtype=np.float32)
    return np.stack(np.meshgrid(steps, steps), axis=-1).reshape(-1, 2)


@functools.partial(jax.jit, static_argnames=("group", "iterations"))
def _motion_disparity(T_ts, ab, disparity, valid, uv, reference, stack, camera, huber, group: int,
                      iterations: int):
    """Each source pixel's disparity from the target left image alone, the pose held fixed.

    Each of the N source pixels is fitted over `group` neighbourhood pixels (uv, reference:
    (N · group,) rows, pixel-major) that share its disparity; Gauss–Newton steps are clipped to 1 px.
    stack: (H, W, 3) the full-resolution target left image and its d/du, d/dv; ab: the fitted
    brightness parameters (row 1 is the target left image's). Returns the (N,) disparities and their
    (N,) Gauss–Newton information Σ w J² (grey levels² per pixel²: the inverse variance per unit
    intensity noise variance).

    With the pose fixed, a pixel with disparity d lands at q = a / d + t in the target camera, where
    a = fu b C ray(u, v) does not change between steps; the steps are written out per component on
    that form (the general `_warp` and `_project_left` with their (·, 2, 3) Jacobians cost 2–3× more
    here, on N · group = 13,500 samples per step with the default parameters).
    """
    n = disparity.shape[0]
    height, width = stack.shape[:2]
    gain = 1.0 + ab[1, 0]
    fu, fv, cu, cv, b = camera.fu, camera.fv, camera.cu, camera.cv, camera.baseline
    C, t = T_ts[:3, :3], T_ts[:3, 3]
    ray = jnp.stack([(uv[:, 0] - cu) / fu, (uv[:, 1] - cv) / fv, jnp.ones_like(uv[:, 0])], axis=-1)
    a = se3.rotate_points(C, (fu * b) * ray).reshape(n, group, 3)
    reference = reference.reshape(n, group)

    def normal_equations(d):
        inv_d = 1.0 / jnp.maximum(d, 1e-3)[:, None]  # (N, 1), shared by the group
        qx, qy, qz = (a[..., i] * inv_d + t[i] for i in range(3))
        front = qz > 1e-2
        inv_z = 1.0 / jnp.where(front, qz, 1.0)
        u, v = fu * qx * inv_z + cu, fv * qy * inv_z + cv
        inside = front & (u >= 1) & (u <= width - 2) & (v >= 1) & (v <= height - 2)
        sampled = bilinear_sample(stack, jnp.stack([u, v], axis=-1).reshape(-1, 2)).reshape(n, group, 3)
        r = sampled[..., 0] * gain + ab[1, 1] - reference
        # dq/dd = −a / d², through the projection's d(u, v)/dq.
        dq_dd = -inv_d * inv_d
        du_dd = fu * inv_z * (a[..., 0] - qx * inv_z * a[..., 2]) * dq_dd
        dv_dd = fv * inv_z * (a[..., 1] - qy * inv_z * a[..., 2]) * dq_dd
        J_d = gain * (sampled[..., 1] * du_dd + sampled[..., 2] * dv_dd)
        use = inside & valid[:, None]
        w = jnp.where(use, jnp.minimum(1.0, huber / jnp.maximum(jnp.abs(r), 1e-6)), 0.0)
        return jnp.sum(w * J_d * J_d, axis=1), jnp.sum(w * J_d * r, axis=1)

    def step(_, d):
        H, b_d = normal_equations(d)
        moved = jnp.maximum(d - jnp.clip(b_d / jnp.maximum(H, 1e-6), -1.0, 1.0), 0.05)
        return jnp.where(valid & (H > 1e-6), moved, d)

    d = jax.lax.fori_loop(0, iterations, step, disparity)
    return d, normal_equations(d)[0]


def stereo_scale(stereo: np.ndarray, motion: np.ndarray, iterations: int = 10) -> float:
    """Slope c of stereo disparities against motion disparities (robust fit through the origin).

    With the translation estimated short by a factor c, the disparities that the image motion implies
    are the true ones ÷ c (the warp depends on disparity × translation only), so stereo ≈ c · motion.
    Noise in the stereo disparities sits in the response of this fit and does not bias its slope,
    while, as regressors of the pose fit, it shrinks the translation. Noise in the motion disparities
    biases c low (the translation is then over-corrected); they come from a patch and the temporal
    baseline, which is several times the stereo one. Iteratively reweighted least squares with a
    Huber weight at 1.5 robust standard deviations, started at the median ratio.

    Args:
      stereo, motion: (M,) positive disparities of the same pixels.
    Returns:
      c (NaN when M = 0).
    """
    stereo, motion = np.asarray(stereo, np.float64), np.asarray(motion, np.float64)
    if len(stereo) == 0:
        return float("nan")
    slope = float(np.median(stereo / motion))
    for _ in range(iterations):
        residual = stereo - slope * motion
        sigma = 1.4826 * np.median(np.abs(residual)) + 1e-12
        w = np.minimum(1.0, 1.5 * sigma / np.maximum(np.abs(residual), 1e-12))
        slope = float(np.sum(w * motion * stereo) / np.sum(w * motion * motion))
    return slope


def _cost(T_ts, ab, disparity, valid, uv, reference, stack, camera):
    """(N,) residuals of each pixel in the target left image at full resolution, and (N,) use mask."""
    r, _, _, inside = _stereo_photometric(T_ts, ab, disparity, uv, reference, stack[TARGET_LEFT:TARGET_LEFT + 1],
                                          camera, 1.0, (TARGET_LEFT,))
    return r[:, 0], valid & inside[:, 0]


@functools.partial(jax.jit, static_argnames=("params",))
def _align_all(T_init, uvd, count, src_levels, other_levels, camera, params: DirectParams):
    """Every device step of `align_direct` in one compiled program (no host round trip between them).

    Args:
      T_init: (4, 4) start; uvd: (params.max_pixels, 3) or, with filled pixels, (params.max_pixels +
        params.fill_pixels, 3) source pixels, the first `count` real.
      src_levels: the source left pyramid, a tuple of (h, w) per level; other_levels: a tuple of
        (3, h, w) per level (source right, target left, target right).
    Returns:
      T (refined, before the scale correction), the refined disparities, the motion disparities and
      their information (for the scale: of every params.rescale_every-th pixel, ⌈len(uvd) /
      rescale_every⌉ of them; zeros of all pixels without params.rescale), valid, and the Huber costs
      and use masks of the start and the end pose at full resolution.
    """
    _, valid = stereo_to_points(uvd, camera, params.min_depth, params.max_depth)
    valid = valid & (jnp.arange(uvd.shape[0]) < count)
    uv, prior = uvd[:, :2], uvd[:, 2]
    huber, prior_weight = jnp.float32(params.huber), jnp.float32(params.disparity_prior_weight)
    references = [bilinear_sample(src_levels[level], _level_coordinates(uv, float(2 ** level)))
                  for level in range(params.levels)]
    stacks = [_image_stack(images) for images in other_levels]
    T, ab, disparity = T_init, jnp.zeros((3, 2), jnp.float32), prior
    # Coarse to fine on the pose alone, then (optionally) pose and disparities at full resolution:
    # freeing the disparities far from the solution lets them absorb misalignment.
    schedule = [(level, False) for level in reversed(range(params.levels))]
    if params.refine_depth:
        schedule.append((0, True))
    for level, refine_depth in schedule:
        T, ab, disparity = _align_level(T, ab, disparity, prior, valid, uv, references[level], stacks[level],
                                        camera, jnp.float32(2 ** level), huber, prior_weight, params.iterations,
                                        refine_depth)
    if params.rescale:
        every = params.rescale_every
        offsets = jnp.asarray(_pattern(params.rescale_radius))
        patch_uv = (uv[::every, None, :] + offsets[None]).reshape(-1, 2)
        patch_reference = bilinear_sample(src_levels[0], patch_uv)
        motion, information = _motion_disparity(T, ab, prior[::every], valid[::every], patch_uv, patch_reference,
                                                stacks[0][TARGET_LEFT], camera, huber, len(offsets),
                                                params.rescale_iterations)
    else:
        motion = information = jnp.zeros_like(prior)
    # Both poses are scored in the target left image with the fitted brightness change, the start with
    # the stereo-matched disparities, the end with the refined ones.
    r_start, use_start = _cost(T_init, ab, prior, valid, uv, references[0], stacks[0], camera)
    r_end, use_end = _cost(T, ab, disparity, valid, uv, references[0], stacks[0], camera)
    return (T, disparity, motion, information, valid, _huber_cost(r_start, huber), use_start,
            _huber_cost(r_end, huber), use_end)


def align_direct(T_init: np.ndarray, source: tuple[np.ndarray, np.ndarray], target: tuple[np.ndarray, np.ndarray],
                 uvd_src: np.ndarray, camera: StereoCamera, params: DirectParams = DirectParams()) -> DirectResult:
    """Refines a source → target pose by direct photometric alignment (module docstring).

    Args:
      T_init: (4, 4) starting T_ts (e.g. from sparse matches, or the previous motion).
      source, target: (left, right) (H, W) uint8 or float rectified images of each frame, e.g.
        illumination-normalised (the right images are used only with params.refine_depth).
      uvd_src: (N, 3) source pixels and their disparities (`select_pixels`, possibly refined, then
        any `fill_pixels`); at most params.max_pixels + params.fill_pixels rows are used.
      camera: stereo intrinsics of the rectified pair.
      params: alignment parameters.
    Returns:
      `DirectResult`; its T_ts equals T_init when fewer than 16 pixels qualify.
    """
    T_init = np.asarray(T_init, np.float64)
    uvd = np.asarray(uvd_src, np.float32)[:params.max_pixels + params.fill_pixels]
    if len(uvd) < 16:
        return DirectResult(T_init, np.inf, np.inf, len(uvd))
    src_left = _blurred(source[0], params.blur)
    others = [_blurred(x, params.blur) for x in (source[1], target[0], target[1])]
    # A fixed size keeps one compiled program per image size, and a second one for frames with filled
    # pixels (`fill_pixels`), so that the others do not pay for their rows.
    size = params.max_pixels if len(uvd) <= params.max_pixels else params.max_pixels + params.fill_pixels
    padded = np.repeat(uvd[:1], size, axis=0)
    padded[:len(uvd)] = uvd
    src_levels = tuple(pyramid(src_left, params.levels))
    other_levels = tuple(np.stack(x) for x in zip(*(pyramid(o, params.levels) for o in others)))  # (3, h, w)
    T, disparity, motion, information, valid, cost_start, use_start, cost_end, use_end = (
        np.asarray(x) for x in _align_all(np.asarray(T_init, np.float32), padded, len(uvd), src_levels,
                                          other_levels, camera, params))
    n = len(uvd)
    scale_correction = 1.0
    if params.rescale:
        rows = np.arange(0, n, params.rescale_every)  # the pixels whose motion disparity was fitted
        motion, information = motion[:len(rows)], information[:len(rows)]
        use = valid[rows] & (motion > 0.1) & (information >= params.rescale_min_information)
        if use.sum() >= params.rescale_min_pixels:
            c = stereo_scale(uvd[rows[use], 2], motion[use])
            if 1.0 / params.max_rescale <= c <= params.max_rescale:
                scale_correction = c
    both = use_start & use_end
    if both.sum() < 16 or not np.all(np.isfinite(T)):
        return DirectResult(T_init, np.inf, np.inf, int(both.sum()))
    start, end = float(cost_start[both].mean()), float(cost_end[both].mean())
    T_ts = np.asarray(T, np.float64)
    T_ts[:3, 3] /= scale_correction
    return DirectResult(T_ts, start, end, int(both.sum()), disparity[:n], scale_correction)
