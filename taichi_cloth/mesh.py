"""What the simulator derives from a garment's rest mesh, once per `ClothSim`, in NumPy: the
graph-coloured distance constraints, lumped masses, each particle's two-ring of mesh neighbours,
the triangle corners the tether distances are propagated over, and the rest-pose patches of the
neighbour lists' patch bound. Also `edge_strains`, the stretch measure of any positions.
"""
import typing

import numpy as np

if typing.TYPE_CHECKING:
    from .garments import Garment

MAX_COLORS = 63  # colours of the constraint graph at most (one bit each in a Python int)


class DistanceConstraints(typing.NamedTuple):
    """Stretch constraints (mesh edges) and bending constraints (the two vertices opposite each
    interior edge), sorted by colour: colour k is pairs[offsets[k]:offsets[k+1]]."""
    pairs: np.ndarray        # (C, 2) int32 particle indices
    rest_length: np.ndarray  # (C,) float32, m
    compliance: np.ndarray   # (C,) float32, m/N: stretch_compliance or bend_compliance
    bending: np.ndarray      # (C,) int32, 1 for a bending constraint, 0 for stretch
    offsets: np.ndarray      # (colours + 1,) int64


def distance_constraints(garment: "Garment", stretch_compliance: float,
                         bend_compliance: float) -> DistanceConstraints:
    """Stretch then bending constraints, coloured together (see `color_constraints`): within a
    colour they keep that order, so a sweep in colour order is one fixed Gauss-Seidel order."""
    rest = garment.rest_positions.astype(np.float64)
    stretch, bend = garment.edges(), garment.bending_pairs()
    pairs = np.concatenate([stretch, bend]).astype(np.int32)
    compliance = np.concatenate([np.full(len(stretch), stretch_compliance),
                                 np.full(len(bend), bend_compliance)])
    bending = np.concatenate([np.zeros(len(stretch), np.int32), np.ones(len(bend), np.int32)])
    order, offsets = color_constraints(pairs, garment.n_particles)
    pairs = pairs[order]
    rest_length = np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1).astype(np.float32)
    return DistanceConstraints(pairs, rest_length, compliance[order].astype(np.float32), bending[order],
                               offsets)


def color_constraints(pairs: np.ndarray, n_particles: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy graph colouring: no two constraints of one colour share a particle.

    Returns (order, offsets): constraints sorted by colour, and colour c = order[offsets[c]:offsets[c+1]].
    """
    used = [0] * n_particles  # bit k set: the particle already has a constraint of colour k
    colors = np.empty(len(pairs), dtype=np.int64)
    for c, (i, j) in enumerate(pairs.tolist()):
        free = ~(used[i] | used[j])
        k = (free & -free).bit_length() - 1  # lowest free colour
        if k >= MAX_COLORS:
            raise ValueError(f"constraint graph needs more than {MAX_COLORS} colours")
        colors[c] = k
        used[i] |= 1 << k
        used[j] |= 1 << k
    order = np.argsort(colors, kind="stable")
    offsets = np.searchsorted(colors[order], np.arange(colors.max() + 2))
    return order, offsets


def particle_masses(garment: "Garment", density: float) -> np.ndarray:
    """Each particle carries a third of the area of its triangles (lumped mass, kg)."""
    p = garment.rest_positions.astype(np.float64)
    f = garment.faces
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    mass = np.zeros(len(p))
    for k in range(3):
        np.add.at(mass, f[:, k], density * area / 3.0)
    mass[mass <= 0] = mass[mass > 0].mean()
    return mass


def two_ring(edges: np.ndarray, n_particles: int) -> np.ndarray:
    """(N, R) sorted indices of each particle's mesh neighbours up to two edges away, padded with
    n_particles. Self-collision ignores these pairs: they are held apart by the mesh itself."""
    adjacent = [set() for _ in range(n_particles)]
    for i, j in edges.tolist():
        adjacent[i].add(j)
        adjacent[j].add(i)
    rings = []
    for i in range(n_particles):
        ring = set(adjacent[i])
        for j in adjacent[i]:
            ring |= adjacent[j]
        ring.discard(i)
        rings.append(sorted(ring))
    width = max(1, max(len(r) for r in rings))
    table = np.full((n_particles, width), n_particles, dtype=np.int32)
    for i, ring in enumerate(rings):
        table[i, :len(ring)] = ring
    return table


def triangle_corners(rest: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle corner c with the opposite edge (a, b), in the triangle's own plane: a at the
    origin, b at (l_ab, 0), c at (c_x, c_y > 0). Returns ids (3F, 3) = (a, b, c) and shapes
    (3F, 5) = (l_ab, c_x, c_y, l_ac, l_bc), for `Grippers.compute_tethers`."""
    ids = np.concatenate([faces[:, [1, 2, 0]], faces[:, [2, 0, 1]], faces[:, [0, 1, 2]]]).astype(np.int32)
    a, b, c = (rest[ids[:, k]] for k in range(3))
    l_ab, l_ac, l_bc = (np.linalg.norm(u, axis=1) for u in (b - a, c - a, c - b))
    c_x = np.einsum("ij,ij->i", c - a, b - a) / np.maximum(l_ab, 1e-12)
    c_y = np.sqrt(np.maximum(l_ac ** 2 - c_x ** 2, 0.0))
    return ids, np.stack([l_ab, c_x, c_y, l_ac, l_bc], axis=1).astype(np.float32)


def rest_patches(garment: "Garment", size: float) -> np.ndarray:
    """(N,) patch of each particle, 0..P-1: squares of side `size` (m) of the rest pose, the back
    layer apart from the front layer and the seam."""
    rest = garment.rest_positions.astype(np.float64)
    cell = np.floor(rest[:, :2] / size).astype(np.int64)
    side = (np.asarray(garment.layer) == 0).astype(np.int64)
    _, patch = np.unique(np.stack([cell[:, 0], cell[:, 1], side], axis=1), axis=0, return_inverse=True)
    return patch.reshape(-1)


def central_particle(garment: "Garment") -> int:
    """The particle nearest to the middle of the rest pose."""
    rest = garment.rest_positions.astype(np.float64)
    return int(np.argmin(np.linalg.norm(rest - rest.mean(axis=0), axis=1)))


def edge_strains(garment: "Garment", x: np.ndarray) -> np.ndarray:
    """(..., E) relative stretch |x_i - x_j| / L - 1 of each mesh edge, in `garment.edges()` order,
    for positions x (..., N, 3)."""
    e, rest = garment.edges(), garment.rest_positions
    rest_length = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    return np.linalg.norm(x[..., e[:, 0], :] - x[..., e[:, 1], :], axis=-1) / rest_length - 1.0
