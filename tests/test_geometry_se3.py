"""SE(3) helpers against independent computations (matrix exponential series, group axioms)."""

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.geometry import se3

AXIS = np.array([0.36, -0.48, 0.8])  # unit vector


def _numpy_expm(xi):
    """Matrix exponential of the 4×4 twist matrix by scaling-and-squaring a Taylor series (float64)."""
    rho, phi = xi[:3], xi[3:]
    A = np.zeros((4, 4))
    A[:3, :3] = [[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]]
    A[:3, 3] = rho
    A = A / 2.0**8
    term, out = np.eye(4), np.eye(4)
    for k in range(1, 20):
        term = term @ A / k
        out = out + term
    for _ in range(8):
        out = out @ out
    return out


def _test_tangents(rng):
    """Generic, near-zero and near-π tangent vectors (rotation angle < π)."""
    generic = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 3))], axis=1)
    angles = np.array([0.0, 1e-9, 1e-6, 1e-3, 0.05, 0.0999, 0.1001, 2.3, 2.4, np.pi - 1e-2, np.pi - 1e-5])
    special = np.concatenate([np.tile([0.4, -1.2, 2.0], (len(angles), 1)), angles[:, None] * AXIS], axis=1)
    xi = np.concatenate([generic, special])
    norms = np.linalg.norm(xi[:, 3:], axis=1, keepdims=True)
    xi[:, 3:] *= np.where(norms > 3.0, 3.0 / np.maximum(norms, 1e-12), 1.0)
    return xi


def test_exp_matches_matrix_exponential_float64():
    with jax.enable_x64(True):
        xi = _test_tangents(np.random.default_rng(0))
        T = np.asarray(se3.exp(jnp.asarray(xi)))
        assert T.dtype == np.float64
        for t, x in zip(T, xi):
            np.testing.assert_allclose(t, _numpy_expm(x), atol=1e-12)


def test_log_inverts_exp():
    with jax.enable_x64(True):
        xi = _test_tangents(np.random.default_rng(1))
        np.testing.assert_allclose(jax.jit(lambda x: se3.log(se3.exp(x)))(jnp.asarray(xi)), xi, atol=1e-9)
    xi32 = jnp.asarray(_test_tangents(np.random.default_rng(1)), jnp.float32)
    np.testing.assert_allclose(jax.jit(lambda x: se3.log(se3.exp(x)))(xi32), xi32, atol=2e-5)


def test_exp_of_log_at_and_near_pi():
    angles = np.array([np.pi - 1e-7, np.pi])
    xi = np.concatenate([np.tile([1.0, 2.0, -0.5], (2, 1)), angles[:, None] * AXIS], axis=1)
    with jax.enable_x64(True):
        T = se3.exp(jnp.asarray(xi))
        back = jax.jit(lambda T: se3.exp(se3.log(T)))(T)
        np.testing.assert_allclose(back, T, atol=1e-9)
        # At exactly π, ±axis describe the same rotation; the angle must be π either way.
        np.testing.assert_allclose(np.linalg.norm(se3.log(T)[:, 3:], axis=-1), angles, atol=1e-7)


def test_derivatives_are_finite_at_identity_and_near_pi():
    angles = np.array([0.0, 1e-6, np.pi - 1e-5, np.pi])
    xi = jnp.asarray(np.concatenate([np.tile([0.3, 0.0, -0.1], (4, 1)), angles[:, None] * AXIS], 1), jnp.float32)
    T = se3.exp(xi)
    jacobians = jax.jit(
        lambda xi, T: (
            jax.vmap(jax.jacfwd(se3.exp))(xi),
            jax.vmap(jax.jacrev(se3.log))(T),
            jax.vmap(jax.grad(se3.rotation_angle))(T),
        )
    )(xi, T)
    for jac in jacobians:
        assert np.all(np.isfinite(jac))
    # At the identity, d log / d xi is the identity map.
    with jax.enable_x64(True):
        J = jax.jacfwd(lambda x: se3.log(se3.exp(x)))(jnp.zeros(6))
        np.testing.assert_allclose(J, np.eye(6), atol=1e-12)


def test_group_properties():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        T_ab, T_bc, T_cd = (se3.exp(jnp.asarray(rng.normal(size=(5, 6)))) for _ in range(3))
        eye = np.broadcast_to(np.eye(4), (5, 4, 4))
        np.testing.assert_allclose(se3.compose(T_ab, se3.inverse(T_ab)), eye, atol=1e-12)
        np.testing.assert_allclose(se3.inverse(T_ab), np.linalg.inv(np.asarray(T_ab)), atol=1e-12)
        np.testing.assert_allclose(
            se3.compose(se3.compose(T_ab, T_bc), T_cd), se3.compose(T_ab, se3.compose(T_bc, T_cd)), atol=1e-12
        )
        xi = jnp.asarray(rng.normal(size=(5, 6)))
        np.testing.assert_allclose(se3.exp(-xi), se3.inverse(se3.exp(xi)), atol=1e-12)
        # Rotation blocks are proper rotations.
        C = np.asarray(T_ab)[:, :3, :3]
        np.testing.assert_allclose(C @ np.swapaxes(C, 1, 2), eye[:, :3, :3], atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(C), 1.0, atol=1e-12)

        # transform_points agrees with homogeneous multiplication and with composition.
        p_c = jnp.asarray(rng.normal(size=(5, 7, 3)))
        homogeneous = np.concatenate([p_c, np.ones((5, 7, 1))], -1)
        expected = np.einsum("bij,bnj->bni", np.asarray(T_bc), homogeneous)[..., :3]
        np.testing.assert_allclose(se3.transform_points(T_bc, p_c), expected, atol=1e-12)
        np.testing.assert_allclose(
            se3.transform_points(T_ab, se3.transform_points(T_bc, p_c)),
            se3.transform_points(se3.compose(T_ab, T_bc), p_c),
            atol=1e-12,
        )
        # One transform applied to an (N, 3) cloud, and broadcast over a batch of clouds.
        np.testing.assert_allclose(se3.transform_points(T_bc[0], p_c[0]), expected[0], atol=1e-12)
        expected_0 = np.einsum("ij,bnj->bni", np.asarray(T_bc[0]), homogeneous)[..., :3]
        np.testing.assert_allclose(se3.transform_points(T_bc[0], p_c), expected_0, atol=1e-12)

        T = se3.from_rotation_translation(jnp.asarray(C), jnp.asarray(np.asarray(T_ab)[:, :3, 3]))
        np.testing.assert_allclose(T, T_ab, atol=0)
        np.testing.assert_allclose(se3.hat(xi[:, 3:]) @ xi[:, :3, None], np.cross(xi[:, 3:], xi[:, :3])[..., None],
                                   atol=1e-12)


def test_rotation_angle_matches_arccos():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        T = np.asarray(se3.exp(jnp.asarray(_test_tangents(rng))))
        C = T[:, :3, :3]
        expected = np.arccos(np.clip((np.trace(C, axis1=1, axis2=2) - 1) / 2, -1, 1))
        np.testing.assert_allclose(se3.rotation_angle(jnp.asarray(T)), expected, atol=1e-7)
        np.testing.assert_allclose(se3.rotation_angle(jnp.asarray(C)), expected, atol=1e-7)


def _unpitched_T_sv(height=1.5):
    """Vehicle (x fwd, y left, z up) -> camera (x right, y down, z fwd), camera `height` m above."""
    C_sv = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_sv = np.eye(4)
    T_sv[:3, :3] = C_sv
    T_sv[:3, 3] = -C_sv @ [0.0, 0.0, height]
    return T_sv


def _camera_pose(yaw_left, right, forward):
    """Live camera pose in the map camera frame for an unpitched camera: yaw about the up axis (−y)."""
    c, s = np.cos(yaw_left), np.sin(yaw_left)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]  # rotation about camera −y by yaw_left
    T[:3, 3] = [right, 0.0, forward]
    return T


def test_path_errors_hand_constructed():
    T_sv = _unpitched_T_sv()
    # The live vehicle truly sits where the map vehicle was; the estimate puts it 0.25 m to the left
    # (camera −x), 0.1 m ahead and turned 3° to the left.
    yaw = np.deg2rad(3.0)
    lon, lat, head = se3.path_errors(
        jnp.asarray(_camera_pose(yaw, -0.25, 0.1)), jnp.asarray(np.eye(4)), jnp.asarray(T_sv)
    )
    np.testing.assert_allclose([lon, lat, head], [0.1, 0.25, yaw], atol=1e-6)
    # True live vehicle 0.3 m left of the map one, estimate 0.5 m left: 0.2 m lateral error.
    lon, lat, head = se3.path_errors(
        jnp.asarray(_camera_pose(0.0, -0.5, 0.0)), jnp.asarray(_camera_pose(0.0, -0.3, 0.0)), jnp.asarray(T_sv)
    )
    np.testing.assert_allclose([lon, lat, head], [0.0, 0.2, 0.0], atol=1e-6)
    # True live vehicle turned 90° left: an estimate 1 m further along the map's x axis is 1 m to
    # the right of the true live vehicle, and 5° of extra yaw is a +5° heading error.
    lon, lat, head = se3.path_errors(
        jnp.asarray(_camera_pose(np.pi / 2 + np.deg2rad(5.0), 0.0, 1.0)),
        jnp.asarray(_camera_pose(np.pi / 2, 0.0, 0.0)),
        jnp.asarray(T_sv),
    )
    np.testing.assert_allclose([lon, lat, head], [0.0, -1.0, np.deg2rad(5.0)], atol=1e-6)


def test_path_errors_do_not_depend_on_the_mount():
    from selfsup_jax.data.calibration import default_T_sv

    rng = np.random.default_rng(4)

    def planar(x, y, yaw):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:2, 3] = [x, y]
        return T

    for _ in range(3):
        T_vt_vs_gt = planar(*rng.normal(size=3))
        error = rng.normal(size=3) * [0.3, 0.3, 0.1]
        T_vt_vs_est = T_vt_vs_gt @ planar(*error)
        for T_sv in (_unpitched_T_sv(), default_T_sv(height=1.4, pitch_down_deg=17.0)):
            T_vs = np.linalg.inv(T_sv)
            errors = se3.path_errors(
                jnp.asarray(T_sv @ T_vt_vs_est @ T_vs), jnp.asarray(T_sv @ T_vt_vs_gt @ T_vs), jnp.asarray(T_sv)
            )
            np.testing.assert_allclose(errors, error, atol=2e-5)


def test_vmap_over_every_function():
    rng = np.random.default_rng(5)
    xi = jnp.asarray(rng.normal(size=(4, 6)), jnp.float32)
    p = jnp.asarray(rng.normal(size=(4, 5, 3)), jnp.float32)
    T = se3.exp(xi)
    T_sv = jnp.asarray(_unpitched_T_sv(), jnp.float32)
    cases = {
        "exp": (se3.exp, (xi,)),
        "log": (se3.log, (T,)),
        "inverse": (se3.inverse, (T,)),
        "compose": (se3.compose, (T, T[::-1])),
        "transform_points": (se3.transform_points, (T, p)),
        "from_rotation_translation": (se3.from_rotation_translation, (T[:, :3, :3], T[:, :3, 3])),
        "rotation_angle": (se3.rotation_angle, (T,)),
        "hat": (se3.hat, (xi[:, 3:],)),
        "path_errors": (lambda a, b: se3.path_errors(a, b, T_sv), (T, T[::-1])),
    }
    for name, (fn, args) in cases.items():
        batched = jax.jit(jax.vmap(fn))(*args)
        single_fn = jax.jit(fn)
        for i in range(4):
            single = single_fn(*(a[i] for a in args))
            jax.tree.map(lambda b, s: np.testing.assert_allclose(b[i], s, rtol=1e-5, atol=1e-5, err_msg=name),
                         batched, single)


def test_rotate_and_transform_points_broadcast_like_matmul():
    # The broadcast products against NumPy's matmul, for single and batched transforms and points.
    rng = np.random.default_rng(5)
    T = np.asarray(se3.exp(jnp.asarray(rng.normal(size=(2, 4, 6)), jnp.float32)), np.float64)  # (2, 4, 4, 4)
    p_shared = rng.normal(size=(7, 3))
    p_batched = rng.normal(size=(4, 7, 3))
    C = T[..., :3, :3]
    np.testing.assert_allclose(np.asarray(se3.rotate_points(jnp.asarray(C[0, 0]), jnp.asarray(p_shared))),
                               p_shared @ C[0, 0].T, atol=1e-5)
    cases = [(T[0, 0], p_shared), (T[0], p_shared), (T[0], p_batched), (T, p_batched)]
    for T_case, p in cases:
        expected = p @ np.swapaxes(T_case[..., :3, :3], -1, -2) + T_case[..., None, :3, 3]
        got = np.asarray(se3.transform_points(jnp.asarray(T_case, jnp.float32), jnp.asarray(p, jnp.float32)))
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, atol=1e-5)
