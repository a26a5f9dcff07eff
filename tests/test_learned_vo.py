"""`evaluation.learned_vo`: the learned-feature VO's chaining, priors and failure handling (a stub
localizer with known answers stands in for the network)."""

import numpy as np

from selfsup_jax.evaluation.learned_vo import learned_odometry
from selfsup_jax.localization.localize import LocalizationSettings
from selfsup_jax.localization.tracking import TrackingSettings


def _step(k):
    """T_{k,k+1} of step k: 1 m forward along the camera's z, a small yaw that grows with k."""
    a = 0.01 * (k + 1)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[2, 3] = 1.0
    return T


class _Estimate:
    def __init__(self, T, ok):
        self.T_ts, self.success = np.asarray(T)[None], np.asarray([ok])


class _Stub:
    """Answers step k (map frame k, live frame k + 1) with _step(k), failing at the steps in `fails`;
    records the prior and the settings of every call."""

    def __init__(self, fails=()):
        self.settings = LocalizationSettings(search_radius_px=32.0)
        self.fails, self.calls = set(fails), []

    def features(self, images, keys):
        assert [k for _, k in keys] == list(range(len(images)))
        return [type("Dense", (), {"features": k})() for k in range(len(images))]

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys, priors=None, settings=None,
                 batch_size=None):
        k = map_features[0].features
        assert live_features[0] == k + 1 and map_disp[0] == k and live_disp[0] == k + 1
        self.calls.append((k, None if priors is None else priors[0], settings))
        return _Estimate(_step(k), k not in self.fails)


def test_learned_odometry_inverts_each_step_and_carries_the_previous_motion():
    stub, tracking = _Stub(fails={3}), TrackingSettings(window=1, search_radius_px=8.0)
    vo, ok = learned_odometry(stub, list(range(7)), list(range(7)), camera=None, tracking=tracking)
    assert vo.shape == (6, 4, 4) and ok.tolist() == [True, True, True, False, True, True]
    for k in (0, 1, 2, 4, 5):  # vo[k] = T_{k+1,k} = T_{k,k+1}⁻¹
        np.testing.assert_allclose(vo[k], np.linalg.inv(_step(k)), atol=1e-12)
    np.testing.assert_allclose(vo[3], vo[2], atol=1e-12)  # a failed step repeats the previous motion
    # The first step has no prior and the untracked settings; every later one the last motion and the
    # tracked window.
    assert stub.calls[0][1] is None and stub.calls[0][2].search_radius_px == 32.0
    for k in range(1, 6):
        expected = _step(2) if k == 4 else _step(k - 1)  # after the failure, the repeated motion
        np.testing.assert_allclose(stub.calls[k][1], expected, atol=1e-12)
        assert stub.calls[k][2].search_radius_px == 8.0
