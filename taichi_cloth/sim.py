"""XPBD cloth on a table: B copies of one garment simulated together.

One substep, in order (`SUBSTEP`); each stage is the `ti.func` of its name below, with the
equation it implements:

    predict           v += g dt, damping, speed clamp ('global'), x* = x + v dt (a grasped
                      particle follows its gripper)
    stretch_and_bend  XPBD distance constraints in one graph-coloured sweep, each either `stretch`
                      (a mesh edge) or `bend` (the two vertices opposite an interior edge); with
                      bending 'dihedral' or 'isometric', the stretch sweep then one of `bend_hinge`
                      (the bending of each interior edge's two triangles)
    tether            while held: each particle within its rest-surface distance of the nearest
                      held one
    self_collision    (speed clamp 'relative': `limit_approach` first) particle pairs that are not
                      mesh neighbours, closer than the thickness when the sweep starts, are pushed
                      apart, with Coulomb friction between the layers
    table_contact     z >= 0, with Coulomb friction against the table
    update_velocity   v = (x* - x) / dt

Two schedules run that list (schedules.py; `ClothSim(solver=...)`):

    per_cloth   (the CPU's) the whole frame is one kernel whose outermost loop runs over cloths, one
                cloth per thread; each cloth sweeps its particles and constraints in index order
                (Gauss-Seidel): bit-for-bit reproducible, and cloth b of a batch equals that cloth
                simulated alone.
    per_stage   (a GPU's) one parallel launch per stage. A colour of the constraints touches each
                particle once, so the constraint sweep is per_cloth's Gauss-Seidel order; self-
                collision gathers each particle's corrections (Jacobi) instead of scattering them.

The bookkeeping lives beside: mesh.py (what is derived from the rest mesh, in NumPy), neighbors.py
(self-collision's candidate pairs: a spatial hash, neighbour lists and when they expire),
grippers.py (grasp, release, tether lengths).

Nothing runs at import: call `ti.init(arch=...)` first (see `init_taichi`).
"""

import typing
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .cli import param
from .fields import FieldTree
from .grippers import NO_GRIPPER, Grippers
from .mesh import (bending_hinges, color_constraints, distance_constraints, edge_strains, particle_masses,
                   triangle_corners, two_ring)
from .neighbors import APPROACH_REACH, NeighborLists
from .schedules import PerCloth, PerStage

if typing.TYPE_CHECKING:
    from .garments import Garment

__all__ = ["GRAVITY", "NO_GRIPPER", "SUBSTEP", "SOLVERS", "SimConfig", "ClothSimError", "init_taichi",
           "ClothSim", "color_constraints", "edge_strains", "particle_masses", "triangle_corners", "two_ring"]

GRAVITY = 9.81          # m/s^2, along -z
# the stages of one substep, in order: both schedules are built from this list
SUBSTEP = ("predict", "stretch_and_bend", "tether", "self_collision", "table_contact", "update_velocity")
SOLVERS = {"per_cloth": PerCloth, "per_stage": PerStage}  # `ClothSim(solver=...)`, or "auto"
BENDING_MODELS = ("distance", "dihedral", "isometric")
SPEED_CLAMPS = ("global", "relative")
BAD, MOVING = 0, 1      # columns of ClothSim.frame_stats
DEGENERATE = 1e-6       # a hinge triangle with |n|^2 below this times |e|^4 is skipped (height < 0.001 |e|)


@dataclass(frozen=True)
class SimConfig:
    """Physical and numerical parameters; every field is a demo flag (`--help`)."""
    frame_dt: float = param(1.0 / 60.0, "s, one frame; `step()` advances whole frames")
    substeps: int = param(10, "substeps per frame (small steps beat many iterations)")
    adaptive_substeps: int = param(8, "a frame takes up to this many times `substeps` where its fastest particle "
                                      "or gripper would move more than max_travel thickness in one, so the "
                                      "global clamp does not slow a fall (1: always `substeps`)")
    iterations: int = param(1, "constraint sweeps per substep")
    stretch_compliance: float = param(0.0, "m/N, XPBD alpha of mesh edges (0 = inextensible)")
    bending: str = param("isometric", "bending model: 'distance' (a distance constraint across each interior "
                                     "edge, bend_compliance), 'dihedral' (1/2 k theta^2 per interior edge, "
                                     "from bending_length) or 'isometric' (1/2 k |K|^2, the same k: quadratic "
                                     "in the positions, the dihedral's for small angles, cheaper)")
    bend_compliance: float = param(2.0, "m/N, XPBD alpha of the bending pairs (larger = softer), "
                                        "bending 'distance'")
    bending_length: float = param(0.02, "m, the fabric's bending length c (cantilever test, ASTM D1388): "
                                        "flexural rigidity G = density g c^3; bending 'dihedral' or 'isometric'")
    density: float = param(0.2, "kg/m^2, areal density of the fabric (T-shirt cotton ~0.15-0.2)")
    damping: float = param(1.0, "1/s, velocity damping, the reference's FleX value (a 1.5 m drop lands at 0.82 "
                                "of the free-fall speed)")
    thickness: float = param(0.012, "m, closest distance two non-neighbouring particles may reach")
    self_collision: bool = param(True, "particle-particle collision between non-neighbours")
    self_friction: float = param(0.6, "Coulomb mu between cloth layers (cotton on cotton ~0.6)")
    static_friction: float = param(0.8, "Coulomb mu_s against the table")
    kinetic_friction: float = param(0.6, "Coulomb mu_k against the table")
    speed_clamp: str = param("global", "'global': no particle moves more than max_travel thickness per "
                                       "substep; 'relative': no two particles within 2 thickness close in on "
                                       "each other faster (free fall is not slowed)")
    max_travel: float = param(0.25, "largest motion per substep, as a fraction of `thickness` (see speed_clamp)")
    neighbor_margin: float = param(1.5, "neighbour lists reach (1 + margin) thickness; rebuilt once used up")
    max_neighbors: int = param(192, "neighbour list capacity per particle, per_cloth solver: its pairs with "
                                    "higher indices; at most 160 particles a thickness apart fit within the "
                                    "default neighbour radius (sphere packing; see neighbor_overflows)")
    grasp_radius: float = param(0.02, "m, gripper takes the particles within this xy radius")
    max_grippers: int = param(2, "grippers per cloth")
    blowup_speed: float = param(50.0, "m/s; a faster particle (or a NaN) raises ClothSimError")
    rest_speed: float = param(0.02, "m/s; a particle moving slower over a frame is at rest")
    rest_fraction: float = param(0.01, "a cloth has settled once fewer of its particles move")

    def __post_init__(self):
        if self.bending not in BENDING_MODELS:
            raise ValueError(f"SimConfig.bending must be one of {BENDING_MODELS}, got {self.bending!r}")
        if self.speed_clamp not in SPEED_CLAMPS:
            raise ValueError(f"SimConfig.speed_clamp must be one of {SPEED_CLAMPS}, got {self.speed_clamp!r}")
        positive = ("frame_dt", "density", "thickness", "max_travel", "neighbor_margin", "grasp_radius",
                    "blowup_speed", "rest_speed", "rest_fraction", "bending_length")
        non_negative = ("stretch_compliance", "bend_compliance", "damping", "self_friction",
                        "static_friction", "kinetic_friction")
        at_least_one = ("substeps", "adaptive_substeps", "iterations", "max_neighbors", "max_grippers")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in at_least_one:
            if getattr(self, name) < 1:
                raise ValueError(f"SimConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.speed_clamp == "relative" and not self.neighbor_margin > APPROACH_REACH - 1.0:
            raise ValueError(f"SimConfig.neighbor_margin must be > {APPROACH_REACH - 1.0:g} with speed_clamp "
                             f"'relative' (its pairs reach {APPROACH_REACH:g} thickness; the lists must reach "
                             f"further), got {self.neighbor_margin}")

    @property
    def dt(self) -> float:
        return self.frame_dt / self.substeps

    @property
    def flexural_rigidity(self) -> float:
        """G = w c^3, N m: the weight per area w = density g times the bending length cubed."""
        return self.density * GRAVITY * self.bending_length ** 3

    @property
    def speed_limit(self) -> float:
        """m/s, the clamp on a particle's speed ('global') or on how fast two close ones approach, at
        `substeps` per frame (with adaptive substeps, a frame that takes n allows n / substeps times it)."""
        return self.max_travel * self.thickness / self.dt

    @property
    def max_substeps(self) -> int:
        return self.substeps * self.adaptive_substeps

    @property
    def neighbor_radius(self) -> float:
        return (1.0 + self.neighbor_margin) * self.thickness


# the defaults before the physics switch (distance bending, a fall capped at 1.8 m/s, heavy damping):
# the bench scripts and tests that measure the old physics build on OLD_DEFAULTS
OLD_DEFAULT_FIELDS = {"bending": "distance", "adaptive_substeps": 1, "damping": 3.0}
OLD_DEFAULTS = SimConfig(**OLD_DEFAULT_FIELDS)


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


@ti.data_oriented
class ClothSim:
    """B cloths of one garment on a table, with up to `max_grippers` grippers each.

    `solver`: "per_cloth" or "per_stage" (see the module docstring), or "auto": per_cloth on the
    CPU, per_stage on a GPU.
    """

    def __init__(self, garment: "Garment", batch: int = 1, config: SimConfig = SimConfig(),
                 solver: str = "auto"):
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        if solver == "auto":
            solver = "per_cloth" if ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64) else "per_stage"
        if solver not in SOLVERS:
            renamed = {"serial": "per_cloth", "parallel": "per_stage"}
            hint = f" (renamed {solver!r} -> {renamed[solver]!r})" if solver in renamed else ""
            raise ValueError(f"solver must be 'auto', 'per_cloth' or 'per_stage', got {solver!r}{hint}")
        self.garment, self.batch, self.config, self.solver = garment, batch, config, solver
        B, N = batch, garment.n_particles
        self.n_particles = N

        # every field of the simulator, its grippers and neighbour lists: one tree, freed by close()
        self.fields = fields = FieldTree()
        # per-particle state, (B, N)
        self.x = fields.vector(3, ti.f32, (B, N))        # positions, m
        self.v = fields.vector(3, ti.f32, (B, N))        # velocities, m/s
        self.x_prev = fields.vector(3, ti.f32, (B, N))   # positions at the substep start
        self.x_frame = fields.vector(3, ti.f32, (B, N))  # positions at the frame start
        self.w = fields.scalar(ti.f32, (B, N))           # inverse mass (0 while grasped)
        self.x_sweep = fields.vector(3, ti.f32, (B, N))  # per_cloth: positions where the
                                                         # self-collision sweep started
        self.dx = fields.vector(3, ti.f32, (B, N))       # per_stage: gathered corrections
        # adaptive substeps (`adaptive_substeps` > 1; else unused): per cloth, the substep count of
        # the last frame it stepped; per_stage also keeps the substep's length, its time in the
        # frame and whether the cloth steps in it
        self.adaptive = config.adaptive_substeps > 1
        self.substep_count = fields.scalar(ti.i32, B)
        self.substep_dt = fields.scalar(ti.f32, B)
        self.substep_time = fields.scalar(ti.f32, B)
        self.stepping = fields.scalar(ti.i32, B)
        self.inv_mass0 = (1.0 / particle_masses(garment, config.density)).astype(np.float32)
        self.w0 = fields.scalar(ti.f32, N, value=self.inv_mass0)  # inverse mass when free
        # distance constraints, shared by all cloths, in colour order
        self.hinged = config.bending != "distance"  # bending by hinges, not distance pairs
        constraints = distance_constraints(garment, config.stretch_compliance,
                                           None if self.hinged else config.bend_compliance)
        self.n_constraints = C = len(constraints.pairs)
        self.color_offsets = constraints.offsets.tolist()  # colour k is [offsets[k], offsets[k+1])
        self.pair = fields.vector(2, ti.i32, C, value=constraints.pairs)
        self.rest_length = fields.scalar(ti.f32, C, value=constraints.rest_length)
        self.alpha = fields.scalar(ti.f32, C, value=constraints.compliance)  # XPBD compliance, m/N
        self.bending = fields.scalar(ti.i32, C, value=constraints.bending)   # 1: bend, 0: stretch
        self.lagrange = fields.scalar(ti.f32, (B, C) if config.iterations > 1 else (1, 1))
        # bending hinges (bending "dihedral" or "isometric"), shared by all cloths, in colour order
        self.n_hinges, self.hinge_offsets = 0, [0]
        if self.hinged:
            self._make_hinges(garment, B, config)
        # per cloth
        self.active = fields.scalar(ti.i32, B)  # steps this frame
        self.uploaded_active = None             # the `active` mask last copied to the field
        # per frame, written by the frame kernel into this host array (no field read-back): NaN or
        # blow-up seen, particles faster than rest_speed
        self.frame_stats = np.zeros((B, 2), np.float32)

        self.grippers = Grippers(garment, B, config, self.x, self.w, self.w0, fields)
        self.neighbors = NeighborLists(garment, B, config, self.x, fields, each_pair_once=solver == "per_cloth")
        fields.finalize()
        self.schedule = SOLVERS[solver](self, SUBSTEP)
        self.reset()

    def _make_hinges(self, garment: "Garment", B: int, config: SimConfig) -> None:
        hinges = bending_hinges(garment, config.flexural_rigidity)
        self.n_hinges = H = len(hinges.hinges)
        self.hinge_offsets = hinges.offsets.tolist()
        rest = garment.rest_positions
        tips = np.linalg.norm(rest[hinges.hinges[:, 2]] - rest[hinges.hinges[:, 3]], axis=1)
        values = dict(  # each hinge field's values (none without hinges: the fields are placeholders)
            hinge=hinges.hinges, rest_angle=hinges.rest_angle,
            alpha=(1.0 / hinges.stiffness).astype(np.float32),
            min_tip=np.minimum(tips, config.thickness).astype(np.float32),
            weight=hinges.weights, flat=hinges.flat.astype(np.int32),
        ) if H else {}
        fields, one = self.fields, max(H, 1)
        self.hinge = fields.vector(4, ti.i32, one, values.get("hinge"))         # a, b (the edge), p, q (the tips)
        self.hinge_rest_angle = fields.scalar(ti.f32, one, values.get("rest_angle"))  # rad
        self.hinge_alpha = fields.scalar(ti.f32, one, values.get("alpha"))      # XPBD compliance 1 / k, 1/(N m)
        self.hinge_min_tip = fields.scalar(ti.f32, one, values.get("min_tip"))  # m, closest the tips p, q may come
        self.hinge_lagrange = fields.scalar(ti.f32, (B, H) if H and config.iterations > 1 else (1, 1))
        self.hinge_weight = fields.vector(4, ti.f32, one, values.get("weight"))  # 1/m, q of K = sum q_k x_k
        self.hinge_flat = fields.scalar(ti.i32, one, values.get("flat"))         # 1: flat at rest (isometric)
        self.curvature_lagrange = fields.vector(
            3, ti.f32, (B, H) if H and config.iterations > 1 and config.bending == "isometric" else (1, 1))

    def close(self) -> None:
        """Free the simulator's Taichi fields (Taichi keeps them until `ti.reset` otherwise, and a
        process may hold about 500 simulators and renderers). The simulator is unusable afterwards."""
        self.fields.free()

    def _check_open(self) -> None:
        self.fields.check_open("this ClothSim")

    # ------------------------------------------------------------------ state
    def reset(self, positions: np.ndarray | None = None, envs: np.ndarray | None = None) -> None:
        """Cloths to `positions` ((N,3) or (B,N,3); default the flat rest pose), at rest, released."""
        x = self.garment.rest_positions if positions is None else positions
        self.set_state(x, envs=envs)

    def set_state(self, positions: np.ndarray, velocities: np.ndarray | None = None,
                  envs: np.ndarray | None = None) -> None:
        """Set the positions (and velocities, default zero) of every cloth, or of those where
        `envs` (B,) is true; their grippers are released. Other cloths are left exactly as they were."""
        self._check_open()
        x = self._batched(positions, "positions")
        v = np.zeros_like(x) if velocities is None else self._batched(velocities, "velocities")
        envs = self.env_mask(envs, "envs")
        B, N = self.batch, self.n_particles
        fresh = {  # field: its value for a freshly set cloth, (B, ...) broadcastable
            self.x: x, self.v: v, self.x_prev: x, self.x_frame: x,
            self.w: np.broadcast_to(self.inv_mass0, (B, N)),
            **self.grippers.fresh_state(),
            **self.neighbors.fresh_state(),  # no lists: a neighbour search on the next substep
        }
        self.frame_stats[envs] = (0.0, N)  # not settled until a frame has been stepped
        self.grippers.next_targets[envs] = 0.0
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

    def env_mask(self, envs, name: str = "envs") -> np.ndarray:
        """A (B,) bool mask, all True for None; anything else is a clear error."""
        if envs is None:
            return np.ones(self.batch, dtype=bool)
        mask = np.asarray(envs)
        if mask.dtype != bool or mask.shape != (self.batch,):
            raise ValueError(f"{name} must be a bool array of shape ({self.batch},), "
                             f"got {mask.dtype} {mask.shape}")
        return mask

    def positions(self) -> np.ndarray:
        """(B, N, 3) particle positions, metres."""
        self._check_open()
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        """(B, N, 3) particle velocities at the end of the last substep, m/s."""
        self._check_open()
        return self.v.to_numpy()

    def frame_speeds(self) -> np.ndarray:
        """(B, N) distance each particle moved in the last frame / frame_dt, m/s."""
        self._check_open()
        return np.linalg.norm(self.x.to_numpy() - self.x_frame.to_numpy(), axis=2) / self.config.frame_dt

    # ------------------------------------------------------------- grippers
    def grasp(self, gripper: int, points: np.ndarray, envs: np.ndarray | None = None) -> np.ndarray:
        """Close `gripper` at `points` (B, 2 or 3): pinch the top layer within `grasp_radius` (xy).

        The gripper takes the particles within the radius whose height is within one thickness of
        the highest of them (a real gripper pinches the top), pins them (inverse mass 0) and carries
        them rigidly from then on. Returns the number of particles taken per cloth (0: missed).
        """
        self._check_open()
        return self.grippers.grasp(gripper, points, self.env_mask(envs, "envs"))

    def hold(self, gripper: int, particles: np.ndarray) -> np.ndarray:
        """Close `gripper` on exactly the particles where `particles` ((N,) or (B, N) bool) is set,
        e.g. the clamped end of a cantilever strip (`bench/cantilever.py`); the gripper sits at
        their mean position and carries them rigidly, as after `grasp`. Returns the count per cloth."""
        self._check_open()
        self.grippers.check(gripper)
        held = np.asarray(particles)
        if held.dtype != bool or held.shape not in ((self.n_particles,), (self.batch, self.n_particles)):
            raise ValueError(f"particles must be a bool array of shape ({self.n_particles},) or "
                             f"({self.batch}, {self.n_particles}), got {held.dtype} {held.shape}")
        held = np.broadcast_to(held, (self.batch, self.n_particles)).copy()
        grip = self.grippers.grip.to_numpy()
        if ((grip != NO_GRIPPER) & held).any() or ((grip == gripper).any(axis=1) & held.any(axis=1)).any():
            raise ValueError(f"gripper {gripper} or some of these particles are already held: release first")
        x = self.x.to_numpy()
        counts = np.maximum(held.sum(axis=1, keepdims=True), 1)
        centres = ((x * held[..., None]).sum(axis=1) / counts).astype(np.float32)
        return self.grippers.hold(gripper, held, centres, x, grip)

    def release(self, gripper: int, envs: np.ndarray | None = None) -> None:
        """Open `gripper`: its particles get their mass back and keep the gripper's velocity."""
        self._check_open()
        self.grippers.release(gripper, self.env_mask(envs, "envs"))

    def move_gripper(self, gripper: int, targets: np.ndarray) -> None:
        """Where `gripper` of each cloth (B, 3) is at the end of the next frame (linear in between)."""
        self._check_open()
        self.grippers.move(gripper, targets)

    def gripper_positions(self) -> np.ndarray:
        """(B, G, 3) gripper positions at the end of the last frame (or where they grasped), m."""
        self._check_open()
        return self.grippers.position.to_numpy()

    # ------------------------------------------------------------ stepping
    def step(self, frames: int = 1, active: np.ndarray | None = None) -> None:
        """Advance the cloths by `frames` frames: all of them, or those where `active` (B,) is true.

        Raises ClothSimError, naming the environment, on NaN or blow-up.
        """
        self._check_open()
        mask = self.env_mask(active, "active").astype(np.int32)
        if self.uploaded_active is None or not np.array_equal(mask, self.uploaded_active):
            self.active.from_numpy(mask)
            self.uploaded_active = mask
        for _ in range(frames):
            self.schedule.frame(self.frame_stats, self.grippers.next_targets)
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
        self.grippers.take_targets(b, targets)
        for i in range(self.n_particles):
            self.x_frame[b, i] = self.x[b, i]

    @ti.func
    def frame_substeps(self, b):
        """Adaptive substeps: how many cloth b takes this frame, n = ceil(travel / (max_travel h))
        within [substeps, max_substeps], travel the most a particle may move in the frame: its speed
        plus what gravity adds, times frame_dt, or for a held particle its gripper's move (targets
        taken). A frame that needs more than max_substeps is slowed by the clamp."""
        fastest2 = 0.0
        moved2 = 0.0
        for i in range(self.n_particles):
            g = self.grippers.grip[b, i]
            if g == NO_GRIPPER:
                fastest2 = ti.max(fastest2, self.v[b, i].norm_sqr())
            else:
                moved2 = ti.max(moved2, (self.grippers.carried(b, i, g, 1.0) - self.x[b, i]).norm_sqr())
        frame = self.config.frame_dt
        travel = ti.max((ti.sqrt(fastest2) + GRAVITY * frame) * frame, ti.sqrt(moved2))
        n = ti.cast(ti.ceil(travel / (self.config.max_travel * self.config.thickness)), ti.i32)
        n = ti.min(ti.max(n, self.config.substeps), self.config.max_substeps)
        self.substep_count[b] = n
        return n

    @ti.func
    def end_frame(self, b, stats: ti.template()):
        """Grippers reach their targets; cloth b's NaN/blow-up flag and moving particles, measured
        over the whole frame (|x_end - x_start| / frame_dt): a particle resting on another layer
        carries a velocity of about g dt inside a substep but does not move."""
        if self.active[b]:
            self.grippers.reach_targets(b)
        bad, moving = 0, 0
        for i in range(self.n_particles):
            s2 = self.v[b, i].norm_sqr()
            finite = not (ti.math.isnan(s2) or ti.math.isinf(s2) or ti.math.isnan(self.x[b, i].sum()))
            if not finite or s2 > self.config.blowup_speed ** 2:
                bad = 1
            elif self.active[b]:
                speed = (self.x[b, i] - self.x_frame[b, i]).norm() / self.config.frame_dt
                if speed > self.config.rest_speed:
                    moving += 1
        stats[b, BAD], stats[b, MOVING] = bad, moving

    # ------------------------------------------------------------ the stages
    @ti.func
    def predict(self, b, i, dt, t):
        """v <- (v + g dt) * (1 - damping dt), |v| <= max_travel h / dt ('global');  x_prev <- x;
        x <- x + v dt. A grasped particle instead moves rigidly with its gripper, to where it is at
        substep time t."""
        self.x_prev[b, i] = self.x[b, i]
        g = self.grippers.grip[b, i]
        if g == NO_GRIPPER:
            v = self.v[b, i]
            v.z -= GRAVITY * dt
            v *= ti.max(0.0, 1.0 - self.config.damping * dt)
            if ti.static(self.config.speed_clamp == "global"):
                limit = self.config.speed_limit * (self.config.dt / dt)  # exactly speed_limit at `substeps`
                speed = v.norm()
                if speed > limit:
                    v *= limit / speed
            self.v[b, i] = v
            self.x[b, i] = self.x[b, i] + v * dt
        else:
            self.x[b, i] = self.grippers.carried(b, i, g, t)

    @ti.func
    def stretch_and_bend(self, b, c, dt, iteration):
        """Constraint c of the coloured sweep: a bending pair or a mesh edge."""
        if self.bending[c]:
            self.bend(b, c, dt, iteration)
        else:
            self.stretch(b, c, dt, iteration)

    @ti.func
    def stretch(self, b, c, dt, iteration):
        """Mesh edge c = (i, j) keeps its rest length L: C = |x_i - x_j| - L, an XPBD distance
        constraint of compliance `stretch_compliance` (0: inextensible)."""
        self.xpbd_distance(b, c, dt, iteration)

    @ti.func
    def bend(self, b, c, dt, iteration):
        """Bending: the two vertices i, j opposite an interior edge (the tips of its two triangles)
        keep their rest distance L, C = |x_i - x_j| - L, an XPBD distance constraint of compliance
        `bend_compliance`: folding the triangles about their edge brings i and j closer."""
        self.xpbd_distance(b, c, dt, iteration)

    @ti.func
    def xpbd_distance(self, b, c, dt, iteration):
        """XPBD distance constraint c = (i, j), C = |x_i - x_j| - L, compliance alpha:
        dlambda = (-C - alpha~ lambda) / (w_i + w_j + alpha~),  alpha~ = alpha / dt^2,
        x_i += w_i dlambda n,  x_j -= w_j dlambda n,  n = (x_i - x_j) / |x_i - x_j|."""
        i, j = self.pair[c][0], self.pair[c][1]
        wi, wj = self.w[b, i], self.w[b, j]
        d = self.x[b, i] - self.x[b, j]
        length = d.norm()
        alpha = self.alpha[c] * (1.0 / (dt * dt))  # times 1/dt^2: a constant and a run-time dt give the same bits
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
    def bend_hinge(self, b, h, dt, iteration):
        """Hinge h of the coloured sweep: `bend_isometric` if bending is 'isometric' and the hinge is
        flat at rest (a seam's folded hinge keeps the dihedral angle), else `bend_dihedral`; then
        `keep_tips_apart`."""
        if ti.static(self.config.bending == "isometric"):
            if self.hinge_flat[h]:
                self.bend_isometric(b, h, dt, iteration)
            else:
                self.bend_dihedral(b, h, dt, iteration)
        else:
            self.bend_dihedral(b, h, dt, iteration)
        self.keep_tips_apart(b, h)

    @ti.func
    def bend_isometric(self, b, h, dt, iteration):
        """Isometric bending of hinge h (Bergou et al. 2006): energy 1/2 k |K|^2 with K = sum_k q_k x_k
        over its four particles (`mesh.curvature_weights`; |K| = 2 sin(theta / 2) for a fold by theta
        without stretch). K is linear in x, so the XPBD step is exact: dlambda = -(K + alpha~ lambda)
        / (sum_k w_k q_k^2 + alpha~), x_k += w_k q_k dlambda, alpha~ = 1 / (k dt^2)."""
        ids = self.hinge[h]
        q = self.hinge_weight[h]
        w = ti.Vector([self.w[b, ids[0]], self.w[b, ids[1]], self.w[b, ids[2]], self.w[b, ids[3]]])
        curvature = ti.Vector([0.0, 0.0, 0.0])
        for k in ti.static(range(4)):
            curvature += q[k] * self.x[b, ids[k]]
        alpha = self.hinge_alpha[h] * (1.0 / (dt * dt))
        lam = ti.Vector([0.0, 0.0, 0.0])
        if ti.static(self.config.iterations > 1):
            if iteration > 0:
                lam = self.curvature_lagrange[b, h]
        dlam = -(curvature + alpha * lam) / ((w * q).dot(q) + alpha)
        for k in ti.static(range(4)):
            self.x[b, ids[k]] = self.x[b, ids[k]] + w[k] * q[k] * dlam
        if ti.static(self.config.iterations > 1):
            self.curvature_lagrange[b, h] = lam + dlam

    @ti.func
    def bend_dihedral(self, b, h, dt, iteration):
        """Dihedral bending of hinge h (edge a-b, tips p and q): C = theta - theta_0, the signed
        angle between the two triangles' normals n1 = e x (p - a), n2 = (q - a) x e (e = b - a),
        an XPBD constraint of compliance 1/k (energy 1/2 k C^2). Its gradients (Bridson et al. 2003):
        grad_p = -|e| n1 / |n1|^2, grad_q = -|e| n2 / |n2|^2,
        grad_a = -((p - b).e n1 / |n1|^2 + (q - b).e n2 / |n2|^2) / |e|, grad_b = -(the other three)."""
        ids = self.hinge[h]
        xa, xb, xp, xq = self.x[b, ids[0]], self.x[b, ids[1]], self.x[b, ids[2]], self.x[b, ids[3]]
        wa, wb, wp, wq = self.w[b, ids[0]], self.w[b, ids[1]], self.w[b, ids[2]], self.w[b, ids[3]]
        e = xb - xa
        length = e.norm()
        n1, n2 = e.cross(xp - xa), (xq - xa).cross(e)
        n1_sq, n2_sq = n1.norm_sqr(), n2.norm_sqr()
        tiny = DEGENERATE * length ** 4  # a triangle flattened onto its edge has no normal
        if wa + wb + wp + wq > 0.0 and n1_sq > tiny and n2_sq > tiny:
            s1, s2 = n1 / n1_sq, n2 / n2_sq
            gp, gq = -length * s1, -length * s2
            ga = -((xp - xb).dot(e) * s1 + (xq - xb).dot(e) * s2) / length
            gb = -(ga + gp + gq)
            c = ti.atan2(n1.cross(n2).dot(e) / length, n1.dot(n2)) - self.hinge_rest_angle[h]
            if c > ti.math.pi:  # the shorter way round
                c -= 2.0 * ti.math.pi
            elif c < -ti.math.pi:
                c += 2.0 * ti.math.pi
            alpha = self.hinge_alpha[h] * (1.0 / (dt * dt))
            lam = 0.0
            if ti.static(self.config.iterations > 1):
                if iteration > 0:
                    lam = self.hinge_lagrange[b, h]
            dlam = (-c - alpha * lam) / (wa * ga.norm_sqr() + wb * gb.norm_sqr() + wp * gp.norm_sqr()
                                         + wq * gq.norm_sqr() + alpha)
            self.x[b, ids[0]] = xa + wa * dlam * ga
            self.x[b, ids[1]] = xb + wb * dlam * gb
            self.x[b, ids[2]] = xp + wp * dlam * gp
            self.x[b, ids[3]] = xq + wq * dlam * gq
            if ti.static(self.config.iterations > 1):
                self.hinge_lagrange[b, h] = lam + dlam

    @ti.func
    def keep_tips_apart(self, b, h):
        """The fold's two tips stay min(thickness, rest distance) apart, also where self-collision
        skips them (a seam's two layers): a hinge never folds flat, where a dihedral angle would
        wrap round and push them through each other."""
        ids = self.hinge[h]
        wp, wq = self.w[b, ids[2]], self.w[b, ids[3]]
        d = self.x[b, ids[2]] - self.x[b, ids[3]]
        gap = d.norm()
        if wp + wq > 0.0 and gap < self.hinge_min_tip[h] and gap > 1e-9:
            push = (self.hinge_min_tip[h] - gap) / (wp + wq) * d / gap
            self.x[b, ids[2]] = self.x[b, ids[2]] + wp * push
            self.x[b, ids[3]] = self.x[b, ids[3]] - wq * push

    @ti.func
    def tether(self, b, i):
        """Long-range attachment (Kim et al. 2012) while the cloth is held: a particle stays within
        its rest-surface distance L of the nearest held particle a, |x_i - x_a| <= L (one-sided)."""
        a = self.grippers.anchor[b, i]
        if a != NO_GRIPPER and self.w[b, i] > 0.0:
            d = self.x[b, i] - self.x[b, a]
            length = d.norm()
            if length > self.grippers.anchor_dist[b, i]:
                self.x[b, i] = self.x[b, a] + d * (self.grippers.anchor_dist[b, i] / length)

    @ti.func
    def self_collision(self, b, i, j):
        """Push particles i and j (not within two mesh edges) apart to the distance h = `thickness`,
        with Coulomb friction on their relative tangential motion t in this substep: static (t
        removed) while |t| < mu depth, else t shrinks by mu depth; depth = h - |x_i - x_j|, mu =
        `self_friction`. Each particle takes its inverse-mass share. Returns (dx_i, dx_j)."""
        d = self.x[b, i] - self.x[b, j]
        dist2 = d.norm_sqr()
        h = self.config.thickness
        di = ti.Vector([0.0, 0.0, 0.0])
        dj = ti.Vector([0.0, 0.0, 0.0])
        wi, wj = self.w[b, i], self.w[b, j]
        if dist2 < h * h and dist2 > 1e-12 and wi + wj > 0.0:
            dist = ti.sqrt(dist2)
            n = d / dist
            if ti.static(self.config.speed_clamp == "relative"):  # a pair may cross within a substep
                came = self.x_prev[b, i] - self.x_prev[b, j]
                if d.dot(came) < 0.0 and came.norm_sqr() > 1e-12:  # back to the side it came from
                    n = came.normalized()
                    dist = d.dot(n)  # negative: the depth h - dist exceeds h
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
    def limit_approach(self, b, i, j):
        """speed_clamp 'relative': particles i and j, closer than APPROACH_REACH h (2 h) both at the
        substep start and where the pass started (`x_sweep`: the lists hold every pair that close
        there, so when they were built changes nothing), close in on each other by at most
        max_travel h this substep: the excess of the approach a = -(dx_i - dx_j) . n0 (n0 = their
        direction at the substep start) is taken off, each particle its inverse-mass share.
        Returns (dx_i, dx_j)."""
        d0 = self.x_prev[b, i] - self.x_prev[b, j]
        di = ti.Vector([0.0, 0.0, 0.0])
        dj = ti.Vector([0.0, 0.0, 0.0])
        wi, wj = self.w[b, i], self.w[b, j]
        h = self.config.thickness
        reach2 = self.neighbors.reach ** 2  # APPROACH_REACH h: the lists hold every pair this close
        dist2 = d0.norm_sqr()
        near = dist2 < reach2 and (self.x_sweep[b, i] - self.x_sweep[b, j]).norm_sqr() < reach2
        if near and dist2 > 1e-12 and wi + wj > 0.0:
            n0 = d0 / ti.sqrt(dist2)
            approach = -((self.x[b, i] - self.x_prev[b, i]) - (self.x[b, j] - self.x_prev[b, j])).dot(n0)
            excess = approach - self.config.max_travel * h
            if excess > 0.0:
                di = wi / (wi + wj) * excess * n0
                dj = -wj / (wi + wj) * excess * n0
        return di, dj

    @ti.func
    def limit_approach_gauss_seidel(self, b, i):
        """per_cloth: `limit_approach` over each pair of particle i's list, in place."""
        for k in range(self.neighbors.count[b, i]):
            j = self.neighbors.index[b, i, k]
            di, dj = self.limit_approach(b, i, j)
            self.x[b, i] = self.x[b, i] + di
            self.x[b, j] = self.x[b, j] + dj

    @ti.func
    def self_collision_gauss_seidel(self, b, i):
        """per_cloth: resolve each pair of particle i's neighbour list in place (each pair is
        listed once, with one of its two particles); a contact is a pair closer than `thickness`
        where the sweep started (`x_sweep`)."""
        h2 = self.config.thickness ** 2
        start = self.x_sweep[b, i]
        for k in range(self.neighbors.count[b, i]):
            j = self.neighbors.index[b, i, k]
            if (start - self.x_sweep[b, j]).norm_sqr() < h2:  # most listed pairs are not in contact
                di, dj = self.self_collision(b, i, j)
                self.x[b, i] = self.x[b, i] + di
                self.x[b, j] = self.x[b, j] + dj

    @ti.func
    def pairs_jacobi(self, b, i, approach: ti.template()):
        """per_stage: particle i averages its own corrections over the pairs of its list into `dx`
        (a gather, no scatter; x is fixed while every particle does this): those of
        `limit_approach` if `approach`, else those of `self_collision`."""
        total = ti.Vector([0.0, 0.0, 0.0])
        count = 0
        for k in range(self.neighbors.count[b, i]):
            j = self.neighbors.index[b, i, k]
            di = ti.Vector([0.0, 0.0, 0.0])
            if ti.static(approach):
                di, _ = self.limit_approach(b, i, j)
            else:
                di, _ = self.self_collision(b, i, j)
            if di.norm_sqr() > 0.0:
                total += di
                count += 1
        self.dx[b, i] = total / ti.max(count, 1)

    @ti.func
    def table_contact(self, b, i):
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
        self.v[b, i] = (self.x[b, i] - self.x_prev[b, i]) * (1.0 / dt)  # (as in xpbd_distance)

    # ------------------------------------------------------------ measures
    @property
    def rebuild_count(self):
        """(B,) i32 field: neighbour searches so far per cloth (a cost statistic)."""
        return self.neighbors.rebuild_count

    def neighbor_overflows(self) -> np.ndarray:
        """(B,) True where a neighbour list overflowed since the last reset: some contacts were
        not seen. Raise `SimConfig.max_neighbors` (or lower `neighbor_margin`) if this happens."""
        self._check_open()
        return self.neighbors.overflow.to_numpy().astype(bool)

    def edge_strains(self) -> np.ndarray:
        """(B, E) relative stretch of each mesh edge (see `edge_strains`)."""
        return edge_strains(self.garment, self.positions())

    def edge_strain(self) -> np.ndarray:
        """(B,) largest relative stretch over the mesh edges."""
        return self.edge_strains().max(axis=1)
