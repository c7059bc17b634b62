"""XPBD cloth on a table: B copies of one garment simulated together.

One substep, in order (each stage is a `ti.func` with the equation it implements):

    predict         v += g dt, damping, speed clamp, x* = x + v dt   (grasped particles follow their gripper)
    solve_distance  XPBD distance constraints: stretch on mesh edges, bending across adjacent triangles
    solve_tether    while held: each particle within its rest-surface distance of the nearest held one
    self_collide    particle-particle repulsion with Coulomb friction for the pairs closer than the
                    thickness when the sweep starts; candidate pairs from a spatial hash
    collide_ground  table contact with position-based Coulomb friction
    update_velocity v = (x* - x) / dt

On the CPU each cloth is solved serially (Gauss-Seidel, bit-for-bit reproducible) and cloths run in
parallel across cores: the whole frame is one kernel whose outermost loop runs over cloths. On a GPU
the same stages run as one parallel launch per stage; the distance constraints are graph coloured so
that a colour touches each particle once (the sweep is then the same Gauss-Seidel order as on the
CPU), and self-collision gathers its corrections per particle (Jacobi) instead of scattering.

Nothing runs at import: call `ti.init(arch=...)` first (see `init_taichi`).
"""

import math
import typing
from dataclasses import dataclass

import numpy as np
import taichi as ti

if typing.TYPE_CHECKING:
    from .garments import Garment

GRAVITY = 9.81          # m/s^2, along -z
NO_GRIPPER = -1
BAD, MOVING, FASTEST = 0, 1, 2  # columns of ClothSim.frame_stats
PATCH_SIZE = 0.1        # m, side of the rest-pose squares that bound motion for the neighbour lists


@dataclass(frozen=True)
class SimConfig:
    """Physical and numerical parameters; every field is a demo flag (`--help`)."""
    frame_dt: float = 1.0 / 60.0       # s, one frame; `step()` advances whole frames
    substeps: int = 10                 # substeps per frame (small steps beat many iterations)
    iterations: int = 1                # constraint sweeps per substep
    stretch_compliance: float = 0.0    # m/N, XPBD alpha of mesh edges (0 = inextensible)
    bend_compliance: float = 2.0       # m/N, XPBD alpha of the bending pairs (larger = softer)
    density: float = 0.2               # kg/m^2, areal density of the fabric (T-shirt cotton ~0.15-0.2)
    damping: float = 3.0               # 1/s, velocity damping (air drag on light fabric)
    thickness: float = 0.012           # m, closest distance two non-neighbouring particles may reach
    self_collision: bool = True        # particle-particle collision between non-neighbours
    self_friction: float = 0.6         # Coulomb mu between cloth layers (cotton on cotton ~0.6)
    static_friction: float = 0.8       # Coulomb mu_s against the table
    kinetic_friction: float = 0.6      # Coulomb mu_k against the table
    max_travel: float = 0.25           # largest motion per substep, as a fraction of `thickness`
    neighbor_margin: float = 1.5       # neighbour lists reach (1 + margin) thickness; rebuilt once used up
    max_neighbors: int = 192           # neighbour list capacity per particle, serial solver: its pairs with
                                       # higher indices; at most 160 particles a thickness apart fit within
                                       # the default neighbour radius (sphere packing; see neighbor_overflows)
    grasp_radius: float = 0.02         # m, gripper takes the particles within this xy radius
    max_grippers: int = 2              # grippers per cloth
    blowup_speed: float = 50.0         # m/s; a faster particle (or a NaN) raises ClothSimError
    rest_speed: float = 0.02           # m/s; a particle moving slower over a frame is at rest
    rest_fraction: float = 0.01        # a cloth has settled once fewer of its particles move

    def __post_init__(self):
        positive = ("frame_dt", "density", "thickness", "max_travel", "neighbor_margin", "grasp_radius",
                    "blowup_speed", "rest_speed", "rest_fraction")
        non_negative = ("stretch_compliance", "bend_compliance", "damping", "self_friction",
                        "static_friction", "kinetic_friction")
        at_least_one = ("substeps", "iterations", "max_neighbors", "max_grippers")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in at_least_one:
            if getattr(self, name) < 1:
                raise ValueError(f"SimConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def dt(self) -> float:
        return self.frame_dt / self.substeps

    @property
    def speed_limit(self) -> float:
        return self.max_travel * self.thickness / self.dt

    @property
    def neighbor_radius(self) -> float:
        return (1.0 + self.neighbor_margin) * self.thickness


class ClothSimError(RuntimeError):
    """The simulation produced NaN or exploded; the message names the environment index."""


def init_taichi(arch: str = "cpu", seed: int = 0, **kwargs) -> None:
    """`ti.init` for entry points: arch is 'cpu', 'cuda', 'gpu' or 'auto' (Taichi's choice of GPU
    backend, CUDA, Vulkan or Metal, when one is present, else the CPU). 'cuda' without a usable CUDA
    device raises RuntimeError instead of Taichi's silent fall-back to the CPU."""
    archs = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu, "auto": ti.gpu}
    if arch not in archs:
        raise ValueError(f"arch must be one of {sorted(archs)}, got {arch!r}")
    ti.init(arch=archs[arch], random_seed=seed, log_level=ti.WARN, **kwargs)
    if arch == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:  # Taichi fell back to the CPU
        raise RuntimeError("arch 'cuda' was asked for, but Taichi found no usable CUDA device and fell "
                           "back to the CPU; check the driver (nvidia-smi), or use arch 'auto' (a GPU "
                           "if there is one, else the CPU) or 'cpu'")


def color_constraints(pairs: np.ndarray, n_particles: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy graph colouring: no two constraints of one colour share a particle.

    Returns (order, offsets): constraints sorted by colour, and colour c = order[offsets[c]:offsets[c+1]].
    """
    used = [0] * n_particles  # bit k set: the particle already has a constraint of colour k
    colors = np.empty(len(pairs), dtype=np.int64)
    for c, (i, j) in enumerate(pairs.tolist()):
        free = ~(used[i] | used[j])
        k = (free & -free).bit_length() - 1  # lowest free colour
        if k >= 63:
            raise ValueError("constraint graph needs more than 63 colours")
        colors[c] = k
        used[i] |= 1 << k
        used[j] |= 1 << k
    order = np.argsort(colors, kind="stable")
    offsets = np.searchsorted(colors[order], np.arange(colors.max() + 2))
    return order, offsets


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
    (3F, 5) = (l_ab, c_x, c_y, l_ac, l_bc), for `ClothSim._compute_tethers`."""
    ids = np.concatenate([faces[:, [1, 2, 0]], faces[:, [2, 0, 1]], faces[:, [0, 1, 2]]]).astype(np.int32)
    a, b, c = (rest[ids[:, k]] for k in range(3))
    l_ab, l_ac, l_bc = (np.linalg.norm(u, axis=1) for u in (b - a, c - a, c - b))
    c_x = np.einsum("ij,ij->i", c - a, b - a) / np.maximum(l_ab, 1e-12)
    c_y = np.sqrt(np.maximum(l_ac ** 2 - c_x ** 2, 0.0))
    return ids, np.stack([l_ab, c_x, c_y, l_ac, l_bc], axis=1).astype(np.float32)


def edge_strains(garment: "Garment", x: np.ndarray) -> np.ndarray:
    """(..., E) relative stretch |x_i - x_j| / L - 1 of each mesh edge, in `garment.edges()` order,
    for positions x (..., N, 3)."""
    e, rest = garment.edges(), garment.rest_positions
    rest_length = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    return np.linalg.norm(x[..., e[:, 0], :] - x[..., e[:, 1], :], axis=-1) / rest_length - 1.0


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


@ti.data_oriented
class ClothSim:
    """B cloths of one garment on a table, with up to `max_grippers` grippers each."""

    def __init__(self, garment: "Garment", batch: int = 1, config: SimConfig = SimConfig(),
                 solver: str = "auto"):
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        if solver == "auto":
            solver = "serial" if ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64) else "parallel"
        if solver not in ("serial", "parallel"):
            raise ValueError(f"solver must be 'auto', 'serial' or 'parallel', got {solver!r}")
        self.garment, self.batch, self.config, self.solver = garment, batch, config, solver
        B, N, G = batch, garment.n_particles, config.max_grippers
        self.n_particles = N

        # constraints: stretch on edges, bending between the vertices opposite each interior edge
        rest = garment.rest_positions.astype(np.float64)
        stretch, bend = garment.edges(), garment.bending_pairs()
        pairs = np.concatenate([stretch, bend]).astype(np.int32)
        compliance = np.concatenate([np.full(len(stretch), config.stretch_compliance),
                                     np.full(len(bend), config.bend_compliance)])
        order, offsets = color_constraints(pairs, N)
        pairs, compliance = pairs[order], compliance[order]
        self.n_constraints = C = len(pairs)
        self.color_offsets = offsets.tolist()
        self.inv_mass0 = (1.0 / particle_masses(garment, config.density)).astype(np.float32)

        # per-particle state, (B, N)
        self.x = ti.Vector.field(3, ti.f32, shape=(B, N))        # positions, m
        self.v = ti.Vector.field(3, ti.f32, shape=(B, N))        # velocities, m/s
        self.x_prev = ti.Vector.field(3, ti.f32, shape=(B, N))   # positions at the substep start
        self.x_frame = ti.Vector.field(3, ti.f32, shape=(B, N))  # positions at the frame start
        self.w = ti.field(ti.f32, shape=(B, N))                  # inverse mass (0 while grasped)
        self.grip = ti.field(ti.i32, shape=(B, N))               # gripper holding the particle, or -1
        self.grip_offset = ti.Vector.field(3, ti.f32, shape=(B, N))
        self.dx = ti.Vector.field(3, ti.f32, shape=(B, N))       # parallel solver: gathered corrections
        self.anchor = ti.field(ti.i32, shape=(B, N))             # nearest held particle, or -1
        self.anchor_dist = ti.field(ti.f32, shape=(B, N))        # rest-surface distance to it, m
        self.source_dist = ti.field(ti.f32, shape=(B, N))        # the same from one held particle
        # garment data shared by all cloths
        self.w0 = ti.field(ti.f32, shape=N)
        self.pair = ti.Vector.field(2, ti.i32, shape=C)
        # tether distances are surface distances of the rest pose, propagated across its triangles
        corners, corner_shape = triangle_corners(rest, garment.faces)
        self.corner = ti.Vector.field(3, ti.i32, shape=len(corners))
        self.corner_shape = ti.Vector.field(5, ti.f32, shape=len(corners))
        self.rest_length = ti.field(ti.f32, shape=C)
        self.alpha = ti.field(ti.f32, shape=C)
        self.lagrange = ti.field(ti.f32, shape=(B, C) if config.iterations > 1 else (1, 1))
        # grippers: position at the frame start and the target reached at the frame end
        self.gripper = ti.Vector.field(3, ti.f32, shape=(B, G))
        self.gripper_target = ti.Vector.field(3, ti.f32, shape=(B, G))
        # where move_gripper sends each gripper; each frame's kernel first copies it to gripper_target
        self._next_targets = np.zeros((B, G, 3), np.float32)
        # per-cloth flags and reductions
        self.active = ti.field(ti.i32, shape=B)
        self.rebuild = ti.field(ti.i32, shape=B)        # parallel solver: lists rebuilt this substep
        self.rebuild_count = ti.field(ti.i32, shape=B)  # neighbour searches so far (a cost statistic)
        self.overflow = ti.field(ti.i32, shape=B)       # a neighbour list was full (contacts missed)
        # per frame, written by the frame kernel into this host array (no field read-back): NaN or
        # blow-up seen, particles faster than rest_speed, fastest particle (m/s)
        self.frame_stats = np.zeros((B, 3), np.float32)
        self.uploaded_active = None                      # the `active` mask last copied to the field
        # spatial hash (per cloth, counting sort): cell h holds entries[start[h]:start[h+1]]
        self.hash_size = H = 1 << max(4, int(math.ceil(math.log2(2 * N))))
        self.cell_start = ti.field(ti.i32, shape=(B, H + 1))
        self.cell_entries = ti.field(ti.i32, shape=(B, N))
        self.cell_positions = ti.Vector.field(3, ti.f32, shape=(B, N))
        self.cell_coords = ti.Vector.field(3, ti.i32, shape=(B, N))   # the cell of each entry
        # neighbour lists within neighbor_radius; the gathering solver lists each pair twice
        self.list_capacity = K = config.max_neighbors * (2 if solver == "parallel" else 1)
        self.neighbors = ti.field(ti.i32, shape=(B, N, K if config.self_collision else 1))
        self.neighbor_count = ti.field(ti.i32, shape=(B, N))
        # Neighbour lists stay valid while no pair can have closed the margin. For any reference
        # motion m, |d_i - d_j| <= |d_i - m| + |d_j - m|, so the largest displacement since the
        # lists were built, relative to that of one reference particle near the middle of the
        # garment, bounds every pair's relative motion: a cloth carried or falling as a whole keeps
        # its lists.
        self.reference = int(np.argmin(np.linalg.norm(rest - rest.mean(axis=0), axis=1)))
        self.x_build = ti.Vector.field(3, ti.f32, shape=(B, N))  # positions when the lists were built
        self.drift = ti.field(ti.f32, shape=B)  # max_i |d_i - d_reference| since then, measured before
                                                # each contact sweep (1e9: no lists yet)
        # The serial sweep takes as contacts the pairs closer than `thickness` when it starts (and
        # resolves each with the positions as it finds them): a pair pushed together during the sweep
        # waits for the next substep whether or not the lists hold it, so the lists change nothing.
        self.x_sweep = ti.Vector.field(3, ti.f32, shape=(B, N))
        # When that bound runs out (a cloth swinging, folding or landing), a finer one: particles are
        # grouped into patches (squares of the rest pose; the back layer apart from the front layer
        # and the seam). A pair now in contact lies in two patches P, Q whose boxes are now within
        # `thickness`, and its relative displacement is at most rho_P + rho_Q + |m_P - m_Q| (m:
        # centre, rho: half diagonal of a patch's box of displacements): a swinging or folding cloth
        # keeps it small far longer than the whole-garment bound.
        cell = np.floor(rest[:, :2] / PATCH_SIZE).astype(np.int64)
        side = (np.asarray(garment.layer) == 0).astype(np.int64)
        _, patch = np.unique(np.stack([cell[:, 0], cell[:, 1], side], axis=1), axis=0, return_inverse=True)
        patch = patch.reshape(-1)
        self.n_patches = P = int(patch.max()) + 1
        # patch p's particles are members[start[p]:start[p+1]]: each box is gathered in registers
        self.patch_members = ti.field(ti.i32, shape=N)
        self.patch_members.from_numpy(np.argsort(patch, kind="stable").astype(np.int32))
        self.patch_start = ti.field(ti.i32, shape=P + 1)
        self.patch_start.from_numpy(np.searchsorted(np.sort(patch), np.arange(P + 1)).astype(np.int32))
        self.patch_lo = ti.Vector.field(3, ti.f32, shape=(B, P))  # box of the patch's positions
        self.patch_hi = ti.Vector.field(3, ti.f32, shape=(B, P))
        self.shift_centre = ti.Vector.field(3, ti.f32, shape=(B, P))  # m_P: centre of its box of
        self.shift_radius = ti.field(ti.f32, shape=(B, P))            # displacements, rho_P: half diagonal

        self.w0.from_numpy(self.inv_mass0)
        self.pair.from_numpy(pairs)
        self.rest_length.from_numpy(np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1)
                                    .astype(np.float32))
        self.alpha.from_numpy(compliance.astype(np.float32))
        self.corner.from_numpy(corners)
        self.corner_shape.from_numpy(corner_shape)
        ring = two_ring(stretch, N)
        self.ring = ti.field(ti.i32, shape=ring.shape)
        self.ring.from_numpy(ring)
        self.ring_last = ti.field(ti.i32, shape=N)  # the largest index in the ring (-1: empty)
        self.ring_last.from_numpy(np.where(ring < N, ring, -1).max(axis=1).astype(np.int32))
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, positions: np.ndarray | None = None, envs: np.ndarray | None = None) -> None:
        """Cloths to `positions` ((N,3) or (B,N,3); default the flat rest pose), at rest, released."""
        x = self.garment.rest_positions if positions is None else positions
        self.set_state(x, envs=envs)

    def set_state(self, positions: np.ndarray, velocities: np.ndarray | None = None,
                  envs: np.ndarray | None = None) -> None:
        """Set the positions (and velocities, default zero) of every cloth, or of those where
        `envs` (B,) is true; their grippers are released. Other cloths are left exactly as they were."""
        x = self._batched(positions, "positions")
        v = np.zeros_like(x) if velocities is None else self._batched(velocities, "velocities")
        envs = self.env_mask(envs, "envs")
        B, N = self.batch, self.n_particles
        fresh = {  # field: its value for a freshly set cloth, (B, ...) broadcastable
            self.x: x, self.v: v, self.x_prev: x, self.x_frame: x,
            self.gripper: np.zeros((B, self.config.max_grippers, 3), np.float32),
            self.w: np.broadcast_to(self.inv_mass0, (B, N)),
            self.grip: np.full((B, N), NO_GRIPPER, np.int32),
            self.anchor: np.full((B, N), NO_GRIPPER, np.int32),
            self.drift: np.full(B, 1e9, np.float32),  # forces a neighbour search on the next substep
            self.overflow: np.zeros(B, np.int32),
        }
        self.frame_stats[envs] = (0.0, N, 0.0)  # not settled until a frame has been stepped
        self._next_targets[envs] = 0.0
        for f, value in fresh.items():
            if envs.all():
                f.from_numpy(np.ascontiguousarray(value))
            else:
                current = f.to_numpy()
                current[envs] = np.broadcast_to(value, current.shape)[envs]
                f.from_numpy(current)

    def _batched(self, a: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32)
        N, B = self.n_particles, self.batch
        if a.shape == (N, 3):
            a = np.broadcast_to(a, (B, N, 3))
        if a.shape != (B, N, 3):
            raise ValueError(f"{name} must have shape ({N}, 3) or ({B}, {N}, 3), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contain NaN or inf")
        return np.ascontiguousarray(a)

    def positions(self) -> np.ndarray:
        """(B, N, 3) particle positions, metres."""
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        """(B, N, 3) particle velocities at the end of the last substep, m/s."""
        return self.v.to_numpy()

    def frame_speeds(self) -> np.ndarray:
        """(B, N) distance each particle moved in the last frame / frame_dt, m/s."""
        return np.linalg.norm(self.x.to_numpy() - self.x_frame.to_numpy(), axis=2) / self.config.frame_dt

    # ------------------------------------------------------------- grippers
    def grasp(self, gripper: int, points: np.ndarray, envs: np.ndarray | None = None) -> np.ndarray:
        """Close `gripper` at `points` (B, 2 or 3): pinch the top layer within `grasp_radius` (xy).

        The gripper takes the particles within the radius whose height is within one thickness of
        the highest of them (a real gripper pinches the top), pins them (inverse mass 0) and carries
        them rigidly from then on. Returns the number of particles taken per cloth (0: missed).
        """
        self._check_gripper(gripper)
        points = np.asarray(points, dtype=np.float64)
        if points.shape not in ((self.batch, 2), (self.batch, 3)):
            raise ValueError(f"grasp points must have shape ({self.batch}, 2) or ({self.batch}, 3), "
                             f"got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("grasp points contain NaN or inf")
        envs = self.env_mask(envs, "envs")
        x, grip = self.x.to_numpy(), self.grip.to_numpy()
        busy = envs & (grip == gripper).any(axis=1)
        if busy.any():
            raise ValueError(f"gripper {gripper} already holds cloth in environment "
                             f"{int(np.flatnonzero(busy)[0])}: release it before grasping again")
        w = self.w.to_numpy()
        offsets = self.grip_offset.to_numpy()
        gripper_pos = self.gripper.to_numpy()
        taken = np.zeros(self.batch, dtype=np.int64)
        for b in np.flatnonzero(envs):
            near = np.hypot(x[b, :, 0] - points[b, 0], x[b, :, 1] - points[b, 1]) < self.config.grasp_radius
            near &= grip[b] == NO_GRIPPER
            if not near.any():
                continue
            top = x[b, near, 2].max()
            held = near & (x[b, :, 2] >= top - self.config.thickness)
            centre = np.array([points[b, 0], points[b, 1], top], dtype=np.float32)
            grip[b, held] = gripper
            w[b, held] = 0.0
            offsets[b, held] = x[b, held] - centre
            gripper_pos[b, gripper] = self._next_targets[b, gripper] = centre  # it stays where it closed
            taken[b] = held.sum()
        self.grip.from_numpy(grip)
        self.w.from_numpy(w)
        self.grip_offset.from_numpy(offsets)
        self.gripper.from_numpy(gripper_pos)
        self._compute_tethers((taken > 0).astype(np.int32))
        return taken

    def env_mask(self, envs, name: str = "envs") -> np.ndarray:
        """A (B,) bool mask, all True for None; anything else is a clear error."""
        if envs is None:
            return np.ones(self.batch, dtype=bool)
        mask = np.asarray(envs)
        if mask.dtype != bool or mask.shape != (self.batch,):
            raise ValueError(f"{name} must be a bool array of shape ({self.batch},), "
                             f"got {mask.dtype} {mask.shape}")
        return mask

    def move_gripper(self, gripper: int, targets: np.ndarray) -> None:
        """Where `gripper` of each cloth (B, 3) is at the end of the next frame (linear in between)."""
        self._check_gripper(gripper)
        targets = np.asarray(targets, dtype=np.float32)
        if targets.shape != (self.batch, 3):
            raise ValueError(f"gripper targets must have shape ({self.batch}, 3), got {targets.shape}")
        if not np.isfinite(targets).all():
            raise ValueError("gripper targets contain NaN or inf")
        self._next_targets[:, gripper] = targets  # no kernel launch here: the next frame's kernel copies them

    def gripper_positions(self) -> np.ndarray:
        """(B, G, 3) gripper positions at the end of the last frame (or where they grasped), m."""
        return self.gripper.to_numpy()

    def release(self, gripper: int, envs: np.ndarray | None = None) -> None:
        """Open `gripper`: its particles get their mass back and keep the gripper's velocity."""
        self._check_gripper(gripper)
        envs = self.env_mask(envs, "envs")
        self._release(gripper, envs.astype(np.int32))
        self._compute_tethers(envs.astype(np.int32))

    @ti.kernel
    def _release(self, gripper: ti.i32, envs: ti.types.ndarray()):
        for b, i in ti.ndrange(self.batch, self.n_particles):
            if envs[b] and self.grip[b, i] == gripper:
                self.grip[b, i] = NO_GRIPPER
                self.w[b, i] = self.w0[i]

    @ti.kernel
    def _compute_tethers(self, envs: ti.types.ndarray()):
        """Rest-surface distance from every particle to the nearest held one: from each held
        particle in turn, sweeps over the triangle corners (forwards, then backwards, until nothing
        changes). Corner c of triangle (a, b, c) takes the shorter of the paths through a and
        through b, and the straight line from the held particle: unfolded into the triangle's
        plane, it lies at s with |s - a| = d_a, |s - b| = d_b, on the far side of ab, and
        d_c = |c - s| when the segment sc crosses ab. Exact on a flat convex cloth; around a concave
        outline the path bends at its corners, as a true surface distance does. A particle already
        nearer to an earlier held particle does not pass distances on (by the triangle inequality,
        nor would the particles beyond it)."""
        n_corners = self.corner.shape[0]
        for b, first in ti.ndrange(self.batch, self.n_particles):  # one cloth per thread
            if first == 0 and envs[b]:
                for i in range(self.n_particles):
                    self.anchor[b, i] = NO_GRIPPER
                    self.anchor_dist[b, i] = 1e9
                for h in range(self.n_particles):
                    if self.grip[b, h] != NO_GRIPPER:
                        for i in range(self.n_particles):
                            self.source_dist[b, i] = 1e9
                        self.source_dist[b, h] = 0.0
                        changed = True
                        while changed:
                            changed = False
                            for k in range(2 * n_corners):
                                e = k if k < n_corners else 2 * n_corners - 1 - k
                                if self.corner_update(b, e):
                                    changed = True
                        for i in range(self.n_particles):
                            if self.source_dist[b, i] < self.anchor_dist[b, i]:
                                self.anchor_dist[b, i] = self.source_dist[b, i]
                                self.anchor[b, i] = h

    @ti.func
    def corner_update(self, b, e):
        """One corner of `_compute_tethers`' sweep; True if it shortened the corner's distance."""
        i, j, c = self.corner[e][0], self.corner[e][1], self.corner[e][2]
        l_ab, c_x, c_y = self.corner_shape[e][0], self.corner_shape[e][1], self.corner_shape[e][2]
        d_a, d_b = self.source_dist[b, i], self.source_dist[b, j]
        open_a = d_a < 1e8 and d_a <= self.anchor_dist[b, i]
        open_b = d_b < 1e8 and d_b <= self.anchor_dist[b, j]
        best = self.source_dist[b, c]
        if open_a:
            best = ti.min(best, d_a + self.corner_shape[e][3])
        if open_b:
            best = ti.min(best, d_b + self.corner_shape[e][4])
        if open_a and open_b and l_ab > 0.0:
            s_x = (d_a * d_a - d_b * d_b + l_ab * l_ab) / (2.0 * l_ab)
            s_y2 = d_a * d_a - s_x * s_x
            if s_y2 > 0.0:
                s_y = -ti.sqrt(s_y2)
                cross = s_x + (c_x - s_x) * (-s_y) / (c_y - s_y)  # where the segment sc meets ab
                if 0.0 <= cross <= l_ab:
                    best = ti.min(best, ti.sqrt((c_x - s_x) ** 2 + (c_y - s_y) ** 2))
        shorter = best < self.source_dist[b, c] - 1e-7
        if shorter:
            self.source_dist[b, c] = best
        return shorter

    def _check_gripper(self, gripper: int) -> None:
        if not 0 <= gripper < self.config.max_grippers:
            raise ValueError(f"gripper must be in [0, {self.config.max_grippers}), got {gripper} "
                             "(raise SimConfig.max_grippers for more)")

    # ------------------------------------------------------------ stepping
    def step(self, frames: int = 1, active: np.ndarray | None = None) -> None:
        """Advance the cloths by `frames` frames: all of them, or those where `active` (B,) is true.

        Raises ClothSimError, naming the environment, on NaN or blow-up.
        """
        mask = self.env_mask(active, "active").astype(np.int32)
        if self.uploaded_active is None or not np.array_equal(mask, self.uploaded_active):
            self.active.from_numpy(mask)
            self.uploaded_active = mask
        for _ in range(frames):
            if self.solver == "serial":
                self._frame_serial(self.frame_stats, self._next_targets)
            else:
                self._begin_frame(self._next_targets)
                self._frame_parallel()
                self._end_frame(self.frame_stats)
            self._check()

    def settle(self, max_frames: int = 120, min_frames: int = 3) -> np.ndarray:
        """Step each cloth until it has settled (see `settled`), at most `max_frames` frames.

        A settled cloth stops stepping while the others go on, so a cloth's result does not depend
        on the rest of the batch. Returns the frames each cloth took.
        """
        frames = np.zeros(self.batch, dtype=np.int64)
        active = np.ones(self.batch, dtype=bool)
        for f in range(max_frames):
            self.step(active=active)
            frames += active
            if f + 1 >= min_frames:
                active &= ~self.settled()
            if not active.any():
                break
        return frames

    def settled(self) -> np.ndarray:
        """(B,) True where fewer than `rest_fraction` of the particles moved faster than
        `rest_speed` in the last frame (a few particles jittering in a pile do not count)."""
        return self.frame_stats[:, MOVING] < self.config.rest_fraction * self.n_particles

    def neighbor_overflows(self) -> np.ndarray:
        """(B,) True where a neighbour list overflowed since the last reset: some contacts were
        not seen. Raise `SimConfig.max_neighbors` (or lower `neighbor_margin`) if this happens."""
        return self.overflow.to_numpy().astype(bool)

    def max_speed(self) -> np.ndarray:
        """(B,) speed of the fastest particle of each cloth after the last frame, m/s."""
        return self.frame_stats[:, FASTEST].copy()

    def _check(self) -> None:
        bad = self.frame_stats[:, BAD] > 0
        if bad.any():
            b = int(np.flatnonzero(bad)[0])
            raise ClothSimError(
                f"environment {b}: cloth state became NaN or exploded (a particle faster than "
                f"{self.config.blowup_speed} m/s); lower frame_dt or raise substeps, and check the "
                "inputs (gripper targets, initial positions)")

    @ti.func
    def begin_frame(self, b, targets: ti.template()):
        """Cloth b's grippers take this frame's targets (B, G, 3), and its positions are kept as
        the frame start."""
        for g in range(self.config.max_grippers):
            self.gripper_target[b, g] = ti.Vector([targets[b, g, 0], targets[b, g, 1], targets[b, g, 2]])
        for i in range(self.n_particles):
            self.x_frame[b, i] = self.x[b, i]

    @ti.kernel
    def _begin_frame(self, targets: ti.types.ndarray()):
        for b, g in self.gripper_target:
            self.gripper_target[b, g] = ti.Vector([targets[b, g, 0], targets[b, g, 1], targets[b, g, 2]])
        for b, i in self.x:
            self.x_frame[b, i] = self.x[b, i]

    @ti.func
    def end_frame(self, b, stats: ti.template()):
        """Gripper reaches its target; cloth b's NaN/blow-up flag, moving particles and fastest
        particle, measured over the whole frame (|x_end - x_start| / frame_dt): a particle resting
        on another layer carries a velocity of about g dt inside a substep but does not move."""
        if self.active[b]:
            for g in range(self.config.max_grippers):
                self.gripper[b, g] = self.gripper_target[b, g]
        bad, moving, fastest = 0, 0, 0.0
        for i in range(self.n_particles):
            s2 = self.v[b, i].norm_sqr()
            finite = not (ti.math.isnan(s2) or ti.math.isinf(s2) or ti.math.isnan(self.x[b, i].sum()))
            if not finite or s2 > self.config.blowup_speed ** 2:
                bad = 1
            elif self.active[b]:
                speed = (self.x[b, i] - self.x_frame[b, i]).norm() / self.config.frame_dt
                fastest = ti.max(fastest, speed)
                if speed > self.config.rest_speed:
                    moving += 1
        stats[b, BAD], stats[b, MOVING], stats[b, FASTEST] = bad, moving, fastest

    @ti.kernel
    def _end_frame(self, stats: ti.types.ndarray()):
        for b in range(self.batch):  # a thread per cloth, its particles in a serial loop (no atomics)
            self.end_frame(b, stats)

    # ---------------------------------------------------------- the stages
    @ti.func
    def predict(self, b, i, dt, t):
        """v <- (v + g dt) * (1 - damping dt), |v| <= speed_limit;  x_prev <- x;  x <- x + v dt.
        A grasped particle instead moves rigidly with its gripper, interpolated at substep time t."""
        self.x_prev[b, i] = self.x[b, i]
        g = self.grip[b, i]
        if g == NO_GRIPPER:
            v = self.v[b, i]
            v.z -= GRAVITY * dt
            v *= ti.max(0.0, 1.0 - self.config.damping * dt)
            speed = v.norm()
            if speed > self.config.speed_limit:
                v *= self.config.speed_limit / speed
            self.v[b, i] = v
            self.x[b, i] = self.x[b, i] + v * dt
        else:
            p = self.gripper[b, g] + t * (self.gripper_target[b, g] - self.gripper[b, g])
            self.x[b, i] = p + self.grip_offset[b, i]

    @ti.func
    def solve_distance(self, b, c, dt, iteration):
        """XPBD distance constraint C = |x_i - x_j| - L (stretch or bending, per compliance alpha):
        dlambda = (-C - alpha~ lambda) / (w_i + w_j + alpha~),  alpha~ = alpha / dt^2,
        x_i += w_i dlambda n,  x_j -= w_j dlambda n,  n = (x_i - x_j) / |x_i - x_j|."""
        i, j = self.pair[c][0], self.pair[c][1]
        wi, wj = self.w[b, i], self.w[b, j]
        d = self.x[b, i] - self.x[b, j]
        length = d.norm()
        alpha = self.alpha[c] / (dt * dt)
        if wi + wj > 0.0 and length > 1e-9:
            lam = 0.0
            if ti.static(self.config.iterations > 1):
                if iteration > 0:
                    lam = self.lagrange[b, c]
            dlam = (-(length - self.rest_length[c]) - alpha * lam) / (wi + wj + alpha)
            n = d / length
            self.x[b, i] = self.x[b, i] + wi * dlam * n
            self.x[b, j] = self.x[b, j] - wj * dlam * n
            if ti.static(self.config.iterations > 1):
                self.lagrange[b, c] = lam + dlam

    @ti.func
    def solve_tether(self, b, i):
        """Long-range attachment (Kim et al. 2012) while the cloth is held: a particle stays within
        its rest-surface distance L of the nearest held particle a, |x_i - x_a| <= L (one-sided)."""
        a = self.anchor[b, i]
        if a != NO_GRIPPER and self.w[b, i] > 0.0:
            d = self.x[b, i] - self.x[b, a]
            length = d.norm()
            if length > self.anchor_dist[b, i]:
                self.x[b, i] = self.x[b, a] + d * (self.anchor_dist[b, i] / length)

    @ti.func
    def cell_of(self, p):
        return ti.floor(p / self.config.neighbor_radius, ti.i32)

    @ti.func
    def hash_cell(self, c):
        h = (c.x * 92837111) ^ (c.y * 689287499) ^ (c.z * 283923481)
        return h & (self.hash_size - 1)

    @ti.func
    def build_hash(self, b):
        """Counting sort of cloth b's particles into hashed cells of side `neighbor_radius` (serial)."""
        H = self.hash_size
        for h in range(H + 1):
            self.cell_start[b, h] = 0
        for i in range(self.n_particles):
            h = self.hash_cell(self.cell_of(self.x[b, i]))
            self.cell_start[b, h] = self.cell_start[b, h] + 1
        total = 0
        for h in range(H):
            total += self.cell_start[b, h]
            self.cell_start[b, h] = total
        self.cell_start[b, H] = total
        for i in range(self.n_particles):
            cell = self.cell_of(self.x[b, i])
            h = self.hash_cell(cell)
            k = self.cell_start[b, h] - 1
            self.cell_start[b, h] = k
            self.cell_entries[b, k] = i
            self.cell_positions[b, k] = self.x[b, i]  # scanned in cell order: contiguous reads
            self.cell_coords[b, k] = cell

    @ti.func
    def find_neighbors(self, b, i):
        """The particles j within `neighbor_radius` of particle i that are not mesh neighbours.
        The gathering solver lists every such j in i's list, from the 27 cells around i. The serial
        one lists each pair once, in the list of its lower index: it scans only the 13 cells after
        i's own (and its own cell for j > i), which halves the search."""
        r2 = self.config.neighbor_radius ** 2
        xi = self.x[b, i]
        ci = self.cell_of(xi)
        first = 13 if ti.static(self.solver == "serial") else 0  # offset 13 is the cell itself
        if ti.static(self.solver == "parallel"):
            self.neighbor_count[b, i] = 0
        for o in range(first, 27):
            off = ti.Vector([o // 9 - 1, o // 3 % 3 - 1, o % 3 - 1])  # lexicographic: o > 13 is after
            h = self.hash_cell(ci + off)
            lowest = -1  # list only j > lowest (and j != i)
            if ti.static(self.solver == "serial"):
                if o == 13:
                    lowest = i
            for k in range(self.cell_start[b, h], self.cell_start[b, h + 1]):
                # nested ifs: each test runs only when the one before it passed; the distance
                # first, as most candidates fail it
                if (xi - self.cell_positions[b, k]).norm_sqr() < r2:
                    j = self.cell_entries[b, k]
                    if j > lowest and j != i:
                        # the bucket may hold other cells' particles (hash collisions): take j only
                        # through its own cell, so no pair is listed twice
                        if all(self.cell_coords[b, k] == ci + off):
                            if not self.in_ring(i, j):
                                if ti.static(self.solver == "serial"):
                                    self.add_neighbor(b, ti.min(i, j), ti.max(i, j))
                                else:
                                    self.add_neighbor(b, i, j)

    @ti.func
    def add_neighbor(self, b, i, j):
        count = self.neighbor_count[b, i]
        if count < self.list_capacity:
            self.neighbors[b, i, count] = j
            self.neighbor_count[b, i] = count + 1
        else:
            self.overflow[b] = 1

    @ti.func
    def sort_neighbors(self, b, i):
        """Insertion sort of i's list: the contacts are then resolved in index order, whatever the
        cells, the margin or the moment the lists were built."""
        for k in range(1, self.neighbor_count[b, i]):
            j = self.neighbors[b, i, k]
            m = k
            while m > 0 and self.neighbors[b, i, m - 1] > j:
                self.neighbors[b, i, m] = self.neighbors[b, i, m - 1]
                m -= 1
            self.neighbors[b, i, m] = j

    @ti.func
    def in_ring(self, i, j):
        """Is j within two mesh edges of i? (a scan of i's sorted ring)"""
        found = False
        if j <= self.ring_last[i]:
            for k in range(self.ring.shape[1]):
                r = self.ring[i, k]
                if r >= j:
                    found = r == j
                    break
        return found

    @ti.func
    def contact_correction(self, b, i, j):
        """Push particles i and j (not within two mesh edges) apart to the distance `thickness`,
        with Coulomb friction on their tangential motion t in this substep: static (t removed)
        while |t| < mu depth, else t shrinks by mu depth; depth = the push distance.
        Returns the corrections (dx_i, dx_j)."""
        d = self.x[b, i] - self.x[b, j]
        dist2 = d.norm_sqr()
        h = self.config.thickness
        di = ti.Vector([0.0, 0.0, 0.0])
        dj = ti.Vector([0.0, 0.0, 0.0])
        wi, wj = self.w[b, i], self.w[b, j]
        if dist2 < h * h and dist2 > 1e-12 and wi + wj > 0.0:
            dist = ti.sqrt(dist2)
            n = d / dist
            share_i, share_j = wi / (wi + wj), wj / (wi + wj)
            rel = (self.x[b, i] - self.x_prev[b, i]) - (self.x[b, j] - self.x_prev[b, j])
            t = rel - rel.dot(n) * n
            slide = t.norm()
            limit = self.config.self_friction * (h - dist)
            if slide > limit:
                t *= limit / slide
            di = share_i * ((h - dist) * n - t)
            dj = -share_j * ((h - dist) * n - t)
        return di, dj

    @ti.func
    def self_collide_gs(self, b, i):
        """Gauss-Seidel: resolve each pair of particle i's neighbour list in place (each pair is
        listed once, with one of its two particles); a contact is a pair closer than `thickness`
        where the sweep started (`x_sweep`)."""
        h2 = self.config.thickness ** 2
        start = self.x_sweep[b, i]
        for k in range(self.neighbor_count[b, i]):
            j = self.neighbors[b, i, k]
            if (start - self.x_sweep[b, j]).norm_sqr() < h2:  # most listed pairs are not in contact
                di, dj = self.contact_correction(b, i, j)
                self.x[b, i] = self.x[b, i] + di
                self.x[b, j] = self.x[b, j] + dj

    @ti.func
    def self_collide_gather(self, b, i):
        """Jacobi: particle i averages its own corrections over its pairs (a gather, no scatter)."""
        total = ti.Vector([0.0, 0.0, 0.0])
        count = 0
        for k in range(self.neighbor_count[b, i]):
            di, _ = self.contact_correction(b, i, self.neighbors[b, i, k])  # x is fixed here
            if di.norm_sqr() > 0.0:
                total += di
                count += 1
        self.dx[b, i] = total / ti.max(count, 1)

    @ti.func
    def reference_shift(self, b):
        """d_reference: the reference particle's displacement since the lists were built."""
        return self.x[b, self.reference] - self.x_build[b, self.reference]

    @ti.func
    def particle_drift(self, b, i, shift):
        """|d_i - d_reference| for particle i, given d_reference (`reference_shift`)."""
        return (self.x[b, i] - self.x_build[b, i] - shift).norm()

    @ti.func
    def measure_drift(self, b):
        if self.drift[b] < 1e8:
            shift = self.reference_shift(b)
            largest = 0.0
            for i in range(self.n_particles):
                largest = ti.max(largest, self.particle_drift(b, i, shift))
            self.drift[b] = largest

    @ti.func
    def lists_expired(self, b):
        """May a pair have closed the margin since the build (2 x the drift, measured now)?"""
        return 2.0 * self.drift[b] > self.config.neighbor_margin * self.config.thickness

    @ti.func
    def patches_moved(self, b):
        """The patch bound: may some pair now in contact have moved by the margin since the build?"""
        for p in range(self.n_patches):
            lo = ti.Vector([1e9, 1e9, 1e9])
            hi, shift_lo, shift_hi = -lo, lo, -lo
            for k in range(self.patch_start[p], self.patch_start[p + 1]):
                i = self.patch_members[k]
                x = self.x[b, i]
                d = x - self.x_build[b, i]
                lo, hi = ti.min(lo, x), ti.max(hi, x)
                shift_lo, shift_hi = ti.min(shift_lo, d), ti.max(shift_hi, d)
            self.patch_lo[b, p], self.patch_hi[b, p] = lo, hi
            self.shift_centre[b, p] = 0.5 * (shift_lo + shift_hi)
            self.shift_radius[b, p] = 0.5 * (shift_hi - shift_lo).norm()
        h = self.config.thickness
        limit = self.config.neighbor_margin * h
        moved = self.drift[b] > 1e8  # never built (or state reset): rebuild
        for p in range(self.n_patches):
            if not moved:
                for q in range(p, self.n_patches):
                    gap = ti.max(self.patch_lo[b, q] - self.patch_hi[b, p], self.patch_lo[b, p] - self.patch_hi[b, q], 0.0)
                    if gap.norm_sqr() < h * h:
                        rho = self.shift_radius[b, p] + self.shift_radius[b, q]
                        if rho + (self.shift_centre[b, p] - self.shift_centre[b, q]).norm() > limit:
                            moved = True
                            break
        return moved

    @ti.func
    def rebuild_neighbors(self, b):
        self.build_hash(b)
        for i in range(self.n_particles):
            self.neighbor_count[b, i] = 0
        for i in range(self.n_particles):
            self.find_neighbors(b, i)
        for i in range(self.n_particles):
            self.sort_neighbors(b, i)
            self.x_build[b, i] = self.x[b, i]
        self.drift[b] = 0.0
        self.rebuild_count[b] += 1

    @ti.func
    def collide_ground(self, b, i):
        """Table z >= 0 with Coulomb friction on the substep's tangential motion t:
        depth = -z; static if |t| < mu_s depth (t removed), else t shrinks by mu_k depth."""
        p = self.x[b, i]
        if p.z < 0.0 and self.w[b, i] > 0.0:
            depth = -p.z
            p.z = 0.0
            t = ti.Vector([p.x - self.x_prev[b, i].x, p.y - self.x_prev[b, i].y])
            slide = t.norm()
            if slide >= self.config.static_friction * depth:  # kinetic: only part of t is removed
                t *= ti.min(self.config.kinetic_friction * depth / slide, 1.0)
            p.x -= t.x
            p.y -= t.y
            self.x[b, i] = p

    @ti.func
    def update_velocity(self, b, i, dt):
        """v = (x - x_prev) / dt."""
        self.v[b, i] = (self.x[b, i] - self.x_prev[b, i]) / dt

    # ------------------------------------------------------ serial (CPU) frame
    @ti.kernel
    def _frame_serial(self, stats: ti.types.ndarray(), targets: ti.types.ndarray()):
        """One frame: cloths in parallel, each cloth's substeps and sweeps serial (Gauss-Seidel)."""
        dt = self.config.dt
        # Taichi runs a parallel loop of a few iterations on one thread, so the loop spans
        # (cloth, particle) pairs and the pair (b, 0) simulates cloth b: B cloths use B cores.
        for b, first in ti.ndrange(self.batch, self.n_particles):
            if first == 0:
                self.begin_frame(b, targets)
            if first == 0 and self.active[b]:
                for s in range(self.config.substeps):
                    t = (s + 1.0) / self.config.substeps
                    for i in range(self.n_particles):
                        self.predict(b, i, dt, t)
                    for it in range(self.config.iterations):
                        for c in range(self.n_constraints):
                            self.solve_distance(b, c, dt, it)
                    for i in range(self.n_particles):
                        self.solve_tether(b, i)
                        if ti.static(self.config.self_collision):
                            self.x_sweep[b, i] = self.x[b, i]  # the self-collision sweep starts here
                    if ti.static(self.config.self_collision):
                        self.measure_drift(b)
                        if self.lists_expired(b):
                            if self.patches_moved(b):
                                self.rebuild_neighbors(b)
                        for i in range(self.n_particles):
                            self.self_collide_gs(b, i)
                    for i in range(self.n_particles):
                        self.collide_ground(b, i)
                        self.update_velocity(b, i, dt)
            if first == 0:
                self.end_frame(b, stats)

    # ---------------------------------------------------- parallel (GPU) frame
    def _frame_parallel(self):
        for s in range(self.config.substeps):
            self._predict_all((s + 1.0) / self.config.substeps)
            for it in range(self.config.iterations):
                for c in range(len(self.color_offsets) - 1):
                    self._solve_color(self.color_offsets[c], self.color_offsets[c + 1], it)
            self._solve_tethers_all()
            if self.config.self_collision:
                self._refresh_neighbors_all()
                self._self_collide_all()
            self._finish_substep()

    @ti.kernel
    def _predict_all(self, t: ti.f32):
        for b, i in self.x:
            if self.active[b]:
                self.predict(b, i, self.config.dt, t)

    @ti.kernel
    def _solve_color(self, start: ti.i32, end: ti.i32, it: ti.i32):
        for b, c in ti.ndrange(self.batch, (start, end)):
            if self.active[b]:
                self.solve_distance(b, c, self.config.dt, it)

    @ti.kernel
    def _solve_tethers_all(self):
        for b, i in self.x:
            if self.active[b]:
                self.solve_tether(b, i)

    @ti.kernel
    def _refresh_neighbors_all(self):
        for b in range(self.batch):  # the drift, measured now (a max: the same in any order)
            if self.active[b] and self.drift[b] < 1e8:
                self.drift[b] = 0.0
        for b, i in self.x:
            if self.active[b] and self.drift[b] < 1e8:
                ti.atomic_max(self.drift[b], self.particle_drift(b, i, self.reference_shift(b)))
        for b in range(self.batch):
            self.rebuild[b] = 0
            if self.active[b] and self.lists_expired(b):
                if self.patches_moved(b):
                    self.rebuild[b] = 1
                    self.build_hash(b)
        for b, i in self.x:
            if self.rebuild[b]:
                self.find_neighbors(b, i)
                self.sort_neighbors(b, i)
                self.x_build[b, i] = self.x[b, i]
        for b in range(self.batch):
            if self.rebuild[b]:
                self.drift[b] = 0.0
                self.rebuild_count[b] += 1

    @ti.kernel
    def _self_collide_all(self):
        for b, i in self.x:
            if self.active[b] and self.w[b, i] > 0.0:
                self.self_collide_gather(b, i)
        for b, i in self.x:
            if self.active[b]:
                self.x[b, i] = self.x[b, i] + self.dx[b, i]
                self.dx[b, i] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _finish_substep(self):
        for b, i in self.x:
            if self.active[b]:
                self.collide_ground(b, i)
        for b, i in self.x:
            if self.active[b]:
                self.update_velocity(b, i, self.config.dt)

    # ------------------------------------------------------------ measures
    def edge_strains(self) -> np.ndarray:
        """(B, E) relative stretch of each mesh edge (see `edge_strains`)."""
        return edge_strains(self.garment, self.positions())

    def edge_strain(self) -> np.ndarray:
        """(B,) largest relative stretch over the mesh edges."""
        return self.edge_strains().max(axis=1)
