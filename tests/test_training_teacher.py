"""The M-step's teacher: VO priors of temporal pairs, visibility, E-step gating and re-scoring, the
spread and score terms, and a training step with every lever on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import geometry
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data import load_dataset
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.geometry import se3
from selfsup_jax.odometry import chain_odometry
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import losses, parallel, step
from selfsup_jax.training.classical_teacher import ClassicalPose
from selfsup_jax.training.relight import NightRelight
from selfsup_jax.training.state import create_state
from training_data import tiny_config, write_plane_dataset


def _pose(rng, scale=0.3):
    xi = rng.normal(size=6) * np.r_[scale, scale, scale, 0.05, 0.05, 0.05]
    return np.asarray(se3.exp(jnp.asarray(xi, jnp.float32)), np.float64)


def test_odometry_pose_composes_forwards_and_backwards():
    rng = np.random.default_rng(0)
    vo = np.stack([_pose(rng) for _ in range(5)])  # vo[k] = T_{k+1,k}
    # Frame k's pose in a world frame: T_world_k = T_world_{k-1} vo[k-1]^-1.
    T_world = [np.eye(4)]
    for k in range(5):
        T_world.append(T_world[-1] @ np.linalg.inv(vo[k]))
    for a, b in ((0, 3), (4, 1), (2, 2), (5, 0)):
        expected = np.linalg.inv(T_world[b]) @ T_world[a]  # T_ba: frame a into frame b
        np.testing.assert_allclose(data_lib.odometry_pose(chain_odometry(vo), a, b), expected, atol=1e-6)


def test_loader_attaches_the_vo_prior_to_temporal_pairs_only(tmp_path):
    write_plane_dataset(tmp_path / "world", num_frames=5)
    dataset = load_dataset(tmp_path / "world")
    rng = np.random.default_rng(1)
    odometry = {e.name: np.stack([_pose(rng) for _ in range(len(e) - 1)]) for e in dataset}
    np.savez(tmp_path / "correspondences.npz", names=np.asarray(dataset.names),
             **{f"vo_{i}": odometry[e.name] for i, e in enumerate(dataset)})
    read = data_lib.read_odometry(tmp_path / "correspondences.npz")
    loader = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                 DisparityCache(tmp_path / "cache"), odometry=read)
    rows = [("exp_00", 1, "exp_00", 3), ("exp_00", 2, "exp_01", 2), ("exp_01", 4, "exp_01", 0)]
    batch = loader.load_rows(rows)
    assert batch.prior_valid.tolist() == [True, False, True]
    np.testing.assert_allclose(batch.T_ts_prior[0], odometry["exp_00"][2] @ odometry["exp_00"][1], atol=1e-6)
    np.testing.assert_allclose(batch.T_ts_prior[1], np.eye(4))
    expected = np.linalg.inv(odometry["exp_01"][3] @ odometry["exp_01"][2] @ odometry["exp_01"][1]
                             @ odometry["exp_01"][0])
    np.testing.assert_allclose(batch.T_ts_prior[2], expected, atol=1e-5)

    # Re-lighting (every eligible pair): one image of each temporal pair changes, the cross-drive pair
    # and the disparities do not, and the same rows give the same batch.
    relit = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                DisparityCache(tmp_path / "cache"), odometry=read, relight=NightRelight(),
                                relight_fraction=1.0, seed=3)
    a, b = relit.load_rows(rows), relit.load_rows(rows)
    for side in ("source_image", "target_image", "source_disparity", "target_disparity"):
        np.testing.assert_array_equal(getattr(a, side), getattr(b, side))
    changed = [[not np.array_equal(getattr(a, s)[j], getattr(batch, s)[j]) for s in ("source_image", "target_image")]
               for j in range(3)]
    assert [sum(c) for c in changed] == [1, 0, 1], changed
    np.testing.assert_array_equal(a.source_disparity, batch.source_disparity)
    # Only the drives named bright enough are re-lit: exp_00's pair stays as recorded, exp_01's is the
    # same night as above.
    gated = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                DisparityCache(tmp_path / "cache"), odometry=read, relight=NightRelight(),
                                relight_fraction=1.0, seed=3, relit_drives={"exp_01"})
    g = gated.load_rows(rows)
    assert gated.relit_side(rows[0]) is None and gated.relit_side(rows[2]) == relit.relit_side(rows[2])
    for side in ("source_image", "target_image"):
        np.testing.assert_array_equal(getattr(g, side)[:2], getattr(batch, side)[:2])
        np.testing.assert_array_equal(getattr(g, side)[2], getattr(a, side)[2])

    # A classical teacher answers for the cross-drive pair only; a refused answer leaves no prior.
    class Teacher:
        def __init__(self, accept):
            self.accept, self.rows = accept, []

        def pose(self, row, src_image, trg_image, src_disparity, trg_disparity, camera):
            self.rows.append(row)
            assert src_image.shape == trg_image.shape and src_disparity.shape == src_image.shape[:2]
            return ClassicalPose(_pose(np.random.default_rng(9)), self.accept, 50, 60)

    for accept in (True, False):
        teacher = Teacher(accept)
        taught = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                     DisparityCache(tmp_path / "cache"), odometry=read, teacher=teacher)
        t = taught.load_rows(rows)
        assert teacher.rows == [rows[1]]
        assert t.prior_valid.tolist() == [True, accept, True]
        np.testing.assert_allclose(t.T_ts_prior[1], _pose(np.random.default_rng(9)) if accept else np.eye(4),
                                   atol=1e-6)
        np.testing.assert_allclose(t.T_ts_prior[0], batch.T_ts_prior[0], atol=1e-6)

    # Cross-drive re-lighting: the pair the teacher answered for has one image re-lit, and the teacher
    # saw the images as recorded; a refused pair and a drive not named stay as recorded; the temporal
    # pairs are the same nights as with temporal re-lighting alone.
    for accept, drives in ((True, None), (False, None), (True, set())):
        teacher = Teacher(accept)
        seen = []
        teacher.pose = (lambda f: lambda row, a, b, *rest: (seen.append((a.copy(), b.copy())), f(row, a, b, *rest))[1])(
            teacher.pose)
        cross = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                    DisparityCache(tmp_path / "cache"), odometry=read, teacher=teacher,
                                    relight=NightRelight(), relight_fraction=1.0, seed=3, relight_cross_fraction=1.0,
                                    relit_drives=drives)
        c = cross.load_rows(rows)
        np.testing.assert_allclose(seen[0][0] / 255.0, batch.source_image[1], atol=1e-6)
        np.testing.assert_allclose(seen[0][1] / 255.0, batch.target_image[1], atol=1e-6)
        changed = [not np.array_equal(getattr(c, s)[1], getattr(batch, s)[1]) for s in ("source_image", "target_image")]
        assert sum(changed) == (1 if accept and drives is None else 0), (accept, drives, changed)
        if drives is None:
            for side in ("source_image", "target_image"):
                np.testing.assert_array_equal(getattr(c, side)[[0, 2]], getattr(a, side)[[0, 2]])
    # Same-frame re-lit pairs: each re-lit temporal pair becomes its re-lit frame against itself as
    # recorded, with the identity pose; the night is the one the pair would have had anyway.
    same = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                               DisparityCache(tmp_path / "cache"), odometry=read, relight=NightRelight(),
                               relight_fraction=1.0, seed=3, relight_self_fraction=1.0)
    s_batch = same.load_rows(rows)
    for j in (0, 2):
        side = relit.relit_side(rows[j])
        other = "target" if side == "source" else "source"
        frame = rows[j][1] if side == "source" else rows[j][3]
        assert same.effective_row(rows[j]) == (rows[j][0], frame, rows[j][2], frame)
        recorded = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                       DisparityCache(tmp_path / "cache")).load_rows([(rows[j][0], frame, rows[j][0], frame)])
        np.testing.assert_array_equal(getattr(s_batch, f"{other}_image")[j], recorded.source_image[0])
        np.testing.assert_array_equal(getattr(s_batch, f"{side}_image")[j], getattr(a, f"{side}_image")[j])
        np.testing.assert_array_equal(s_batch.T_ts_prior[j], np.eye(4))
    assert same.effective_row(rows[1]) == rows[1]  # a cross-drive pair stays as it is
    np.testing.assert_array_equal(s_batch.source_image[1], batch.source_image[1])
    with pytest.raises(ValueError, match="relight_cross_fraction"):
        data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"), DisparityCache(tmp_path / "cache"),
                            odometry=read, relight_cross_fraction=1.5)

    # The ground-truth-teacher ablation: every pair, within a drive or across, carries its true pose.
    oracle = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                 DisparityCache(tmp_path / "cache"), odometry=read, ground_truth_teacher=True)
    o = oracle.load_rows(rows)
    assert o.prior_valid.tolist() == [True, True, True] and o.T_ts_gt is None
    for j, (s, ks, t, kt) in enumerate(rows):
        T_world_s, T_world_t = dataset[s].ground_truth()[ks], dataset[t].ground_truth()[kt]
        np.testing.assert_allclose(o.T_ts_prior[j], np.linalg.solve(T_world_t, T_world_s), atol=1e-5)


def test_relight_candidates_are_the_drives_bright_enough():
    brightness = {"noon": 115.0, "dusk": 58.0, "dawn": 57.0, "night": 36.0}
    assert data_lib.relight_candidates(brightness, 0.5) == {"noon", "dusk"}  # 57.5 is the line
    assert data_lib.relight_candidates(brightness, 0.0) == set(brightness)
    assert data_lib.relight_candidates(brightness, 1.0) == {"noon"}
    with pytest.raises(ValueError, match="min_share"):
        data_lib.relight_candidates(brightness, 1.5)


def test_the_re_lighting_shares_are_checked_by_their_config_field():
    from selfsup_jax.training.train import _share

    assert _share({"relight_fraction": 0.25}, "relight_fraction") == 0.25 and _share({}, "relight_fraction") == 0.0
    for name in ("relight_fraction", "relight_cross_fraction", "relight_min_brightness"):
        for bad in (-0.1, 1.5, float("nan")):
            with pytest.raises(ValueError, match=f"'train.{name}' must be in"):
                _share({name: bad}, name)
    from selfsup_jax.training.train import _rotation_bounds

    assert _rotation_bounds({}, "relight_self_rotation_deg") == (0.0, 0.0, 0.0)
    assert _rotation_bounds({"r": (1, 4.5, 0)}, "r") == (1.0, 4.5, 0.0)
    for bad in ((1.0, 2.0), (-1.0, 0.0, 0.0), (0.0, 31.0, 0.0), (0.0, float("nan"), 0.0), 3.0, ("a", 0, 0)):
        with pytest.raises(ValueError, match="'train.r' must be three bounds"):
            _rotation_bounds({"r": bad}, "r")


def _camera():
    return geometry.StereoCamera(*(jnp.float32(x) for x in (100.0, 100.0, 31.5, 15.5, 0.5)))


def _corr(p_src, uv_trg, valid_src=None, score=None):
    n = len(p_src)
    camera = _camera()
    uvd = np.asarray(geometry.points_to_stereo(jnp.asarray(p_src, jnp.float32), camera))
    valid_src = np.ones(n, bool) if valid_src is None else valid_src
    return losses.Correspondences(
        uv_src=jnp.asarray(uvd[:, :2]), uv_trg=jnp.asarray(uv_trg, jnp.float32),
        p_src=jnp.asarray(p_src, jnp.float32), p_trg=jnp.zeros((n, 3)), weights=jnp.ones(n),
        valid=jnp.asarray(valid_src), valid_src=jnp.asarray(valid_src), desc_src=jnp.zeros((n, 4)),
        score_src=jnp.full(n, 0.5) if score is None else jnp.asarray(score, jnp.float32))


def test_visible_projections_drop_points_outside_the_view_and_occluded():
    camera = _camera()
    T = np.eye(4)
    T[0, 3] = -0.3
    p_src = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 4.0], [-4.0, 0.0, 5.0], [0.2, 0.0, 10.0]], np.float32)
    # Target disparity: the true one of each projected point, except that point 3 is hidden behind
    # a nearer surface (disparity 12 px at its pixel instead of 5).
    disparity = np.full((32, 64), 0.0, np.float32)
    valid = np.zeros((32, 64), bool)
    p_trg = p_src @ T[:3, :3].T + T[:3, 3]
    uvd = np.stack([100 * p_trg[:, 0] / p_trg[:, 2] + 31.5, 100 * p_trg[:, 1] / p_trg[:, 2] + 15.5,
                    50.0 / p_trg[:, 2]], 1)
    for (u, v, d), hidden in zip(uvd, (False, False, False, True)):
        if 0 <= u < 63 and 0 <= v < 31:
            r, c = int(np.floor(v)), int(np.floor(u))
            disparity[r:r + 2, c:c + 2] = 12.0 if hidden else d
            valid[r:r + 2, c:c + 2] = True
    corr = _corr(p_src, np.zeros((4, 2)))
    uv, visible = losses.visible_projections(jnp.asarray(T, jnp.float32), corr, jnp.asarray(disparity),
                                             jnp.asarray(valid), camera, 1.0)
    np.testing.assert_allclose(uv, uvd[:, :2], atol=1e-3)
    # Point 2 projects outside the image (u < 0), point 3 is occluded.
    assert np.asarray(visible).tolist() == [True, True, False, False]


def test_teacher_uses_the_prior_where_asked_and_gates_e_step_pairs():
    rng = np.random.default_rng(2)
    camera = _camera()
    p_src = np.c_[rng.uniform(-1, 1, 40), rng.uniform(-0.5, 0.5, 40), rng.uniform(4, 8, 40)].astype(np.float32)
    disparity = np.full((32, 64), 0.0, np.float32)
    valid = np.zeros((32, 64), bool)
    corr = _corr(p_src, np.zeros((40, 2)))
    inliers = np.zeros(40, bool)
    inliers[:8] = True
    estimate = geometry.PoseEstimate(jnp.eye(4), jnp.asarray(inliers), jnp.int32(8), jnp.bool_(True))
    settings = losses.LossSettings(min_inlier_ratio=0.25, min_inliers=6)
    # E-step teacher: 8 of 40 valid correspondences are inliers, below the 25 % ratio.
    t = losses.make_teacher(corr, estimate, settings, camera, jnp.asarray(disparity), jnp.asarray(valid))
    assert not bool(t.counts) and not bool(t.from_prior)
    t = losses.make_teacher(corr, estimate, losses.LossSettings(min_inlier_ratio=0.2), camera,
                            jnp.asarray(disparity), jnp.asarray(valid))
    assert bool(t.counts)
    np.testing.assert_array_equal(t.mask, inliers)
    # Prior teacher: every point visible under the identity prior (exact target disparity everywhere).
    uvd = np.asarray(geometry.points_to_stereo(jnp.asarray(p_src), camera))
    for u, v, d in uvd:
        r, c = int(np.floor(v)), int(np.floor(u))
        disparity[r:r + 2, c:c + 2] = d
        valid[r:r + 2, c:c + 2] = True
    t = losses.make_teacher(corr, estimate, settings, camera, jnp.asarray(disparity), jnp.asarray(valid),
                            jnp.eye(4), jnp.bool_(True))
    assert bool(t.counts) and bool(t.from_prior)
    assert int(np.sum(t.mask)) >= 30  # neighbouring points may share a 2x2 patch and disagree


def test_teacher_loss_terms_against_numpy():
    camera = _camera()
    p_src = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 4.0], [-0.3, 0.1, 6.0]], np.float32)
    uvd = np.asarray(geometry.points_to_stereo(jnp.asarray(p_src), camera))
    offsets = np.array([[0.5, 0.0], [3.0, 4.0], [20.0, 0.0]], np.float32)
    score = np.array([0.9, 0.2, 0.6], np.float32)
    corr = _corr(p_src, uvd[:, :2] + offsets, score=score)
    teacher = losses.Teacher(jnp.eye(4), jnp.asarray([True, True, True]), jnp.bool_(True), jnp.bool_(True))
    spread = jnp.asarray([1.0, 2.0, 3.0])
    settings = losses.LossSettings(loss_space="image", loss_cap=10.0, spread_weight=0.5, score_weight=2.0,
                                   score_threshold=2.0)
    loss, terms = losses.teacher_loss(corr, teacher, settings, camera, spread)
    keypoint = np.mean(np.minimum((offsets ** 2).sum(1), 100.0))
    hit = np.array([True, False, False])
    bce = -np.mean(np.where(hit, np.log(score), np.log(1 - score)))
    np.testing.assert_allclose(terms["keypoint"], keypoint, rtol=1e-5)
    np.testing.assert_allclose(terms["spread"], 2.0, rtol=1e-6)
    np.testing.assert_allclose(terms["score"], bce, rtol=1e-5)
    np.testing.assert_allclose(loss, keypoint + 0.5 * 2.0 + 2.0 * bce, rtol=1e-5)
    off = losses.Teacher(jnp.eye(4), jnp.ones(3, bool), jnp.bool_(False), jnp.bool_(False))
    assert float(losses.teacher_loss(corr, off, settings, camera, spread)[0]) == 0.0


def test_offset_term_is_the_squared_mean_error_of_the_close_matches():
    """Against NumPy: the mean (u, v) error of the masked matches within the radius, its square, and the
    gradient 2 mean / n on each of those matches (none on the others), in closed form."""
    rng = np.random.default_rng(5)
    target = rng.uniform(0, 100, (40, 2)).astype(np.float32)
    error = rng.normal(scale=0.8, size=(40, 2)).astype(np.float32) + np.float32([0.4, -0.6])  # planted offset
    error[:6] = [[9.0, -7.0]] * 6  # outliers beyond the radius
    mask = np.ones(40, bool)
    mask[6:10] = False
    match = target + error
    near = mask & ((error ** 2).sum(1) < 9.0)
    mean = error[near].mean(0)
    value, got_mean = losses.offset_term(jnp.asarray(match), jnp.asarray(target), jnp.asarray(mask), 3.0)
    np.testing.assert_allclose(got_mean, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(value, (mean ** 2).sum(), rtol=1e-5)
    assert 0.3 < float(value) < 0.8  # the plant (0.4² + 0.6²), not the outliers' 9² + 7²
    grad = np.asarray(jax.grad(lambda m: losses.offset_term(m, jnp.asarray(target), jnp.asarray(mask), 3.0)[0])(
        jnp.asarray(match)))
    np.testing.assert_allclose(grad[near], np.broadcast_to(2 * mean / near.sum(), (near.sum(), 2)), rtol=1e-4)
    np.testing.assert_array_equal(grad[~near], 0.0)
    # No match close enough: 0, not NaN.
    value, _ = losses.offset_term(jnp.asarray(match), jnp.asarray(target), jnp.zeros(40, bool), 3.0)
    assert float(value) == 0.0
    # In the teacher loss it is added with its weight (the keypoint term unchanged).
    camera = _camera()
    p_src = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 4.0], [-0.3, 0.1, 6.0]], np.float32)
    uvd = np.asarray(geometry.points_to_stereo(jnp.asarray(p_src), camera))
    offsets = np.array([[0.5, 0.0], [3.0, 4.0], [20.0, 0.0]], np.float32)
    corr = _corr(p_src, uvd[:, :2] + offsets)
    teacher = losses.Teacher(jnp.eye(4), jnp.asarray([True, True, True]), jnp.bool_(True), jnp.bool_(True))
    settings = losses.LossSettings(loss_space="image", loss_cap=10.0, offset_weight=2.0, offset_radius=6.0)
    loss, terms = losses.teacher_loss(corr, teacher, settings, camera)
    expected = ((offsets[:2].mean(0)) ** 2).sum()  # the 20 px match is beyond 6 px
    np.testing.assert_allclose(terms["offset"], expected, rtol=1e-5)
    np.testing.assert_allclose([terms["offset_du"], terms["offset_dv"]], offsets[:2].mean(0), rtol=1e-5)
    np.testing.assert_allclose(loss, terms["keypoint"] + 2.0 * expected, rtol=1e-5)
    with pytest.raises(ValueError, match="offset_radius"):
        losses.LossSettings(offset_weight=1.0, offset_radius=0.0)


def test_rescored_inliers_are_those_of_the_returned_pose():
    rng = np.random.default_rng(3)
    n = 200
    T = _pose(rng, 0.5)
    p_src = np.c_[rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(3, 20, n)]
    p_trg = p_src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.08, size=(n, 3))
    p_trg[:100] = np.c_[rng.uniform(-5, 5, 100), rng.uniform(-2, 2, 100), rng.uniform(3, 20, 100)]
    args = (jnp.asarray(p_src, jnp.float32), jnp.asarray(p_trg, jnp.float32), jnp.ones(n), jnp.ones(n, bool),
            jax.random.key(0))
    plain = geometry.ransac_pose(*args, num_hypotheses=64, threshold=0.2)
    rescored = geometry.ransac_pose(*args, num_hypotheses=64, threshold=0.2, rescore=True)
    assert int(rescored.num_inliers) >= int(plain.num_inliers)
    # Property: the returned inliers are the points within the threshold of the refit's first pose...
    residual = np.linalg.norm(p_src @ np.asarray(plain.T_ts)[:3, :3].T + np.asarray(plain.T_ts)[:3, 3] - p_trg,
                              axis=1)
    first_refit = residual < 0.2
    assert first_refit.sum() > plain.num_inliers  # the refit pose explains more points than the hypothesis
    np.testing.assert_array_equal(np.asarray(rescored.inliers), first_refit)
    # ...and the returned pose is the weighted SVD on them.
    expected = geometry.weighted_kabsch(args[0], args[1], jnp.asarray(rescored.inliers, jnp.float32))
    np.testing.assert_allclose(rescored.T_ts, expected, atol=1e-4)


def test_search_centres_are_the_prior_projections_or_the_own_pixel():
    rng = np.random.default_rng(11)
    camera = geometry.StereoCamera(*(jnp.float32(x) for x in (100.0, 110.0, 64.0, 32.0, 0.2)))
    p_src = np.c_[rng.uniform(-2, 2, (6, 2)), rng.uniform(3, 9, 6)].astype(np.float32)
    p_src[5] = [0.0, 0.0, 1.0]  # moved behind the target camera by the prior below
    uv_src = rng.uniform(0, 100, (6, 2)).astype(np.float32)
    valid = np.array([True, True, True, True, False, True])
    T = np.eye(4)
    T[:3, 3] = [0.4, -0.1, -2.0]
    got = np.asarray(losses.search_centres(jnp.asarray(uv_src), jnp.asarray(p_src), jnp.asarray(valid), camera,
                                           jnp.asarray(T, jnp.float32)))
    q = p_src.astype(np.float64) + T[:3, 3]
    expected = np.c_[64.0 + 100.0 * q[:, 0] / q[:, 2], 32.0 + 110.0 * q[:, 1] / q[:, 2]]
    np.testing.assert_allclose(got[:4], expected[:4], rtol=1e-5)
    # No depth, or behind the camera: the point's own pixel; no prior: every point's own pixel.
    np.testing.assert_array_equal(got[4:], uv_src[4:])
    no_prior = losses.search_centres(jnp.asarray(uv_src), jnp.asarray(p_src), jnp.asarray(valid), camera, None)
    np.testing.assert_array_equal(np.asarray(no_prior), uv_src)


def test_train_step_with_every_lever_learns_without_nan(tmp_path):
    write_plane_dataset(tmp_path / "world", num_frames=5)
    dataset = load_dataset(tmp_path / "world")
    # Exact VO of the plane world (frames slide by frame_step px at constant depth), from its geometry.
    calib = dataset[0].calibration
    depth = calib.fu * calib.baseline / 8
    step_m = 3 * depth / calib.fu
    vo = np.tile(np.eye(4), (4, 1, 1))
    vo[:, 0, 3] = -step_m
    odometry = {e.name: vo for e in dataset}
    config = tiny_config(temporal_fraction=0.5, spread_weight=1.0, score_weight=1.0, rescore=True,
                         min_inlier_ratio=0.05, depth_weighting=True, loss_space="image", loss_cap=10.0,
                         offset_weight=10.0)
    config.model.match_valid_only = True
    config.model.match_search_radius = 12.0  # windows centred on the VO prior's projections
    config.model.image_height, config.model.image_width = 64, 128
    settings = losses.settings_from_config(config)
    assert settings.uses_teacher
    state, model, tx = create_state(config, jax.random.key(0))
    mesh = parallel.make_mesh(1)
    fn = step.make_train_step(model, tx, settings, mesh)
    loader = data_lib.PairLoader(dataset, read_pairs(tmp_path / "world" / "pairs_train.csv"),
                                 DisparityCache(tmp_path / "cache"), odometry=odometry)
    batch = loader.load_rows([("exp_00", 1, "exp_00", 2), ("exp_00", 3, "exp_00", 1)])
    np.testing.assert_allclose(batch.T_ts_prior[0][0, 3], -step_m, rtol=1e-5)
    losses_seen = []
    for i in range(6):
        state, metrics = fn(state, parallel.shard_batch(batch, mesh), jax.random.key(i))
        metrics = jax.device_get(metrics)
        assert metrics["skipped"] == 0.0
        assert metrics["prior_pairs_in_loss"] == 2.0
        losses_seen.append(float(metrics["loss"]))
    assert np.all(np.isfinite(losses_seen))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(jax.device_get(state.params)))
    assert losses_seen[-1] < losses_seen[0]


def test_teacher_report_counts_acceptances_and_errors(tmp_path):
    from selfsup_jax.training.train import teacher_report

    write_plane_dataset(tmp_path / "world", num_frames=5)
    dataset = load_dataset(tmp_path / "world")
    pairs = read_pairs(tmp_path / "world" / "pairs_train.csv")
    loader = data_lib.PairLoader(dataset, pairs, DisparityCache(tmp_path / "cache"))
    rows = np.arange(3)
    shift = np.eye(4)
    shift[0, 3] = 0.05  # every accepted answer is 5 cm off along x

    class Teacher:
        def pose(self, row, *args):
            accepted = row != data_lib.manifest_rows(pairs, [1])[0]
            return ClassicalPose(shift if accepted else np.eye(4), accepted, 40, 50)

    T_gt = np.tile(np.eye(4), (3, 1, 1))
    report = teacher_report(Teacher(), loader, rows, T_gt, np.array([True, True, False]))
    assert report["accepted_share"] == pytest.approx(2 / 3)
    assert report["accepted_median_translation_error_m"] == pytest.approx(0.05)
    assert report["accepted_share_within_0.1m"] == 1.0
    assert report["day_accepted_share"] == pytest.approx(1 / 2)


def test_read_odometry_names_the_file_for_a_bare_array(tmp_path):
    from selfsup_jax.data import DataError

    np.save(tmp_path / "vo.npy", np.zeros(3))
    (tmp_path / "vo.npy").rename(tmp_path / "correspondences.npz")
    with pytest.raises(DataError, match="correspondences.npz"):
        data_lib.read_odometry(tmp_path / "correspondences.npz")
    with pytest.raises(DataError, match=r"none\.npz: missing; the stage-1 VO"):
        data_lib.read_odometry(tmp_path / "none.npz")
