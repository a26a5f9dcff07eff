"""SeqSLAM against an independent loop-based NumPy implementation (float64) and on real data."""

import fractions
import math

import cv2
import numpy as np
import pytest

from selfsup_jax.place_recognition import (
    difference_matrix,
    enhance_contrast,
    patch_normalize,
    preprocess,
    preprocess_experience,
    select_matches,
    seqslam,
    seqslam_preprocessed,
    sequence_scores,
)

VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)


# ---------------------------------------------------------------- NumPy reference (loops, float64)

def np_preprocess(images, size=(64, 32), patch=8):
    out = []
    for image in images:
        x = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
        grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) if x.ndim == 3 else x
        small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float64)
        norm = np.zeros_like(small)
        for r in range(0, small.shape[0], patch):
            for c in range(0, small.shape[1], patch):
                p = small[r:r + patch, c:c + patch]
                if p.std() > 1e-5 * abs(p.mean()) + 1e-8:
                    norm[r:r + patch, c:c + patch] = (p - p.mean()) / p.std()
        out.append(norm)
    return np.stack(out)


def np_difference(ref, qry):
    d = np.zeros((len(ref), len(qry)))
    for i in range(len(ref)):
        for j in range(len(qry)):
            d[i, j] = np.mean(np.abs(ref[i].astype(np.float64) - qry[j].astype(np.float64)))
    return d


def np_enhance(d, window=10):
    z = np.zeros_like(d, dtype=np.float64)
    n = d.shape[0]
    for i in range(n):
        rows = d[max(0, i - window // 2):min(n - 1, i + window // 2) + 1].astype(np.float64)
        for j in range(d.shape[1]):
            col = rows[:, j]
            sd = col.std(ddof=1) if len(col) > 1 else 0.0
            z[i, j] = (d[i, j] - col.mean()) / sd if sd > 1e-5 * abs(col.mean()) else 0.0
    return z - z.min()


def np_offset(v, k):
    """Nearest integer to v * k in exact decimal arithmetic, halves away from zero."""
    x = fractions.Fraction(str(v)) * k
    return int(math.copysign(math.floor(abs(x) + fractions.Fraction(1, 2)), x))


def np_scores(e, ds=10, velocities=VELOCITIES):
    nr, nq = e.shape
    h = ds // 2
    s = np.full((nr, nq), np.inf)
    for j in range(h, nq - h):
        for i in range(nr):
            for v in velocities:
                rows = [i + np_offset(v, k) for k in range(-h, h + 1)]
                if min(rows) >= 0 and max(rows) < nr:
                    total = sum(e[r, j + k] for r, k in zip(rows, range(-h, h + 1)))
                    s[i, j] = min(s[i, j], total)
    return s


def np_select(s, rwindow=10):
    nr, nq = s.shape
    matches = np.full(nq, -1)
    ratios = np.full(nq, np.inf)
    for j in range(nq):
        col = s[:, j]
        if not np.isfinite(col).any():
            continue
        b = int(np.argmin(col))
        others = [col[i] for i in range(nr) if abs(i - b) > rwindow]
        second = min(others) if others else np.inf
        matches[j] = b
        ratios[j] = 1.0 if second == 0 else col[b] / second
    return matches, ratios


def assert_inf_pattern_equal(actual, expected):
    actual = np.asarray(actual)
    assert not np.isnan(actual).any()
    np.testing.assert_array_equal(np.isinf(actual), np.isinf(expected))
    finite = np.isfinite(expected)
    np.testing.assert_allclose(actual[finite], expected[finite], rtol=1e-4, atol=1e-4)


def route_images(n, seed, height=48, width=96):
    """Smoothly changing RGB uint8 frames, like a camera moving along a route."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n + 40, height // 4, width // 4, 3))
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 2.0) ** 2)
    smooth = sum(w * base[k:k + n] for k, w in enumerate(kernel)) / kernel.sum()
    big = np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_LINEAR) for f in smooth])
    big = big + 0.3 * rng.normal(size=big.shape)
    return np.clip(128 + 60 * big, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- intermediates

@pytest.mark.parametrize("shape", [(2, 64, 128, 3), (2, 50, 100, 3), (2, 45, 70)])
def test_preprocess_matches_opencv(shape):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=shape, dtype=np.uint8)
    images[0, : shape[1] // 3, : shape[2] // 3] = 77  # flat region -> some flat patches
    if len(shape) == 3:
        images = images.astype(np.float32) / 255.0
    out = np.asarray(preprocess(images))
    expected = np_preprocess(images)
    assert out.shape == (shape[0], 32, 64) and out.dtype == np.float32
    np.testing.assert_allclose(out, expected, atol=2e-4)
    assert (expected[0, :8, :8] == 0).all() and (out[0, :8, :8] == 0).all()


def test_patch_normalize_zero_mean_unit_std():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, size=(2, 16, 24)).astype(np.float32)
    patches = np.asarray(patch_normalize(x, 8)).reshape(2, 2, 8, 3, 8)
    np.testing.assert_allclose(patches.mean(axis=(2, 4)), 0.0, atol=1e-5)
    np.testing.assert_allclose(patches.std(axis=(2, 4)), 1.0, atol=1e-5)


@pytest.mark.parametrize(
    "block_size,query_tile,image_shape", [(1, 1024, (32, 64)), (4, 4, (32, 64)), (64, 2, (10, 10)), (5, 9, (6,))])
def test_difference_matrix_matches_numpy(block_size, query_tile, image_shape):
    rng = np.random.default_rng(2)
    ref = rng.normal(size=(13, *image_shape)).astype(np.float32)
    qry = rng.normal(size=(9, *image_shape)).astype(np.float32)
    out = difference_matrix(ref, qry, block_size, query_tile)
    np.testing.assert_allclose(out, np_difference(ref, qry), rtol=1e-5)


@pytest.mark.parametrize("window,block_size", [(10, 5), (4, 256), (3, 7)])
def test_enhance_contrast_matches_numpy(window, block_size):
    d = np.random.default_rng(3).uniform(0.5, 1.5, size=(17, 6)).astype(np.float32)
    out = np.asarray(enhance_contrast(d, window, block_size))
    np.testing.assert_allclose(out, np_enhance(d, window), rtol=1e-4, atol=1e-4)
    assert out.min() == 0.0


@pytest.mark.parametrize("ds,velocities", [(10, VELOCITIES), (5, (0.5, 1.7)), (4, (1.0,))])
def test_sequence_scores_matches_numpy(ds, velocities):
    e = np.random.default_rng(4).uniform(0, 3, size=(20, 15)).astype(np.float32)
    out = sequence_scores(e, ds, velocities, block_size=6)
    assert_inf_pattern_equal(out, np_scores(e, ds, velocities))


@pytest.mark.parametrize("rwindow,block_size", [(3, 4), (0, 1), (10, 100), (4, 2)])
def test_select_matches_matches_numpy(rwindow, block_size):
    rng = np.random.default_rng(5)
    s = rng.uniform(1, 5, size=(23, 8)).astype(np.float32)
    s[:3] = np.inf
    s[:, 0] = np.inf                  # no line at all -> unmatched
    s[:, 1] = 0.0                     # all equal zero -> ratio 1, first row
    s[:, 2] = np.inf
    s[10:12, 2] = [2.0, 1.0]          # competitor 2.0 only when rwindow == 0, else ratio 0
    s[7, 3] = 0.01                    # a clear minimum near a block edge
    matches, ratios = select_matches(s, rwindow, block_size)
    expected_m, expected_r = np_select(s.astype(np.float64), rwindow)
    np.testing.assert_array_equal(matches, expected_m)
    assert_inf_pattern_equal(ratios, expected_r)
    assert matches[0] == -1 and ratios[1] == 1.0 and ratios[2] == (0.5 if rwindow == 0 else 0.0)


@pytest.mark.parametrize("return_enhanced", [True, False])
def test_seqslam_matches_numpy_pipeline(return_enhanced):
    reference = route_images(32, seed=6)
    query = route_images(27, seed=6)[1:] // 2 + 40  # shifted and darker copy
    result = seqslam(reference, query, block_size=8, rwindow=3, return_enhanced=return_enhanced)
    ref_p, qry_p = np_preprocess(reference), np_preprocess(query)
    d = np_difference(ref_p, qry_p)
    e = np_enhance(d)
    matches, ratios = np_select(np_scores(e), rwindow=3)
    np.testing.assert_allclose(result.difference, d, rtol=1e-4, atol=1e-4)
    if return_enhanced:
        np.testing.assert_allclose(result.enhanced, e, rtol=1e-4, atol=1e-4)
    else:
        assert result.enhanced is None
    np.testing.assert_array_equal(result.matches, matches)
    assert_inf_pattern_equal(result.ratios, ratios)


# ---------------------------------------------------------------- behaviour

def test_constant_images_give_no_nan():
    reference = np.full((25, 40, 80, 3), 90, np.uint8)
    query = np.zeros((20, 40, 80, 3), np.uint8)
    for return_enhanced in (True, False):
        result = seqslam(reference, query, return_enhanced=return_enhanced)
        for name in ("matches", "ratios", "difference", "enhanced"):
            value = getattr(result, name)
            if value is not None:
                assert not np.isnan(np.asarray(value, np.float64)).any(), name
        np.testing.assert_array_equal(result.difference, 0.0)
        matched = np.asarray(result.matches) >= 0
        np.testing.assert_array_equal(matched, (np.arange(20) >= 5) & (np.arange(20) < 15))
        np.testing.assert_array_equal(np.asarray(result.ratios)[matched], 1.0)


@pytest.mark.parametrize("ds", [10, 7])
def test_sequence_ends_unmatched(ds):
    reference = route_images(40, seed=7)
    result = seqslam(reference, reference, ds=ds)
    matches, ratios = np.asarray(result.matches), np.asarray(result.ratios)
    h = ds // 2
    np.testing.assert_array_equal(matches[:h], -1)
    np.testing.assert_array_equal(matches[-h:], -1)
    assert np.isinf(ratios[:h]).all() and np.isinf(ratios[-h:]).all()
    np.testing.assert_array_equal(matches[h:-h], np.arange(h, 40 - h))


def test_time_warped_queries_are_recovered():
    reference = route_images(160, seed=8)
    rng = np.random.default_rng(8)
    speed = 1.0 + 0.18 * np.sin(np.arange(120) / 9.0)  # 0.82 .. 1.18 reference frames per query
    truth = np.round(5 + np.cumsum(speed)).astype(int)
    noisy = reference[truth].astype(np.float64) * 0.7 + 50 + rng.normal(0, 12, size=reference[truth].shape)
    query = np.clip(noisy, 0, 255).astype(np.uint8)
    result = seqslam(reference, query)
    matches = np.asarray(result.matches)
    matched = matches >= 0
    assert matched.sum() == 110
    assert np.mean(np.abs(matches[matched] - truth[matched]) <= 1) >= 0.95


def test_nordland_winter_against_summer(shared_data):
    root = shared_data / "nordland_64x32"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    seasons = {}
    for season in ("summer", "winter"):
        files = sorted((root / season).glob("images-*.png"))
        seasons[season] = ([f.name for f in files], np.stack([cv2.imread(str(f))[..., ::-1] for f in files]))
    assert seasons["summer"][0] == seasons["winter"][0] and len(seasons["summer"][0]) == 1200
    reference, query = (preprocess(seasons[s][1]) for s in ("summer", "winter"))
    enhanced = enhance_contrast(difference_matrix(reference, query, block_size=32))
    place = np.arange(1200)
    # Unmatched queries (-1, the first and last ds//2) count as misses: recall over all 1200.
    # Measured: 0.781 (ds = 10) and 0.884 (ds = 20).
    for ds, minimum in ((10, 0.75), (20, 0.85)):
        matches, _ = select_matches(sequence_scores(enhanced, ds))
        recall = np.mean(np.abs(np.asarray(matches) - place) <= 1)
        assert recall >= minimum, (ds, recall)


# ---------------------------------------------------------------- bad input

def test_different_image_sizes_rejected():
    with pytest.raises(ValueError, match=r"\(4, 40, 80, 3\).*\(4, 48, 80, 3\)"):
        seqslam(np.zeros((4, 40, 80, 3), np.uint8), np.zeros((4, 48, 80, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\(3, 32, 64\).*\(3, 16, 32\)"):
        seqslam_preprocessed(np.zeros((3, 32, 64)), np.zeros((3, 16, 32)))


def test_short_sequences_give_no_matches():
    images = route_images(12, seed=9)
    short_query = seqslam(images, images[:7], ds=10)  # 7 queries < 11-frame window
    np.testing.assert_array_equal(short_query.matches, -1)
    assert np.isinf(np.asarray(short_query.ratios)).all()
    short_reference = seqslam(images[:3], images, ds=10)  # no line fits in 3 rows
    np.testing.assert_array_equal(short_reference.matches, -1)
    assert not np.isnan(np.asarray(short_reference.ratios)).any()


def test_invalid_values_rejected():
    good = np.zeros((12, 32, 64), np.float32)
    bad = good.copy()
    bad[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match="query contains NaN"):
        seqslam_preprocessed(good, bad)
    with pytest.raises(ValueError, match="reference has no frames"):
        seqslam_preprocessed(good[:0], good)
    with pytest.raises(ValueError, match="ds must be"):
        seqslam_preprocessed(good, good, ds=0)
    with pytest.raises(ValueError, match="size"):
        preprocess(np.zeros((1, 40, 80, 3), np.uint8), size=(60, 32))


class FakeExperience:
    def __init__(self, images):
        self.images = images
        self.reads = []

    def __len__(self):
        return len(self.images)

    def left(self, k):
        self.reads.append(k)
        return self.images[k]


def test_preprocess_experience_in_chunks(capsys):
    images = route_images(10, seed=10)
    experience = FakeExperience(images)
    out = preprocess_experience(experience, chunk_size=4, show_progress=True)
    np.testing.assert_allclose(out, np.asarray(preprocess(images)), atol=1e-6)
    assert experience.reads == list(range(10))
    assert "10/10" in capsys.readouterr().err
    images = list(images)
    images[6] = np.zeros((20, 30, 3), np.uint8)
    with pytest.raises(ValueError, match="left image 6 has shape"):
        preprocess_experience(FakeExperience(images))
