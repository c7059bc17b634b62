"""Physics invariants of the XPBD cloth simulator, on coarse garments so that the suite stays fast."""
import dataclasses
import hashlib
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import taichi as ti

from taichi_cloth.garments import CATEGORIES, DEFAULT_SPACING, make_garment
from taichi_cloth.primitive import PickPlaceConfig, gripper_path, pick_and_place
from taichi_cloth.render import Renderer, flat_area
from taichi_cloth.sim import GRAVITY, OLD_DEFAULTS, ClothSim, ClothSimError, SimConfig, edge_strains, two_ring
from taichi_cloth.tasks import default_task_file, load_tasks
from conftest import bench_script, init_cpu

COARSE = 0.03   # m particle spacing for tests
CFG = SimConfig()                            # isometric bending, adaptive substeps, damping 1
DISTANCE = OLD_DEFAULTS                      # the defaults before the physics switch
NEW_PHYSICS = dataclasses.replace(DISTANCE, bending="dihedral", bending_length=0.02, speed_clamp="relative",
                                  damping=1.0)
ISOMETRIC = dataclasses.replace(NEW_PHYSICS, bending="isometric")


@pytest.fixture(scope="module")
def towel():
    return make_garment("towel", seed=0, spacing=COARSE)


@pytest.fixture
def towel_sim(towel):
    return ClothSim(towel, batch=1, config=CFG)


def lifted(garment, height):
    x = garment.rest_positions.copy()
    x[:, 2] += height
    return x


def non_neighbour_distances(garment, x):
    """Distances between the particles more than two mesh edges apart."""
    n = garment.n_particles
    near = np.eye(n, dtype=bool)
    ring = two_ring(garment.edges(), n)
    rows = np.repeat(np.arange(n), ring.shape[1])
    keep = ring.reshape(-1) < n
    near[rows[keep], ring.reshape(-1)[keep]] = True
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    return d[~near]


def non_neighbour_min_distance(garment, x):
    """Smallest distance between particles more than two mesh edges apart."""
    return non_neighbour_distances(garment, x).min()


def non_neighbour_pairs(garment, x, distance):
    """Pairs of particles more than two mesh edges apart and closer than `distance`."""
    return int((non_neighbour_distances(garment, x) < distance).sum()) // 2


@pytest.mark.parametrize("category", CATEGORIES)
def test_drop_settles_on_table(category):
    garment = make_garment(category, seed=1, spacing=COARSE)
    sim = ClothSim(garment, batch=1, config=CFG)
    sim.reset(lifted(garment, 0.3))
    sim.step(40)
    frames = sim.settle(max_frames=120)
    x = sim.positions()[0]
    assert np.isfinite(x).all()
    assert x[:, 2].min() > -1e-3, "a particle sank below the table"
    # within three thicknesses, but for a ruck where the skirt's side seams land at full fall speed
    # (3.8 cm; 1.2-1.3 cm with the old clamp, with damping 3 or with the old defaults)
    assert x[:, 2].max() <= (0.05 if category == "skirt" else 3 * CFG.thickness), \
        f"flat drop ended {x[:, 2].max():.4f} m high"
    speed = sim.frame_speeds()[0]
    print(f"{category}: settle frames {frames[0]}, speed mean {speed.mean():.4f} max {speed.max():.4f} m/s")
    assert speed.mean() < 0.01, "the cloth is still moving as a whole"
    assert non_neighbour_min_distance(garment, x) > 0.5 * CFG.thickness


@pytest.mark.parametrize("spacing", [COARSE, DEFAULT_SPACING])
def test_hanging_strain(spacing):
    towel = make_garment("towel", seed=0, spacing=spacing)
    sim = ClothSim(towel, batch=1, config=CFG)
    sim.reset(lifted(towel, 0.8))
    corner = int(np.argmin(towel.rest_positions[:, 0] + towel.rest_positions[:, 1]))
    p = sim.positions()[0, corner]
    assert sim.grasp(0, p[None, :2])[0] >= 1
    sim.move_gripper(0, sim.gripper_positions()[:, 0])
    sim.step(120)
    strain = float(sim.edge_strain()[0])
    print(f"hanging 2 s from a corner, {spacing * 1000:.0f} mm spacing: max edge strain {strain:.3f}")
    assert strain <= 0.10
    assert sim.positions()[0, :, 2].min() > 0.0, "a 0.5 m towel hung 0.8 m up must not touch the table"


def test_edge_strains_measure_stretch(towel, towel_sim):
    """Per-edge strain in `garment.edges()` order: zero at rest, exactly +10% on a cloth scaled by
    1.1, -10% scaled by 0.9, more on the edges of a particle pulled out of the scaled cloth; the
    module function takes stacked positions."""
    sim = towel_sim
    e = towel.edges()
    try:
        sim.reset()
        assert sim.edge_strains().shape == (1, len(e))
        np.testing.assert_allclose(sim.edge_strains(), 0.0, atol=1e-6)
        scaled = {f: towel.rest_positions * np.array([f, f, 1.0], np.float32) for f in (1.1, 0.9)}
        pulled = scaled[1.1].copy()
        pulled[0, 0] -= 0.01  # particle 0 (a corner) 1 cm further out along -x
        sim.reset(pulled)
        strain = sim.edge_strains()[0]
        touches = (e == 0).any(axis=1)
        np.testing.assert_allclose(strain[~touches], 0.1, atol=1e-5)
        assert (strain[touches] > 0.1 + 1e-3).all()
        assert sim.edge_strain()[0] == strain.max()
        stacked = edge_strains(towel, np.stack([scaled[1.1], scaled[0.9]]))
        assert stacked.shape == (2, len(e))
        np.testing.assert_allclose(stacked[0], 0.1, atol=1e-5)
        np.testing.assert_allclose(stacked[1], -0.1, atol=1e-5)
    finally:
        sim.reset()


def held_and_tethers(garment, sim):
    """Cloth 0's held particles, each particle's straight rest distance to the nearest of them,
    and its tether length."""
    held = np.flatnonzero(sim.grippers.grip.to_numpy()[0] >= 0)
    r = garment.rest_positions
    straight = np.linalg.norm(r[:, None] - r[held][None], axis=2).min(axis=1)
    return held, straight, sim.grippers.anchor_dist.to_numpy()[0]


def test_tethers_are_rest_surface_distances(towel, towel_sim):
    # a flat convex towel: the surface distance is the straight line, from any held particle
    sim = towel_sim
    sim.reset()
    assert sim.grasp(0, towel.rest_positions[[len(towel.rest_positions) // 3], :2])[0] >= 1
    _, straight, tether = held_and_tethers(towel, sim)
    np.testing.assert_allclose(tether, straight, rtol=1e-5, atol=1e-6)
    sim.release(0)
    # pants held at the right leg's hem: a path to the left leg goes round the crotch, the corner
    # of the outline between the legs, so it is at least as long as the two straight pieces
    pants = make_garment("pants", seed=0, spacing=COARSE)
    sim = ClothSim(pants, batch=1, config=CFG)
    r = pants.rest_positions
    hem = int(np.argmin(r[:, 1] - 0.1 * r[:, 0]))          # the right leg's hem, outer corner
    assert sim.grasp(0, r[[hem], :2])[0] >= 1
    held, straight, tether = held_and_tethers(pants, sim)
    assert (tether >= straight - 1e-5).all(), "a tether shorter than the rest pose allows"
    crotch = int(np.argmin(np.where(np.abs(r[:, 0]) < 0.5 * COARSE, r[:, 1], np.inf)))
    left = (r[:, 0] < r[crotch, 0] - 2 * COARSE) & (r[:, 1] < r[crotch, 1] - 2 * COARSE)
    around = (np.linalg.norm(r[left] - r[crotch], axis=1)
              + np.linalg.norm(r[held] - r[crotch], axis=1).min())
    assert left.sum() > 10 and (tether[left] >= around - 1e-4).all()
    assert (tether[left] < 1.3 * around).all(), "tethers far looser than the surface distance"


def test_crumpled_drop_keeps_layers_apart():
    garment = make_garment("shirt", seed=2, spacing=COARSE)
    sim = ClothSim(garment, batch=1, config=CFG)
    assert sim.grasp(0, np.array([[0.0, 0.0]]))[0] >= 1
    start = sim.gripper_positions()[0, 0]
    for k in range(30):
        sim.move_gripper(0, (start + [0.0, 0.0, 0.6 * (k + 1) / 30])[None])
        sim.step()
    sim.step(20)
    sim.release(0)
    sim.step(60)
    x = sim.positions()[0]
    gap = non_neighbour_min_distance(garment, x)
    print(f"closest non-neighbours after a crumpled drop: {gap * 1000:.1f} mm")
    assert gap > 0.5 * CFG.thickness
    assert not sim.neighbor_overflows()[0]
    assert x[:, 2].min() > -1e-3


def test_resting_cloth_does_not_drift(towel, towel_sim):
    sim = towel_sim
    sim.reset()
    sim.step(120)
    drift = np.abs(sim.positions()[0] - towel.rest_positions).max()
    assert drift < 1e-3, f"drifted {drift * 1000:.2f} mm in 2 s"


def slide_flat(sim, garment, velocity_xy, frames=60):
    """Start the flat garment sliding on the table at `velocity_xy` (m/s) and step."""
    v = np.zeros((garment.n_particles, 3), np.float32)
    v[:, :2] = velocity_xy
    sim.set_state(garment.rest_positions, v)
    sim.step(frames)


def test_static_friction_holds_a_slow_cloth(towel, towel_sim):
    slide_flat(towel_sim, towel, (0.0, 0.01))
    drift = np.abs(towel_sim.positions()[0] - towel.rest_positions).max()
    assert drift < 1e-4, f"a cloth started at 1 cm/s slid {drift * 1000:.2f} mm"


def test_sliding_cloth_stops(towel, towel_sim):
    sim = towel_sim
    slide_flat(sim, towel, (0.5, 0.0))
    moved = sim.positions()[0, :, 0].mean() - towel.rest_positions[:, 0].mean()
    assert np.abs(sim.velocities()).max() < 0.01, "still sliding after 1 s"
    # Coulomb: v^2 / (2 mu_k g) = 2.1 cm; allow for the static phase and the first substeps
    assert 0.005 < moved < 0.05


def test_grasp_follows_gripper(towel, towel_sim):
    sim = towel_sim
    sim.reset()
    pick = np.array([[0.1, 0.05]])
    assert sim.grasp(0, pick)[0] >= 1
    held = sim.grippers.grip.to_numpy()[0] == 0
    offsets = sim.positions()[0, held] - sim.gripper_positions()[0, 0]
    target = sim.gripper_positions()[0, 0]
    for k in range(30):
        target = target + np.array([0.004, 0.0, 0.008])
        sim.move_gripper(0, target[None])
        sim.step()
        error = np.abs(sim.positions()[0, held] - (target + offsets)).max()
        assert error < 1e-3


def test_gripper_path_descends_on_a_slant():
    config = PickPlaceConfig()
    start, place = np.array([0.1, 0.05, 0.01]), np.array([-0.2, -0.35])
    unit = (place - start[:2]) / np.linalg.norm(place - start[:2])

    def descent(path):  # from the last point at lift height down
        return path[np.flatnonzero(path[:, 2] >= config.lift_height - 1e-12)[-1]:]

    path = gripper_path(start, place, config, CFG.frame_dt)
    np.testing.assert_allclose(path[-1], [place[0], place[1], config.place_height])
    slant = descent(path)
    np.testing.assert_allclose(slant[0, :2], place - config.lay_distance * unit)
    back = (place - slant[:, :2]) @ unit / config.lay_distance  # 1 -> 0 while z falls to place_height
    np.testing.assert_allclose(back, (slant[:, 2] - config.place_height)
                               / (config.lift_height - config.place_height), atol=1e-9)
    np.testing.assert_allclose((place - slant[:, :2]) @ [-unit[1], unit[0]], 0.0, atol=1e-12)
    # the slant takes as long as its slower part: 0.2 m across at 0.3 m/s (0.21 m down at 0.5 m/s)
    assert len(slant) - 1 == int(np.ceil(config.lay_distance / config.move_speed / CFG.frame_dt))
    straight = descent(gripper_path(start, place, PickPlaceConfig(lay_distance=0.0), CFG.frame_dt))
    np.testing.assert_allclose(straight[:, :2], np.tile(place, (len(straight), 1)))
    short = gripper_path(start, place, PickPlaceConfig(lay_distance=1.0), CFG.frame_dt)
    np.testing.assert_allclose(descent(short)[0], [start[0], start[1], config.lift_height])  # all slant
    assert np.all(np.diff(descent(short)[:, 2]) < 0), "a short move holds no still frame at the top"
    high = np.array([0.1, 0.05, 0.4])  # grasped above the lift height: it carries at that height
    assert gripper_path(high, place, config, CFG.frame_dt)[:, 2].max() == high[2]
    on_the_spot = gripper_path(start, start[:2], config, CFG.frame_dt)
    assert np.isfinite(on_the_spot).all()
    np.testing.assert_allclose(on_the_spot[:, :2], np.tile(start[:2], (len(on_the_spot), 1)))
    holding = gripper_path(start, place, PickPlaceConfig(hold_frames=5), CFG.frame_dt)
    np.testing.assert_allclose(holding[-6:], np.tile(path[-1], (6, 1)))  # arrives, then holds still
    assert len(holding) == len(path) + 5


def test_placed_point_lands_near_place_point(towel, towel_sim):
    """At the release the gripper has put the held particles exactly where it was sent. After
    settling, over 12 random pick-and-places of 10-30 cm from the flat towel, the median grasped
    point lies within 2 cm of it: on today's defaults, and lowered to one thickness and held, on
    the old defaults too (medians 0.5-1.2 cm with Taichi's default build and the tests'). One case
    alone is chaotic: the one below lands 1.1 cm off on the old defaults with the default build
    and 3.1 cm with the tests' build."""
    sim = towel_sim
    sim.reset()
    pick = np.array([[0.1, 0.05]])
    place = np.array([[-0.15, -0.05]])
    assert sim.grasp(0, pick)[0] >= 1
    held = sim.grippers.grip.to_numpy()[0] == 0
    start = sim.positions()[0, held].mean(axis=0)
    for target in gripper_path(sim.gripper_positions()[0, 0], place[0], PickPlaceConfig(), CFG.frame_dt):
        sim.move_gripper(0, target[None])
        sim.step()
    offset = sim.positions()[0, held].mean(axis=0) - start
    np.testing.assert_allclose(offset[:2], place[0] - pick[0], atol=1e-3)

    bench = bench_script("sim")
    picks, places = bench.place_cases(towel, 12)
    held_down = PickPlaceConfig(place_height=CFG.thickness, hold_frames=20)
    for config, ways in ((CFG, (PickPlaceConfig(), held_down)), (DISTANCE, (held_down,))):
        sim = ClothSim(towel, batch=12, config=config)
        for way in ways:
            sim.reset()
            off, result = bench.placement_errors(sim, picks, places, way)
            assert result["settled"].all(), "a placed towel did not come to rest"
            print(f"{way.hold_frames} frames held: placed points off by {np.round(off * 100, 1)} cm")
            assert np.median(off) < 0.02


# the old defaults' global clamp reaches less far than the relative clamp of isometric_relative
@pytest.mark.parametrize("config, margins", [(CFG, (0.7, 2.5)), (ISOMETRIC, (1.2, 2.5))],
                         ids=["defaults", "isometric_relative"])
def test_neighbour_search_does_not_change_the_physics(config, margins):
    """Contacts are the pairs closer than the thickness when the sweep starts (and, with the
    relative clamp, approach limits the pairs closer than two), resolved in index order, and the
    lists are rebuilt whenever such a pair could be missing from them, so when and how far the
    lists reach should change nothing: two margins rebuild them at very different times (both with
    room in their lists) and give the same positions bit for bit. A pair missed by either would
    show here (the default shirt laid on itself: before contacts were fixed at the sweep's start,
    the two margins ended apart; before the lists' expiry counted the relative clamp's reach, so
    did the relative clamp's)."""
    garment = make_garment("shirt", seed=0)
    results, rebuilds = [], []
    for margin in margins:
        sim = ClothSim(garment, batch=1, config=dataclasses.replace(config, neighbor_margin=margin,
                                                                   max_neighbors=384))
        assert pick_and_place(sim, np.array([[-0.0545, -0.1988]]), np.array([[0.0926, 0.0627]]))["grasped"][0]
        results.append(sim.positions())
        rebuilds.append(int(sim.rebuild_count.to_numpy()[0]))
        assert not sim.neighbor_overflows().any()
    assert rebuilds[0] > 2 * rebuilds[1]
    np.testing.assert_array_equal(results[0], results[1])


@pytest.mark.users_build  # one pile: how full its lists get depends on the last bits
def test_default_capacity_holds_a_pressed_pile():
    """The default shirt laid on itself (a place_shirt case of bench/sim.py that overflowed the
    old capacity), lowered to one thickness and held there: the gripper presses the held layer into
    the pile and lists grow past 96 entries. The default capacity holds them; with 96 the same
    action misses contacts."""
    garment = make_garment("shirt", seed=0)
    pick, place = np.array([[0.18, -0.052]]), np.array([[0.1233, 0.1236]])
    pressing = PickPlaceConfig(place_height=CFG.thickness, hold_frames=20)
    overflowed = []
    for capacity in (96, CFG.max_neighbors):
        sim = ClothSim(garment, batch=1, config=dataclasses.replace(DISTANCE, max_neighbors=capacity))
        assert pick_and_place(sim, pick, place, pressing)["grasped"][0]
        overflowed.append(bool(sim.neighbor_overflows()[0]))
    assert overflowed == [True, False]


def test_pick_on_empty_table_changes_nothing(towel, towel_sim):
    sim = towel_sim
    sim.reset()
    before = sim.positions()
    result = pick_and_place(sim, np.array([[0.6, 0.6]]), np.array([[0.0, 0.0]]))
    assert not result["grasped"][0] and result["frames"][0] == 0
    np.testing.assert_array_equal(sim.positions(), before)


@pytest.mark.parametrize("config", [CFG, DISTANCE], ids=["defaults", "distance"])
def test_deterministic_and_batch_independent(towel, config):
    """Cloth b of a batch equals cloth b alone, bit for bit, and a rerun the first run; with
    adaptive substeps each cloth takes its own substep count."""
    batch = ClothSim(towel, batch=2, config=config)
    alone = ClothSim(towel, batch=1, config=config)
    starts = np.stack([lifted(towel, 0.2), lifted(towel, 0.1)])
    picks = towel.rest_positions[[0, towel.n_particles // 2], :2].astype(np.float64)
    places = np.array([[0.2, 0.0], [-0.1, 0.0]])
    batch.reset(starts)
    result = pick_and_place(batch, picks, places)
    assert result["grasped"].all() and (result["frames"] > 0).all()
    for b in range(2):
        alone.reset(starts[b])
        pick_and_place(alone, picks[b:b + 1], places[b:b + 1])
        np.testing.assert_array_equal(batch.positions()[b], alone.positions()[0])
    first = batch.positions()
    batch.reset(starts)
    pick_and_place(batch, picks, places)
    np.testing.assert_array_equal(batch.positions(), first)
    if config.adaptive_substeps > 1:  # a cloth falling at 2.5 m/s beside one at rest
        batch.reset(np.stack([lifted(towel, 0.5), lifted(towel, 0.1)]))
        batch.step(18)
        counts = batch.substep_count.to_numpy()
        assert counts[0] > config.substeps == counts[1], counts


def test_adaptive_substeps_change_nothing_while_nothing_is_fast(towel):
    """A frame that needs no more than `substeps` is the fixed build's frame, bit for bit: a towel
    folded over itself and dropped from 5 cm (under 1 m/s; its layers in contact) lands exactly
    as with fixed substeps. Dropped from 0.5 m it needs more, and lands elsewhere."""
    falls = bench_script("falls")
    sims = [ClothSim(towel, batch=1, config=config)
            for config in (dataclasses.replace(CFG, adaptive_substeps=1), CFG)]
    for height, same in ((0.05, True), (0.5, False)):
        start = falls.folded(towel, height=height)
        runs, most = [], 0
        for sim in sims:
            sim.reset(start)
            for _ in range(40):
                sim.step()
                most = max(most, int(sim.substep_count.to_numpy()[0]))
            runs.append(sim.positions())
        assert (most == CFG.substeps) == same, (height, most)
        assert np.array_equal(runs[0], runs[1]) == same, height
        assert non_neighbour_min_distance(towel, runs[1][0]) > 0.5 * CFG.thickness


# isometric bending runs in the defaults and the relative clamp in dihedral_relative (the old
# defaults' distance bending and global clamp take the same contact and schedule code)
@pytest.mark.parametrize("config", [CFG, NEW_PHYSICS], ids=["defaults", "dihedral_relative"])
def test_per_stage_flat_drop_equals_per_cloth(towel, config):
    per_cloth = ClothSim(towel, batch=1, config=config, solver="per_cloth")
    per_stage = ClothSim(towel, batch=2, config=config, solver="per_stage")
    for sim in (per_cloth, per_stage):
        sim.reset(lifted(towel, 0.3))
        sim.step(60)
    x = per_stage.positions()
    # graph colouring makes the per-stage constraint sweep the per-cloth one; on a flat drop the
    # self-collision lists stay empty, so the two schedules agree bit for bit
    np.testing.assert_array_equal(x[0], per_cloth.positions()[0])
    np.testing.assert_array_equal(x[0], x[1])
    assert x[..., 2].min() > -1e-3 and x[..., 2].max() < 3 * config.thickness
    # grasp, tethers and self-collision through the per-stage kernels
    result = pick_and_place(per_stage, towel.rest_positions[[0, 5], :2].astype(np.float64),
                            np.array([[0.1, 0.1], [-0.1, 0.0]]))
    assert result["grasped"].all()
    assert np.isfinite(per_stage.positions()).all() and per_stage.positions()[..., 2].min() > -1e-3
    assert not per_stage.neighbor_overflows().any()


def test_per_stage_agrees_with_per_cloth_on_a_pile():
    """On a pile the two schedules differ: self-collision is Gauss-Seidel in place per cloth and
    Jacobi (gathered) per stage. From the first shirt test task (a settled crumpled pile, contacts
    everywhere) both take the same short pick-and-place of its top particle and must agree as
    physics. On the first 8 tasks of the old-physics set the two ended at most 0.032 apart in
    coverage, 21% in mean height and a factor 2.2 in the largest edge strain (Jacobi is softer:
    lower piles, less stretch), with no pair closer than 0.52 thickness; on the first task of
    today's set: 0.001, 2% and 1.7."""
    tasks = load_tasks(default_task_file("shirt"), "shirt")
    garment, start = tasks.garment, tasks.positions[:1]
    area = flat_area(garment.rest_positions, garment.faces)
    renderer = Renderer(garment.faces, garment.n_particles, batch=1, resolution=128)
    pick = start[0, np.argmax(start[0, :, 2]), :2].astype(np.float64)[None]
    short = PickPlaceConfig(lift_height=0.12, lay_distance=0.05, max_settle_frames=20)
    in_contact = non_neighbour_pairs(garment, start[0], CFG.thickness)
    assert in_contact > 500, f"only {in_contact} pairs in contact in the pile"
    ends = {}
    for solver in ("per_cloth", "per_stage"):
        sim = ClothSim(garment, batch=1, config=tasks.sim_config, solver=solver)
        sim.reset(start)
        sim.step(3)
        listed = int(sim.neighbors.count.to_numpy().sum())
        assert pick_and_place(sim, pick, pick + [0.1, 0.05], short)["grasped"][0]
        x = sim.positions()[0]
        assert np.isfinite(x).all() and x[:, 2].min() > -1e-3
        assert not sim.neighbor_overflows()[0]
        gap = non_neighbour_min_distance(garment, x)
        assert gap > 0.5 * CFG.thickness, f"{solver}: layers {gap * 1000:.1f} mm apart"
        ends[solver] = {"listed": listed, "coverage": renderer.coverage(sim.x, area)[0],
                        "height": x[:, 2].mean(), "strain": sim.edge_strain()[0]}
        print(solver, {k: round(float(v), 4) for k, v in ends[solver].items()})
    a, b = ends["per_cloth"], ends["per_stage"]
    # per_stage lists each pair with both of its particles, per_cloth once
    assert a["listed"] > 5000 and abs(b["listed"] / (2 * a["listed"]) - 1) < 0.05
    assert abs(a["coverage"] - b["coverage"]) < 0.05
    assert 1 / 1.25 < a["height"] / b["height"] < 1.25
    assert max(a["strain"], b["strain"]) < 0.6 and 1 / 2.5 < a["strain"] / b["strain"] < 2.5


# sha256 of the float32 positions after the drop and after the pick-and-place of
# test_positions_match_pinned_hashes (x86-64, Taichi 1.7.4, x64 backend): on the old defaults taken
# on the simulator before it was split into modules, on today's at the physics switch. The two
# schedules differ after the fold: its contacts are resolved Gauss-Seidel per cloth, Jacobi per
# stage. Taichi compiles for the host's vector units, and per_stage's parallel loops gave other
# bits for the fold on an AMD EPYC without AVX-512 than on the host of the first pin; each such
# host's hash is listed (per_cloth's were the same on both). Taichi's fast math also lets the
# layout of the fields change the bits: when every field of a simulator moved into one tree
# (fields.FieldTree), per_cloth's on today's defaults changed in the last bit (identical with
# fast_math=False) and were pinned again, on the AMD EPYC. On an AMD EPYC with AVX-512 (family
# 26) the adaptive-substep defaults gave other bits from the drop on (the distance cases the same);
# the commits of the pin gave those same bits there, and with fast_math=False the same bits as
# today's code, so that host's pair is listed too.
PINNED = {  # (drop, fold) of each kind of host
    ("per_cloth", "distance"): {("34f1e32ac6aab08047d00e118a6828046156af849a7fc58ca582e8549e99694e",
                                 "15df9ad91bc32129eb0b6498159505eeed963a3e6f6860bd1c86d437f176fee6")},
    ("per_stage", "distance"): {("34f1e32ac6aab08047d00e118a6828046156af849a7fc58ca582e8549e99694e",
                                 "62bcd3d9d5169fff809212a1078015f7bbad168951386d6278df852641b09737"),
                                ("34f1e32ac6aab08047d00e118a6828046156af849a7fc58ca582e8549e99694e",  # AMD EPYC
                                 "2a1115d6bc61a923c1dbaf02c98b8edb88de127ce50c7be3ccd68353a22012d1")},
    ("per_cloth", "defaults"): {("21abc2b7e5281b674b07160f560c83b0d81e4af91950983718ab6525b2c00e87",
                                 "5f89f5d2522181642047631cbd5bd285d2979bc5148fabbbba83ecb876372e40"),
                                ("3c315c58ad7237da29efecc41009c6b1f0a4b6ffb77b4f1e712503b44f34b43d",  # AVX-512
                                 "6cff9436758f679e2f4b86cce9599c8aa807fd4a1071d18514d8f435f6936497")},
    ("per_stage", "defaults"): {("b61cb851965dcad06dbbc38e2cbf6e5d97b8e7e7f4a97e67a1a79c1d142e081e",  # AMD EPYC
                                 "b60642d932a17889e24b24f28c39f07e304cc8ed8b68656143c079aff6d5cc95"),
                                ("a452e5fa8b26e7a3ea246f5d88226a9aa41679b76ac6b22aff9afab2dd723381",  # AVX-512
                                 "e0eca031bd129cc43a4ed0b0d94042c6f1ac5c4e9cd1392b4064107daeb79280")},
}


@pytest.mark.users_build
@pytest.mark.parametrize("solver, physics", sorted(PINNED))
def test_positions_match_pinned_hashes(solver, physics):
    """A tilted drop and a short pick-and-place that folds a side of the coarse shirt onto itself
    (grasp, tethers, self-collision, table friction, release, settling) give, bit for bit, the
    positions pinned in PINNED: refactoring the simulator must not change a number. A deliberate
    physics change updates the pin (run with -s: the test prints the new hashes). Float bits
    differ between CPUs, backends and compilers, so the pin holds for x86-64, Taichi 1.7.4 and its
    x64 backend only; the test skips elsewhere."""
    if (platform.machine() != "x86_64" or ti.lang.impl.current_cfg().arch != ti.x64
            or ti.__version__ != (1, 7, 4)):
        arch = ti.lang.impl.current_cfg().arch.name
        pytest.skip("the float bits are pinned for x86-64 with Taichi 1.7.4's x64 backend, not "
                    f"{platform.machine()} with Taichi {ti.__version__}'s {arch}")
    garment = make_garment("shirt", seed=0, spacing=COARSE)
    sim = ClothSim(garment, batch=1, config={"distance": DISTANCE, "defaults": CFG}[physics], solver=solver)
    x = garment.rest_positions.copy()
    x[:, 2] += 0.1 + 0.3 * np.clip(x[:, 0], 0, None)
    sim.reset(x)
    sim.step(20)
    hashes = [hashlib.sha256(sim.positions().tobytes()).hexdigest()]
    fold = PickPlaceConfig(lift_height=0.1, lay_distance=0.05, max_settle_frames=15)
    assert pick_and_place(sim, np.array([[0.15, 0.0]]), np.array([[-0.02, 0.02]]), fold)["grasped"][0]
    hashes.append(hashlib.sha256(sim.positions().tobytes()).hexdigest())
    print(solver, physics, hashes)
    drops = {drop for drop, _ in PINNED[solver, physics]}
    assert hashes[0] in drops, f"the drop gave {hashes[0]}: on a new kind of host, add it to PINNED; else the physics changed"
    assert tuple(hashes) in PINNED[solver, physics], (f"the fold gave {hashes[1]}: on a new kind of host with the "
                                                      "other pins passing, add it to PINNED; else the physics changed")


def test_two_grippers_and_regrasp(towel, towel_sim):
    sim = towel_sim
    sim.reset()
    a, b = towel.rest_positions[0, :2], towel.rest_positions[-1, :2]
    assert sim.grasp(0, a[None])[0] >= 1 and sim.grasp(1, b[None])[0] >= 1
    with pytest.raises(ValueError, match="already holds"):
        sim.grasp(0, b[None])
    lift = sim.gripper_positions()[0] + [0.0, 0.0, 0.1]
    sim.move_gripper(0, lift[0][None])
    sim.move_gripper(1, lift[1][None])
    sim.step(10)
    held = sim.grippers.grip.to_numpy()[0]
    assert np.allclose(sim.positions()[0, held >= 0, 2], towel.rest_positions[held >= 0, 2] + 0.1, atol=1e-3)
    sim.release(1)
    grip = sim.grippers.grip.to_numpy()[0]
    assert (grip == 1).sum() == 0 and (grip == 0).sum() >= 1
    sim.step(30)
    assert np.isfinite(sim.positions()).all()
    sim.reset()
    assert not sim.settled()[0], "settled() must not report the previous episode"
    np.testing.assert_array_equal(sim.gripper_positions(), 0.0)


def test_more_iterations_run(towel):
    sim = ClothSim(towel, batch=1, config=SimConfig(iterations=3, substeps=4))
    sim.reset(lifted(towel, 0.2))
    sim.step(30)
    assert np.isfinite(sim.positions()).all() and sim.positions()[0, :, 2].min() > -1e-3


def test_nan_raises_with_env_index(towel):
    sim = ClothSim(towel, batch=3, config=CFG)
    with pytest.raises(ValueError, match="NaN"):
        sim.reset(np.full((towel.n_particles, 3), np.nan))
    x = sim.x.to_numpy()
    x[2, 0] = np.nan
    sim.x.from_numpy(x)
    with pytest.raises(ClothSimError, match="environment 2"):
        sim.step()


def test_bad_inputs(towel, towel_sim):
    sim = towel_sim
    sim.reset()
    before = sim.positions()
    with pytest.raises(ValueError, match="shape"):
        sim.reset(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="velocities"):
        sim.set_state(towel.rest_positions, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="gripper"):
        sim.grasp(7, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="shape"):
        sim.grasp(0, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        sim.grasp(0, np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="bool array"):
        sim.grasp(0, np.zeros((1, 2)), envs=np.array([1]))
    with pytest.raises(ValueError, match="bool array"):
        sim.release(0, envs=np.array([True, False]))
    with pytest.raises(ValueError, match="bool array"):
        sim.step(active=np.array([True, True]))
    with pytest.raises(ValueError, match="NaN"):
        sim.move_gripper(0, np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        sim.move_gripper(0, np.zeros(3))
    with pytest.raises(ValueError, match="picks"):
        pick_and_place(sim, np.zeros((1, 3)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="places"):
        pick_and_place(sim, np.zeros((1, 2)), np.full((1, 2), np.inf))
    with pytest.raises(ValueError, match="below the cloth thickness"):
        pick_and_place(sim, np.zeros((1, 2)), np.zeros((1, 2)), PickPlaceConfig(place_height=0.005))
    assert (sim.grippers.grip.to_numpy() == -1).all(), "a refused call must not hold anything"
    np.testing.assert_array_equal(sim.positions(), before)
    for bad in ({"substeps": 0}, {"thickness": 0.0}, {"damping": -1.0}, {"max_grippers": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SimConfig(**bad)
    with pytest.raises(ValueError, match="renamed 'serial' -> 'per_cloth'"):
        ClothSim(towel, solver="serial")
    with pytest.raises(ValueError, match="place_height"):
        PickPlaceConfig(place_height=0.3)
    with pytest.raises(ValueError, match="speeds"):
        PickPlaceConfig(move_speed=0.0)
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match="hold_frames"):
            PickPlaceConfig(hold_frames=bad)
    for bad in (-0.1, np.nan, np.inf, True):
        with pytest.raises(ValueError, match="lay_distance"):
            PickPlaceConfig(lay_distance=bad)


def test_a_closed_simulator_or_renderer_says_so(towel, towel_sim):
    """Fields freed by close() or by a new Taichi runtime give a clear error, not a crash."""
    renderer = Renderer(towel.faces, towel.n_particles, batch=1, resolution=16, coverage_resolution=32)
    x = towel_sim.positions()
    renderer.render(x)
    towel_sim.close()
    renderer.close()
    for call in (towel_sim.positions, towel_sim.step, towel_sim.reset, lambda: renderer.render(x),
                 lambda: towel_sim.grasp(0, np.zeros((1, 2))), lambda: renderer.coverage(x, 1.0)):
        with pytest.raises(RuntimeError, match="ClothSim is closed|Renderer is closed"):
            call()
    towel_sim.close()  # a second close does nothing
    sim = ClothSim(towel, batch=1, config=CFG)
    init_cpu()
    with pytest.raises(RuntimeError, match="ClothSim is closed.*ti.init"):
        sim.positions()


def test_render_mask_matches_coverage():
    garment = make_garment("shirt", seed=3, spacing=COARSE)
    sim = ClothSim(garment, batch=1, config=CFG)
    sim.reset(lifted(garment, 0.2))
    sim.step(30)
    sim.settle()
    renderer = Renderer(garment.faces, garment.n_particles, batch=1, resolution=128)
    area = flat_area(garment.rest_positions, garment.faces)
    coverage = renderer.coverage(sim.x, area)[0]
    mask_area = renderer.render(sim.x)["mask"][0].sum() * renderer.camera.pixel_size ** 2
    assert abs(mask_area - coverage * area) < 0.03 * coverage * area


@pytest.mark.parametrize("category", CATEGORIES)
def test_flat_garment_coverage_is_one(category):
    garment = make_garment(category, seed=4)
    renderer = Renderer(garment.faces, garment.n_particles, batch=1)
    area = flat_area(garment.rest_positions, garment.faces)
    assert renderer.coverage(garment.rest_positions, area)[0] == pytest.approx(1.0, abs=0.01)
    # moved and turned inside the workspace
    c, s = np.cos(0.7), np.sin(0.7)
    x = garment.rest_positions @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], np.float32) + [0.1, -0.08, 0]
    assert renderer.coverage(x, area)[0] == pytest.approx(1.0, abs=0.01)


def test_every_config_field_has_help():
    # the demo's flags take their help from the fields (`taichi_cloth.cli.param`)
    for field in dataclasses.fields(SimConfig):
        assert field.metadata.get("help"), f"SimConfig.{field.name} has no help text"
    # and argparse %-formats them: a bare % in one breaks every tool's --help
    import argparse
    from taichi_cloth.cli import add_flags
    for only_given in (False, True):
        parser = argparse.ArgumentParser()
        add_flags(parser, SimConfig, prefix="sim_", only_given=only_given)
        assert "--sim-damping" in parser.format_help()


def test_given_sim_flags_change_only_those_fields():
    # bench/ceiling.py and bench/stretch.py: --sim-FIELD flags that are given replace those fields
    import argparse
    from taichi_cloth.cli import add_flags, given_flags
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=5)
    add_flags(parser, SimConfig, prefix="sim_", only_given=True)
    assert given_flags(parser.parse_args(["--episodes", "3"]), "sim_") == {}
    changes = given_flags(parser.parse_args(["--sim-substeps", "20", "--no-sim-self-collision",
                                             "--sim-bending", "isometric"]), "sim_")
    assert changes == {"substeps": 20, "self_collision": False, "bending": "isometric"}
    config = dataclasses.replace(SimConfig(), **changes)
    assert (config.substeps, config.self_collision, config.damping) == (20, False, SimConfig().damping)


def test_to_flags_gives_the_config_back():
    # tasks.TaskSet.command: the flags that rebuild a config, one per field that differs
    import argparse
    from taichi_cloth.cli import add_flags, given_flags, to_flags
    config = dataclasses.replace(DISTANCE, frame_dt=1 / 120, self_collision=False, thickness=0.0105)
    flags = to_flags(config, SimConfig(), prefix="sim_")
    assert "--no-sim-self-collision" in flags and "--sim-bending" in flags
    parser = argparse.ArgumentParser()
    add_flags(parser, SimConfig, prefix="sim_", only_given=True)
    assert dataclasses.replace(SimConfig(), **given_flags(parser.parse_args(flags), "sim_")) == config
    assert to_flags(SimConfig(), SimConfig()) == []


def test_demo_refuses_out_of_range_flags(capsys):
    from taichi_cloth import demo
    for flags, message in ((["--hold-frames", "-1"], "hold_frames"), (["--substeps", "0"], "substeps"),
                           (["--lay-distance", "nan"], "lay_distance")):
        with pytest.raises(SystemExit) as exit_info:
            demo.main(flags)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_cuda_asked_for_without_cuda_is_an_error():
    # Taichi falls back to the CPU when CUDA is missing; arch "cuda" must not do that silently
    code = ("import taichi as ti; from taichi_cloth.sim import init_taichi; init_taichi('cuda'); "
            "print('arch', ti.lang.impl.current_cfg().arch.name)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    if run.returncode == 0 and "arch cuda" in run.stdout:
        pytest.skip("this machine has CUDA")
    assert run.returncode != 0 and "no usable CUDA device" in run.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is for Linux")
@pytest.mark.parametrize("display, said", [(None, "no display"), (":987", "could not open a GGUI window")])
def test_demo_gui_without_a_display_says_so(tmp_path, display, said):
    # Taichi's window library would end the process without a Python error: the demo checks first
    # (in a subprocess, so that a regression fails this test instead of ending the test session);
    # DISPLAY unset, or naming a display where no server runs
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    if display:
        env["DISPLAY"] = display
    run = subprocess.run([sys.executable, "-m", "taichi_cloth.demo", "--gui", "--category", "towel",
                          "--out", str(tmp_path)], env=env, capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)
    assert run.returncode != 0 and said in run.stderr and "xvfb-run" in run.stderr
    assert not list(tmp_path.glob("demo_*"))  # it stopped before simulating anything


def test_hold_clamps_exactly_the_given_particles():
    """ClothSim.hold: the clamp of a cantilever test; those particles stay put, the rest sags."""
    from taichi_cloth.garments import make_strip
    strip = make_strip(0.12, 0.03, 0.015)
    x = strip.rest_positions.astype(np.float64) + [0.0, 0.0, 0.5]
    sim = ClothSim(strip, 1, SimConfig())
    sim.reset(x)
    clamped = x[:, 0] <= x[:, 0].min() + 0.031
    assert sim.hold(0, clamped)[0] == clamped.sum()
    sim.step(30)
    p = sim.positions()[0]
    np.testing.assert_allclose(p[clamped], x[clamped], atol=1e-6)
    assert p[~clamped, 2].min() < 0.5 - 0.02  # the free end sags
    with pytest.raises(ValueError, match="already held"):
        sim.hold(1, clamped)
    with pytest.raises(ValueError, match="bool array of shape"):
        sim.hold(1, np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="gripper must be in"):
        sim.hold(5, clamped)


def test_elastica_bending_length_exact_cases():
    """The heavy elastica behind the cantilever test: Peirce's 41.5 degrees at L = 2c, and the
    inversion returns the c it was given."""
    import math
    from taichi_cloth.fabric import bending_length, elastica_chord_angles, peirce
    ratios = np.array([0.5, 1.0, 2.0, 4.0, 8.0])
    angles = elastica_chord_angles(ratios)
    assert np.all(np.diff(angles) > 0)
    assert math.degrees(angles[2]) == pytest.approx(41.5, abs=0.3)
    assert peirce(0.1, angles[2]) == pytest.approx(0.05, rel=0.03)  # Peirce is good there
    for ratio, angle in zip(ratios, angles):
        assert bending_length(0.1, angle) == pytest.approx(0.1 / ratio, rel=2e-3)
    assert bending_length(0.1, math.radians(89.9)) is None  # softer than the overhang can measure
    assert peirce(0.1, math.radians(95.0)) is None


def test_elastica_shape_small_and_large_deflection():
    """The elastica's links: a stiff strip sags as a linear cantilever beam, tip drop w L^4 / (8 G)
    = L (L / c)^3 / 8; a long one (the drape over a table edge) hangs straight down, bent only
    within about c sqrt(c / L) of the clamp."""
    from taichi_cloth.fabric import elastica_link_angles
    stiff, long = elastica_link_angles(np.array([0.5, 20.0]))
    h = 1.0 / len(stiff)
    assert h * np.sin(stiff).sum() == pytest.approx(0.5 ** 3 / 8, rel=0.02)
    assert np.all(np.diff(stiff) > 0) and np.all(np.diff(long) > -1e-12)  # steeper towards the free end
    assert np.degrees(long[-1]) > 89.0
    reach_over_c = 20.0 * h * np.cos(long).sum()  # x of the free end, in bending lengths
    assert 0.5 * np.sqrt(1 / 20.0) < reach_over_c < 2.0 * np.sqrt(1 / 20.0)


# ------------------------------------------------------------------ dihedral bending, fall speed


def test_dihedral_angles_exact_cases():
    """Flat across the edge is 0, a right-angle fold +-pi/2 (its sign says which way), folded flat
    onto itself pi; the generated shirt's seams rest folded (near +-pi), its flat layers at 0."""
    from taichi_cloth.mesh import bending_hinges, dihedral_angles
    hinge = np.array([[0, 1, 2, 3]])
    a, b, p = [0.0, 0, 0], [1.0, 0, 0], [0.5, 1, 0]
    for q, expected in (([0.5, -1, 0], 0.0), ([0.5, 0, 1], np.pi / 2), ([0.5, 0, -1], -np.pi / 2),
                        ([0.5, 1, 0.001], np.pi)):
        assert abs(dihedral_angles(np.array([a, b, p, q]), hinge)[0]) == pytest.approx(abs(expected), abs=2e-3)
    up = dihedral_angles(np.array([a, b, p, [0.5, 0, 1]]), hinge)[0]
    down = dihedral_angles(np.array([a, b, p, [0.5, 0, -1]]), hinge)[0]
    assert up == pytest.approx(-down) and up != pytest.approx(down)
    towel = make_garment("towel", seed=0, spacing=COARSE)
    assert np.abs(bending_hinges(towel, 1e-5).rest_angle).max() < 1e-5
    shirt = np.abs(bending_hinges(make_garment("shirt", seed=0, spacing=COARSE), 1e-5).rest_angle)
    assert np.mean(shirt < 1e-5) > 0.6  # the flat inside of each layer
    assert shirt.max() > 0.8 * np.pi  # seams: the two layers folded over each other


def test_curvature_weights_exact_cases():
    """Isometric bending's K = sum q_k x_k: zero on the flat hinge and on any linear map of it plus
    a shift (in-plane stretch and shear are not bending), 2 sin(theta / 2) once one triangle turns
    by theta about the edge; the shirt's flat hinges have K = 0 at rest, its seams are not flat."""
    from taichi_cloth.mesh import bending_hinges, curvature_weights
    hinge = np.array([[0, 1, 2, 3]])
    x = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.3, -0.8, 0], [0.7, 0.9, 0]])  # not symmetric
    q = curvature_weights(x, hinge)[0]
    rng = np.random.default_rng(0)
    for moved in (x, x @ rng.normal(size=(3, 3)).T + rng.normal(size=3)):
        assert np.abs(q @ moved).max() < 1e-12
    for theta in (0.3, 1.5, 3.0):
        folded = x.copy()
        folded[3] = [0.7, 0.9 * np.cos(theta), 0.9 * np.sin(theta)]
        assert np.linalg.norm(q @ folded) == pytest.approx(2 * np.sin(theta / 2), rel=1e-9)
    shirt = make_garment("shirt", seed=0, spacing=COARSE)
    hinges = bending_hinges(shirt, 1e-5)
    rest = shirt.rest_positions.astype(np.float64)
    K = np.einsum("hk,hkd->hd", hinges.weights.astype(np.float64), rest[hinges.hinges])
    assert np.abs(K[hinges.flat]).max() < 1e-3 and 0.6 < hinges.flat.mean() < 1.0


@pytest.mark.parametrize("bending", ["dihedral", "isometric"])
def test_cantilever_gives_the_bending_length_it_was_set_to(bending):
    """Peirce's cantilever test in the simulator (bench/cantilever.py): with either hinge bending
    the measured bending length is the configured one, within 15% at two overhangs (the static
    shape does not depend on damping; more of it settles the strip sooner)."""
    cantilever = bench_script("cantilever").cantilever
    config = dataclasses.replace(NEW_PHYSICS, bending=bending, damping=3.0)
    for overhang in (0.06, 0.12):
        row = cantilever(config, overhang, 0.045, DEFAULT_SPACING, seconds=3.0)
        assert row["c_elastica_cm"] == pytest.approx(100 * NEW_PHYSICS.bending_length, rel=0.15), row
        assert row["end_speed_m_s"] < config.rest_speed, row  # it had settled


@pytest.mark.parametrize("solver", ["per_cloth", "per_stage"])
def test_free_fall_is_not_slowed_by_the_relative_clamp_or_adaptive_substeps(solver):
    """With damping 0, a dropped strip falls at g t with the relative clamp (it limits only how fast
    close particles approach) and with adaptive substeps (a fast frame takes more, shorter
    substeps); the global clamp at fixed substeps caps it at max_travel thickness / dt."""
    from taichi_cloth.garments import make_strip
    strip = make_strip(0.1, 0.1, 0.02)
    for changes in ({"speed_clamp": "relative"}, {"adaptive_substeps": 8}, {}):
        config = dataclasses.replace(NEW_PHYSICS, **{"damping": 0.0, "speed_clamp": "global", **changes})
        sim = ClothSim(strip, 1, config, solver=solver)
        sim.reset(lifted(strip, 1.5))
        sim.step(30)  # 0.5 s, still in the air
        speed = -sim.velocities()[0][:, 2]
        if changes:
            assert speed == pytest.approx(np.full_like(speed, GRAVITY * 0.5), rel=0.01), changes
        else:
            assert speed.max() <= config.speed_limit * 1.0001 < GRAVITY * 0.5
        if "adaptive_substeps" in changes:  # (4.9 m/s + g frame_dt) frame_dt / (max_travel h) = 28
            assert sim.substep_count.to_numpy()[0] == 28


@pytest.mark.parametrize("config", [dataclasses.replace(CFG, damping=0.0), DISTANCE],
                         ids=["defaults_undamped", "distance"])
@pytest.mark.parametrize("scene", ["folded", "hanging"])
def test_layers_never_cross(scene, config):
    """A folded strip dropped from 1.5 m, and a hanging one falling onto itself: no particle passes
    through a triangle of the cloth, checked every substep (`layer_crossings`; with adaptive
    substeps every 1/600 s). The defaults falling at full speed (no damping) by adaptive substeps,
    and the old defaults; with the relative clamp it does not reach 0 yet (bench/falls.py)."""
    from taichi_cloth.garments import make_strip
    from taichi_cloth.mesh import layer_crossings
    falls = bench_script("falls")
    strip = make_strip(0.15, 0.15, DEFAULT_SPACING)
    start = falls.folded(strip) if scene == "folded" else falls.hanging(strip)
    crossings, landed = falls.count_crossings(strip, start, config, seconds=1.2)
    assert landed[:, 2].max() < 0.1  # it has landed
    assert crossings == 0


def test_layer_crossings_counts_a_particle_through_a_triangle():
    from taichi_cloth.mesh import layer_crossings
    faces = np.array([[0, 1, 2]])
    triangle = [[0.0, 0, 0], [0.02, 0, 0], [0, 0.02, 0]]
    through = np.array(triangle + [[0.005, 0.005, 0.003]]), np.array(triangle + [[0.005, 0.005, -0.003]])
    beside = np.array(triangle + [[0.03, 0.03, 0.003]]), np.array(triangle + [[0.03, 0.03, -0.003]])
    assert layer_crossings(faces, *through) == 1
    assert layer_crossings(faces, *beside) == 0
    assert layer_crossings(faces, through[0], through[0]) == 0


def test_near_pairs_finds_every_pair_within_reach():
    """The grid search behind `layer_crossings` returns exactly the pairs that a search over all
    pairs finds: on points spread over many cells, and on a crumpled shirt against its triangles."""
    from taichi_cloth.garments import make_garment
    from taichi_cloth.mesh import near_pairs
    rng = np.random.default_rng(0)
    shirt = make_garment("shirt", seed=0, spacing=0.03)
    crumpled = shirt.rest_positions * [0.3, 0.3, 1.0] + rng.normal(0, 0.01, shirt.rest_positions.shape)
    for points, centres, reach in ((rng.uniform(-0.1, 0.1, (300, 3)), rng.uniform(-0.1, 0.1, (200, 3)), 0.03),
                                   (crumpled, crumpled[shirt.faces].mean(axis=1), 0.05)):
        i, j = near_pairs(points, centres, reach)
        everywhere = np.linalg.norm(points[:, None] - centres[None], axis=2) < reach
        assert len(i) == everywhere.sum() > 0 and everywhere[i, j].all()
        assert len(set(zip(i.tolist(), j.tolist()))) == len(i)  # each pair once


def test_new_physics_fields_are_validated():
    with pytest.raises(ValueError, match="bending must be one of"):
        SimConfig(bending="springs")
    with pytest.raises(ValueError, match="speed_clamp must be one of"):
        SimConfig(speed_clamp="none")
    with pytest.raises(ValueError, match="bending_length must be > 0"):
        SimConfig(bending_length=0.0)
    with pytest.raises(ValueError, match="neighbor_margin must be > 1 with speed_clamp 'relative'"):
        SimConfig(speed_clamp="relative", neighbor_margin=1.0)
    with pytest.raises(ValueError, match="adaptive_substeps must be >= 1"):
        SimConfig(adaptive_substeps=0)
