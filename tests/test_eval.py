"""eval.py and policy/episodes.py: metrics and tables on exact cases, the episode loop against a
hand-written one, results that do not depend on batching or pictures, the pictures, the command
line end to end, and the bad inputs named (on a coarse towel)."""
import json
import shutil
from dataclasses import asdict

import cv2
import numpy as np
import pytest
import torch

import eval as evaluation
from policy.checkpoint import load_checkpoint
from policy.episodes import NO_VALID_PICK
from policy.presets import PRESETS
from policy.figures import FRAME_SIZE
from policy.maps import observation_tensors
from taichi_cloth.env import ClothUnfoldEnv
from taichi_cloth.garments import make_garment
from taichi_cloth.primitive import PickPlaceConfig
from taichi_cloth.render import WORKSPACE, Camera
from taichi_cloth.tasks import default_task_file, generate_tasks, load_tasks


@pytest.fixture(scope="module")
def towel(towel_task_file):
    return towel_task_file


def test_summary_metrics_exact():
    result = {"initial": np.array([0.2, 0.4]), "final": np.array([0.5, 0.7]), "best": np.array([0.6, 0.7]),
              "improved": 3, "actions": 4}
    row = evaluation.summarise(result)
    assert row["final_coverage"] == pytest.approx(0.6) and row["delta_coverage"] == pytest.approx(0.3)
    assert row["percent_positive"] == pytest.approx(75.0) and row["best_coverage"] == pytest.approx(0.65)
    assert row["final_coverage_ci95"] == pytest.approx(1.96 * np.std([0.5, 0.7], ddof=1) / np.sqrt(2))


def test_markdown_table_layout():
    row = {"initial_coverage": 0.25, "final_coverage": 0.5, "delta_coverage": 0.25, "percent_positive": 60.0,
           "best_coverage": 0.55, "final_coverage_ci95": 0.031}
    text = evaluation.markdown({"random": {"shirt": row, "pants": row},
                                "runs/x.pt": {"shirt": {**row, "final_coverage": 0.6}, "pants": row}}, 7)
    lines = text.splitlines()
    assert "7 hard test tasks" in lines[0]
    assert "| policy | shirt | pants |" in lines and "| initial coverage | 25.0 | 25.0 |" in lines
    assert "| random (masked uniform) | 50.0 / 25.0 / 60.0 | 50.0 / 25.0 / 60.0 |" in lines
    assert "| runs/x.pt | 60.0 / 25.0 / 60.0 | 50.0 / 25.0 / 60.0 |" in lines
    assert "| random (masked uniform) | best 55.0, final ±3.1 | best 55.0, final ±3.1 |" in lines


def test_paired_differences_exact():
    row = {"initial_coverage": 0.25, "final_coverage": 0.55, "delta_coverage": 0.3, "percent_positive": 50.0,
           "best_coverage": 0.6, "final_coverage_ci95": 0.1}
    a = {"shirt": {**row, "per_episode": {"final": [0.5, 0.6]}}}
    b = {"shirt": {**row, "per_episode": {"final": [0.6, 0.6]}}}
    lines = evaluation.markdown({"random": a, "clothppo": b}, 2).splitlines()
    ci = 1.96 * np.std([10.0, 0.0], ddof=1) / np.sqrt(2)
    assert f"| ClothPPO − random (masked uniform) | +5.0 ±{ci:.1f} (1/2) |" in lines


def test_random_policy_episodes(towel):
    policy = evaluation.RandomPolicy.of_preset("cpu", seed=0)
    result = evaluation.evaluate(policy, str(towel), episodes=3, num_envs=2, max_steps=2)
    assert len(result["final"]) == 3 and 0 < result["actions"] <= 6
    np.testing.assert_array_equal(result["task"], [0, 1, 2])
    np.testing.assert_allclose(result["initial"], load_tasks(towel).initial_coverage[:3], rtol=1e-6)
    assert (result["best"] >= result["final"]).all() and (result["best"] >= result["initial"]).all()
    assert set(result["end_reason"]) <= {"success", "max_steps", "out_of_view", "no_cloth_visible", "no_valid_pick"}
    assert (result["steps"] <= 2).all() and result["steps"].sum() == result["actions"]
    # every episode draws from its own stream: the same numbers in batches of 1 and from task 1 on
    alone = evaluation.evaluate(policy, str(towel), episodes=3, num_envs=1, max_steps=2)
    for key in ("final", "best", "steps"):
        np.testing.assert_array_equal(alone[key], result[key])
    other_policy = evaluation.RandomPolicy.of_preset("cpu", seed=1)
    shared = evaluation.evaluation_envs(other_policy, str(towel), episodes=3, num_envs=2, max_steps=2)
    other_seed = evaluation.evaluate(other_policy, str(towel), 3, 2, 2, envs=shared)
    assert not np.array_equal(other_seed["final"], result["final"])
    # environments that another policy played in give the numbers of fresh ones
    again = evaluation.evaluate(policy, str(towel), 3, 2, 2, envs=shared)
    for key in ("final", "best", "steps"):
        np.testing.assert_array_equal(again[key], result[key])
    assert not shared.closed  # the caller's to close
    with pytest.raises(ValueError, match="64-pixel observations, the policy takes 128"):
        evaluation.evaluate(evaluation.RandomPolicy.of_preset("paper"), str(towel), 3, 2, 2, envs=shared)
    shared.close()


def test_an_environment_without_valid_actions_ends_with_its_reason(towel):
    """Environment 1 loses every valid action after its first step: its episode ends there,
    terminated, with end reason no_valid_pick, while environment 0 plays on."""
    from policy.episodes import NO_VALID_PICK, play_episodes
    from taichi_cloth.env import ClothUnfoldVectorEnv
    policy = evaluation.RandomPolicy.of_preset("cpu", seed=0)

    class LosesPicks(type(policy.maps)):
        calls = 0

        def views(self, images, mask):
            views = super().views(images, mask)
            self.calls += 1
            if self.calls > 1:
                views.valid[1] = False
            return views

    maps = LosesPicks(policy.maps.config, policy.resolution)
    envs = ClothUnfoldVectorEnv(2, category=None, tasks=towel, resolution=policy.resolution, max_steps=3,
                                autoreset_mode="Disabled")

    def choose(views, acting):
        index = torch.zeros(2, dtype=torch.long)
        index[torch.as_tensor(acting)] = policy.act(views.select(acting), np.flatnonzero(acting))
        return index, {}

    records, _, initial = play_episodes(envs, maps, choose, [0, 1])
    assert [bool(r["acting"][1]) for r in records] == [True, False, False]
    assert records[0]["terminated"][1] and records[0]["end_reason"][1] == NO_VALID_PICK
    assert all(r["acting"][0] for r in records) and records[-1]["truncated"][0]
    np.testing.assert_allclose(initial, load_tasks(towel).initial_coverage[:2], rtol=1e-6)
    # in the evaluation: its end reason, and its pictures end where its episode ended
    policy.maps = LosesPicks(policy.maps.config, policy.resolution)
    pictures = {1: []}
    result = evaluation.evaluate(policy, str(towel), episodes=2, num_envs=2, max_steps=3, pictures=pictures)
    assert result["end_reason"] == ["max_steps", NO_VALID_PICK] and list(result["steps"]) == [3, 1]
    assert len(pictures[1]) == 2 and pictures[1][-1]["coverage"] == result["final"][1]
    single = ClothUnfoldEnv(category=None, tasks=towel, resolution=policy.resolution,
                            render_resolution=evaluation.RENDER_SIZE)
    single.reset(options={"task_index": 1})
    single.step(pictures[1][0]["world"])  # the end picture is the state after that step, not later
    np.testing.assert_array_equal(pictures[1][-1]["frame"], single.frames(np.full((1, 4), np.nan))[0])


def test_evaluation_equals_a_hand_written_single_env_loop(towel):
    """The shared episode loop over the vector env gives exactly what one env stepped by hand gives."""
    policy = evaluation.load_policy("clothppo")
    result = evaluation.evaluate(policy, str(towel), episodes=2, num_envs=2, max_steps=3)
    env = ClothUnfoldEnv(category=None, tasks=towel, resolution=policy.resolution, max_steps=3)
    reasons = []
    for task in range(2):
        obs, info = env.reset(options={"task_index": task})
        coverage, done = [info["coverage"]], False
        while not done:
            views = policy.maps.views(*observation_tensors(obs))
            if not views.flat_valid.any():
                info = {**info, "end_reason": NO_VALID_PICK}
                break
            world = policy.maps.decode(policy.act(views), views)[0]
            obs, _, terminated, truncated, info = env.step(world)
            coverage.append(info["coverage"])
            done = terminated or truncated
        reasons.append(info["end_reason"])
        assert result["final"][task] == coverage[-1] and result["best"][task] == max(coverage)
        assert result["steps"][task] == len(coverage) - 1
    assert result["end_reason"] == reasons


def test_pictures_of_episodes(towel, tmp_path):
    policy = evaluation.load_policy("pretrained")
    pictures = {1: []}
    result = evaluation.evaluate(policy, str(towel), episodes=2, num_envs=2, max_steps=2, pictures=pictures)
    plain = evaluation.evaluate(policy, str(towel), episodes=2, num_envs=2, max_steps=2)
    for key in ("final", "best", "steps"):
        np.testing.assert_array_equal(plain[key], result[key])  # drawing changes nothing
    steps = pictures[1]
    assert len(steps) == result["steps"][1] + 1  # each step's state, then the final one
    assert steps[-1]["coverage"] == result["final"][1] and steps[0]["coverage"] == result["initial"][1]
    # the frame before a step shows that step's pick as a dot at its pixel
    camera = Camera(evaluation.RENDER_SIZE, load_tasks(towel).meta.get("workspace", WORKSPACE))
    row, col = camera.world_to_pixel(steps[0]["world"][0], steps[0]["world"][1])
    np.testing.assert_array_equal(steps[0]["frame"][int(round(float(row))), int(round(float(col)))], (40, 220, 255))
    written = evaluation.save_pictures({"pretrained": pictures}, "towel", tmp_path, {"pretrained": policy}, mp4=True)
    names = sorted(p.name for p in written)
    assert names == ["towel-task1-pretrained-probabilities.png", "towel-task1-pretrained.mp4", "towel-task1.png"]
    strip = cv2.imread(str(tmp_path / "towel-task1.png"))
    assert strip.shape == (24 + FRAME_SIZE, FRAME_SIZE * len(steps), 3)
    video = cv2.VideoCapture(str(tmp_path / "towel-task1-pretrained.mp4"))
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames == len(steps) + 1


def test_probabilities_are_distributions(towel):
    env = ClothUnfoldEnv(category=None, tasks=towel, resolution=64)
    obs, _ = env.reset(options={"task_index": 0})
    for policy in (evaluation.RandomPolicy.of_preset(), evaluation.load_policy("clothppo")):
        views = policy.maps.views(*observation_tensors(obs))
        probs = policy.probabilities(views)
        assert probs.shape == views.valid.shape
        assert float(probs.sum()) == pytest.approx(1.0, abs=1e-5) and float(probs[~views.valid].sum()) == 0
    greedy = evaluation.load_policy("clothppo")
    views = greedy.maps.views(*observation_tensors(obs))
    assert int(greedy.act(views)) == int(greedy.probabilities(views).flatten().argmax())  # greedy = most probable


def test_command_line_writes_json_and_markdown(towel, tmp_path):
    out = evaluation.main(["--policy", "random,pretrained", "--tasks", str(towel), "--episodes", "2",
                           "--max-steps", "1", "--num-envs", "2", "--json", str(tmp_path / "r.json"),
                           "--markdown", str(tmp_path / "r.md")])
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["results"]["random"]["towel"]["episodes"] == 2 and saved["policies"] == ["random", "pretrained"]
    assert saved["results"] == json.loads(json.dumps(out["results"]))
    assert len(saved["results"]["pretrained"]["towel"]["per_episode"]["final"]) == 2
    table = (tmp_path / "r.md").read_text()
    assert "| policy | towel |" in table and "Cloth Funnels-P (stage 1, greedy)" in table
    # the table plays the primitive the first checkpoint was trained with (the shipped: the slant)
    assert saved["pick_place"] == asdict(PickPlaceConfig())


def test_the_table_plays_the_first_checkpoints_primitive(towel, tmp_path, capsys):
    def run(*flags):
        out = evaluation.main([*flags, "--tasks", str(towel), "--episodes", "2", "--max-steps", "2"])
        notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
        return out, notes

    old = edited_checkpoint(tmp_path, "old.pt", pick_place=asdict(PickPlaceConfig(lay_distance=0.0)))
    slant, notes = run("--policy", f"clothppo,{old}")
    assert slant["pick_place"] == asdict(PickPlaceConfig())
    assert notes == [f"note: {old} was trained with other pick-and-place settings than this table's "
                     "(lay_distance 0.0 -> 0.2)"]
    straight, notes = run("--policy", f"clothppo,{old}", "--lay-distance", "0")
    assert straight["pick_place"] == asdict(PickPlaceConfig(lay_distance=0.0))
    assert notes == ["note: clothppo was trained with other pick-and-place settings than this table's "
                     "(lay_distance 0.2 -> 0.0)"]
    assert straight["results"]["clothppo"] != slant["results"]["clothppo"]  # the envs did run them
    first, notes = run("--policy", f"{old},clothppo")
    assert first["pick_place"]["lay_distance"] == 0.0 and len(notes) == 1  # the first checkpoint's
    alone, notes = run("--policy", "random")
    assert alone["pick_place"] == asdict(PickPlaceConfig()) and notes == []  # no checkpoint: the code's
    with pytest.raises(SystemExit, match="lay_distance"):
        run("--policy", "clothppo", "--lay-distance", "-1")
    unrecorded = edited_checkpoint(tmp_path, "unrecorded.pt", pick_place=None, version=1)  # from before the record
    assert run("--policy", unrecorded)[0]["pick_place"]["lay_distance"] == 0.0


def test_defaults_are_the_shipped_clothppo_on_the_five_test_sets():
    args = evaluation.parse_args([])
    assert args.policies == ["clothppo"] and args.episodes == 50 and args.max_steps == 10
    files = evaluation.task_files(args.tasks, args.categories, args.episodes)
    assert files == {c: default_task_file(c) for c in evaluation.CATEGORY_ORDER}


def edited_checkpoint(tmp_path, name, **changes):
    ckpt = load_checkpoint(evaluation.CHECKPOINTS / "clothppo.pt")
    for key, value in changes.items():
        if isinstance(value, dict):
            ckpt[key] = {**ckpt.get(key, {}), **value}
        elif value is None:
            del ckpt[key]
        else:
            ckpt[key] = value
    path = tmp_path / name
    torch.save(ckpt, path)
    return str(path)


def test_bad_arguments(towel, tmp_path):
    def fails(argv, match):
        with pytest.raises(SystemExit, match=match):
            evaluation.main(argv)

    fails(["--categories", "hat"], "unknown categories")
    fails(["--policy", "no-such-checkpoint.pt"], "unknown policy")
    fails(["--policy", "random,random"], "lists a policy twice")
    fails(["--policy", ","], "at least one policy")
    fails(["--mp4"], "pass --visualise too")
    fails(["--device", "gpu0"], "not a torch device")
    fails(["--tasks", str(towel), "--episodes", "5"], "holds 4 tasks, fewer than --episodes 5.*--n 5")
    fails(["--visualise", "60"], "among the 50 evaluated")
    fails(["--visualise", "a"], "task indices")
    fails(["--tasks", str(tmp_path / "nowhere")], "no such task file or folder")
    # a task file for another garment
    fails(["--tasks", str(towel), "--categories", "shirt"], "holds towel tasks, but category .shirt. was asked for")
    fails(["--categories", "towel"], "no towel test tasks.*taichi_cloth.tasks --category towel")
    shutil.copy(default_task_file("pants"), tmp_path / "shirt-test.npz")
    fails(["--tasks", str(tmp_path), "--categories", "shirt", "--policy", "random"], "pants")
    fails(["--tasks", str(tmp_path), "--categories", "dress"], "no dress test tasks")
    # checkpoints of another action space (preset), resume files, damaged weights, missing files
    paper = edited_checkpoint(tmp_path, "paper.pt", preset="paper", config={"resolution": 128}, maps={
        "rotations": 16, "scales": [1.0, 1.5, 2.0, 2.5, 3.0], "place_pixels": 10.0, "margin": 16})
    with pytest.raises(SystemExit, match="preset 'paper'.*16 rotations.*another action space.*--preset paper"):
        evaluation.load_policies(["clothppo", paper])
    odd = edited_checkpoint(tmp_path, "odd.pt", maps={"rotations": 12})
    with pytest.raises(SystemExit, match="12 rotations.*checkpoints of the same action space"):
        evaluation.load_policies(["clothppo", odd])
    with pytest.raises(SystemExit, match="another action space than the 'paper' preset"):
        evaluation.load_policies(["clothppo"], preset="paper")
    random = evaluation.load_policies([paper, "random"])[1]  # random follows the first checkpoint
    assert random.maps.config.rotations == 16 and random.resolution == 128
    with pytest.raises(SystemExit, match="unknown preset"):
        evaluation.load_policies(["random"], preset="huge")
    with pytest.raises(SystemExit, match="resume file"):
        evaluation.load_policy(edited_checkpoint(tmp_path, "resume.pt", unet=None))
    with pytest.raises(SystemExit, match="do not fit the architecture"):
        evaluation.load_policy(edited_checkpoint(tmp_path, "wide.pt", unet={"width": 16}))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="cannot be read safely"):
        evaluation.load_policy(str(tmp_path / "junk.pt"))


def test_missing_shipped_checkpoint_and_short_names(tmp_path, monkeypatch):
    monkeypatch.setattr(evaluation, "CHECKPOINTS", tmp_path)
    with pytest.raises(SystemExit, match="shipped checkpoint .*clothppo.pt is missing"):
        evaluation.load_policy("clothppo")
    with pytest.raises(SystemExit, match="no FlingBot checkpoint is shipped yet: train one with python train.py "
                                         "pretrain --primitives fling --label coverage --name flingbot-cpu and pass "
                                         "--policy runs/flingbot-cpu/checkpoint.pt"):
        evaluation.load_policy("flingbot")
    assert evaluation.short_names(["clothppo", "runs/a/checkpoint.pt", "runs/b/checkpoint.pt", "x/best.pt"]) == {
        "clothppo": "clothppo", "runs/a/checkpoint.pt": "a-checkpoint", "runs/b/checkpoint.pt": "b-checkpoint",
        "x/best.pt": "best"}


def test_one_episode_has_no_interval():
    result = {"initial": np.array([0.2]), "final": np.array([0.5]), "best": np.array([0.6]), "improved": 1,
              "actions": 2}
    row = evaluation.summarise(result)
    assert row["final_coverage_ci95"] is None and "null" in json.dumps(row)
    assert "50.0 / 30.0 / 50.0" in evaluation.markdown({"random": {"shirt": row}}, 1)
    assert "best 60.0, final ±n/a" in evaluation.markdown({"random": {"shirt": row}}, 1)


@pytest.mark.parametrize("name", ["pretrained", "ppo-scratch", "clothppo"])
def test_shipped_checkpoints_load_safely_with_the_cpu_preset(name):
    policy = evaluation.load_policy(name)
    assert policy.resolution == PRESETS["cpu"]["resolution"] and policy.preset == "cpu"
    random = evaluation.RandomPolicy.of_preset("cpu")
    assert evaluation.describe_space(policy) == evaluation.describe_space(random)
    assert evaluation.load_policies(["random", name], preset="cpu")[1].maps.config == policy.maps.config
    assert policy.maps.shape[:2] == (PRESETS["cpu"]["rotations"], 3)
    ckpt = load_checkpoint(evaluation.CHECKPOINTS / f"{name}.pt")
    assert ckpt["preset"] == "cpu" and (ckpt["critic"] is None) == (name == "pretrained")
    assert ckpt["pick_place"] == asdict(PickPlaceConfig())  # trained on the primitive the code plays by default
    assert (evaluation.CHECKPOINTS / f"{name}.pt").stat().st_size < 10e6
