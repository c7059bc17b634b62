"""Stage 1 labels: what one pick-and-place did, as a number to regress.

canonical (default, Cloth Funnels): the distance of the garment to its flat canonical pose, split in
    a deformable part (mean particle distance once the best rigid motion in the table plane is
    undone) and a rigid part (how far that rigid motion moves the particles), each divided by
    sqrt(flat area) and by 0.072, weighted 0.65 / 0.35. The label is the decrease of that distance.
coverage: the coverage gain of the step.
"""
import numpy as np

LABELS = ("canonical", "coverage")
DEFORMABLE_WEIGHT, RIGID_WEIGHT = 0.65, 0.35
DISTANCE_UNIT = 0.072  # the reference's normalisation, after dividing by sqrt(flat area)


def rigid_fit(x: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) in the table plane that best move `x` (N, 3) onto `rest`
    (least squares, Kabsch without reflection)."""
    a, b = x[:, :2].astype(np.float64), rest[:, :2].astype(np.float64)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = (u @ np.diag([1.0, d]) @ vt).T
    return rotation, cb - rotation @ ca


def canonical_distance(x: np.ndarray, rest: np.ndarray, flat_area: float) -> dict:
    """Deformable, rigid and weighted distance of positions `x` (N, 3) to the flat pose `rest`."""
    rotation, translation = rigid_fit(x, rest)
    aligned = x.astype(np.float64).copy()
    aligned[:, :2] = x[:, :2] @ rotation.T + translation
    scale = np.sqrt(flat_area) * DISTANCE_UNIT
    deformable = np.linalg.norm(aligned - rest, axis=1).mean() / scale
    rigid = np.linalg.norm(aligned[:, :2] - x[:, :2], axis=1).mean() / scale
    return {"deformable": float(deformable), "rigid": float(rigid),
            "total": float(DEFORMABLE_WEIGHT * deformable + RIGID_WEIGHT * rigid)}


def step_label(kind: str, before: np.ndarray, after: np.ndarray, rest: np.ndarray, flat_area: float,
               coverage_before: float, coverage_after: float) -> float:
    """The label of one step: larger is better."""
    if kind == "canonical":
        return (canonical_distance(before, rest, flat_area)["total"]
                - canonical_distance(after, rest, flat_area)["total"])
    if kind == "coverage":
        return float(coverage_after - coverage_before)
    raise ValueError(f"label must be one of {LABELS}, got {kind!r}")
