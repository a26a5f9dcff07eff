"""The localization pipeline localizes: with ideal descriptors it recovers a known offset.

A map view and a live view of the procedural world are ray cast (exact depth and world point per
pixel); the live vehicle sits 0.5 m to the left of the map vehicle and is turned 3° to the left.
"Ideal" descriptors are random Fourier features of each pixel's world point, so that the same scene
point has the same descriptor in both images and different points (farther apart than ~0.2 m) have
unrelated ones. Fed with them and the renderer's exact disparities, `localize_dense` (and the sparse
`localize`) must recover the offset; descriptors of the image position instead of the scene (the
negative control) must not, which shows that the assertions can fail.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs.world import get_config
from selfsup_jax.data import StereoCalibration
from selfsup_jax.extractor.inference import DenseFeatures, Features
from selfsup_jax.features import descriptors as descriptors_lib
from selfsup_jax.features import matching
from selfsup_jax.geometry import path_errors
from selfsup_jax.localization.localize import LocalizationSettings, localize, localize_dense
from selfsup_jax.plain import plain_config
from selfsup_jax.world import build_world, calibration, cast, make_drives

WIDTH, HEIGHT = 256, 128
CELL = 8
LATERAL = 0.5  # m, live vehicle to the left of the map vehicle
YAW = math.radians(3.0)  # live vehicle turned left
# Windowed soft-argmax temperatures: the CPU config's 0.002 and the paper's 0.01 (both precise here:
# median match error 0.32 / 0.20 px on the ideal descriptors).
TEMPERATURES = (0.002, 0.01)
SETTINGS = LocalizationSettings(threshold=2.0, threshold_space="stereo", num_hypotheses=256, min_inliers=10,
                                matcher="dense", depth_edge_px=1.0)


def _planar(x, y, yaw):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


def _fourier(x: np.ndarray, num: int, wavelengths: tuple[float, float], seed: int) -> np.ndarray:
    """(P, 2 num) [sin(w·x + b), cos(w·x + b)] with random directions and log-uniform wavelengths."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(num, x.shape[-1]))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    wavelength = np.exp(rng.uniform(np.log(wavelengths[0]), np.log(wavelengths[1]), num))
    w = 2 * np.pi * direction / wavelength[:, None]
    phase = x @ w.T + rng.uniform(0, 2 * np.pi, num)
    return np.concatenate([np.sin(phase), np.cos(phase)], axis=-1)


class View:
    """One ray-cast left camera: exact depth, disparity (NaN for the sky) and world points."""

    def __init__(self, world, T_world_cam, calib):
        self.T_world_cam, self.calib = T_world_cam, calib
        hits = cast(world, T_world_cam, calib)
        self.depth = hits.depth.reshape(HEIGHT, WIDTH)
        self.surface = np.isfinite(self.depth)
        with np.errstate(divide="ignore"):
            self.disparity = np.where(self.surface, calib.fu * calib.baseline / self.depth, np.nan).astype(np.float32)
        self.points = hits.point.reshape(HEIGHT, WIDTH, 3)

    def descriptor_map(self, kind: str) -> np.ndarray:
        """(H, W, C) normalised descriptors: 'scene' (of the world point) or 'image' (of (u, v))."""
        if kind == "scene":
            raw = _fourier(self.points.reshape(-1, 3), 32, (0.3, 3.0), seed=0)
        else:
            v, u = np.mgrid[:HEIGHT, :WIDTH]
            raw = _fourier(np.stack([u.ravel(), v.ravel()], -1).astype(np.float64), 32, (4.0, 40.0), seed=0)
        raw = np.where(self.surface.reshape(-1, 1), raw, 0.0)  # the sky: constant → descriptor 0
        return np.asarray(descriptors_lib.normalize_descriptors(jnp.asarray(raw.reshape(HEIGHT, WIDTH, -1))))

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixels of world points in this view and (N,) bool: in the image and not occluded."""
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]  # camera → world
        p = (points_world - t) @ R
        z = p[:, 2]
        c = self.calib
        uv = np.stack([c.fu * p[:, 0] / z + c.cu, c.fv * p[:, 1] / z + c.cv], -1)
        inside = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] <= WIDTH - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= HEIGHT - 1)
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, WIDTH - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, HEIGHT - 1)
        visible = inside & (np.abs(self.depth[vi, ui] - z) < 0.02 * z)
        return uv, visible


def _scene():
    config = plain_config(get_config("tiny"))
    world = build_world(config)
    drive = make_drives(world.route, config)[0]
    T_sv = calibration(config).T_sv
    calib = StereoCalibration(fu=WIDTH / 2, fv=WIDTH / 2, cu=(WIDTH - 1) / 2, cv=(HEIGHT - 1) / 2,
                              baseline=0.24, width=WIDTH, height=HEIGHT, T_sv=T_sv)
    T_world_vehicle_map = drive.T_world_vehicle[12]
    T_world_vehicle_live = T_world_vehicle_map @ _planar(0.0, LATERAL, YAW)
    T_vs = np.linalg.inv(T_sv)
    return world, calib, T_world_vehicle_map @ T_vs, T_world_vehicle_live @ T_vs


WORLD, CALIB, T_WORLD_MAP, T_WORLD_LIVE = _scene()
T_MAP_LIVE = np.linalg.inv(T_WORLD_MAP) @ T_WORLD_LIVE


@pytest.fixture(scope="module")
def views():
    return View(WORLD, T_WORLD_MAP, CALIB), View(WORLD, T_WORLD_LIVE, CALIB)


def _live_keypoints(live: View) -> np.ndarray:
    """(N, 2) one keypoint per CELL × CELL cell, at an integer pixel near its centre, with a surface."""
    v, u = np.mgrid[CELL // 2:HEIGHT:CELL, CELL // 2:WIDTH:CELL]
    uv = np.stack([u.ravel(), v.ravel()], -1)
    return uv[live.surface[uv[:, 1], uv[:, 0]]].astype(np.float32)


def _features(desc_map: np.ndarray, uv: np.ndarray) -> Features:
    uv = jnp.asarray(uv, jnp.float32)
    desc = descriptors_lib.sample_descriptors((jnp.asarray(desc_map),), uv)
    return Features(keypoints=uv, descriptors=desc, scores=jnp.ones(uv.shape[0], jnp.float32))


def _errors(T_est):
    lon, lat, head = path_errors(jnp.asarray(T_est, jnp.float32), jnp.asarray(T_MAP_LIVE, jnp.float32),
                                 jnp.asarray(CALIB.T_sv, jnp.float32))
    return float(lon), float(lat), math.degrees(float(head))


def _estimated_offset(T_est):
    """(lateral m, yaw °) of the estimated live vehicle in the map vehicle frame."""
    V = np.linalg.inv(CALIB.T_sv) @ np.asarray(T_est, np.float64) @ CALIB.T_sv
    return V[1, 3], math.degrees(math.atan2(V[1, 0], V[0, 0]))


def _run_dense(map_view: View, live_view: View, kind: str, temperature: float):
    map_desc = map_view.descriptor_map(kind)
    live_desc = live_view.descriptor_map(kind)
    uv = _live_keypoints(live_view)
    live = _features(live_desc, uv)
    map_dense = DenseFeatures(features=_features(map_desc, uv), descriptor_maps=(jnp.asarray(map_desc),),
                              score_map=jnp.ones((HEIGHT, WIDTH), jnp.float32))
    run = jax.jit(lambda m, l, dm, dl, key: localize_dense(m, l, dm, dl, CALIB, key, settings=SETTINGS,
                                                           temperature=temperature))
    estimate = run(map_dense, live, jnp.asarray(map_view.disparity), jnp.asarray(live_view.disparity),
                   jax.random.PRNGKey(0))
    return estimate, live, map_dense


def test_identity_is_far_from_the_truth():
    """The reference point of the assertions below: not moving at all is 0.5 m / 3° off."""
    _, lat, head = _errors(np.eye(4))
    assert abs(lat) == pytest.approx(LATERAL, rel=0.01)
    assert abs(head) == pytest.approx(3.0, rel=0.01)
    assert _estimated_offset(T_MAP_LIVE) == pytest.approx((LATERAL, 3.0), abs=1e-6)


@pytest.mark.parametrize("temperature", TEMPERATURES)
def test_dense_localization_recovers_offset_with_ideal_descriptors(views, temperature):
    map_view, live_view = views
    estimate, live, map_dense = _run_dense(map_view, live_view, "scene", temperature)
    lon, lat, head = _errors(estimate.T_ts)
    est_lat, est_yaw = _estimated_offset(estimate.T_ts)
    # Diagnostics: how far the dense matches are from the true projection of each live point.
    match = matching.dense_match(live.descriptors, map_dense.descriptor_maps, temperature,
                                 SETTINGS.dense_stride, SETTINGS.dense_radius,
                                 trg_valid=jnp.asarray(np.isfinite(map_view.disparity)))
    kp = np.asarray(live.keypoints).astype(int)
    true_uv, visible = map_view.project(live_view.points[kp[:, 1], kp[:, 0]])
    offset = (np.asarray(match.uv) - true_uv)[visible]
    err = np.linalg.norm(offset, axis=-1)
    bias = np.median(offset[err < 2.0], axis=0)
    print(f"ideal tau {temperature}: lon {lon:+.4f} m lat {lat:+.4f} m head {head:+.4f} deg; est lateral {est_lat:.4f} m "
          f"yaw {est_yaw:.3f} deg; inliers {int(estimate.num_inliers)}/{len(kp)} success {bool(estimate.success)}; "
          f"match error px median {np.median(err):.3f} p90 {np.percentile(err, 90):.3f} "
          f"<1px {np.mean(err < 1):.3f} bias {bias.round(3)} (visible {visible.sum()})")
    assert bool(estimate.success)
    # The matches land on the true projections: sub-pixel, and without a convention shift (a
    # half-pixel offset would tilt the yaw by only ~0.2°, under the pose tolerance below).
    assert np.mean(err < 1.0) > 0.8
    assert np.median(err) < 0.5
    assert np.all(np.abs(bias) < 0.1)
    assert int(estimate.num_inliers) > 0.7 * visible.sum()
    assert abs(lat) < 0.03
    assert abs(head) < 0.3
    assert est_lat == pytest.approx(LATERAL, rel=0.1)


def test_image_position_descriptors_do_not_localize(views):
    """Negative control: descriptors of (u, v), not of the scene, give (nearly) the identity."""
    map_view, live_view = views
    estimate, _, _ = _run_dense(map_view, live_view, "image", TEMPERATURES[0])
    lon, lat, head = _errors(estimate.T_ts)
    est_lat, _ = _estimated_offset(estimate.T_ts)
    print(f"control: lon {lon:+.4f} m lat {lat:+.4f} m head {head:+.4f} deg; est lateral {est_lat:.4f}; "
          f"inliers {int(estimate.num_inliers)} success {bool(estimate.success)}")
    assert (abs(lat) > 0.3) or not bool(estimate.success)


def test_sparse_localization_recovers_offset_with_ideal_descriptors(views):
    map_view, live_view = views
    uv_live = _live_keypoints(live_view)
    kp = uv_live.astype(int)
    uv_map, visible = map_view.project(live_view.points[kp[:, 1], kp[:, 0]])
    live = _features(live_view.descriptor_map("scene"), uv_live)
    map_features = _features(map_view.descriptor_map("scene"), uv_map[visible])
    run = jax.jit(lambda m, l, dm, dl, key: localize(m, l, dm, dl, CALIB, key, settings=SETTINGS))
    estimate = run(map_features, live, jnp.asarray(map_view.disparity), jnp.asarray(live_view.disparity),
                   jax.random.PRNGKey(0))
    lon, lat, head = _errors(estimate.T_ts)
    est_lat, est_yaw = _estimated_offset(estimate.T_ts)
    print(f"sparse: lon {lon:+.4f} m lat {lat:+.4f} m head {head:+.4f} deg; est lateral {est_lat:.4f} "
          f"yaw {est_yaw:.3f}; inliers {int(estimate.num_inliers)}/{visible.sum()} success {bool(estimate.success)}")
    assert bool(estimate.success)
    assert abs(lat) < 0.03
    assert abs(head) < 0.3
    assert est_lat == pytest.approx(LATERAL, rel=0.1)


def test_cycle_check_keeps_consistent_matches_and_needs_the_live_maps(views):
    import dataclasses

    map_view, live_view = views
    uv = _live_keypoints(live_view)
    settings = dataclasses.replace(SETTINGS, cycle_check_px=2.0)

    def run(kind):
        live_desc, map_desc = live_view.descriptor_map(kind), map_view.descriptor_map(kind)
        ones = jnp.ones((HEIGHT, WIDTH), jnp.float32)
        live = DenseFeatures(features=_features(live_desc, uv), descriptor_maps=(jnp.asarray(live_desc),),
                             score_map=ones)
        map_dense = DenseFeatures(features=_features(map_desc, uv), descriptor_maps=(jnp.asarray(map_desc),),
                                  score_map=ones)
        return localize_dense(map_dense, live, jnp.asarray(map_view.disparity), jnp.asarray(live_view.disparity),
                              CALIB, jax.random.PRNGKey(0), settings=settings, temperature=0.01)

    estimate = run("scene")
    lon, lat, head = _errors(estimate.T_ts)
    plain, _, _ = _run_dense(map_view, live_view, "scene", 0.01)
    # Ideal descriptors match both ways: the pose and most inliers survive the check.
    assert bool(estimate.success) and abs(lat) < 0.03 and abs(head) < 0.3
    assert int(estimate.num_inliers) > 0.8 * int(plain.num_inliers)
    # Without the live frame's maps the check cannot run: a clear error, not a silent skip.
    with pytest.raises(ValueError, match="cycle_check_px"):
        localize_dense(DenseFeatures(_features(map_view.descriptor_map("scene"), uv),
                                     (jnp.asarray(map_view.descriptor_map("scene")),), jnp.ones((HEIGHT, WIDTH))),
                       _features(live_view.descriptor_map("scene"), uv), jnp.asarray(map_view.disparity),
                       jnp.asarray(live_view.disparity), CALIB, jax.random.PRNGKey(0), settings=settings)


def test_dense_search_around_a_pose_prior(views):
    """A prior near the true pose lets a 4 px window and a 0.2 m / 1° bound find it; the keyframe
    prior (identity), 0.5 m / 3° away, cannot under the same window and bound. The cycle check's way
    back is searched around the match moved back by the prior's flow, so it keeps the matches."""
    import dataclasses

    from selfsup_jax.evaluation.methods import _localize_dense_batch
    from selfsup_jax.geometry import StereoCamera

    map_view, live_view = views
    uv = _live_keypoints(live_view)
    live = _features(live_view.descriptor_map("scene"), uv)
    map_dense = DenseFeatures(features=_features(map_view.descriptor_map("scene"), uv),
                              descriptor_maps=(jnp.asarray(map_view.descriptor_map("scene")),),
                              score_map=jnp.ones((HEIGHT, WIDTH), jnp.float32))
    live_dense = DenseFeatures(features=live, descriptor_maps=(jnp.asarray(live_view.descriptor_map("scene")),),
                               score_map=jnp.ones((HEIGHT, WIDTH), jnp.float32))
    tight = dataclasses.replace(SETTINGS, search_radius_px=4.0, max_translation=0.2, max_rotation_deg=1.0)
    near = T_MAP_LIVE @ _planar(0.05, -0.08, math.radians(0.4))  # a prior 0.1 m / 0.4° off
    disparities = (jnp.asarray(map_view.disparity), jnp.asarray(live_view.disparity))
    for settings, live_input in ((tight, live), (dataclasses.replace(tight, cycle_check_px=1.0), live_dense)):
        est = localize_dense(map_dense, live_input, *disparities, CALIB, jax.random.PRNGKey(0), settings,
                             TEMPERATURES[0], prior=jnp.asarray(near, jnp.float32))
        _, lat, head = _errors(est.T_ts)
        assert bool(est.success) and int(est.num_inliers) > 0.5 * len(uv)
        assert abs(lat) < 0.03 and abs(head) < 0.3
    keyframe = localize_dense(map_dense, live, *disparities, CALIB, jax.random.PRNGKey(0), tight, TEMPERATURES[0],
                              prior=jnp.eye(4))
    assert not bool(keyframe.success)
    # The batched evaluation path with a prior per frame gives the single-frame answer.
    batch = lambda x: jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], x)  # noqa: E731
    cam = StereoCamera(*(jnp.float32(getattr(CALIB, f)) for f in StereoCamera._fields))
    batched, batched_correspondences = _localize_dense_batch(batch(map_dense), batch(live), *(d[None] for d in disparities), cam,
                                       jax.random.PRNGKey(0)[None], jnp.asarray(near, jnp.float32)[None],
                                       settings=tight, temperature=TEMPERATURES[0], eps=1e-6)
    single = localize_dense(map_dense, live, *disparities, cam, jax.random.PRNGKey(0), tight, TEMPERATURES[0],
                            prior=jnp.asarray(near, jnp.float32))
    np.testing.assert_allclose(np.asarray(batched.T_ts)[0], np.asarray(single.T_ts), atol=1e-4)
    # ... and hands the tracker the correspondences that single frame's pose came from.
    from selfsup_jax.localization.localize import dense_correspondences
    own = dense_correspondences(map_dense, live, *disparities, cam, tight, TEMPERATURES[0],
                                prior=jnp.asarray(near, jnp.float32))
    for got, want in zip(batched_correspondences, own):
        if want is None:  # the optional information matrices (off)
            assert got is None
            continue
        np.testing.assert_allclose(np.asarray(got)[0], np.asarray(want), atol=1e-5)
    # With the match information on, the batched path carries the same (u, v) information matrices,
    # symmetric and positive definite, where the single frame has them.
    informed = dataclasses.replace(tight, match_information=True)
    _, batched_info = _localize_dense_batch(batch(map_dense), batch(live), *(d[None] for d in disparities), cam,
                                            jax.random.PRNGKey(0)[None], jnp.asarray(near, jnp.float32)[None],
                                            settings=informed, temperature=TEMPERATURES[0], eps=1e-6)
    own_info = dense_correspondences(map_dense, live, *disparities, cam, informed, TEMPERATURES[0],
                                     prior=jnp.asarray(near, jnp.float32)).information
    got_info = np.asarray(batched_info.information)[0]
    np.testing.assert_allclose(got_info, np.asarray(own_info), atol=1e-4)
    np.testing.assert_allclose(got_info, np.swapaxes(got_info, -1, -2), atol=1e-5)
    assert np.all(np.linalg.eigvalsh(got_info) >= 0.1 - 1e-4)
