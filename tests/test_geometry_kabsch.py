"""Weighted Kabsch: exactness, an SVD-free reference (Horn's quaternions), derivatives, degenerate input."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from selfsup_jax.geometry import kabsch_three_points, polar_rotation, se3, weighted_kabsch


def _horn(p, q, w):
    """Horn (1987): the rotation is the top eigenvector of a 4×4 symmetric matrix, as a quaternion."""
    w = w / w.sum()
    p_mean, q_mean = w @ p, w @ q
    S = np.einsum("n,na,nb->ab", w, p - p_mean, q - q_mean)  # S_ab = Σ w p̃_a q̃_b
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    N = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    _, vectors = np.linalg.eigh(N)
    a, b, c, d = vectors[:, -1]
    C = np.array([
        [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
        [2 * (c * b + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
        [2 * (d * b - a * c), 2 * (d * c + a * b), a * a - b * b - c * c + d * d],
    ])
    T = np.eye(4)
    T[:3, :3] = C
    T[:3, 3] = q_mean - C @ p_mean
    return T


def _random_pose(rng, angle_scale=1.0):
    xi = np.concatenate([rng.normal(size=3), rng.normal(size=3) * angle_scale])
    return np.asarray(se3.exp(jnp.asarray(xi, jnp.float32)), np.float64)


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def test_recovers_rigid_transforms_exactly():
    rng = np.random.default_rng(0)
    T_true = np.stack([_random_pose(rng) for _ in range(8)])
    p = rng.uniform(-5, 5, size=(8, 40, 3))
    q = np.einsum("bij,bnj->bni", T_true[:, :3, :3], p) + T_true[:, None, :3, 3]
    w = rng.uniform(0.1, 2.0, size=(8, 40))
    T = jax.jit(jax.vmap(weighted_kabsch))(*(jnp.asarray(x, jnp.float32) for x in (p, q, w)))
    np.testing.assert_allclose(T, T_true, atol=5e-5)


def test_matches_horn_under_noise_and_weights():
    rng = np.random.default_rng(1)
    cases = []
    for _ in range(6):
        p = rng.normal(size=(30, 3)) * [4.0, 1.0, 10.0]
        q = _apply(_random_pose(rng), p) + rng.normal(scale=0.3, size=p.shape)
        q[:5] = rng.normal(size=(5, 3)) * 5  # gross outliers still give one well-defined optimum
        cases.append((p, q, rng.uniform(0.0, 3.0, size=30)))
    # A mirrored target, where the unconstrained optimum is a reflection: both must return a rotation.
    p = rng.normal(size=(30, 3))
    cases.append((p, p * [1.0, 1.0, -1.0] + rng.normal(scale=0.05, size=p.shape), np.ones(30)))
    with jax.enable_x64(True):
        fn = jax.jit(weighted_kabsch)
        for p, q, w in cases:
            T = np.asarray(fn(jnp.asarray(p), jnp.asarray(q), jnp.asarray(w)))
            np.testing.assert_allclose(T, _horn(p, q, w), atol=1e-9)
            np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-12)


def test_three_point_closed_form_matches_horn_and_flags_degenerate_sets():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(200, 3, 3))
    q = rng.normal(size=(200, 3, 3))  # unrelated triangles: in-plane rotations and reflections both occur
    T_noisy = np.stack([_random_pose(rng) for _ in range(50)])
    q[:50] = np.einsum("bij,bnj->bni", T_noisy[:, :3, :3], p[:50]) + T_noisy[:, None, :3, 3]
    q[:50] += rng.normal(scale=0.05, size=(50, 3, 3))
    with jax.enable_x64(True):
        T, ok = jax.jit(kabsch_three_points)(jnp.asarray(p), jnp.asarray(q))
        T = np.asarray(T)
    for i in range(200):
        if ok[i]:
            np.testing.assert_allclose(T[i], _horn(p[i], q[i], np.ones(3)), atol=1e-8, err_msg=str(i))
    assert np.mean(ok) > 0.8

    good = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    degenerate = {
        "collinear": np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0], [2.0, 2.0, 1.0]]),
        "near-collinear": np.array([[0.0, 0.0, 1.0], [1.0, 0.01, 1.0], [2.0, 0.0, 1.0]]),
        "coincident": np.zeros((3, 3)),
        "two equal": np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [2.0, 0.0, 1.0]]),
    }
    pairs = np.stack([np.stack([good, good])] + [np.stack([d, good]) for d in degenerate.values()]
                     + [np.stack([good, d]) for d in degenerate.values()])
    T, ok = kabsch_three_points(jnp.asarray(pairs[:, 0], jnp.float32), jnp.asarray(pairs[:, 1], jnp.float32))
    np.testing.assert_array_equal(ok, [True] + [False] * (2 * len(degenerate)))
    assert np.all(np.isfinite(T))


def _projection_loss(T, seed=3):
    R = jnp.asarray(np.random.default_rng(seed).normal(size=(4, 4)), T.dtype)
    return jnp.sum(T * R)


def test_gradients_match_finite_differences_float64():
    rng = np.random.default_rng(4)
    generic_p = rng.normal(size=(12, 3)) * [3.0, 1.0, 2.0]
    generic = (generic_p, _apply(_random_pose(rng), generic_p) + rng.normal(scale=0.2, size=(12, 3)),
               rng.uniform(0.2, 2.0, 12))
    # Planar source (s₃ = 0) with a noisy target: the rotation is unique, its derivative exact.
    planar_p = np.concatenate([rng.normal(size=(10, 2)) * 2.0, np.zeros((10, 1))], axis=1)
    planar = (planar_p, _apply(_random_pose(rng), planar_p) + rng.normal(scale=0.1, size=(10, 3)), np.ones(10))
    # Cube corners mapped rigidly: three equal singular values.
    cube = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T.astype(float)
    cube_case = (cube, _apply(_random_pose(rng), cube), np.ones(8))
    with jax.enable_x64(True):
        fn = jax.jit(weighted_kabsch)
        for p, q, w in (generic, planar, cube_case):
            args = tuple(jnp.asarray(x, jnp.float64) for x in (p, q, w))
            check_grads(fn, args, order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)


def _degenerate_cases():
    """Eight-point problems (zero-weight padding where fewer points are meant)."""
    rng = np.random.default_rng(5)
    T = _random_pose(rng)
    cube = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T.astype(float)
    octahedron = np.concatenate([np.eye(3), -np.eye(3), np.zeros((2, 3))])
    octahedron_w = np.array([1.0] * 6 + [0.0, 0.0])
    grid = np.concatenate([np.stack(np.meshgrid(np.arange(4), np.arange(2)), -1).reshape(-1, 2),
                           np.full((8, 1), 3.0)], axis=1)
    line = np.linspace(0, 1, 8)[:, None] * [1.0, 2.0, 3.0] + [0.0, 0.0, 5.0]
    ones = np.ones(8)
    one_hot = np.eye(8)[2]
    return {
        "cube": (cube, _apply(T, cube), ones),
        "isotropic": (octahedron, _apply(T, octahedron), octahedron_w),
        "identical": (cube, cube, ones),
        "planar": (grid, _apply(T, grid), ones),
        "planar identical": (grid, grid, ones),
        "collinear": (line, _apply(T, line), ones),
        "collinear identical": (line, line, ones),
        "mirrored planar": (grid, grid * [1.0, -1.0, 1.0], ones),
        "all-zero weights": (cube, _apply(T, cube), np.zeros(8)),
        "one weight": (cube, _apply(T, cube), one_hot),
        "two weights": (cube, _apply(T, cube), np.eye(8)[0] + np.eye(8)[5]),
        "coincident points": (np.ones((8, 3)), np.ones((8, 3)) * 2.0, ones),
    }


def test_gradients_are_finite_in_degenerate_cases():
    cases = _degenerate_cases()
    names = list(cases)
    for dtype, x64 in ((jnp.float32, False), (jnp.float64, True)):
        with jax.enable_x64(x64):
            p, q, w = (jnp.asarray(np.stack([cases[n][i] for n in names]), dtype) for i in range(3))
            loss = lambda p, q, w: _projection_loss(weighted_kabsch(p, q, w))
            grads = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2))))(p, q, w)
            jacobians = jax.jit(jax.vmap(jax.jacfwd(weighted_kabsch, argnums=(0, 1, 2))))(p, q, w)
            T = jax.jit(jax.vmap(weighted_kabsch))(p, q, w)
            for i, name in enumerate(names):
                for g in grads + jacobians:
                    assert np.all(np.isfinite(g[i])), (name, dtype)
                assert np.all(np.isfinite(T[i])), (name, dtype)
                C = np.asarray(T[i, :3, :3], np.float64)
                np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-5, err_msg=name)
            zero = names.index("all-zero weights")
            np.testing.assert_array_equal(T[zero], np.eye(4))
            for g in grads:
                assert np.all(np.abs(g[zero]) < 1e-6)
            # Well-determined degenerate cases are still solved exactly.
            for name in ("cube", "isotropic", "planar"):
                i = names.index(name)
                np.testing.assert_allclose(_apply(np.asarray(T[i], np.float64), cases[name][0]), cases[name][1],
                                           atol=1e-4, err_msg=name)


def test_polar_rotation_and_vmap():
    rng = np.random.default_rng(6)
    H = rng.normal(size=(5, 3, 3))
    C = jax.jit(jax.vmap(polar_rotation))(jnp.asarray(H, jnp.float32))
    # No rotation does better on tr(Cᵀ H): compare against many random ones.
    others = np.asarray(se3.exp(jnp.asarray(np.c_[np.zeros((200, 3)), rng.normal(size=(200, 3))])))[:, :3, :3]
    for h, c in zip(H, np.asarray(C, np.float64)):
        np.testing.assert_allclose(c @ c.T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(c), 1.0, atol=1e-5)
        assert np.trace(c.T @ h) >= np.einsum("kij,ij->k", others, h).max() - 1e-5
    p = jnp.asarray(rng.normal(size=(3, 6, 3)), jnp.float32)
    q = jnp.asarray(rng.normal(size=(3, 6, 3)), jnp.float32)
    T_batched = jax.jit(jax.vmap(weighted_kabsch, in_axes=(0, 0, None)))(p, q, jnp.ones(6))
    single = jax.jit(weighted_kabsch)
    for i in range(3):
        np.testing.assert_allclose(T_batched[i], single(p[i], q[i], jnp.ones(6)), atol=1e-5)
    T3, ok3 = jax.jit(jax.vmap(kabsch_three_points))(p[:, :3], q[:, :3])
    T3_direct, ok3_direct = kabsch_three_points(p[:, :3], q[:, :3])
    np.testing.assert_allclose(T3, T3_direct, atol=1e-6)
    np.testing.assert_array_equal(ok3, ok3_direct)
