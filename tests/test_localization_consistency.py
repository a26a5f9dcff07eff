"""Temporal consistency of localizations along both drives' VO (`localization.consistency`)."""

import cv2
import numpy as np
import pytest

from selfsup_jax.localization import consistency, metrics


def _pose(rotvec, xyz):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, np.float64))[0]
    T[:3, 3] = xyz
    return T


def _drives(rng, n_teach=30, n_repeat=24):
    """World poses T_world_cam of a teach and a repeat drive along x, the repeat offset sideways and
    turned a little; and each drive's exact VO as T_{k,0} = T_world_k⁻¹ T_world_0."""
    def drive(n, lateral, yaw):
        return np.stack([_pose((0.01 * rng.normal(), yaw + 0.02 * rng.normal(), 0.01 * rng.normal()),
                               (k * 1.0 + 0.1 * rng.normal(), lateral + 0.05 * rng.normal(), 0.02 * rng.normal()))
                         for k in range(n)])
    teach, repeat = drive(n_teach, 0.0, 0.0), drive(n_repeat, 0.4, 0.05)
    chain = lambda T_w: np.linalg.inv(T_w) @ T_w[0]  # noqa: E731
    return teach, repeat, chain(teach), chain(repeat)


def test_disagreement_is_the_translation_and_angle_of_the_relative_pose():
    # The check measures agreement with `metrics.pose_errors` (of T_reference⁻¹ · T_estimate).
    a = _pose((0.1, -0.2, 0.3), (1.0, 2.0, -1.0))
    b = a @ _pose((0.0, 0.0, np.radians(2.5)), (0.3, 0.0, 0.4))
    dt, dr = metrics.pose_errors(b, a)
    np.testing.assert_allclose([dt, dr], [0.5, 2.5], atol=1e-9)
    dt, dr = metrics.pose_errors(np.stack([a, b]), np.stack([a, a]))
    np.testing.assert_allclose(dt, [0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(dr, [0.0, 2.5], atol=1e-6)


def test_carrying_a_true_localization_gives_the_true_one_of_another_frame():
    teach, repeat, teach_vo, repeat_vo = _drives(np.random.default_rng(0))
    truth = lambda k, l: np.linalg.inv(teach[k]) @ repeat[l]  # noqa: E731  T_{K L} from the world poses
    for (k_m, l_m), (k_n, l_n) in [((3, 2), (7, 6)), ((10, 9), (4, 3)), ((20, 20), (21, 20))]:
        got = consistency.carried(truth(k_m, l_m), teach_vo, repeat_vo, (k_m, l_m), (k_n, l_n))
        np.testing.assert_allclose(got, truth(k_n, l_n), atol=1e-9)


def _estimates(rng, stride=3):
    teach, repeat, teach_vo, repeat_vo = _drives(rng)
    live = np.arange(0, len(repeat), stride)
    keyframes = np.array([np.argmin(np.linalg.norm(teach[:, :3, 3] - repeat[l, :3, 3], axis=1)) for l in live])
    T = np.stack([np.linalg.inv(teach[k]) @ repeat[l] for k, l in zip(keyframes, live)])
    # Localization noise of a few centimetres and a tenth of a degree.
    T = np.stack([t @ _pose(0.002 * rng.normal(size=3), 0.02 * rng.normal(size=3)) for t in T])
    return T, keyframes, live, teach_vo, repeat_vo


def test_a_blunder_is_not_confirmed_and_does_not_confirm_the_next_frame():
    T, keyframes, live, teach_vo, repeat_vo = _estimates(np.random.default_rng(1))
    T[3] = T[3] @ _pose((0.0, np.radians(4.0), 0.0), (0.6, 0.0, 0.3))  # metres and degrees off
    success = np.ones(len(T), bool)
    success[5] = False
    one_back = consistency.ConsistencySettings(window=3, max_translation=0.15, max_rotation_deg=1.5)
    got = consistency.confirmed(T, success, keyframes, live, teach_vo, repeat_vo, one_back)
    expected = np.ones(len(T), bool)
    # 0: nothing earlier; 3: the blunder; 4: its only predecessor in the window is the blunder;
    # 5: RANSAC failed; 6: its predecessor within 3 frames failed.
    expected[[0, 3, 4, 5, 6]] = False
    np.testing.assert_array_equal(got, expected)
    two_back = consistency.ConsistencySettings(window=6, max_translation=0.15, max_rotation_deg=1.5)
    got = consistency.confirmed(T, success, keyframes, live, teach_vo, repeat_vo, two_back)
    expected = np.ones(len(T), bool)
    expected[[0, 3, 5]] = False  # 4 and 6 reach back to 2 and 4
    np.testing.assert_array_equal(got, expected)


def test_the_tolerances_decide_agreement():
    T, keyframes, live, teach_vo, repeat_vo = _estimates(np.random.default_rng(2))
    exact = T.copy()
    # Only frames 0 and 1, with frame 1 moved by 0.10 m or 0.30 m (0.15 m tolerance), or turned 1° or 2°.
    success = np.zeros(len(T), bool)
    success[:2] = True
    settings = consistency.ConsistencySettings(window=3, max_translation=0.15, max_rotation_deg=1.5)
    truth_1 = consistency.carried(exact[0], teach_vo, repeat_vo, (keyframes[0], live[0]), (keyframes[1], live[1]))
    for offset, kept in [(_pose((0, 0, 0), (0.1, 0, 0)), True), (_pose((0, 0, 0), (0, 0.3, 0)), False),
                         (_pose((0, np.radians(1.0), 0), (0, 0, 0)), True),
                         (_pose((np.radians(2.0), 0, 0), (0, 0, 0)), False)]:
        T[1] = truth_1 @ offset
        got = consistency.confirmed(T, success, keyframes, live, teach_vo, repeat_vo, settings)
        assert got.tolist()[:2] == [False, kept]


def test_no_window_keeps_ransac_verdict_and_bad_settings_are_refused():
    T, keyframes, live, teach_vo, repeat_vo = _estimates(np.random.default_rng(3))
    success = np.arange(len(T)) % 3 != 0
    got = consistency.confirmed(T, success, keyframes, live, teach_vo, repeat_vo, consistency.ConsistencySettings())
    np.testing.assert_array_equal(got, success)
    with pytest.raises(ValueError, match="increasing"):
        consistency.confirmed(T, success, keyframes, live[::-1], teach_vo, repeat_vo,
                              consistency.ConsistencySettings(window=3))
    with pytest.raises(ValueError, match="window >= 0"):
        consistency.ConsistencySettings(window=-1)
    with pytest.raises(ValueError, match="positive tolerances"):
        consistency.ConsistencySettings(window=3, max_translation=0.0)
