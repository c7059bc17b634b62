"""policy/figures.py: TensorBoard scalars read back exactly, the smoothing, the crop box, the curve
figure and its command line."""
import numpy as np
import pytest
from torch.utils.tensorboard import SummaryWriter

from policy import figures


def test_scalars_round_trip_and_curves(tmp_path):
    for name, scale in (("a", 1.0), ("b", 2.0)):
        with SummaryWriter(str(tmp_path / name)) as writer:
            for step in range(0, 50, 5):
                writer.add_scalar("charts/coverage_final", scale * step / 100, step)
            if name == "a":
                writer.add_scalar("losses/value_loss", 0.5, 0)
    steps, values = figures.read_scalars(tmp_path / "b", ["charts/coverage_final", "absent"])["charts/coverage_final"]
    np.testing.assert_array_equal(steps, np.arange(0, 50, 5))
    np.testing.assert_allclose(values, 2 * np.arange(0, 50, 5) / 100, rtol=1e-6)
    out = tmp_path / "curves.png"
    figures.main(["--runs", f"A={tmp_path / 'a'}", f"B={tmp_path / 'b'}@100",
                  "--keys", "charts/coverage_final,losses/value_loss,charts/SPS", "--out", str(out)])
    import cv2
    image = cv2.imread(str(out))
    assert image.shape == (2 * 320, 2 * 520, 3)  # three panels on a 2 x 2 grid
    with pytest.raises(SystemExit, match="no TensorBoard event files"):
        figures.main(["--runs", f"A={tmp_path / 'nowhere'}"])
    with pytest.raises(SystemExit, match="LABEL=RUN_DIR"):
        figures.main(["--runs", str(tmp_path / "a")])


def test_smoothing_is_a_debiased_moving_average():
    np.testing.assert_allclose(figures.smooth(np.array([1.0, 3.0, 3.0]), 0.5),
                               [1.0, (0.25 + 1.5) / 0.75, (0.875 + 1.5) / 0.875])
    np.testing.assert_array_equal(figures.smooth(np.array([4.0, 4.0]), 0.9), [4.0, 4.0])


def test_cloth_box_holds_every_drawn_pixel():
    a, b = np.zeros((100, 100, 3), np.uint8), np.zeros((100, 100, 3), np.uint8)
    a[20:30, 40:45] = 200
    b[60:62, 10:12] = 200
    top, left, side = figures.cloth_box([a, b])
    assert top <= 20 and left <= 10 and top + side >= 62 and left + side >= 45 and side <= 100
    assert figures.cloth_box([np.zeros((8, 8, 3), np.uint8)]) == (0, 0, 8)
