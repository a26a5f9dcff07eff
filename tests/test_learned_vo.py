"""`evaluation.learned_vo`: the learned-feature VO's chaining, priors, start and failure handling (a stub
localizer with known answers stands in for the network)."""

import numpy as np

from selfsup_jax.evaluation.learned_vo import learned_odometry
from selfsup_jax.localization.localize import LocalizationSettings
from selfsup_jax.localization.tracking import TrackingSettings

# T_sv of a camera looking along the vehicle's x axis: its rotation's columns are the vehicle's x (ahead),
# y (left) and z (up) axes in the camera frame (z ahead, x right, y down).
T_SV = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


def _step(k):
    """T_{k,k+1} of step k: 1 m forward along the camera's z, a small yaw that grows with k."""
    a = 0.01 * (k + 1)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[2, 3] = 1.0
    return T


class _Estimate:
    def __init__(self, T, ok, inliers):
        self.T_ts, self.success, self.num_inliers = np.asarray(T)[None], np.asarray([ok]), np.asarray([inliers])


class _Stub:
    """Answers step k (map frame k, live frame k + 1) with _step(k), failing at the steps in `fails`.
    Without a prior it fails at the steps in `needs_prior`; with a prior its inliers grow with how
    close the prior's forward translation is to 1 m. Records every call's step, prior and settings."""

    def __init__(self, fails=(), needs_prior=()):
        self.settings = LocalizationSettings(search_radius_px=32.0)
        self.fails, self.needs_prior, self.calls = set(fails), set(needs_prior), []

    def features(self, images, keys):
        assert [k for _, k in keys] == list(images)  # the stub's images are the frame numbers
        self.extracted = getattr(self, "extracted", []) + list(images)
        return list(images)

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys, priors=None, settings=None,
                 batch_size=None):
        k = map_features[0]
        assert live_features[0] == k + 1 and map_disp[0] == k and live_disp[0] == k + 1
        prior = None if priors is None else priors[0]
        self.calls.append((k, prior, settings))
        ok = k not in self.fails and not (prior is None and k in self.needs_prior)
        inliers = 50 if prior is None else int(100 - 50 * abs(prior[2, 3] - 1.0))
        T = _step(k)
        if prior is not None and k in self.needs_prior:
            T[2, 3] = prior[2, 3]  # the answer follows the start it was searched around
        return _Estimate(T if ok else np.eye(4), ok, inliers)


def test_learned_odometry_inverts_each_step_and_carries_the_previous_motion():
    stub, tracking = _Stub(fails={3}), TrackingSettings(window=1, search_radius_px=8.0)
    stub.batch_size = 3
    vo, ok = learned_odometry(stub, list(range(7)), list(range(7)), camera=None, tracking=tracking)
    assert stub.extracted == list(range(7))  # each frame's features extracted once, a batch at a time
    assert vo.shape == (6, 4, 4) and ok.tolist() == [True, True, True, False, True, True]
    for k in (0, 1, 2, 4, 5):  # vo[k] = T_{k+1,k} = T_{k,k+1}⁻¹
        np.testing.assert_allclose(vo[k], np.linalg.inv(_step(k)), atol=1e-12)
    np.testing.assert_allclose(vo[3], vo[2], atol=1e-12)  # a failed step repeats the previous motion
    # The first step has no prior and the untracked settings (no T_sv: no straight-drive starts); every
    # later one the last successful motion and the tracked window; the step after the failure tries the
    # keyframe prior too.
    assert [c[0] for c in stub.calls] == [0, 1, 2, 3, 4, 4, 5]
    assert stub.calls[0][1] is None and stub.calls[0][2].search_radius_px == 32.0
    for call, expected in zip(stub.calls[1:], [_step(0), _step(1), _step(2), _step(2), None, _step(4)]):
        if expected is None:
            assert call[1] is None and call[2].search_radius_px == 32.0
        else:
            np.testing.assert_allclose(call[1], expected, atol=1e-12)
            assert call[2].search_radius_px == 8.0


def test_learned_odometry_starts_from_straight_drives_until_a_first_success():
    """Steps 0 and 1 fail without a prior (as at night, where the keyframe window cannot reach a 1 m
    step): each tries the straight drives of 0.5, 1 and 2 m too and keeps the best-supported success;
    once a step has succeeded, only its motion is tried."""
    stub = _Stub(needs_prior={0, 1, 2}, fails={0})
    vo, ok = learned_odometry(stub, list(range(5)), list(range(5)), camera=None,
                              tracking=TrackingSettings(window=1), T_sv=T_SV)
    assert ok.tolist() == [False, True, True, True]
    np.testing.assert_allclose(vo[0], np.eye(4))  # nothing succeeded yet: no motion
    # Step 1 keeps the best-supported start, the 1 m drive (the stub answers with its start's z).
    np.testing.assert_allclose(vo[1], np.linalg.inv(_step(1)), atol=1e-12)
    assert stub.calls[4][1] is None and [c[1][2, 3] for c in stub.calls[5:8]] == [0.5, 1.0, 2.0]
    first_two = [c for c in stub.calls if c[0] in (0, 1)]
    assert len(first_two) == 8  # keyframe prior + three straight drives, for each of steps 0 and 1
    drives = [c[1][2, 3] for c in first_two if c[1] is not None]
    np.testing.assert_allclose(drives, [0.5, 1.0, 2.0] * 2)  # T_{k,k+1} of a drive d ahead: +d along z
    assert [c[0] for c in stub.calls[8:]] == [2, 3]
    np.testing.assert_allclose(stub.calls[8][1], _step(1), atol=1e-12)
