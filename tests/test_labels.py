"""policy/labels.py: the Kabsch fit in the table plane and the two stage 1 labels, on exact cases."""
import numpy as np
import pytest

from policy.labels import DEFORMABLE_WEIGHT, DISTANCE_UNIT, RIGID_WEIGHT, canonical_distance, rigid_fit, step_label


def square(n: int = 5, side: float = 0.4) -> np.ndarray:
    """A flat n x n grid (N, 3), centred at the origin."""
    u = np.linspace(-side / 2, side / 2, n)
    x, y = np.meshgrid(u, u)
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)


def turned(points: np.ndarray, angle: float, shift) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = points.copy()
    out[:, :2] = points[:, :2] @ np.array([[c, -s], [s, c]]).T + np.asarray(shift)
    return out


def test_rigid_fit_undoes_a_rotation_and_translation_exactly():
    rest = square()
    for angle in (0.0, 0.3, -2.0, np.pi):
        moved = turned(rest, angle, (0.25, -0.1))
        rotation, translation = rigid_fit(moved, rest)
        np.testing.assert_allclose(moved[:, :2] @ rotation.T + translation, rest[:, :2], atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)  # a rotation, never a reflection


def test_rigid_fit_never_reflects_a_mirrored_cloth():
    rest = square()
    mirrored = rest.copy()
    mirrored[:, 0] *= -1  # the best fit with a reflection would be exact; a rotation cannot be
    mirrored[:, 1] *= 0.5
    rotation, _ = rigid_fit(mirrored, rest)
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_canonical_distance_exact_cases():
    rest, area = square(), 0.16
    scale = np.sqrt(area) * DISTANCE_UNIT
    assert canonical_distance(rest, rest, area) == pytest.approx({"deformable": 0.0, "rigid": 0.0, "total": 0.0},
                                                                 abs=1e-12)
    # moved rigidly: nothing deformable, the rigid part is the mean distance the fit moves each particle
    shifted = turned(rest, 0.0, (0.3, 0.4))
    d = canonical_distance(shifted, rest, area)
    assert d["deformable"] == pytest.approx(0.0, abs=1e-12) and d["rigid"] == pytest.approx(0.5 / scale)
    assert d["total"] == pytest.approx(RIGID_WEIGHT * 0.5 / scale)
    # lifted 5 cm in place: the fit (in the table plane) leaves it, all of it deformable
    lifted = rest + [0.0, 0.0, 0.05]
    d = canonical_distance(lifted, rest, area)
    assert d["deformable"] == pytest.approx(0.05 / scale) and d["rigid"] == pytest.approx(0.0, abs=1e-12)
    assert d["total"] == pytest.approx(DEFORMABLE_WEIGHT * 0.05 / scale)


def test_step_labels_reward_getting_closer_to_flat():
    rest, area = square(), 0.16
    folded = rest.copy()
    right = folded[:, 0] > 0
    folded[right, 0] *= -1  # the right half folded over the left
    folded[right, 2] = 0.01
    better = step_label("canonical", folded, rest, rest, area, 0.5, 1.0)
    assert better == pytest.approx(canonical_distance(folded, rest, area)["total"]) and better > 0
    assert step_label("canonical", rest, folded, rest, area, 1.0, 0.5) == pytest.approx(-better)
    assert step_label("coverage", folded, rest, rest, area, 0.5, 0.8) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="label must be one of"):
        step_label("area", folded, rest, rest, area, 0.5, 0.8)
