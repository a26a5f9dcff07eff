"""The lighting-gap curriculum (`training.curriculum`) and the batches it admits."""

import math

import numpy as np
import pytest

from selfsup_jax.data import Dataset, Experience, StereoCalibration
from selfsup_jax.data.experience import mean_brightness, write_image
from selfsup_jax.data.pairs import Pairs
from selfsup_jax.place_recognition.pipeline import darkest_experience
from selfsup_jax.training import curriculum as curriculum_lib
from selfsup_jax.training.data import training_rows

CALIB = StereoCalibration(fu=50.0, fv=50.0, cu=15.5, cv=7.5, baseline=0.24, width=32, height=16)
BRIGHTNESS = {"noon": 200.0, "dusk": 170.0, "night": 15.0}


def _constant_drive(root, name, value, n=5):
    paths = []
    (root / name).mkdir()
    for k in range(n):
        path = root / name / f"{k}.png"
        write_image(path, np.full((CALIB.height, CALIB.width, 3), value, np.uint8))
        paths.append(path)
    return Experience(name, CALIB, paths, paths, np.arange(n, dtype=float))


def _pairs():
    """Twelve rows: noon-dusk, noon-night, dusk-night, noon-dusk, ... (frame i on both sides)."""
    kinds = [("noon", "dusk"), ("noon", "night"), ("dusk", "night")]
    return Pairs.from_rows([(kinds[i % 3][0], i, kinds[i % 3][1], i, 0.0, 1) for i in range(12)])


def test_mean_brightness_and_the_darkest_drive_from_the_images(tmp_path):
    dataset = Dataset(tuple(_constant_drive(tmp_path, n, v) for n, v in [("noon", 200), ("night", 15), ("dusk", 170)]))
    assert mean_brightness(dataset) == {"noon": 200.0, "night": 15.0, "dusk": 170.0}
    assert darkest_experience(dataset) == 1


def test_lighting_gap_is_the_log_brightness_difference():
    gap = curriculum_lib.lighting_gap(_pairs(), BRIGHTNESS)
    expected = {0: math.log(201 / 171), 1: math.log(201 / 16), 2: math.log(171 / 16)}
    np.testing.assert_allclose(gap, [expected[i % 3] for i in range(12)], rtol=1e-12)


def test_share_ramps_linearly_to_the_whole_manifest():
    c = curriculum_lib.Curriculum(np.arange(8), start_share=0.25, ramp_steps=100)
    assert [c.share(s) for s in (0, 50, 100, 400)] == pytest.approx([0.25, 0.625, 1.0, 1.0])
    assert [c.admitted(s) for s in (0, 1, 50, 100, 400)] == [2, 2, 5, 8, 8]
    with pytest.raises(ValueError, match="start_share"):
        curriculum_lib.Curriculum(np.arange(8), start_share=0.0, ramp_steps=100)
    with pytest.raises(ValueError, match="ramp_steps"):
        curriculum_lib.Curriculum(np.arange(8), start_share=0.5, ramp_steps=0)


def test_batches_hold_similar_light_first_and_every_pair_after_the_ramp():
    pairs = _pairs()
    order = np.argsort(curriculum_lib.lighting_gap(pairs, BRIGHTNESS), kind="stable")
    c = curriculum_lib.Curriculum(order, start_share=1 / 3, ramp_steps=1000)
    dataset = None  # no temporal pairs: the manifest alone

    def kinds(steps):
        return {(s, t) for step in steps for s, _, t, _ in training_rows(step, 2, pairs, dataset, 0, curriculum=c)}

    assert kinds(range(0, 40)) == {("noon", "dusk")}
    assert ("noon", "night") not in kinds(range(0, 300))  # noon-night (gap 2.53) enters after dusk-night (2.37)
    late = {r for step in range(1000, 1100) for r in training_rows(step, 2, pairs, dataset, 0, curriculum=c)}
    assert len(late) == 12  # every manifest row once the ramp is over
    # Without a curriculum, the same call draws from the whole manifest from the start.
    assert kinds(range(0, 40)) != {(s, t) for step in range(40) for s, _, t, _ in training_rows(step, 2, pairs, None, 0)}
