"""Fabric measurements: the bending length of a cantilever test (Peirce 1930; ASTM D1388).

A strip clamped flat with an overhang L sags under its weight; its chord angle theta (from the
clamp edge to the free end, below horizontal) gives the bending length c = (G / w)^(1/3), the
flexural rigidity G over the weight per unit length w, through the heavy elastica

    G theta''(s) = -w (L - s) cos theta(s),   theta(0) = 0 (clamped),  theta'(L) = 0 (free end).

`bending_length` inverts it exactly (to the discretisation); Peirce's closed form `peirce` is
accurate near theta = 41.5 degrees (L = 2c) only. Cotton shirting and knits measure about
c = 1.5-3 cm. `bench/cantilever.py` runs the test in the simulator.
"""
import functools
import math

import numpy as np

ELASTICA_SEGMENTS = 200  # links of the discrete elastica


def elastica_chord_angles(ratios: np.ndarray, segments: int = ELASTICA_SEGMENTS) -> np.ndarray:
    """Chord angles (rad) of heavy elasticas clamped flat, for overhang / bending length L / c."""
    h = 1.0 / segments
    return np.array([math.atan2(h * np.sin(theta).sum(), h * np.cos(theta).sum())
                     for theta in elastica_link_angles(ratios, segments)])


def elastica_link_angles(ratios: np.ndarray, segments: int = ELASTICA_SEGMENTS) -> list[np.ndarray]:
    """The shapes of heavy elasticas clamped flat, for overhang / bending length L / c: each the
    angles (rad, below horizontal) of its `segments` links, from the clamp to the free end.

    The strip is `segments` rigid links of angles theta_i below horizontal; the stable shape is the
    minimum of bending plus gravitational energy, whose gradient is the discrete elastica
    (c^3 / h) (2 theta_i - theta_{i-1} - theta_{i+1}) = h^2 (n - i + 1/2) cos theta_i (L = 1,
    theta_0 = 0, free end). Newton's method, continued from each ratio to the next (ascending)."""
    n, h = segments, 1.0 / segments
    beyond = h * h * (n - np.arange(1, n + 1) + 0.5)  # lever arm of the weight beyond each link
    laplacian = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    laplacian[-1, -1] = 1.0  # free end: no link beyond the last
    theta, angles = np.zeros(n), []
    for ratio in np.asarray(ratios, dtype=np.float64):
        stiffness = 1.0 / ratio ** 3 / h  # c^3 / h with L = 1
        for _ in range(100):
            residual = stiffness * laplacian @ theta - beyond * np.cos(theta)
            jacobian = stiffness * laplacian + np.diag(beyond * np.sin(theta))
            step = np.linalg.solve(jacobian, residual)
            theta = theta - np.clip(step, -0.2, 0.2)
            if np.abs(step).max() < 1e-12:
                break
        angles.append(theta.copy())
    return angles


RATIOS = np.geomspace(0.2, 12.0, 100)  # L / c, ascending: the range a strip can measure


@functools.lru_cache(maxsize=1)
def ratio_angles() -> np.ndarray:
    """The chord angles of RATIOS (computed once, on first use)."""
    return elastica_chord_angles(RATIOS)


def bending_length(overhang: float, chord_angle: float) -> float | None:
    """The c (m) whose elastica has this chord angle (rad) at this overhang; None where the strip
    hangs more steeply than an elastica of c = L / 12 (softer than this overhang can measure)."""
    angles = ratio_angles()
    if not angles[0] <= chord_angle <= angles[-1]:
        return None
    return overhang / float(np.interp(chord_angle, angles, RATIOS))


def peirce(overhang: float, chord_angle: float) -> float | None:
    """Peirce's closed form (None past 90 degrees, where it has no meaning)."""
    if not 0 < chord_angle < math.pi / 2:
        return None
    return overhang * (math.cos(chord_angle / 2) / (8 * math.tan(chord_angle))) ** (1 / 3)


