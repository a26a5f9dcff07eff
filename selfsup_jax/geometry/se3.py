"""SE(3) helpers on 4×4 homogeneous matrices (transform names: docs/CONVENTIONS.md §1).

`T_ab` (..., 4, 4) maps frame-b points into frame a: `p_a = C_ab p_b + r_ab`; `T_ac = T_ab @ T_bc`.
Tangent vectors are 6-vectors `xi = (rho, phi)`: translation part `rho` first, rotation vector `phi`
(axis × angle, radians) last, with `exp(xi) = [[exp(phi^), J(phi) rho], [0, 1]]` (Barfoot's convention).
All functions broadcast over leading axes and are safe to differentiate at the identity and near π; the
public ones are jitted (inlined when called from traced code) so that eager calls compile once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this squared angle the trigonometric coefficients switch to Taylor series: the closed forms
# lose all float32 precision to cancellation well before θ reaches zero ((θ − sin θ) at θ = 0.01).
_SERIES_THETA2 = 1e-2
# Above this angle (cos θ < −0.7, θ ≳ 134°) log() reads the rotation axis from the symmetric part
# of C, because the skew part, proportional to sin θ, vanishes at π.
_NEAR_PI_COS = -0.7


@jax.jit
def hat(phi: jax.Array) -> jax.Array:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with `hat(a) @ b = a × b`."""
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _vee(skew: jax.Array) -> jax.Array:
    return jnp.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1)


@jax.jit
def from_rotation_translation(C: jax.Array, r: jax.Array) -> jax.Array:
    """(..., 3, 3) rotation C_ab and (..., 3) translation r_ab -> (..., 4, 4) T_ab."""
    batch = jnp.broadcast_shapes(C.shape[:-2], r.shape[:-1])
    C = jnp.broadcast_to(C, batch + (3, 3))
    r = jnp.broadcast_to(r, batch + (3,))
    top = jnp.concatenate([C, r[..., None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


@jax.jit
def inverse(T_ab: jax.Array) -> jax.Array:
    """(..., 4, 4) T_ab -> T_ba, using the rotation's transpose (no general matrix inverse)."""
    C_ba = jnp.swapaxes(T_ab[..., :3, :3], -1, -2)
    r_ba = -jnp.einsum("...ij,...j->...i", C_ba, T_ab[..., :3, 3])
    return from_rotation_translation(C_ba, r_ba)


@jax.jit
def compose(T_ab: jax.Array, T_bc: jax.Array) -> jax.Array:
    """(..., 4, 4) T_ab, (..., 4, 4) T_bc -> T_ac = T_ab @ T_bc."""
    return jnp.matmul(T_ab, T_bc)


@jax.jit
def rotate_points(C_ab: jax.Array, p_b: jax.Array) -> jax.Array:
    """Applies rotations (or any 3 × 3 matrices) C_ab (..., 3, 3) to points p_b (..., N, 3).

    Written as three broadcast products of coordinate and matrix column: XLA on CPUs runs an
    (N, 3) × (3, 3) matmul as a library call that cost 7× this fused elementwise loop on 2000 points
    and 19× on a batch of 64 poses (`experiments/benchmarks/geometry_ops.py`, one run).
    """
    C = C_ab[..., None, :, :]
    return p_b[..., 0:1] * C[..., 0] + p_b[..., 1:2] * C[..., 1] + p_b[..., 2:3] * C[..., 2]


@jax.jit
def transform_points(T_ab: jax.Array, p_b: jax.Array) -> jax.Array:
    """Applies T_ab (..., 4, 4) to points p_b (..., N, 3) (or (N, 3)); returns p_a with the broadcast shape."""
    return rotate_points(T_ab[..., :3, :3], p_b) + T_ab[..., None, :3, 3]


def _exp_coefficients(theta2: jax.Array):
    """sin θ/θ, (1 − cos θ)/θ², (θ − sin θ)/θ³ from θ², stable at θ = 0."""
    small = theta2 < _SERIES_THETA2
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(t2)
    a_big = jnp.sin(theta) / theta
    half = jnp.sin(0.5 * theta) / (0.5 * theta)
    b_big = 0.5 * half * half  # 2 sin²(θ/2) / θ², free of the cancellation in 1 − cos θ
    c_big = (theta - jnp.sin(theta)) / (t2 * theta)
    s2 = jnp.where(small, theta2, jnp.zeros_like(theta2))
    a_small = 1.0 - s2 / 6.0 * (1.0 - s2 / 20.0 * (1.0 - s2 / 42.0))
    b_small = 0.5 - s2 / 24.0 * (1.0 - s2 / 30.0 * (1.0 - s2 / 56.0))
    c_small = 1.0 / 6.0 - s2 / 120.0 * (1.0 - s2 / 42.0 * (1.0 - s2 / 72.0))
    return (
        jnp.where(small, a_small, a_big),
        jnp.where(small, b_small, b_big),
        jnp.where(small, c_small, c_big),
    )


@jax.jit
def exp(xi: jax.Array) -> jax.Array:
    """(..., 6) tangent vector (rho, phi) -> (..., 4, 4) transform."""
    rho, phi = xi[..., :3], xi[..., 3:]
    theta2 = jnp.sum(phi * phi, axis=-1)
    a, b, c = (x[..., None, None] for x in _exp_coefficients(theta2))
    Phi = hat(phi)
    Phi2 = jnp.matmul(Phi, Phi)
    eye = jnp.eye(3, dtype=xi.dtype)
    C = eye + a * Phi + b * Phi2
    J = eye + b * Phi + c * Phi2
    return from_rotation_translation(C, jnp.einsum("...ij,...j->...i", J, rho))


def _so3_log(C: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(..., 3, 3) rotation -> ((..., 3) rotation vector, (...,) θ² of it)."""
    cos_theta = 0.5 * (jnp.trace(C, axis1=-2, axis2=-1) - 1.0)
    sin_axis = 0.5 * _vee(C - jnp.swapaxes(C, -1, -2))  # sin θ · axis
    s2 = jnp.sum(sin_axis * sin_axis, axis=-1)
    small = (cos_theta > 0.0) & (s2 < _SERIES_THETA2)
    near_pi = cos_theta < _NEAR_PI_COS

    sin_theta = jnp.sqrt(jnp.where(small, jnp.ones_like(s2), jnp.maximum(s2, jnp.finfo(C.dtype).tiny)))
    theta = jnp.arctan2(sin_theta, cos_theta)
    # θ / sin θ as a series in sin²θ (θ = asin s for θ < π/2).
    s2_small = jnp.where(small, s2, jnp.zeros_like(s2))
    ratio_small = 1.0 + s2_small / 6.0 + 3.0 * s2_small * s2_small / 40.0
    ratio = jnp.where(small, ratio_small, theta / sin_theta)
    phi_generic = ratio[..., None] * sin_axis

    # Near π: (C + Cᵀ)/2 − cos θ I = (1 − cos θ) a aᵀ; take the column of the largest diagonal entry.
    one_minus_cos = jnp.where(near_pi, 1.0 - cos_theta, jnp.ones_like(cos_theta))
    sym = 0.5 * (C + jnp.swapaxes(C, -1, -2)) - cos_theta[..., None, None] * jnp.eye(3, dtype=C.dtype)
    # Away from π the branch is unused; feed it the identity so that its gradient stays finite.
    aat = jnp.where(near_pi[..., None, None], sym / one_minus_cos[..., None, None], jnp.eye(3, dtype=C.dtype))
    diag = jnp.diagonal(aat, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    column = jnp.take_along_axis(aat, k[..., None, None], axis=-1)[..., 0]
    diag_k = jnp.take_along_axis(diag, k[..., None], axis=-1)[..., 0]
    axis = column / jnp.sqrt(diag_k)[..., None]  # diag_k ≥ 1/3: the diagonal of a aᵀ sums to 1
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    sign = jnp.where(jnp.sum(axis * sin_axis, axis=-1) < 0, -1.0, 1.0).astype(C.dtype)
    phi_pi = (sign * theta)[..., None] * axis

    phi = jnp.where(near_pi[..., None], phi_pi, phi_generic)
    theta2 = jnp.where(small, s2_small * ratio_small * ratio_small, theta * theta)
    return phi, theta2


@jax.jit
def log(T: jax.Array) -> jax.Array:
    """(..., 4, 4) transform -> (..., 6) tangent vector (rho, phi), rotation angle in [0, π]."""
    phi, theta2 = _so3_log(T[..., :3, :3])
    small = theta2 < _SERIES_THETA2
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    half = 0.5 * jnp.sqrt(t2)
    # J⁻¹ = I − ½ Φ + d Φ², d = (1 − (θ/2) cot(θ/2)) / θ²; cot(θ/2) stays finite up to and at π.
    d_big = (1.0 - half * jnp.cos(half) / jnp.sin(half)) / t2
    s2 = jnp.where(small, theta2, jnp.zeros_like(theta2))
    d_small = 1.0 / 12.0 + s2 / 720.0 + s2 * s2 / 30240.0
    d = jnp.where(small, d_small, d_big)[..., None, None]
    Phi = hat(phi)
    J_inv = jnp.eye(3, dtype=T.dtype) - 0.5 * Phi + d * jnp.matmul(Phi, Phi)
    rho = jnp.einsum("...ij,...j->...i", J_inv, T[..., :3, 3])
    return jnp.concatenate([rho, phi], axis=-1)


@jax.jit
def rotation_angle(T_or_C: jax.Array) -> jax.Array:
    """Rotation angle in [0, π] of (..., 4, 4) transforms or (..., 3, 3) rotations; differentiable at 0."""
    C = T_or_C[..., :3, :3]
    cos_theta = 0.5 * (jnp.trace(C, axis1=-2, axis2=-1) - 1.0)
    sin_axis = 0.5 * _vee(C - jnp.swapaxes(C, -1, -2))
    s2 = jnp.sum(sin_axis * sin_axis, axis=-1)
    nonzero = s2 > 0
    sin_theta = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, s2, jnp.ones_like(s2))), 0.0)
    return jnp.arctan2(sin_theta, cos_theta)


@jax.jit
def path_errors(
    T_ts_est: jax.Array, T_ts_gt: jax.Array, T_sv: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Planar path-following errors of an estimated relative pose, in the vehicle frame.

    `T_ts` maps live (source) camera points into the map (target) camera frame. The error transform is
    the estimated live vehicle frame expressed in the true live vehicle frame:

        E_v = T_vs · inverse(T_ts_gt) · T_ts_est · T_sv,   T_vs = inverse(T_sv),

    i.e. `T_{v_true, v_est}` (both vehicle frames x forward, y left, z up; same sensor mount).

    Args:
      T_ts_est, T_ts_gt: (..., 4, 4) estimated and true camera-frame relative poses.
      T_sv: (4, 4) or (..., 4, 4) vehicle → sensor transform.
    Returns:
      longitudinal: (...,) E_v x translation (forward), metres.
      lateral: (...,) E_v y translation (left), metres.
      heading: (...,) yaw of E_v about vehicle z, radians in (−π, π], estimated minus true heading.
    """
    T_sv = jnp.asarray(T_sv, dtype=jnp.result_type(T_ts_est))
    E_v = compose(inverse(T_sv), compose(compose(inverse(T_ts_gt), T_ts_est), T_sv))
    return E_v[..., 0, 3], E_v[..., 1, 3], jnp.arctan2(E_v[..., 1, 0], E_v[..., 0, 0])
