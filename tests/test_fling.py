"""The dual-arm fling (`primitive.fling`) and the environments that take it, on coarse garments."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import taichi_cloth  # noqa: F401  (registers the environments)
from taichi_cloth.env import ClothUnfoldEnv, ClothUnfoldVectorEnv
from taichi_cloth.garments import make_garment
from taichi_cloth.primitive import FlingConfig, fling, fling_setup_path, fling_swing_path
from taichi_cloth.render import Renderer, flat_area
from taichi_cloth.sim import ClothSim, SimConfig
from taichi_cloth.tasks import generate_tasks, load_tasks
from conftest import bench_script

FRAME_DT = SimConfig().frame_dt


@pytest.fixture(scope="module")
def towel_tasks(towel_task_file):
    return load_tasks(towel_task_file)


@pytest.fixture(scope="module")
def shirt_tasks():
    return generate_tasks(make_garment("shirt", seed=1, spacing=0.05), n=4, seed=0, batch=2)


ends_of = bench_script("fling").pile_ends  # the pile's two ends along its longest axis: where a person would grasp


def picks_for(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = zip(*(ends_of(x) for x in positions))
    return np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)


def test_fling_paths_exact():
    config = FlingConfig()
    grasps = np.array([[0.2, 0.1, 0.02], [-0.1, 0.15, 0.03]])
    setup = fling_setup_path(grasps, 0.4, config, FRAME_DT)
    assert setup.shape[1:] == (2, 3)
    np.testing.assert_allclose(setup[-1], [[0.2, -config.back_distance, config.lift_height],
                                           [-0.2, -config.back_distance, config.lift_height]])
    up = int(np.ceil((config.lift_height - 0.02) / config.lift_speed / FRAME_DT))  # the farther gripper rises 0.68 m
    np.testing.assert_allclose(setup[up - 1, :, 2], config.lift_height)          # both arrive together
    np.testing.assert_allclose(setup[:up, :, :2], np.broadcast_to(grasps[:, :2], (up, 2, 2)))  # straight up

    pose = setup[-1]
    lowest, highest = 0.35, 0.69  # a cloth hanging 0.34 m, its lowest point 0.35 m up
    swing = fling_swing_path(pose, lowest, highest, config, FRAME_DT)
    height = config.lift_height + config.clearance - lowest  # lowered to clear the table by `clearance`
    a = (highest - lowest) / 2
    np.testing.assert_allclose(swing[:, 0, 0], 0.2)       # the grippers keep their width
    np.testing.assert_allclose(swing[:, 1, 0], -0.2)
    np.testing.assert_allclose(swing[-1, :, 1:], [[-a, config.release_height]] * 2)
    forward = np.flatnonzero(np.isclose(swing[:, 0, 1], a))[0]
    np.testing.assert_allclose(swing[forward, 0], [0.2, a, height])
    steps = np.linalg.norm(np.diff(swing[:forward + 1, 0], axis=0), axis=1)
    back = np.flatnonzero(np.isclose(swing[:, 0, 1], -a))[0]  # the swing forward starts here
    forward_steps = steps[back + 1:]
    np.testing.assert_allclose(forward_steps, forward_steps[0], rtol=1e-9)  # a constant speed,
    n = len(forward_steps)  # the fling speed rounded down to whole frames
    assert (n - 1) / n * config.fling_speed * FRAME_DT < forward_steps[0] <= config.fling_speed * FRAME_DT
    dragging = fling_swing_path(pose, 0.0, 0.9, config, FRAME_DT)  # a long cloth: raised, but no higher than allowed
    assert dragging[:, 0, 2].max() == pytest.approx(min(config.max_fling_height, config.lift_height + config.clearance))


@pytest.mark.parametrize("garment", ["towel", "shirt"])
def test_fling_spreads_a_crumpled_cloth(garment, towel_tasks, shirt_tasks):
    """Grasped at the two ends of the pile, the fling raises the coverage of most tasks, without
    NaN (ClothSimError) and with every particle on the table inside the view. (Layers of these
    coarse cloths do pass through each other, in a fling as in a pick-and-place: `bench/fling.py`
    counts them.)"""
    tasks = {"towel": towel_tasks, "shirt": shirt_tasks}[garment]
    g, n = tasks.garment, len(tasks)
    sim = ClothSim(g, batch=n, config=tasks.sim_config)
    renderer = Renderer(g.faces, g.n_particles, n, 64)
    area = flat_area(g.rest_positions, g.faces)
    sim.reset(tasks.positions)
    before = renderer.coverage(sim.x, area)
    result = fling(sim, *picks_for(tasks.positions))
    after = renderer.coverage(sim.x, area)
    print(f"{garment}: coverage {np.round(before, 3)} -> {np.round(after, 3)}, width {np.round(result['width'], 2)} m, "
          f"{result['frames']} frames")
    assert result["grasped"].all() and (result["frames"] > 0).all()
    assert ((0 < result["width"]) & (result["width"] <= FlingConfig().max_width)).all()
    assert (after > before).sum() >= n - 1, "the fling should spread most piles"
    x = sim.positions()
    assert np.isfinite(x).all() and (np.abs(x[..., :2]) < 0.72).all() and x[..., 2].min() > -1e-3
    assert (sim.grippers.grip.to_numpy() == -1).all(), "the grippers should have let go"
    assert (x[..., 2].mean(axis=1) < FlingConfig().release_height).all(), "the cloth should have come down"


def test_fling_is_deterministic_and_batch_independent(towel_tasks):
    """Cloth b of a batch flings exactly as cloth b alone, bit for bit, with the picks given
    either way round."""
    g = towel_tasks.garment
    starts = towel_tasks.positions[:2]
    picks = picks_for(starts)
    batch, alone = ClothSim(g, 2, towel_tasks.sim_config), ClothSim(g, 1, towel_tasks.sim_config)
    batch.reset(starts)
    first = fling(batch, *picks)
    for a, b in (picks, picks[::-1]):  # the picks the other way round: the same fling
        alone.reset(starts[1])
        result = fling(alone, a[1:], b[1:])
        np.testing.assert_array_equal(alone.positions()[0], batch.positions()[1])
        assert result["frames"][0] == first["frames"][1]


def test_a_missed_grasp_leaves_the_cloth_as_it_was(towel_tasks):
    g = towel_tasks.garment
    sim = ClothSim(g, 2, towel_tasks.sim_config)
    sim.reset(towel_tasks.positions[:2])
    x, w = sim.positions(), sim.w.to_numpy()
    a, _ = picks_for(towel_tasks.positions[:2])
    off = np.array([[0.7, 0.7], [0.7, -0.7]])
    for picks in ((a, off), (off, a)):
        result = fling(sim, *picks)
        assert not result["grasped"].any() and (result["frames"] == 0).all() and np.isnan(result["width"]).all()
        np.testing.assert_array_equal(sim.positions(), x)
        np.testing.assert_array_equal(sim.w.to_numpy(), w)
        assert (sim.grippers.grip.to_numpy() == -1).all()


def test_fling_bad_input(towel_tasks):
    g = towel_tasks.garment
    sim = ClothSim(g, 1, towel_tasks.sim_config)
    sim.reset(towel_tasks.positions[0])
    x = sim.positions()
    for picks, match in (((np.zeros((2, 2)), np.zeros((1, 2))), "picks_a"),
                         ((np.zeros((1, 2)), np.zeros((1, 3))), "picks_b"),
                         ((np.full((1, 2), np.nan), np.zeros((1, 2))), "NaN")):
        with pytest.raises(ValueError, match=match):
            fling(sim, *picks)
    with pytest.raises(ValueError, match="below the cloth thickness"):
        fling(sim, np.zeros((1, 2)), np.ones((1, 2)) * 0.1, FlingConfig(release_height=0.005, min_fling_height=0.3))
    np.testing.assert_array_equal(sim.positions(), x)
    assert (sim.grippers.grip.to_numpy() == -1).all(), "a refused call must not hold anything"
    one_gripper = ClothSim(g, 1, SimConfig(max_grippers=1))
    with pytest.raises(ValueError, match="two grippers"):
        fling(one_gripper, np.zeros((1, 2)), np.zeros((1, 2)))
    for bad in ({"fling_speed": 0.0}, {"max_width": np.inf}, {"taut_fraction": 1.5}, {"clearance": -0.1},
                {"max_hang_frames": 2.5}, {"max_settle_frames": -1}, {"lift_speed": True}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FlingConfig(**bad)
    with pytest.raises(ValueError, match="release_height < min_fling_height <= lift_height"):
        FlingConfig(lift_height=1.2)


# ---------------------------------------------------------------- the environments
def test_two_primitives_are_a_one_of_action(towel_tasks):
    env = ClothUnfoldEnv(category="towel", tasks=towel_tasks, resolution=32, primitives=("place", "fling"),
                         render_mode="rgb_array", render_resolution=64)
    assert isinstance(env.action_space, gym.spaces.OneOf) and len(env.action_space.spaces) == 2
    check_env(env, skip_render_check=True)
    obs, info = env.reset(options={"task_index": 1})
    assert info["primitive"] is None
    x, steps = env.positions(), info["step"]
    a, b = ends_of(x)
    for bad, match in (((2, np.zeros(4)), "primitive index"), ((True, np.zeros(4)), "primitive index"),
                       ((1, np.zeros(3)), "k, four floats"), (np.zeros(4), "k, four floats"),
                       ((1, np.array([np.nan, 0, 0, 0])), "NaN"), ((0, np.array([0.9, 0, 0, 0])), "leaves the workspace")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
        np.testing.assert_array_equal(env.positions(), x)
    _, _, _, _, info = env.step((1, np.concatenate([a, b])))
    assert info["primitive"] == "fling" and info["step"] == steps + 1
    frame = env.render()
    assert frame.shape == (64, 64, 3)
    _, _, _, _, info = env.step((0, np.array([0.1, 0.0, 0.2, 0.0])))
    assert info["primitive"] == "place"
    with pytest.raises(ValueError, match="primitives must be distinct names"):
        ClothUnfoldEnv(category="towel", tasks=towel_tasks, primitives=("place", "place"))
    with pytest.raises(ValueError, match="primitives must be distinct names"):
        ClothUnfoldEnv(category="towel", tasks=towel_tasks, primitives=("throw",))
    with pytest.raises(TypeError, match="fling must be a FlingConfig"):
        ClothUnfoldEnv(category="towel", tasks=towel_tasks, primitives=("fling",), fling=0.5)


def test_vector_env_flings_as_single_envs(towel_tasks):
    """A sub-environment of a vector env with both primitives flings exactly as an env of the
    fling alone (whose action is the Box of two grasp points) with the same task and grasps."""
    vec = ClothUnfoldVectorEnv(num_envs=2, category="towel", tasks=towel_tasks, resolution=32,
                               primitives=("place", "fling"))
    vec.reset(options={"task_index": [0, 2]})
    x = vec.positions()
    actions = ((1, np.concatenate(ends_of(x[0]))), (0, np.array([0.05, 0.0, 0.2, 0.0])))
    _, reward, _, _, infos = vec.step(actions)
    assert list(infos["primitive"]) == ["fling", "place"]
    assert infos["coverage"][0] > infos["initial_coverage"][0] and reward[0] > 0, "the fling should spread the pile"
    fling_only = ClothUnfoldEnv(category="towel", tasks=towel_tasks, resolution=32, primitives=("fling",))
    assert fling_only.primitives == ("fling",) and fling_only.action_space.shape == (4,)
    fling_only.reset(options={"task_index": 0})
    _, r, _, _, info = fling_only.step(actions[0][1].astype(np.float32))
    assert info["primitive"] == "fling" and r == reward[0] and info["coverage"] == infos["coverage"][0]
    np.testing.assert_array_equal(fling_only.positions(), vec.positions()[0])
