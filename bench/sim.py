"""Simulator speed: one JSON object per scene.

    python bench/sim.py --json              # square 64 x 64 and the default shirt, one core
    python bench/sim.py --json --envs 2     # plus aggregate pick-and-place actions/s with 2 cloths
    python bench/sim.py --json --arch cuda --envs 256
    python bench/sim.py --json --physics    # only the physics options side by side (below)
    python bench/sim.py --json --adaptive   # only adaptive substeps against fixed ones (below)

Scenes: a 0.5 m square of 64 x 64 particles dropped from 0.3 m, and the default shirt; both with
self-collision on. Then `hang_*` rows: the largest edge strain of a towel held at a corner and a
shirt held at a sleeve cuff for 2 s, at several particle spacings. Then `place_*` rows: how far the
grasped point ends from where the gripper put it, over random pick-and-places (also lowered
straight down, `*_straight_down`), and in how many of them a neighbour list overflowed (contacts
missed; should be 0). Then `tasks_*` rows, one per shipped test task file (no simulation;
categories without one are skipped): over its settled piles, the median and range of the number of
edges stretched by more than 10%, the median of each pile's 99th percentile of edge strain, and the
range of each pile's largest strain.

With --physics, only these instead: each setting of PHYSICS (the old defaults, `distance`; dihedral
bending, with the relative clamp, with 20 substeps, with 4 iterations; isometric bending, with the
relative clamp, with adaptive substeps and damping 1: today's defaults)
side by side, as `cost` rows (ms per frame of the shirt's drop, with self-collision on and off, and
ns per distance constraint and per hinge swept alone),
`pick_place` rows (the shirt scene's pick-and-places, wall time and the strain left, for five of
them) and `hang` rows (largest and 99th-percentile edge strain after hanging 2 s: a towel at 1.5
cm, the shirt at 2 and 1.5 cm).

With --adaptive, only `adaptive_piles` (ms per frame on four resting shipped shirt piles) and
`adaptive_pick_place` (the shirt scene's pick-and-place in its three directions: mean wall time,
frames and ms per frame; the two builds lay the cloth down differently, so their frames differ),
isometric bending with damping 1, adaptive substeps (8) and fixed ones timed in turn (about three
minutes).

- `constraint_updates_per_s_per_core`: projections per second of the simulator's own XPBD
  constraint stage (serial sweeps), next to a bare serial Gauss-Seidel distance loop in Taichi over
  the same constraints, in mesh order and in colour order: the three are timed in turn, five
  rounds (REPEATS), and each keeps its best round (a slow spell of the machine hits all three).
- `ms_per_frame`, `wall_s_per_sim_s`: 60 frames of the drop, best of five from the same start.
- `frame_constraint_updates_per_s`: the constraint projections of whole frames (every stage,
  self-collision off, the same drop) divided by their wall time.
- `pick_place_wall_s`: one full pick-and-place (lift 0.25 m, move 0.3 m, lower on a slant, release,
  settle) from the flat cloth, the mean over three directions of the best of five runs each;
  `edges_stretched_over_10pct_after_each`, `max_edge_strain_after_each`: the settled pile each
  direction leaves (edges stay stretched where layers press on each other, or where a layer is
  caught between the two ends of an edge).
- With --envs B: `speedup_same_action` is the throughput of B cloths in one simulator over one
  cloth's when all do the same action (parallel scaling); `speedup_varied_actions` when picks and
  places differ by up to 5 cm (the slowest cloth sets the pace), over one cloth doing those same
  actions one after another (the first 4 of them, timed alone, stand for all B); best of five
  runs throughout. `speedup_parallel_control` is the same ratio for compute-only arithmetic (no
  memory traffic, nothing shared), one thread per slot as in the frame kernel, launched as often as
  the action has frames and each launch about as long as one of its frames, timed in turn with the
  cloths: what the machine's second core gives such work at that time (not always a whole core).
"""
import argparse
import dataclasses
import json
import os
import time

import numpy as np
import taichi as ti

from taichi_cloth.garments import CATEGORIES, make_garment, make_square
from taichi_cloth.primitive import PickPlaceConfig, pick_and_place
from taichi_cloth.sim import OLD_DEFAULTS, ClothSim, SimConfig, color_constraints, edge_strains, init_taichi
from taichi_cloth.tasks import default_task_file, load_tasks

REPEATS = 5  # timed runs of each measurement; the best one counts (other load only ever adds time)
SHIRT_PICK, SHIRT_PLACE = np.array([0.2, 0.05]), np.array([-0.1, 0.05])  # the shirt scene's action, m


def best_walls(runs: dict) -> dict:
    """Each entry, name: (prepare or None, run), is timed in turn for REPEATS rounds (prepare is
    not timed); returns each one's best round, s. Taking turns makes a slow spell of the machine
    hit every entry alike, so their ratios hold."""
    best = dict.fromkeys(runs, float("inf"))
    for _ in range(REPEATS):
        for name, (prepare, run) in runs.items():
            if prepare is not None:
                prepare()
            start = time.perf_counter()
            run()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def bare_gauss_seidel(garment, colored: bool, sweeps: int = 200):
    """The plainest serial distance loop (the baseline), over the same constraints as the
    simulator, in mesh order or in the simulator's colour order (consecutive constraints then share
    no particle, which lets the CPU overlap them). Returns (projections per call, the call)."""
    pairs = np.concatenate([garment.edges(), garment.bending_pairs()]).astype(np.int32)
    if colored:
        pairs = pairs[color_constraints(pairs, garment.n_particles)[0]]
    rest = garment.rest_positions
    x = ti.Vector.field(3, ti.f32, shape=garment.n_particles)
    pair = ti.Vector.field(2, ti.i32, shape=len(pairs))
    length = ti.field(ti.f32, shape=len(pairs))
    x.from_numpy(rest)
    pair.from_numpy(pairs)
    length.from_numpy(0.99 * np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1).astype(np.float32))

    @ti.kernel
    def sweep(n: ti.i32):
        for _ in range(1):
            for _s in range(n):
                for c in range(pair.shape[0]):
                    i, j = pair[c][0], pair[c][1]
                    d = x[i] - x[j]
                    dist = d.norm()
                    if dist > 1e-9:
                        corr = 0.5 * (dist - length[c]) / dist * d
                        x[i] = x[i] - corr
                        x[j] = x[j] + corr

    sweep(1)
    return len(pairs) * sweeps, lambda: sweep(sweeps)


@ti.data_oriented
class TimedSim(ClothSim):
    """The simulator with one extra kernel: its own XPBD constraint stage (stretch and bend, in
    colour order), swept n times."""

    @ti.kernel
    def sweep_constraints(self, n: ti.i32):
        for _ in range(1):
            for _s in range(n):
                for c in range(self.n_constraints):
                    self.stretch_and_bend(0, c, self.config.dt, 0)


def constraint_rates(garment, config, sweeps: int = 300) -> dict:
    """Projections per second of the simulator's own constraint stage and of the bare loops in
    mesh and colour order, timed in turn for REPEATS rounds; each keeps its best round."""
    sim = TimedSim(garment, batch=1, config=config)
    sim.sweep_constraints(1)
    runs = {"constraint_updates_per_s_per_core": (sim.n_constraints * sweeps,
                                                  lambda: sim.sweep_constraints(sweeps)),
            "bare_gauss_seidel_mesh_order": bare_gauss_seidel(garment, colored=False),
            "bare_gauss_seidel_colour_order": bare_gauss_seidel(garment, colored=True)}
    best = best_walls({name: (None, run) for name, (_, run) in runs.items()})
    return {name: updates / best[name] for name, (updates, _) in runs.items()}


def dropped(garment, height=0.3):
    x = garment.rest_positions.copy()
    x[:, 2] += height
    return x


def time_drop(sim: ClothSim, frames: int) -> float:
    """Wall time of `frames` frames of the cloth dropped from 0.3 m, best of REPEATS, s."""
    start_positions = dropped(sim.garment)
    sim.reset(start_positions)
    sim.step(1)  # compile
    return best_walls({"drop": (lambda: sim.reset(start_positions), lambda: sim.step(frames))})["drop"]


def three_directions(pick: np.ndarray, place: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(picks, places), each (1, 2), of the action turned by 0, 2.1 and 4.2 rad about the centre."""
    actions = []
    for angle in (0.0, 2.1, 4.2):
        c, s = np.cos(angle), np.sin(angle)
        turn = np.array([[c, -s], [s, c]])
        actions.append(((turn @ pick)[None], (turn @ place)[None]))
    return actions


def three_pick_places(sim: ClothSim, pick: np.ndarray, place: np.ndarray) -> dict:
    """One full pick-and-place of cloth 0 from the flat garment (lift, move, lower, release,
    settle) in three directions (`three_directions`), each timed as
    `best_pick_place`; per direction the wall time, frames and the edge strain it leaves."""
    pick_and_place(sim, pick[None], place[None])  # compile and warm up
    out = {"wall_s_each": [], "frames_each": [], "max_edge_strain_each": [], "p99_edge_strain_each": [],
           "edges_over_10pct_each": []}
    for picks, places in three_directions(pick, place):
        wall, result = best_pick_place(sim, picks, places)
        strains = sim.edge_strains()[0]
        out["wall_s_each"].append(round(wall, 3))
        out["frames_each"].append(int(result["frames"][0]))
        out["max_edge_strain_each"].append(round(float(strains.max()), 3))
        out["p99_edge_strain_each"].append(round(float(np.percentile(strains, 99)), 3))
        out["edges_over_10pct_each"].append(int((strains > 0.1).sum()))
    return out


def best_pick_place(sim: ClothSim, picks, places) -> tuple[float, dict]:
    """One pick-and-place of every cloth from the rest pose, timed `REPEATS` times: (the shortest
    wall time in s, the result of the last run)."""
    result = {}
    fastest = best_walls({"action": (sim.reset, lambda: result.update(pick_and_place(sim, picks, places)))})
    return fastest["action"], result


@ti.kernel
def arithmetic(batch: ti.i32, steps: ti.i32, out: ti.types.ndarray()):
    """`steps` multiply-adds in each of `batch` slots, one thread per slot through a (slot, index)
    loop like the simulator's frame kernel: the compute-only control (no memory traffic)."""
    for b, first in ti.ndrange(batch, 4096):
        if first == 0:
            x, y = 0.0, 1.0
            for _ in range(steps):
                x = x * 0.9999999 + 1.0
                y = y * 0.9999998 + x * 1e-9
            out[b] = x + y


def parallel_control(envs: int, launches: int, launch_s: float) -> dict:
    """best_walls entries for the compute-only control: `launches` launches of about `launch_s`
    each (calibrated on one launch), one slot and `envs` slots."""
    out = np.zeros(envs, np.float32)
    steps = 100_000
    arithmetic(1, steps, out)  # compile
    start = time.perf_counter()
    arithmetic(1, steps, out)
    steps = max(1, int(steps * launch_s / (time.perf_counter() - start)))

    def launch_all(batch):
        for _ in range(launches):
            arithmetic(batch, steps, out)
    return {"control_one": (None, lambda: launch_all(1)), "control_batch": (None, lambda: launch_all(envs))}


def bench_scene(name, garment, config, envs, arch, pick, place):
    sim = ClothSim(garment, batch=1, config=config)
    frames = 60
    drop_wall = time_drop(sim, frames)
    plain = ClothSim(garment, batch=1, config=SimConfig(**{**config.__dict__, "self_collision": False}))
    plain_drop_wall = time_drop(plain, frames)
    updates = plain.n_constraints * config.substeps * config.iterations * frames

    # one full pick-and-place from the flat garment: lift 0.25 m, move 0.3 m, lower, hold, release,
    # settle; three pick points, each in its own direction (best of REPEATS: other load on the
    # machine only ever adds time)
    actions = three_pick_places(sim, pick, place)
    walls, frames_taken = actions["wall_s_each"], actions["frames_each"]
    pick_place_wall = float(np.mean(walls))
    row = {
        "scene": name, "arch": arch, "particles": garment.n_particles,
        "constraints": sim.n_constraints, "self_collision": config.self_collision,
        "substeps": config.substeps, "iterations": config.iterations,
        "ms_per_frame": 1000 * drop_wall / frames,
        "wall_s_per_sim_s": drop_wall / (frames * config.frame_dt),
        **constraint_rates(garment, config),
        "frame_constraint_updates_per_s": updates / plain_drop_wall,
        "pick_place_wall_s": pick_place_wall,
        "pick_place_wall_s_each": walls,
        "pick_place_frames_each": frames_taken,
        "edges": len(garment.edges()),
        "edges_stretched_over_10pct_after_each": actions["edges_over_10pct_each"],
        "max_edge_strain_after_each": actions["max_edge_strain_each"],
    }
    if envs > 1:
        batch = ClothSim(garment, batch=envs, config=config)
        rng = np.random.default_rng(0)
        same = (np.tile(pick, (envs, 1)), np.tile(place, (envs, 1)))
        varied = (pick + rng.uniform(-0.05, 0.05, (envs, 2)), place + rng.uniform(-0.05, 0.05, (envs, 2)))
        pick_and_place(batch, *same)  # compile
        # versus one cloth alone: the same action, and the first varied actions one after another
        runs = {"one_same": (sim.reset, lambda: pick_and_place(sim, same[0][:1], same[1][:1])),
                "batch_same": (batch.reset, lambda: pick_and_place(batch, *same)),
                "batch_varied": (batch.reset, lambda: pick_and_place(batch, *varied))}
        alone = min(envs, 4)
        for b in range(alone):
            one_action = (varied[0][b:b + 1], varied[1][b:b + 1])
            runs[f"one_varied_{b}"] = (sim.reset, lambda a=one_action: pick_and_place(sim, *a))
        runs.update(parallel_control(envs, frames_taken[0], walls[0] / frames_taken[0]))
        timed = best_walls(runs)
        one_varied = np.mean([timed[f"one_varied_{b}"] for b in range(alone)])
        row["actions_per_s_same_action"] = envs / timed["batch_same"]
        row["speedup_same_action"] = envs * timed["one_same"] / timed["batch_same"]
        row["actions_per_s_varied_actions"] = envs / timed["batch_varied"]
        row["speedup_varied_actions"] = envs * one_varied / timed["batch_varied"]
        row["speedup_parallel_control"] = envs * timed["control_one"] / timed["control_batch"]
        row["envs"] = envs
        row["actions_per_s_one_env"] = 1.0 / timed["one_same"]
    return row


def hanging_strains(garment, config: SimConfig = SimConfig(), seconds: float = 2.0) -> np.ndarray:
    """Edge strains after hanging `seconds` from one point, 0.8 m above the table: a towel from a
    corner, any other garment from its sleeve cuff (the particle furthest along +x)."""
    r = garment.rest_positions
    held = int(np.argmin(r[:, 0] + r[:, 1]) if garment.category == "towel" else np.argmax(r[:, 0]))
    sim = ClothSim(garment, batch=1, config=config)
    sim.reset(dropped(garment, 0.8))
    sim.grasp(0, sim.positions()[0, held][None, :2])
    sim.move_gripper(0, sim.gripper_positions()[:, 0])
    sim.step(int(round(seconds / sim.config.frame_dt)))
    return sim.edge_strains()[0]


def hanging_rows() -> list[dict]:
    """Towels held at a corner and shirts at a sleeve cuff, at test, task and default spacings."""
    rows = []
    for category, spacing in (("towel", 0.03), ("towel", 0.015), ("shirt", 0.02), ("shirt", 0.015)):
        g = make_garment(category, seed=0, spacing=spacing)
        rows.append({"scene": f"hang_{category}", "spacing": spacing, "particles": g.n_particles,
                     "held_at": "corner" if category == "towel" else "sleeve cuff",
                     "max_edge_strain": round(float(hanging_strains(g).max()), 3)})
    return rows


def _old(**changes) -> SimConfig:
    """A PHYSICS row: a change of the old defaults."""
    return dataclasses.replace(OLD_DEFAULTS, **changes)


PHYSICS = {"distance": OLD_DEFAULTS,
           "dihedral": _old(bending="dihedral"),
           "dihedral_relative": _old(bending="dihedral", speed_clamp="relative", damping=1.0),
           "dihedral_substeps_20": _old(bending="dihedral", substeps=20),
           "dihedral_iterations_4": _old(bending="dihedral", iterations=4),
           "isometric": _old(bending="isometric"),
           "isometric_relative": _old(bending="isometric", speed_clamp="relative", damping=1.0),
           "isometric_adaptive": _old(bending="isometric", adaptive_substeps=8, damping=1.0)}  # today's defaults


PICK_PLACE_PHYSICS = ("distance", "dihedral", "isometric", "isometric_relative", "isometric_adaptive")


def sweep_ns(sim: ClothSim, sweeps: int = 50) -> dict:
    """ns per distance constraint and per hinge: the simulator's own constraint functions swept alone
    over cloth 0 (colour order, the shirt as it lies), best of REPEATS."""
    @ti.kernel
    def distances(n: ti.i32):
        for b, first in ti.ndrange(1, sim.n_particles):  # one thread
            if first == 0:
                for _ in range(n):
                    for c in range(sim.n_constraints):
                        sim.stretch_and_bend(b, c, sim.config.dt, 0)

    @ti.kernel
    def hinges(n: ti.i32):
        for b, first in ti.ndrange(1, sim.n_particles):
            if first == 0:
                for _ in range(n):
                    for h in range(sim.n_hinges):
                        sim.bend_hinge(b, h, sim.config.dt, 0)

    runs = {"distance": (None, lambda: distances(sweeps))}
    if sim.n_hinges:
        runs["hinge"] = (None, lambda: hinges(sweeps))
    for _, run in runs.values():
        run()  # compile
    walls = best_walls(runs)
    out = {"ns_per_distance_constraint": round(1e9 * walls["distance"] / (sweeps * sim.n_constraints), 1)}
    if sim.n_hinges:
        out["ns_per_hinge"] = round(1e9 * walls["hinge"] / (sweeps * sim.n_hinges), 1)
    return out


def physics_rows() -> list[dict]:
    """Each of PHYSICS side by side: `cost` rows, ms per frame of the default shirt's drop (60
    frames, self-collision on and off; the difference is the contact stage's share); `pick_place`
    rows (PICK_PLACE_PHYSICS only), the shirt scene's three pick-and-places
    (`three_pick_places`), with the strain each leaves; and `hang` rows, the largest and 99th-percentile
    edge strain after hanging 2 s (as `hanging_rows`)."""
    shirt = make_garment("shirt", seed=0)
    rows = []
    for name, config in PHYSICS.items():
        sim = ClothSim(shirt, 1, config)
        alone = ClothSim(shirt, 1, dataclasses.replace(config, self_collision=False))
        rows.append({"scene": "cost", "physics": name, "particles": shirt.n_particles,
                     "distance_constraints": sim.n_constraints, "hinges": sim.n_hinges,
                     "ms_per_frame": round(1000 * time_drop(sim, 60) / 60, 2),
                     "ms_per_frame_without_self_collision": round(1000 * time_drop(alone, 60) / 60, 2),
                     **sweep_ns(alone)})
    for name in PICK_PLACE_PHYSICS:
        actions = three_pick_places(ClothSim(shirt, 1, PHYSICS[name]), SHIRT_PICK, SHIRT_PLACE)
        rows.append({"scene": "pick_place", "physics": name, **actions,
                     "wall_s_mean": round(float(np.mean(actions["wall_s_each"])), 3)})
    for category, spacing in (("towel", 0.015), ("shirt", 0.02), ("shirt", 0.015)):
        garment = make_garment(category, seed=0, spacing=spacing)
        for name, config in PHYSICS.items():
            strains = hanging_strains(garment, config)
            rows.append({"scene": f"hang_{category}", "spacing": spacing, "physics": name,
                         "max_edge_strain": round(float(strains.max()), 3),
                         "p99_edge_strain": round(float(np.percentile(strains, 99)), 3)})
    return rows


def adaptive_rows(frames: int = 20) -> list[dict]:
    """Adaptive substeps (8) against fixed ones, on isometric bending with damping 1, timed in turn
    (`best_walls`): ms per frame of `frames` frames from each of the shipped shirt test piles 0-3
    (resting: nearly every frame at `substeps`), and one pick-and-place of the shirt scene."""
    builds = {"fixed": SimConfig(adaptive_substeps=1), "adaptive": SimConfig()}
    tasks = load_tasks(default_task_file("shirt"))
    piles = range(4)
    sims = {name: ClothSim(tasks.garment, 1, config) for name, config in builds.items()}
    adaptive, faster = sims["adaptive"], 0  # faster: its frames that took more than `substeps`
    for k in piles:
        adaptive.set_state(tasks.positions[k])
        for _ in range(frames):
            adaptive.step()
            faster += int(adaptive.substep_count.to_numpy()[0] > adaptive.config.substeps)

    def pile(sim, k):
        return lambda: sim.set_state(tasks.positions[k]), lambda: sim.step(frames)
    walls = best_walls({(name, k): pile(sim, k) for name, sim in sims.items() for k in piles})
    ms = {name: 1000 * sum(walls[name, k] for k in piles) / (len(piles) * frames) for name in sims}
    rows = [{"scene": "adaptive_piles", "particles": tasks.garment.n_particles, "frames": frames,
             "ms_per_frame": {name: round(v, 2) for name, v in ms.items()},
             "adaptive_over_fixed": round(ms["adaptive"] / ms["fixed"], 3),
             "frames_over_substeps": faster}]
    shirt = make_garment("shirt")
    sims = {name: ClothSim(shirt, 1, config) for name, config in builds.items()}
    taken = {}  # (build, direction): frames of its pick-and-place
    actions = three_directions(SHIRT_PICK, SHIRT_PLACE)

    def pick_place(name, sim, k):
        def run():
            taken[name, k] = int(pick_and_place(sim, *actions[k])["frames"][0])
        return sim.reset, run
    for sim in sims.values():
        sim.reset()
        pick_and_place(sim, *actions[0])  # compile
    walls = best_walls({(name, k): pick_place(name, sim, k) for name, sim in sims.items()
                        for k in range(len(actions))})
    wall = {name: sum(walls[name, k] for k in range(len(actions))) for name in sims}
    total = {name: sum(taken[name, k] for k in range(len(actions))) for name in sims}
    rows.append({"scene": "adaptive_pick_place", "particles": shirt.n_particles,
                 "wall_s_mean": {name: round(v / len(actions), 3) for name, v in wall.items()},
                 "frames_each": {name: [taken[name, k] for k in range(len(actions))] for name in sims},
                 "ms_per_frame": {name: round(1000 * wall[name] / total[name], 2) for name in sims},
                 "adaptive_over_fixed_per_frame": round(wall["adaptive"] * total["fixed"]
                                                        / (wall["fixed"] * total["adaptive"]), 3)})
    return rows


def place_cases(garment, cases: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(cases, 2) picks and places, m: a random particle of the flat garment, moved 10-30 cm in a
    random direction (kept on the table)."""
    rng = np.random.default_rng(seed)
    picks, places = [], []
    for _ in range(cases):
        pick = garment.rest_positions[rng.integers(garment.n_particles), :2].astype(np.float64)
        angle, length = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.3)
        picks.append(pick)
        places.append(np.clip(pick + length * np.array([np.cos(angle), np.sin(angle)]), -0.5, 0.5))
    return np.array(picks), np.array(places)


def placement_errors(sim: ClothSim, picks, places, pick_place: PickPlaceConfig) -> tuple[np.ndarray, dict]:
    """Each cloth's pick-and-place from its present state, and how far (B,) its grasped point
    ended, after settling, from where the gripper put it; with pick_and_place's result."""
    sim.grasp(0, picks)
    held = sim.grippers.grip.to_numpy() == 0
    sim.release(0)
    starts = np.stack([x[h].mean(axis=0) for x, h in zip(sim.positions(), held)])
    result = pick_and_place(sim, picks, places, pick_place)
    moved = np.stack([x[h].mean(axis=0) for x, h in zip(sim.positions(), held)]) - starts
    return np.linalg.norm(moved[:, :2] - (places - picks), axis=1), result


def placement_rows(cases: int = 48) -> list[dict]:
    """Where the grasped point ends: random pick-and-places (10-30 cm) of the flat garment, each
    from the rest pose; the distance, after settling, from where the gripper put it. With the
    default slanted descent, then lowered straight down (`lay_distance=0`) on the same cases."""
    rows = []
    for category, spacing in (("towel", 0.03), ("shirt", 0.015)):
        g = make_garment(category, seed=0, spacing=spacing)
        sim = ClothSim(g, batch=1, config=SimConfig())
        picks, places = place_cases(g, cases)
        for name, pick_place in (("", PickPlaceConfig()), ("_straight_down", PickPlaceConfig(lay_distance=0.0))):
            errors, overflows = [], 0
            for pick, place in zip(picks, places):
                sim.reset()
                errors.append(float(placement_errors(sim, pick[None], place[None], pick_place)[0][0]))
                overflows += int(sim.neighbor_overflows()[0])
            errors = np.array(errors)
            rows.append({"scene": f"place_{category}{name}", "spacing": spacing, "cases": cases,
                         "lay_distance": pick_place.lay_distance,
                         "placement_error_cm_median": round(100 * float(np.median(errors)), 1),
                         "placement_error_cm_max": round(100 * float(errors.max()), 1),
                         "within_2cm": int((errors < 0.02).sum()),
                         "neighbor_overflows": overflows})
    return rows


def task_strain_rows(paths: list | None = None) -> list[dict]:
    """How stretched the settled piles of task files lie (no simulation): the shipped test task
    files, or those at `paths`."""
    rows = []
    given = [(path, None) for path in paths or []]
    shipped = [(path, category) for category in CATEGORIES if (path := default_task_file(category)).exists()]
    for path, category in given or shipped:
        tasks = load_tasks(path, category)
        strain = edge_strains(tasks.garment, tasks.positions)  # (tasks, edges)
        stretched = (strain > 0.1).sum(axis=1)
        rows.append({"scene": f"tasks_{tasks.garment.category}", "file": str(path), "tasks": len(tasks),
                     "initial_coverage_mean": round(float(tasks.initial_coverage.mean()), 4),
                     "edges": strain.shape[1],
                     "edges_stretched_over_10pct_median": float(np.median(stretched)),
                     "edges_stretched_over_10pct_range": [int(stretched.min()), int(stretched.max())],
                     "edge_strain_p99_median": round(float(np.median(np.percentile(strain, 99, axis=1))), 3),
                     "max_edge_strain_range": [round(float(strain.max(axis=1).min()), 3),
                                               round(float(strain.max(axis=1).max()), 3)]})
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--envs", type=int, default=1, help="also time B cloths in one simulator")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    parser.add_argument("--physics", action="store_true", help="only the physics options side by side")
    parser.add_argument("--adaptive", action="store_true", help="only adaptive substeps against fixed ones")
    args = parser.parse_args()
    kwargs = {"cpu_max_num_threads": args.threads} if args.threads else {}
    init_taichi(args.arch, offline_cache=True, **kwargs)
    if args.physics or args.adaptive:
        for row in physics_rows() if args.physics else adaptive_rows():
            print(json.dumps(row) if args.json else row, flush=True)
        return
    arch = ti.lang.impl.current_cfg().arch.name
    config = SimConfig()
    square = make_square(side=0.5, n=64)
    rows = []
    # lift 0.25 m, move 0.3 m, lower on a slant, release, settle
    rows.append(bench_scene("square64", square, config, args.envs, arch, np.array([0.15, 0.0]),
                            np.array([-0.15, 0.0])))
    rows.append(bench_scene("shirt", make_garment("shirt"), config, args.envs, arch, SHIRT_PICK, SHIRT_PLACE))
    rows += hanging_rows()
    rows += placement_rows()
    rows += task_strain_rows()
    for row in rows:
        row["cpu_cores"] = os.cpu_count()
        print(json.dumps(row) if args.json else row, flush=True)


if __name__ == "__main__":
    main()
