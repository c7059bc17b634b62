"""Top-down orthographic rendering and coverage measurement of cloth meshes.

The camera looks straight down on the table (the plane z = 0) and sees a square
workspace of side ``workspace`` centred at the origin. Image convention: pixel
(row, col); col grows with +x, row grows with -y, so image up is +y.

Everything is drawn by one small triangle rasteriser written in Taichi kernels:
for every cloth and triangle, visit the pixels of the triangle's bounding box and
keep those whose centre lies inside the triangle. It is used twice:

* ``Renderer.render``: RGB, depth (height above the table) and mask images.
  The highest cloth point wins each pixel, because the camera looks down.
* ``Renderer.projected_area`` / ``coverage``: the same rasteriser on a finer
  occupancy grid; the covered cells times the cell area give the area the cloth
  covers, seen from above. ``flat_area`` measures a garment's flat rest pose the
  same way, so coverage means one thing everywhere (reward, logging, evaluation).

Every result is deterministic: pixels are combined with order-independent
atomic max operations and cells are counted with integer sums, so the same input
gives bit-identical output however the parallel loops are scheduled.

Taichi must be initialised (``ti.init``) by the caller before a Renderer is built.
"""
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .fields import FieldTree

WORKSPACE = 1.44  # side of the square workspace seen by the camera, metres

EMPTY_DEPTH = -1.0e30  # depth-buffer value of a pixel no triangle covers
NO_TRIANGLE = -1  # winning-triangle id of a pixel no triangle covers
# The second pass looks for the triangle whose height equals the stored maximum.
# Both passes compute the height with the same code, but a compiler may still
# round the two differently; cloth layers are millimetres apart, so accepting
# heights within a micrometre of the top never picks a visibly wrong triangle.
DEPTH_TIE_TOLERANCE = 1.0e-6  # metres
DEPTH, WINNER, COVERAGE = 0, 1, 2  # the stages of `Renderer._rasterise`

LIGHT_DIRECTION = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
AMBIENT = 0.35  # share of the brightness that does not depend on the light
MIN_BRIGHTNESS = 0.2  # keeps every cloth pixel away from the black background
BACK_SIDE_SHADE = 0.65  # back-layer particles (layer 0) are drawn this much darker


@dataclass(frozen=True)
class Camera:
    """Orthographic top-down camera over the square workspace, ``resolution`` pixels a side."""

    resolution: int = 128
    workspace: float = WORKSPACE

    def __post_init__(self) -> None:
        if int(self.resolution) != self.resolution or self.resolution < 1:
            raise ValueError(f"resolution: expected a positive integer, got {self.resolution!r}")
        if not self.workspace > 0:
            raise ValueError(f"workspace: expected a positive side in metres, got {self.workspace!r}")

    @property
    def pixel_size(self) -> float:
        """Side of one pixel, metres."""
        return self.workspace / self.resolution

    def world_to_pixel(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (row, col) of world points; the centre of pixel (0, 0) is (0.0, 0.0)."""
        half = self.workspace / 2
        col = (np.asarray(x, dtype=np.float64) + half) / self.pixel_size - 0.5
        row = (half - np.asarray(y, dtype=np.float64)) / self.pixel_size - 0.5
        return row, col

    def pixel_to_world(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of continuous pixel coordinates; the inverse of ``world_to_pixel``."""
        half = self.workspace / 2
        x = -half + (np.asarray(col, dtype=np.float64) + 0.5) * self.pixel_size
        y = half - (np.asarray(row, dtype=np.float64) + 0.5) * self.pixel_size
        return x, y

    def contains(self, x, y, margin: float = 0.0) -> np.ndarray:
        """Whether world points lie inside the workspace square shrunk by ``margin`` on every side."""
        limit = self.workspace / 2 - margin
        return (np.abs(np.asarray(x)) <= limit) & (np.abs(np.asarray(y)) <= limit)


@ti.func
def _edge(a: ti.math.vec2, b: ti.math.vec2, p: ti.math.vec2) -> ti.f32:
    """Twice the signed area of triangle (a, b, p): its sign says on which side of a->b p lies."""
    # Evaluate with the endpoints in a fixed order and flip the sign after, so
    # the two triangles sharing an edge get exactly opposite values: a pixel
    # centre on the edge is then never missed by both (no cracks in the mask).
    sign = 1.0
    start, end = a, b
    if b.x < a.x or (b.x == a.x and b.y < a.y):
        sign = -1.0
        start, end = b, a
    return sign * ((end.x - start.x) * (p.y - start.y) - (end.y - start.y) * (p.x - start.x))


@ti.func
def _barycentric(
    p0: ti.math.vec2, p1: ti.math.vec2, p2: ti.math.vec2, inverse_area: ti.f32, point: ti.math.vec2
) -> ti.math.vec3:
    """Barycentric weights of ``point``: all >= 0 exactly when it is inside the triangle or on an edge."""
    # Scaling by the inverse of the signed area makes the weights of an inside
    # point non-negative whether the triangle is counter-clockwise or flipped.
    return ti.math.vec3(_edge(p1, p2, point), _edge(p2, p0, point), _edge(p0, p1, point)) * inverse_area


@ti.func
def _pixel_box(p0: ti.math.vec2, p1: ti.math.vec2, p2: ti.math.vec2, resolution: ti.template()):
    """First and last (col, row) pixel whose centre can lie in the triangle, clipped to the grid."""
    first = ti.math.clamp(ti.ceil(ti.min(p0, p1, p2)), 0.0, resolution)
    last = ti.math.clamp(ti.floor(ti.max(p0, p1, p2)), -1.0, resolution - 1.0)
    return ti.cast(first, ti.i32), ti.cast(last, ti.i32)


@ti.data_oriented
class Renderer:
    """Renders a batch of cloths of one garment (RGB, depth, mask) and measures their coverage.

    Positions are a Taichi vec3 field of shape (batch, n_particles), or a numpy
    array (batch, n_particles, 3), or (n_particles, 3) for a single cloth (the
    results then have a leading axis of length 1). ``layer`` (n_particles,) marks
    back particles 0 (a garment's ``layer``: 1 front, 2 seam); faces touching the back are darker.
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_particles: int,
        batch: int,
        resolution: int = 128,
        workspace: float = WORKSPACE,
        coverage_resolution: int = 512,
        colour: tuple[float, float, float] = (0.85, 0.35, 0.25),
        layer: np.ndarray | None = None,
    ) -> None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
            raise ValueError(f"faces: expected shape (F, 3) with F > 0, got {faces.shape}")
        if not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"faces: expected integer vertex indices, got dtype {faces.dtype}")
        if n_particles < 1 or batch < 1:
            raise ValueError(f"n_particles and batch: expected positive, got {n_particles} and {batch}")
        if faces.min() < 0 or faces.max() >= n_particles:
            raise ValueError(
                f"faces: expected indices in [0, {n_particles}), got [{faces.min()}, {faces.max()}]"
            )
        colour = np.asarray(colour, dtype=np.float64)
        if colour.shape != (3,) or colour.min() < 0.0 or colour.max() > 1.0 or colour.max() < 0.1:
            raise ValueError(f"colour: expected 3 values in [0, 1], not all below 0.1, got {colour}")
        if layer is None:
            layer = np.ones(n_particles)  # everything drawn as the front side
        layer = np.asarray(layer, dtype=np.float64)
        if layer.shape != (n_particles,):
            raise ValueError(f"layer: expected shape ({n_particles},), got {layer.shape}")

        self.camera = Camera(resolution, workspace)
        self.coverage_camera = Camera(coverage_resolution, workspace)
        self.n_particles = int(n_particles)
        self.batch = int(batch)
        self.n_faces = int(faces.shape[0])
        self.resolution = int(resolution)
        self.coverage_resolution = int(coverage_resolution)
        self.workspace = float(workspace)
        self._colour = ti.math.vec3(*colour)
        self._light_direction = ti.math.vec3(*LIGHT_DIRECTION)

        self._fields = fields = FieldTree()  # freed by close()
        self._faces = fields.vector(3, ti.i32, self.n_faces, value=faces.astype(np.int32))
        # 0 for a face with a back-layer particle, 1 otherwise (front layer and seams, layer 2)
        self._face_side = fields.scalar(ti.f32, self.n_faces,
                                        value=(layer[faces] != 0).all(axis=1).astype(np.float32))

        image = (self.batch, self.resolution, self.resolution)
        self._positions = fields.vector(3, ti.f32, (self.batch, self.n_particles))
        self._staging = np.zeros((self.batch, self.n_particles, 3), dtype=np.float32)
        self._depth_buffer = fields.scalar(ti.f32, image)
        self._winner = fields.scalar(ti.i32, image)
        self._rgb = fields.vector(3, ti.u8, image)
        self._depth = fields.scalar(ti.f32, image)
        self._mask = fields.scalar(ti.u8, image)
        grid = (self.batch, self.coverage_resolution, self.coverage_resolution)
        self._occupancy = fields.scalar(ti.u8, grid)
        self._covered_cells = fields.scalar(ti.i32, self.batch)
        fields.finalize()

    def close(self) -> None:
        """Free the renderer's Taichi fields; it is unusable afterwards."""
        self._fields.free()

    # ----------------------------------------------------------------- public API

    def render(self, x) -> dict[str, np.ndarray]:
        """RGB (B,H,W,3) uint8, depth (B,H,W) float32 metres above the table (0 off cloth), mask (B,H,W) uint8."""
        positions, n_cloths = self._as_positions(x)
        self._clear_image(n_cloths)
        self._rasterise(positions, n_cloths, DEPTH)
        self._rasterise(positions, n_cloths, WINNER)
        self._shade(positions, n_cloths)
        return {
            "rgb": self._rgb.to_numpy()[:n_cloths],
            "depth": self._depth.to_numpy()[:n_cloths],
            "mask": self._mask.to_numpy()[:n_cloths],
        }

    def projected_area(self, x) -> np.ndarray:
        """Area (B,) in m^2 the cloths cover seen from above, inside the workspace."""
        positions, n_cloths = self._as_positions(x)
        self._clear_coverage(n_cloths)
        self._rasterise(positions, n_cloths, COVERAGE)
        self._count_coverage(n_cloths)
        cell_area = self.coverage_camera.pixel_size**2
        return self._covered_cells.to_numpy()[:n_cloths].astype(np.float64) * cell_area

    def coverage(self, x, flat_area: float) -> np.ndarray:
        """Projected area (B,) as a fraction of the garment's flat area (see ``flat_area``)."""
        if not flat_area > 0:
            raise ValueError(f"flat_area: expected a positive area, got {flat_area!r}")
        return self.projected_area(x) / flat_area

    # ------------------------------------------------------------------- helpers

    def _as_positions(self, x):
        """The Taichi field to rasterise and the number of cloths in it; numpy input is copied in."""
        self._fields.check_open("this Renderer")
        batch, n = self.batch, self.n_particles
        expected = f"a Taichi vec3 field of shape ({batch}, {n}) or an array of shape ({batch}, {n}, 3) or ({n}, 3)"
        if isinstance(x, ti.Field):
            is_vec3 = isinstance(x, ti.MatrixField) and (x.n, x.m) == (3, 1)
            if not is_vec3 or x.shape != (batch, n):
                kind = "vec3 field" if is_vec3 else "field of non-vec3 entries"
                raise ValueError(f"positions: expected {expected}, got a {kind} of shape {x.shape}")
            return x, batch
        array = np.asarray(x)
        if array.shape == (batch, n, 3):
            self._staging[:] = array
            n_cloths = batch
        elif array.shape == (n, 3):
            self._staging[0] = array
            n_cloths = 1
        else:
            raise ValueError(f"positions: expected {expected}, got an array of shape {array.shape}")
        self._positions.from_numpy(self._staging)
        return self._positions, n_cloths

    @ti.func
    def _to_grid(self, position: ti.math.vec3, resolution: ti.template()) -> ti.math.vec2:
        """Continuous (col, row) of a world point on a grid of ``resolution`` cells a side."""
        scale = resolution / self.workspace
        half = self.workspace / 2
        return ti.math.vec2((position.x + half) * scale - 0.5, (half - position.y) * scale - 0.5)

    @ti.func
    def _triangle_on_grid(self, x: ti.template(), b: ti.i32, face: ti.i32, resolution: ti.template()):
        """Corners of a triangle of cloth ``b`` in continuous (col, row) grid coordinates, and their heights."""
        corner = self._faces[face]
        v0, v1, v2 = x[b, corner[0]], x[b, corner[1]], x[b, corner[2]]
        p0 = self._to_grid(v0, resolution)
        p1 = self._to_grid(v1, resolution)
        p2 = self._to_grid(v2, resolution)
        return p0, p1, p2, ti.math.vec3(v0.z, v1.z, v2.z)

    # ------------------------------------------------------------------- kernels

    @ti.kernel
    def _clear_image(self, n_cloths: ti.i32):
        """Empty the depth buffer and the winning-triangle ids before drawing."""
        for b, row, col in ti.ndrange(n_cloths, self.resolution, self.resolution):
            self._depth_buffer[b, row, col] = EMPTY_DEPTH
            self._winner[b, row, col] = NO_TRIANGLE

    @ti.kernel
    def _rasterise(self, x: ti.template(), n_cloths: ti.i32, stage: ti.template()):
        """Every pixel centre that a triangle covers, for one rendering stage: DEPTH keeps the
        greatest cloth height over each pixel; WINNER then finds the triangle that reaches it (the
        largest id on ties); COVERAGE marks the occupancy cells (on the coverage grid)."""
        resolution = ti.static(self.coverage_resolution if stage == COVERAGE else self.resolution)
        for b, face in ti.ndrange(n_cloths, self.n_faces):
            p0, p1, p2, heights = self._triangle_on_grid(x, b, face, resolution)
            area = _edge(p0, p1, p2)
            if area != 0.0:  # a triangle seen edge-on covers no pixel centre
                inverse_area = 1.0 / area
                first, last = _pixel_box(p0, p1, p2, resolution)
                for row in range(first.y, last.y + 1):
                    for col in range(first.x, last.x + 1):
                        weights = _barycentric(p0, p1, p2, inverse_area, ti.math.vec2(col, row))
                        if ti.static(stage == DEPTH):
                            if weights.min() >= 0.0:
                                ti.atomic_max(self._depth_buffer[b, row, col], weights.dot(heights))
                        elif ti.static(stage == WINNER):
                            top = self._depth_buffer[b, row, col]
                            if weights.min() >= 0.0 and weights.dot(heights) >= top - DEPTH_TIE_TOLERANCE:
                                ti.atomic_max(self._winner[b, row, col], face)
                        else:
                            if weights.min() >= 0.0:
                                self._occupancy[b, row, col] = ti.u8(1)

    @ti.kernel
    def _shade(self, x: ti.template(), n_cloths: ti.i32):
        """Turn the depth buffer and winning triangles into rgb, depth and mask images."""
        for b, row, col in ti.ndrange(n_cloths, self.resolution, self.resolution):
            top = self._depth_buffer[b, row, col]
            covered = top > EMPTY_DEPTH
            rgb = ti.math.vec3(0.0)
            if covered:
                normal = ti.math.vec3(0.0, 0.0, 1.0)  # used only if rounding left no winner
                side = 1.0
                face = self._winner[b, row, col]
                if face != NO_TRIANGLE:
                    corner = self._faces[face]
                    v0, v1, v2 = x[b, corner[0]], x[b, corner[1]], x[b, corner[2]]
                    cross = (v1 - v0).cross(v2 - v0)
                    if cross.norm() > 0.0:
                        normal = cross.normalized()
                    if normal.z < 0.0:  # a flipped triangle shows its other side to the camera
                        normal = -normal
                    side = self._face_side[face]
                lambert = ti.max(normal.dot(self._light_direction), 0.0)
                lit = AMBIENT + (1.0 - AMBIENT) * lambert
                brightness = lit * (BACK_SIDE_SHADE + (1.0 - BACK_SIDE_SHADE) * side)
                rgb = self._colour * ti.max(brightness, MIN_BRIGHTNESS)
            self._rgb[b, row, col] = ti.cast(ti.min(rgb * 255.0 + 0.5, 255.0), ti.u8)
            # The select also turns a -0.0 height into +0.0, so equal scenes give equal bits.
            self._depth[b, row, col] = ti.select(covered and top > 0.0, top, 0.0)
            self._mask[b, row, col] = ti.cast(covered, ti.u8)

    @ti.kernel
    def _clear_coverage(self, n_cloths: ti.i32):
        """Empty the occupancy grid and the covered-cell counts."""
        for b, row, col in ti.ndrange(n_cloths, self.coverage_resolution, self.coverage_resolution):
            self._occupancy[b, row, col] = ti.u8(0)
        for b in range(n_cloths):
            self._covered_cells[b] = 0

    @ti.kernel
    def _count_coverage(self, n_cloths: ti.i32):
        """Count the covered cells of every cloth (an integer sum, so the order does not matter)."""
        for b, row in ti.ndrange(n_cloths, self.coverage_resolution):
            covered_in_row = 0  # summed locally so only one atomic add per row
            for col in range(self.coverage_resolution):
                covered_in_row += ti.cast(self._occupancy[b, row, col], ti.i32)
            self._covered_cells[b] += covered_in_row


def flat_area(
    rest_positions: np.ndarray,
    faces: np.ndarray,
    workspace: float = WORKSPACE,
    coverage_resolution: int = 512,
) -> float:
    """Area in m^2 of the garment laid flat, measured on the same grid as ``Renderer.coverage``.

    The rest pose (N, 3) or (N, 2) is flattened onto the table and its xy bounding-box
    centre moved to the origin; it must then fit inside the workspace.
    """
    rest = np.asarray(rest_positions, dtype=np.float64)
    if rest.ndim != 2 or rest.shape[1] not in (2, 3) or rest.shape[0] == 0:
        raise ValueError(f"rest_positions: expected shape (N, 3) or (N, 2), got {rest.shape}")
    xy = rest[:, :2]
    flat = np.zeros((rest.shape[0], 3))
    flat[:, :2] = xy - (xy.min(axis=0) + xy.max(axis=0)) / 2
    half_extent = np.abs(flat[:, :2]).max()
    if half_extent > workspace / 2:
        raise ValueError(
            f"rest_positions: expected a garment fitting the {workspace} m workspace, "
            f"got a half extent of {half_extent:.3f} m"
        )
    measure = Renderer(faces, rest.shape[0], batch=1, resolution=1, workspace=workspace,
                       coverage_resolution=coverage_resolution)
    area = float(measure.projected_area(flat)[0])
    measure.close()
    return area
