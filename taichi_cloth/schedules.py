"""How `ClothSim` runs a frame: the two schedules of its substep.

Both are built from one ordered list of stage names (`sim.SUBSTEP`): a schedule has a method of
each stage's name that runs `ClothSim`'s `ti.func` of that name over what the stage loops over
(particles, constraints in colour order, or contact pairs). Adding a stage is adding its name to
the list, its `ti.func` to ClothSim and its loop to both schedules here.
"""
import taichi as ti


def check_stages(schedule, stages) -> None:
    missing = [stage for stage in stages if not callable(getattr(schedule, stage, None))]
    if missing:
        raise ValueError(f"{type(schedule).__name__} has no loop for the stages {missing}")


@ti.data_oriented
class PerCloth:
    """One kernel per frame at fixed substeps (the CPU's schedule). Its outermost loop runs over
    cloths, one per thread; each cloth runs the stages one after another, each a serial loop over
    its particles or constraints (Gauss-Seidel). Each stage method takes (cloth b, dt, substep time t).

    With adaptive substeps each cloth counts its own substeps (`ClothSim.frame_substeps`) and, in
    the same launch, runs them along one of two compiled paths: a cloth that takes `substeps` runs
    exactly the fixed frame's code (the count and dt constants: bit for bit the fixed build's
    frame), one that needs more runs a loop whose count is read at run time (slower code: as the
    only path it made the whole frame 1.2-1.4 times as long, even at the same count). One launch
    lets a fast cloth and a slow one run side by side on two cores; as separate launches for the two
    paths they ran one after the other."""

    def __init__(self, sim, stages: tuple[str, ...]):
        check_stages(self, stages)
        self.sim, self.stages = sim, stages

    def frame(self, stats, targets):
        if self.sim.adaptive:
            self.adaptive_frame(stats, targets)
        else:
            self.fixed_frame(stats, targets)

    # Taichi runs a parallel loop of a few iterations on one thread, so each loop spans (cloth,
    # particle) pairs and the pair (b, 0) simulates cloth b: B cloths use B cores.
    @ti.kernel
    def fixed_frame(self, stats: ti.types.ndarray(), targets: ti.types.ndarray()):
        sim = self.sim
        for b, first in ti.ndrange(sim.batch, sim.n_particles):
            if first == 0:
                sim.begin_frame(b, targets)
                if sim.active[b]:
                    self.substeps(b, sim.config.substeps, sim.config.dt)
                sim.end_frame(b, stats)

    @ti.kernel
    def adaptive_frame(self, stats: ti.types.ndarray(), targets: ti.types.ndarray()):
        """Adaptive substeps: each stepping cloth counts its substeps and takes them, the fixed
        frame's code at `substeps`, the run-time count's above."""
        sim = self.sim
        base = sim.config.substeps
        for b, first in ti.ndrange(sim.batch, sim.n_particles):
            if first == 0:
                sim.begin_frame(b, targets)
                if sim.active[b]:
                    sim.frame_substeps(b)
                    if sim.substep_count[b] == base:
                        self.substeps(b, base, sim.config.dt)
                    else:
                        n = sim.substep_count[b]
                        self.substeps(b, n, sim.config.frame_dt / n)
                sim.end_frame(b, stats)

    @ti.func
    def substeps(self, b, n, dt):
        for s in range(n):
            t = (s + 1.0) / n
            for stage in ti.static(self.stages):
                ti.static(getattr(self, stage))(b, dt, t)

    @ti.func
    def predict(self, b, dt, t):
        for i in range(self.sim.n_particles):
            self.sim.predict(b, i, dt, t)

    @ti.func
    def stretch_and_bend(self, b, dt, t):
        for it in range(self.sim.config.iterations):
            for c in range(self.sim.n_constraints):
                self.sim.stretch_and_bend(b, c, dt, it)
            if ti.static(self.sim.hinged):
                for h in range(self.sim.n_hinges):
                    self.sim.bend_hinge(b, h, dt, it)

    @ti.func
    def tether(self, b, dt, t):
        for i in range(self.sim.n_particles):
            self.sim.tether(b, i)

    @ti.func
    def self_collision(self, b, dt, t):
        sim = self.sim
        if ti.static(sim.config.self_collision):
            sim.neighbors.refresh(b)
            if ti.static(sim.config.speed_clamp == "relative"):
                for i in range(sim.n_particles):
                    sim.x_sweep[b, i] = sim.x[b, i]  # the approach limits: pairs within reach here
                for i in range(sim.n_particles):
                    sim.limit_approach_gauss_seidel(b, i)
                sim.neighbors.refresh(b)  # the limits moved particles: list the contacts' pairs too
            for i in range(sim.n_particles):
                sim.x_sweep[b, i] = sim.x[b, i]  # the contacts: pairs closer than thickness here
            for i in range(sim.n_particles):
                sim.self_collision_gauss_seidel(b, i)

    @ti.func
    def table_contact(self, b, dt, t):
        for i in range(self.sim.n_particles):
            self.sim.table_contact(b, i)

    @ti.func
    def update_velocity(self, b, dt, t):
        for i in range(self.sim.n_particles):
            self.sim.update_velocity(b, i, dt)


@ti.data_oriented
class PerStage:
    """One parallel launch per stage (a GPU's schedule): particles (or the constraints of one
    colour) of all cloths at once. Each stage method takes the substep time t (only predict
    uses it). With adaptive substeps the frame runs as many substeps as its slowest-stepping cloth
    needs; a cloth steps in the first n of them (`ClothSim.stepping`), each of its own length
    (`substep_dt`, `substep_time`)."""

    def __init__(self, sim, stages: tuple[str, ...]):
        check_stages(self, stages)
        self.sim, self.stages = sim, stages

    def frame(self, stats, targets):
        self.begin_frame(targets)
        substeps = self.sim.config.substeps
        if self.sim.adaptive:
            self.count_substeps()
            stepping = self.sim.uploaded_active.astype(bool)
            substeps = int(self.sim.substep_count.to_numpy()[stepping].max(initial=0))
        for s in range(substeps):
            t = (s + 1.0) / substeps
            if self.sim.adaptive:
                self.begin_substep(s)
            for stage in self.stages:
                getattr(self, stage)(t)
        self.end_frame(stats)

    @ti.kernel
    def count_substeps(self):
        sim = self.sim
        for b in range(sim.batch):  # a thread per cloth (a max over its particles, no atomics)
            if sim.active[b]:
                sim.frame_substeps(b)

    @ti.kernel
    def begin_substep(self, s: ti.i32):
        sim = self.sim
        for b in range(sim.batch):
            n = sim.substep_count[b]
            sim.stepping[b] = sim.active[b] and s < n
            sim.substep_dt[b] = sim.config.frame_dt / ti.max(n, 1)
            sim.substep_time[b] = (s + 1.0) / ti.max(n, 1)

    @ti.func
    def steps(self, b):
        """Does cloth b step in this substep?"""
        on = self.sim.active[b] != 0
        if ti.static(self.sim.adaptive):
            on = self.sim.stepping[b] != 0
        return on

    @ti.func
    def dt(self, b):
        dt = self.sim.config.dt
        if ti.static(self.sim.adaptive):
            dt = self.sim.substep_dt[b]
        return dt

    @ti.func
    def time(self, b, t):
        """Cloth b's time in the frame at the end of this substep (t at fixed substeps)."""
        time = t
        if ti.static(self.sim.adaptive):
            time = self.sim.substep_time[b]
        return time

    @ti.kernel
    def begin_frame(self, targets: ti.types.ndarray()):
        """ClothSim.begin_frame, its particle loop spread over threads."""
        sim = self.sim
        for b in range(sim.batch):
            sim.grippers.take_targets(b, targets)
        for b, i in sim.x:
            sim.x_frame[b, i] = sim.x[b, i]

    @ti.kernel
    def end_frame(self, stats: ti.types.ndarray()):
        for b in range(self.sim.batch):  # a thread per cloth, its particles in a serial loop (no atomics)
            self.sim.end_frame(b, stats)

    @ti.kernel
    def predict(self, t: ti.f32):
        sim = self.sim
        for b, i in sim.x:
            if self.steps(b):
                sim.predict(b, i, self.dt(b), self.time(b, t))

    def stretch_and_bend(self, t):
        offsets, hinge_offsets = self.sim.color_offsets, self.sim.hinge_offsets
        for it in range(self.sim.config.iterations):
            for k in range(len(offsets) - 1):
                self.color(offsets[k], offsets[k + 1], it, False)
            for k in range(len(hinge_offsets) - 1):
                self.color(hinge_offsets[k], hinge_offsets[k + 1], it, True)

    @ti.kernel
    def color(self, start: ti.i32, end: ti.i32, it: ti.i32, hinges: ti.template()):
        """One colour: distance constraints [start, end), or bending hinges if `hinges`."""
        sim = self.sim
        for b, c in ti.ndrange(sim.batch, (start, end)):
            if self.steps(b):
                if ti.static(hinges):
                    sim.bend_hinge(b, c, self.dt(b), it)
                else:
                    sim.stretch_and_bend(b, c, self.dt(b), it)

    @ti.kernel
    def tether(self, t: ti.f32):
        sim = self.sim
        for b, i in sim.x:
            if self.steps(b):
                sim.tether(b, i)

    def self_collision(self, t):
        if self.sim.config.self_collision:
            stepping = self.sim.stepping if self.sim.adaptive else self.sim.active
            self.sim.neighbors.refresh_all(stepping)
            if self.sim.config.speed_clamp == "relative":
                self.gather_pairs(True)
                self.sim.neighbors.refresh_all(stepping)  # the limits moved particles
            self.gather_pairs(False)

    @ti.kernel
    def gather_pairs(self, approach: ti.template()):
        """Every particle gathers its corrections (`ClothSim.pairs_jacobi`: the approach limits
        if `approach`, else the contacts), then all apply them at once."""
        sim = self.sim
        if ti.static(approach):
            for b, i in sim.x:
                sim.x_sweep[b, i] = sim.x[b, i]  # where the approach limits take their pairs
        for b, i in sim.x:
            if self.steps(b) and sim.w[b, i] > 0.0:
                sim.pairs_jacobi(b, i, approach)
        for b, i in sim.x:
            if self.steps(b):
                sim.x[b, i] = sim.x[b, i] + sim.dx[b, i]
                sim.dx[b, i] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def table_contact(self, t: ti.f32):
        sim = self.sim
        for b, i in sim.x:
            if self.steps(b):
                sim.table_contact(b, i)

    @ti.kernel
    def update_velocity(self, t: ti.f32):
        sim = self.sim
        for b, i in sim.x:
            if self.steps(b):
                sim.update_velocity(b, i, self.dt(b))
