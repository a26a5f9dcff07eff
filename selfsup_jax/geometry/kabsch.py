"""Weighted Kabsch / SVD pose and a closed-form three-point pose.

`weighted_kabsch` gives the rotation a custom derivative. With `H = Σ wᵢ q̃ᵢ p̃ᵢᵀ = U S Vᵀ` and the
reflection fix `D = diag(1, 1, det(U Vᵀ))`, the rotation is the special-orthogonal polar factor
`C = U D Vᵀ` of `H = C P`, `P = V (D S) Vᵀ` symmetric. Differentiating `H = C P` with `dC = C Ω`
(Ω skew) and taking skew parts gives `Ω P + P Ω = Cᵀ dH − dHᵀ C`, which in P's eigenbasis reads

    Ω̃ᵢⱼ (σᵢ + σⱼ) = M̃ᵢⱼ − M̃ⱼᵢ,   M̃ = D Uᵀ dH V,   σ = (s₁, s₂, det(U Vᵀ) s₃),   dC = U D Ω̃ Vᵀ.

The denominators σᵢ + σⱼ are sums (never negative, as s₁ ≥ s₂ ≥ s₃ ≥ 0), not the differences sᵢ² − sⱼ²
of the generic SVD derivative, so repeated singular values (cubes, isotropic clouds) are harmless and
planar points (s₃ = 0) keep an exact derivative. Only sums that vanish — collinear points (s₂ = s₃ = 0),
all-zero weights — mean that the rotation is not unique; they are floored at a small epsilon, which
keeps gradients finite there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from selfsup_jax.geometry import se3

# Total weights at or below this give the identity (no information about the pose).
MIN_TOTAL_WEIGHT = 1e-12
# Floor of the derivative's denominators σᵢ + σⱼ, relative to s₁ (with an absolute floor for H = 0).
_DEN_EPS_REL = 1e-6
_DEN_EPS_ABS = 1e-12


def _rotation_from_svd(H: jax.Array):
    U, s, Vt = jnp.linalg.svd(H)
    det_sign = jnp.where(jnp.linalg.det(jnp.matmul(U, Vt)) < 0, -1.0, 1.0).astype(H.dtype)
    D = jnp.stack([jnp.ones_like(det_sign), jnp.ones_like(det_sign), det_sign], axis=-1)
    UD = U * D[..., None, :]
    return jnp.matmul(UD, Vt), UD, s * D, Vt


@jax.custom_jvp
def polar_rotation(H: jax.Array) -> jax.Array:
    """Rotation maximising tr(Cᵀ H): (..., 3, 3) H -> (..., 3, 3) C = U diag(1, 1, det(U Vᵀ)) Vᵀ.

    Differentiable everywhere with finite derivatives (see the module docstring).
    """
    return _rotation_from_svd(H)[0]


@polar_rotation.defjvp
def _polar_rotation_jvp(primals, tangents):
    (H,), (dH,) = primals, tangents
    C, UD, sigma, Vt = _rotation_from_svd(H)
    V = jnp.swapaxes(Vt, -1, -2)
    M = jnp.matmul(jnp.swapaxes(UD, -1, -2), jnp.matmul(dH, V))
    den = sigma[..., :, None] + sigma[..., None, :]
    eps = jnp.maximum(_DEN_EPS_REL * jnp.abs(sigma[..., :1, None]), _DEN_EPS_ABS)
    Omega = (M - jnp.swapaxes(M, -1, -2)) / jnp.maximum(den, eps)
    return C, jnp.matmul(UD, jnp.matmul(Omega, Vt))


@jax.jit
def weighted_kabsch(p_src: jax.Array, p_trg: jax.Array, weights: jax.Array) -> jax.Array:
    """Weighted least-squares rigid transform: argmin Σ wᵢ ‖C pᵢ + r − qᵢ‖².

    Args:
      p_src: (N, 3) source points pᵢ.
      p_trg: (N, 3) target points qᵢ.
      weights: (N,) non-negative weights wᵢ.
    Returns:
      (4, 4) T_ts with C = polar rotation of H = Σ wᵢ q̃ᵢ p̃ᵢᵀ (centred on the weighted centroids) and
      r = q̄ − C p̄; the identity when Σ wᵢ ≤ MIN_TOTAL_WEIGHT. Gradients w.r.t. all inputs are finite.
    """
    total = jnp.sum(weights)
    informative = total > MIN_TOTAL_WEIGHT
    w = weights / jnp.where(informative, total, jnp.ones_like(total))
    p_mean = w @ p_src
    q_mean = w @ p_trg
    H = jnp.einsum("n,ni,nj->ij", w, p_trg - q_mean, p_src - p_mean)
    C = polar_rotation(H)
    T_ts = se3.from_rotation_translation(C, q_mean - C @ p_mean)
    return jnp.where(informative, T_ts, jnp.eye(4, dtype=T_ts.dtype))


def _unit(x: jax.Array) -> jax.Array:
    n2 = jnp.sum(x * x, axis=-1, keepdims=True)
    return x / jnp.sqrt(jnp.maximum(n2, jnp.finfo(x.dtype).tiny))


def _triangle_frame(p: jax.Array, min_height_ratio: float):
    """(..., 3, 3) triangle (rows are points) -> (frame (..., 3, 3) columns e₁ e₂ n, well-shaped (...,))."""
    e1 = p[..., 1, :] - p[..., 0, :]
    e2 = p[..., 2, :] - p[..., 0, :]
    normal = jnp.cross(e1, e2)
    longest2 = jnp.maximum(
        jnp.maximum(jnp.sum(e1 * e1, -1), jnp.sum(e2 * e2, -1)),
        jnp.sum((e2 - e1) ** 2, -1),
    )
    # ‖e₁ × e₂‖ / longest² = height over the longest side ÷ its length.
    well_shaped = jnp.linalg.norm(normal, axis=-1) > min_height_ratio * longest2
    x = _unit(e1)
    z = _unit(normal)
    return jnp.stack([x, jnp.cross(z, x), z], axis=-1), well_shaped


@jax.jit
def kabsch_three_points(
    p_src: jax.Array, p_trg: jax.Array, min_height_ratio: float = 0.05
) -> tuple[jax.Array, jax.Array]:
    """Closed-form least-squares pose of three correspondences, without an SVD.

    Three points are coplanar, so H = Σ q̃ p̃ᵀ = F_q [S₂ 0; 0 0] F_pᵀ with F the triangles' orthonormal
    in-plane frames and S₂ a 2×2 matrix. The optimal rotation maps the planes onto each other with the
    2-D orthogonal Procrustes solution in-plane — a rotation, or a reflection combined with flipping
    the normal, whichever attains the larger nuclear norm of S₂ — which equals `weighted_kabsch`
    with unit weights.

    Args:
      p_src, p_trg: (..., 3, 3) three source / target points (rows).
      min_height_ratio: a triangle whose height over its longest side is below this fraction of that
        side's length is near-collinear: the pose is then flagged unusable.
    Returns:
      T_ts: (..., 4, 4), finite even when unusable.
      well_conditioned: (...,) bool, both triangles well-shaped.
    """
    F_p, ok_p = _triangle_frame(p_src, min_height_ratio)
    F_q, ok_q = _triangle_frame(p_trg, min_height_ratio)
    p_mean = jnp.mean(p_src, axis=-2)
    q_mean = jnp.mean(p_trg, axis=-2)
    a = jnp.matmul(p_src - p_mean[..., None, :], F_p[..., :2])  # (..., 3, 2) in-plane coordinates
    b = jnp.matmul(p_trg - q_mean[..., None, :], F_q[..., :2])
    S = jnp.matmul(jnp.swapaxes(b, -1, -2), a)  # S₂ = Σ bᵢ aᵢᵀ
    sxx, sxy, syx, syy = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    # tr(R₂ᵀ S₂) for R₂ = [[c, −s], [s, c]] is c (sxx + syy) + s (syx − sxy); for the reflection
    # [[c, s], [s, −c]] it is c (sxx − syy) + s (sxy + syx).
    rot = jnp.stack([sxx + syy, syx - sxy], axis=-1)
    ref = jnp.stack([sxx - syy, sxy + syx], axis=-1)
    use_rot = jnp.sum(rot * rot, -1) >= jnp.sum(ref * ref, -1)
    cs = _unit(jnp.where(use_rot[..., None], rot, ref))
    c, s = cs[..., 0], cs[..., 1]
    flip = jnp.where(use_rot, 1.0, -1.0).astype(c.dtype)
    zero = jnp.zeros_like(c)
    R = jnp.stack(
        [
            jnp.stack([c, -flip * s, zero], axis=-1),
            jnp.stack([s, flip * c, zero], axis=-1),
            jnp.stack([zero, zero, flip], axis=-1),
        ],
        axis=-2,
    )
    C = jnp.matmul(F_q, jnp.matmul(R, jnp.swapaxes(F_p, -1, -2)))
    r = q_mean - jnp.einsum("...ij,...j->...i", C, p_mean)
    return se3.from_rotation_translation(C, r), ok_p & ok_q
