"""The OpenCV plots: files are valid PNGs and data land where the axes say."""

import cv2
import numpy as np
import pytest

from selfsup_jax import atomic, plotting


def test_save_png_round_trip_is_rgb(tmp_path):
    image = np.zeros((10, 20, 3), np.uint8)
    image[..., 0] = 200  # red
    path = plotting.save_png(tmp_path / "a.png", image)
    back = cv2.imread(str(path))[:, :, ::-1]
    np.testing.assert_array_equal(back, image)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_line_plot_draws_the_series_colour_at_its_points():
    x = np.linspace(0, 10, 50)
    image = plotting.line_plot({"a": (x, 2 * x)}, size=(300, 400))
    # The first palette colour must appear on the plot, and only within the axes.
    colour = np.array(plotting.PALETTE[0])
    hits = np.argwhere(np.all(np.abs(image.astype(int) - colour) < 30, axis=-1))
    assert len(hits) > 50
    assert hits[:, 0].min() >= 28 - 1 and hits[:, 1].min() >= 60 - 1


def test_heatmap_keeps_matrix_orientation():
    m = np.zeros((40, 20))
    m[:10] = 1.0  # bright top rows
    image = plotting.heatmap(m)
    body = image[28:28 + 40, 24:24 + 20].astype(int).sum(-1)
    assert body[:10].mean() > body[-10:].mean()


def test_histogram_and_grid_shapes():
    assert plotting.histogram(np.arange(100.0), bins=10, size=(200, 300)).shape == (200, 300, 3)
    tiles = [[np.zeros((8, 12, 3), np.uint8)] * 3] * 2
    grid = plotting.image_grid(tiles, gap=1)
    assert grid.shape == (2 * 9, 3 * 13, 3)


def test_failed_png_write_keeps_the_hint(tmp_path, monkeypatch):
    monkeypatch.setattr(plotting.cv2, "imwrite", lambda name, image: False)
    path = tmp_path / "a.png"
    with pytest.raises(atomic.WriteError) as failure:
        plotting.save_png(path, np.zeros((4, 4, 3), np.uint8))
    assert str(failure.value) == (f"{path}: could not be written (OpenCV could not write the PNG (disk full?)); "
                                  f"nothing was left in its place")
    assert list(tmp_path.iterdir()) == []
