"""The match-precision analysis: its signed-bias table and its ground-truth projections."""

import math

import numpy as np
import pytest

from experiments import match_precision
from selfsup_jax import geometry


def test_signed_bias_means_the_close_matches_of_each_depth_bin():
    rng = np.random.default_rng(0)
    near = rng.normal([0.4, -0.2], 0.5, (400, 2))
    far = rng.normal([-0.3, -0.6], 0.5, (300, 2))
    wrong = rng.uniform(10, 40, (100, 2)) * rng.choice([-1, 1], (100, 2))  # far outliers, left out
    errors = np.concatenate([near, far, wrong])
    depth = np.concatenate([rng.uniform(1, 4.9, 400), rng.uniform(16, 29, 300), rng.uniform(16, 29, 100)])
    rows = match_precision.signed_bias(errors, depth, within=3.0)
    assert [(r.lo, r.hi) for r in rows] == list(zip(match_precision.DEPTH_BINS[:-1], match_precision.DEPTH_BINS[1:]))
    by_bin = {r.lo: r for r in rows}
    close = np.linalg.norm(errors, axis=1) < 3.0
    for lo, sel in ((0.0, slice(0, 400)), (15.0, slice(400, 800))):
        keep = np.zeros(len(errors), bool)
        keep[sel] = True
        keep &= close
        row = by_bin[lo]
        assert row.count == sel.stop - sel.start
        assert row.within == keep.sum()
        # Independent sums, not the function's means.
        assert row.mean_du == pytest.approx(errors[keep, 0].sum() / keep.sum(), abs=1e-12)
        assert row.mean_dv == pytest.approx(errors[keep, 1].sum() / keep.sum(), abs=1e-12)
    # The outliers do not reach the far bin's mean, which stays near the planted bias.
    assert by_bin[15.0].mean_du == pytest.approx(-0.3, abs=0.1)
    assert by_bin[15.0].mean_dv == pytest.approx(-0.6, abs=0.1)
    empty = by_bin[5.0]
    assert empty.count == 0 and math.isnan(empty.mean_du) and math.isnan(empty.median_error)
    with pytest.raises(ValueError, match="errors but"):
        match_precision.signed_bias(errors, depth[:-1])


def test_true_projections_agree_with_a_pinhole():
    class Calib:
        fu, fv, cu, cv, baseline = 128.0, 126.0, 127.5, 63.5, 0.24

    rng = np.random.default_rng(1)
    points = np.stack([rng.uniform(-5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(2, 40, 50)], axis=1)
    angle = math.radians(4.0)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
    T[:3, 3] = [0.3, -0.05, 1.2]
    uv, z = match_precision.true_projections(points, T, geometry.StereoCamera.from_calibration(Calib))
    p = points @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(z, p[:, 2], rtol=1e-12)
    np.testing.assert_allclose(uv[:, 0], Calib.fu * p[:, 0] / p[:, 2] + Calib.cu, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], Calib.fv * p[:, 1] / p[:, 2] + Calib.cv, atol=1e-3)
