"""train.py and the policy library: GAE, the PPO loss, reward scaling, stage 1 learning on a fixed
batch, both stages end to end (in-process through `train.main`, and once each as the command a user
types), exact resume, safe checkpoint loading and data-parallel ranks, on a coarse towel."""
import json
import subprocess
import sys
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pytest
import torch

import eval
import train
from policy.episodes import play_episodes
from policy.checkpoint import VERSION, check_architecture, header, load_checkpoint
from policy.maps import ActionMapConfig, ActionMaps
from policy.ppo import RunningStd, compute_gae, ppo_loss
from policy.presets import PRESETS
from policy.unet import UNet, UNetConfig
from taichi_cloth.primitive import FlingConfig, PickPlaceConfig

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--resolution", "32", "--rotations", "2", "--scales", "1,2", "--place-pixels", "3", "--margin", "2",
        "--width", "4", "--depth", "2", "--max-steps", "2", "--num-envs", "2", "--warmup-steps", "2",
        "--grad-every", "2", "--grad-steps", "2", "--batch-size", "4", "--replay-size", "64", "--epochs", "1",
        "--minibatch-size", "2", "--rounds-per-update", "1", "--checkpoint-every", "1", "--image-every", "1",
        "--threads", "1"]


def test_gae_matches_a_brute_force_sum():
    rng = np.random.default_rng(0)
    T, gamma, lam = 9, 0.9, 0.8
    rewards, values, next_values = (torch.tensor(rng.normal(size=T), dtype=torch.float32) for _ in range(3))
    terminated = torch.tensor([0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=torch.float32)
    episode_end = torch.tensor([0, 0, 1, 0, 0, 1, 0, 0, 1], dtype=torch.float32)  # step 5 truncated
    advantages, returns = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
    delta = rewards + gamma * next_values * (1 - terminated) - values
    for t in range(T):
        expected, weight = 0.0, 1.0
        for k in range(t, T):
            expected += weight * float(delta[k])
            if episode_end[k]:
                break
            weight *= gamma * lam
        assert float(advantages[t]) == pytest.approx(expected, rel=1e-5, abs=1e-6)
    torch.testing.assert_close(returns, advantages + values)


def test_ppo_loss_hand_computed():
    new = torch.log(torch.tensor([0.5, 0.2]))
    old = torch.log(torch.tensor([0.25, 0.4]))          # ratios 2.0 and 0.5
    adv = torch.tensor([1.0, -2.0])
    loss = ppo_loss(new, old, adv, torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0]),
                    torch.tensor([0.3, 0.1]), clip=0.2, vf_coef=0.5, ent_coef=0.01)
    # sample 1: max(-1 * 2.0, -1 * 1.2) = -1.2; sample 2: max(2 * 0.5, 2 * 0.8) = 1.6
    assert float(loss["policy"]) == pytest.approx((-1.2 + 1.6) / 2)
    assert float(loss["value"]) == pytest.approx(0.5 * (1 + 4) / 2)
    assert float(loss["entropy"]) == pytest.approx(0.2)
    assert float(loss["total"]) == pytest.approx(0.2 - 0.01 * 0.2 + 0.5 * 1.25)
    assert float(loss["clipfrac"]) == 1.0
    kl = ((2.0 - 1) - np.log(2.0) + (0.5 - 1) - np.log(0.5)) / 2
    assert float(loss["approx_kl"]) == pytest.approx(kl, rel=1e-5)


def test_running_std_is_the_variance_of_every_return_seen():
    """Reward scaling: after each step, var is NumPy's variance of all discounted returns so far
    (over the acting environments; an ended episode's return starts again at 0)."""
    rng = np.random.default_rng(3)
    gamma, n_envs = 0.9, 3
    scaler = RunningStd(n_envs, gamma)
    returns, seen = np.zeros(n_envs), []
    for t in range(40):
        rewards = rng.normal(size=n_envs)
        acting = rng.random(n_envs) < 0.8
        ended = acting & (rng.random(n_envs) < 0.2)
        scaled = scaler.scale(rewards, acting, ended)
        returns = np.where(acting, gamma * returns + rewards, returns)
        seen += list(returns[acting])
        returns[ended] = 0.0
        # NumPy over every return seen, plus the prior: 1e-4 of an observation of mean 0 and variance 1
        x, prior = np.array(seen), 1e-4
        mean = x.sum() / (len(x) + prior)
        var = (((x - mean) ** 2).sum() + prior * (1.0 + mean ** 2)) / (len(x) + prior)
        assert scaler.mean == pytest.approx(mean, rel=1e-9) and scaler.var == pytest.approx(var, rel=1e-9)
        assert scaler.var == pytest.approx(np.var(x), rel=0.01)
        np.testing.assert_allclose(scaled, rewards / np.sqrt(scaler.var + 1e-8))
    restored = RunningStd(n_envs, gamma)
    restored.load(scaler.state())
    assert (restored.var, restored.count) == (scaler.var, scaler.count)
    np.testing.assert_array_equal(restored.returns, scaler.returns)


@pytest.mark.parametrize("primitives", [("place",), ("place", "fling")])
def test_pretraining_overfits_a_fixed_batch(primitives):
    """Stage 1's loss on fixed labels falls tenfold; with two primitives each label trains the head
    of its action's primitive, on that primitive's view, and the learned scores are read back
    through the full maps (action_scores) at the labelled actions."""
    from policy.agent import action_scores
    from policy.maps import make_maps
    torch.manual_seed(0)
    maps = make_maps(ActionMapConfig(rotations=4, scales=(1.0, 2.0), place_pixels=3, margin=2, fling_pixels=3), 32,
                     primitives=primitives)
    unet = UNet(UNetConfig(width=8, depth=2, heads=len(primitives)))
    images = torch.rand(8, 4, 32, 32)
    mask = torch.zeros(8, 32, 32, dtype=torch.bool)
    mask[:, 8:24, 8:24] = True
    index = torch.randint(maps.n_actions, (8,))
    label = torch.randn(8)
    optimizer = torch.optim.Adam(unet.parameters(), lr=3e-3)
    first = float(train.pretrain_loss(unet, maps, images, mask, index, label))
    for _ in range(150):
        loss = train.pretrain_loss(unet, maps, images, mask, index, label)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(loss) < first / 10
    with torch.no_grad():
        scores = action_scores(unet, maps.views(images, mask))[torch.arange(8), index]
    torch.testing.assert_close(scores, label, atol=0.3, rtol=0)  # smooth-L1 to a tenth of the start


def test_args_defaults_are_the_cpu_preset():
    """One source of defaults: Args' fields equal the cpu preset's values; None means "unset"."""
    defaults = {f.name: f.default for f in fields(train.Args)}
    for key, value in PRESETS["cpu"].items():
        if key != "total_steps":
            assert defaults[key] == value, key
    assert defaults["lay_distance"] == PickPlaceConfig().lay_distance
    assert all(defaults[k] is None for k in ("name", "total_steps", "threads", "learning_rate", "init"))
    cpu = train.parse_args(["pretrain"])
    assert (cpu.resolution, cpu.rotations, cpu.scales, cpu.learning_rate) == (64, 8, "1,2,3", 1e-3)
    assert cpu.total_steps == 3000 and cpu.name == "pretrain-cpu-s0" and cpu.threads is None
    paper = train.parse_args(["ppo", "--preset", "paper", "--width", "16"])
    assert (paper.resolution, paper.rotations, paper.width, paper.learning_rate) == (128, 16, 16, 1e-4)
    assert paper.total_steps == 10_000 and paper.name == "ppo-paper-s0" and paper.logit_scale == 1.0
    assert train.parse_args(["ppo", "--init", "none"]).init is None  # the command line's "from scratch"
    assert train.parse_args(["pretrain", "--lay-distance", "0"]).lay_distance == 0.0
    assert train.parse_args(["ppo", "--no-reward-scaling"]).reward_scaling is False
    flingbot = train.parse_args(["pretrain", "--primitives", "fling", "--label", "coverage", "--reward", "over"])
    assert (flingbot.primitives, flingbot.label, flingbot.reward, flingbot.fling_pixels) == ("fling", "coverage", "over", 8.0)
    with pytest.raises(SystemExit):
        train.parse_args(["pretrain", "--preset", "laptop"])
    for flag, word in (("--reward", "bonus"), ("--label", "depth")):
        with pytest.raises(SystemExit, match=f"{flag} must be one of .*, got '{word}'"):
            train.parse_args(["pretrain", flag, word])
    for word in ("wave", "place,place", ""):
        with pytest.raises(SystemExit, match="--primitives: primitives must be distinct names from"):
            train.parse_args(["pretrain", "--primitives", word])
    with pytest.raises(SystemExit, match="the action maps' flags: need fling_pixels > 0, got 0"):
        train.parse_args(["pretrain", "--primitives", "fling", "--fling-pixels", "0"])


# ---------------------------------------------------------------------------------- end to end

def train_in_process(*args, runs, tasks) -> dict:
    """train.main with the tiny settings, in this process (torch's thread count restored after)."""
    threads = torch.get_num_threads()
    try:
        return train.main([*args, *TINY, "--tasks", str(tasks), "--runs-dir", str(runs)])
    finally:
        torch.set_num_threads(threads)


def train_process(*args, runs, tasks, torchrun=False, timeout=300) -> subprocess.CompletedProcess:
    """The command a user types: python train.py ... (or torchrun with two ranks)."""
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"] if torchrun else [sys.executable]
    cmd = launcher + [str(ROOT / "train.py"), *args, *TINY, "--tasks", str(tasks), "--runs-dir", str(runs)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def scalar_tags(run_dir: Path) -> set:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(run_dir))
    events.Reload()
    return set(events.Tags()["scalars"]) | set(events.Tags()["images"])


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory, towel_task_file):
    """A tiny stage 1 run, in-process: (runs folder, its summary)."""
    runs = tmp_path_factory.mktemp("runs")
    return runs, train_in_process("pretrain", "--name", "pre", "--total-steps", "8", runs=runs, tasks=towel_task_file)


@pytest.mark.slow
def test_both_stages_run_as_commands(tmp_path, towel_task_file):
    """python train.py pretrain, then python train.py ppo --init: the checkpoints, the TensorBoard keys."""
    out = json.loads(train_process("pretrain", "--name", "pre", "--total-steps", "8", runs=tmp_path,
                                   tasks=towel_task_file).stdout.strip().splitlines()[-1])
    assert out["steps"] >= 8 and out["rounds"] >= 2
    ckpt = load_checkpoint(tmp_path / "pre" / "checkpoint.pt")
    assert ckpt["stage"] == "pretrain" and ckpt["config"]["width"] == 4 and ckpt["step"] == out["steps"]
    assert ckpt["version"] == VERSION and ckpt["pick_place"] == asdict(PickPlaceConfig())
    assert {"charts/coverage_final", "charts/coverage_delta", "charts/coverage_best", "charts/percent_positive", "charts/SPS",
            "charts/episodic_return", "losses/value_loss", "observation/action"} <= scalar_tags(tmp_path / "pre")
    train_process("ppo", "--name", "ft", "--init", str(tmp_path / "pre" / "checkpoint.pt"), "--total-steps", "8",
                  runs=tmp_path, tasks=towel_task_file)
    ft = load_checkpoint(tmp_path / "ft" / "checkpoint.pt")
    assert ft["critic"] is not None and ft["stage"] == "ppo"
    assert not torch.equal(ft["actor"]["head.weight"], ckpt["actor"]["head.weight"])  # it learned
    assert {"losses/policy_loss", "losses/approx_kl", "losses/clipfrac", "losses/explained_variance",
            "losses/entropy", "observation/action_probability"} <= scalar_tags(tmp_path / "ft")


def test_stage_2_starts_from_stage_1_or_from_scratch(pretrained, towel_task_file, capsys):
    runs, out = pretrained
    pre = runs / "pre" / "checkpoint.pt"
    ckpt = load_checkpoint(pre)
    assert ckpt["stage"] == "pretrain" and ckpt["step"] == out["steps"] >= 8 and ckpt["critic"] is None
    ft = train_in_process("ppo", "--name", "ft", "--init", str(pre), "--total-steps", "4", runs=runs,
                          tasks=towel_task_file)
    tuned = load_checkpoint(ft["checkpoint"])
    assert tuned["config"]["init"] == str(pre) and tuned["critic"] is not None
    assert not torch.equal(tuned["actor"]["head.weight"], ckpt["actor"]["head.weight"])  # it learned
    # fine-tuning a checkpoint on another primitive than it was trained with is allowed, with a note
    capsys.readouterr()
    train_in_process("ppo", "--name", "ft-straight", "--init", str(pre), "--lay-distance", "0",
                     "--total-steps", "2", runs=runs, tasks=towel_task_file)
    assert "other settings (pick-and-place: lay_distance 0.2 -> 0.0)" in capsys.readouterr().err
    scratch = load_checkpoint(train_in_process("ppo", "--name", "scratch", "--total-steps", "2", runs=runs,
                                               tasks=towel_task_file)["checkpoint"])
    assert scratch["config"]["init"] is None


def test_bad_runs_are_refused_and_overwrite_nothing(pretrained, towel_task_file):
    runs, _ = pretrained
    pre = runs / "pre" / "checkpoint.pt"
    before = pre.read_bytes()
    with pytest.raises(SystemExit, match="already holds a checkpoint"):
        train_in_process("pretrain", "--name", "pre", runs=runs, tasks=towel_task_file)
    assert pre.read_bytes() == before  # never overwritten
    with pytest.raises(SystemExit, match="nothing to resume"):
        train_in_process("pretrain", "--name", "never-ran", "--resume", runs=runs, tasks=towel_task_file)
    # a checkpoint of another architecture is refused with the fix in the message
    with pytest.raises(ValueError, match=r"does not fit this run \(width: checkpoint 4, run 8\); use --preset cpu"):
        train.main(["ppo", "--init", str(pre), *TINY[:-2], "--width", "8", "--tasks", str(towel_task_file),
                    "--runs-dir", str(runs), "--name", "bad"])
    with pytest.raises(FileNotFoundError, match="python train.py pretrain"):
        train_in_process("ppo", "--init", str(runs / "missing.pt"), "--name", "bad2", runs=runs, tasks=towel_task_file)


def test_resume_matches_an_uninterrupted_run(tmp_path, towel_task_file):
    kwargs = {"runs": tmp_path, "tasks": towel_task_file}
    train_in_process("pretrain", "--name", "whole", "--total-steps", "8", **kwargs)
    train_in_process("pretrain", "--name", "split", "--total-steps", "4", **kwargs)
    train_in_process("pretrain", "--name", "split", "--total-steps", "8", "--resume", **kwargs)
    whole = load_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    split = load_checkpoint(tmp_path / "split" / "checkpoint.pt")
    assert whole["step"] == split["step"] and whole["rounds"] == split["rounds"]
    for key, value in whole["actor"].items():
        assert torch.equal(value, split["actor"][key]), key
    # a resume file played with another primitive (say, from older code) is refused, and left as it was
    resume = tmp_path / "split" / "resume-rank0.pt"
    state = torch.load(resume, weights_only=True)
    state["pick_place"]["lay_distance"] = 0.0
    torch.save(state, resume)
    before = resume.read_bytes()
    again = ("pretrain", "--name", "split", "--total-steps", "12", "--resume")
    with pytest.raises(ValueError, match="lay_distance 0.0 -> 0.2"):
        train_in_process(*again, **kwargs)
    assert resume.read_bytes() == before
    with pytest.raises(ValueError, match="reward threshold -> immediate"):  # nor with another reward
        train_in_process(*again, "--reward", "immediate", **kwargs)
    assert resume.read_bytes() == before
    del state["pick_place"]
    torch.save({**state, "version": 1}, resume)  # a version 1 file without the record: lowered straight down
    with pytest.raises(ValueError, match="lay_distance 0.0 -> 0.2"):
        train_in_process(*again, **kwargs)
    torch.save(state, resume)  # version 2 always records it: a file without is damaged
    with pytest.raises(ValueError, match=r"lacks \['pick_place'\]"):
        train_in_process(*again, **kwargs)


def test_checkpoints_never_run_code(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("this would run on load",))
    path = tmp_path / "evil.pt"
    torch.save({**header(), "x": Payload()}, path)
    with pytest.raises(ValueError, match="cannot be read safely"):
        load_checkpoint(path)
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="cannot be read safely"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="python train.py pretrain"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({**header(), "version": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="version 99, this code reads versions"):
        load_checkpoint(tmp_path / "future.pt")
    args = asdict(train.parse_args(["ppo", "--preset", "cpu"]))
    other = {"config": asdict(train.parse_args(["pretrain", "--preset", "paper"])), "preset": "paper"}
    with pytest.raises(ValueError, match="--preset paper"):
        check_architecture(other, args, "x.pt")


def test_flingbot_trains_on_flings_and_plays_them(tmp_path, towel_task_file, monkeypatch):
    """Stage 1 with --primitives fling --label coverage (FlingBot): the environments fling, the
    checkpoint records the primitive, its settings and the reward, eval.py plays it with flings,
    and a pick-and-place run refuses it as its start."""
    made = []
    real = train.ClothUnfoldVectorEnv
    monkeypatch.setattr(train, "ClothUnfoldVectorEnv", lambda *a, **k: made.append(k) or real(*a, **k))
    out = train_in_process("pretrain", "--name", "flingbot", "--primitives", "fling", "--label", "coverage",
                           "--reward", "immediate", "--fling-pixels", "4", "--total-steps", "4",
                           runs=tmp_path, tasks=towel_task_file)
    assert (made[0]["primitives"], made[0]["reward"]) == (("fling",), "immediate")
    ckpt = load_checkpoint(out["checkpoint"])
    assert (ckpt["config"]["primitives"], ckpt["config"]["reward"], ckpt["maps"]["fling_pixels"]) == ("fling", "immediate", 4.0)
    assert ckpt["fling"] == asdict(FlingConfig())
    assert "observation/action" in scalar_tags(tmp_path / "flingbot")
    policy = eval.CheckpointPolicy(out["checkpoint"])
    assert policy.maps.primitives == ("fling",) and eval.table_fling({"r": eval.RandomPolicy.of_preset(),
                                                                       "f": policy}) == FlingConfig()
    pictures = {0: []}
    result = eval.evaluate(policy, towel_task_file, 2, 2, max_steps=1, pictures=pictures)
    assert result["actions"] == 2 and len(pictures[0]) == 2
    left, right = pictures[0][0]["world"][:2], pictures[0][0]["world"][2:]  # the grasps, either side of the centre
    view = policy.maps.views(pictures[0][0]["images"], pictures[0][0]["mask"])
    r, s, row, col = policy.maps.unravel(torch.tensor([pictures[0][0]["index"]]))
    theta = view.theta[0, r, s]
    centre = policy.maps.camera.pixel_to_world(*(v.numpy() for v in policy.maps.view_to_image(theta, row, col)))
    np.testing.assert_allclose((left + right) / 2, np.ravel(centre), atol=1e-9)
    random, flingbot = eval.load_policies(["random", out["checkpoint"]])  # random picks and places
    assert (random.maps.primitives, flingbot.maps.primitives) == (("place",), ("fling",))
    place_envs = eval.evaluation_envs(random, towel_task_file, 2, 2, max_steps=1)
    with pytest.raises(ValueError, match="the environments run \\('place',\\), the policy acts with \\('fling',\\)"):
        eval.evaluate(policy, towel_task_file, 2, 2, max_steps=1, envs=place_envs)
    with pytest.raises(ValueError, match=r"primitives: checkpoint 'fling', run 'place'\); use --primitives fling"):
        train_in_process("ppo", "--init", out["checkpoint"], "--name", "bad", runs=tmp_path, tasks=towel_task_file)


def test_cloth_funnels_chooses_between_fling_and_place(tmp_path, towel_task_file):
    """Stage 1 with --primitives place,fling (Cloth Funnels): one UNet with a head per primitive,
    each scoring its own maps; the greedy policy takes the best action of either, the environments
    run the primitive it names, and eval.py draws a probability figure per primitive."""
    out = train_in_process("pretrain", "--name", "funnels", "--primitives", "place,fling", "--fling-pixels", "4",
                           "--total-steps", "4", runs=tmp_path, tasks=towel_task_file)
    ckpt = load_checkpoint(out["checkpoint"])
    assert ckpt["unet"]["heads"] == 2 and ckpt["actor"]["head.weight"].shape[0] == 2
    assert "charts/fling_share" in scalar_tags(tmp_path / "funnels")
    tuned = train_in_process("ppo", "--init", out["checkpoint"], "--primitives", "place,fling", "--fling-pixels", "4",
                             "--name", "funnels-ppo", "--total-steps", "2", runs=tmp_path, tasks=towel_task_file)
    tuned = load_checkpoint(tuned["checkpoint"])  # stage 2 on both primitives: actor and critic with two heads
    assert tuned["critic"]["unet.head.weight"].shape[0] == 2
    assert not torch.equal(tuned["actor"]["head.weight"], ckpt["actor"]["head.weight"])
    policy = eval.CheckpointPolicy(out["checkpoint"])
    assert policy.maps.primitives == ("place", "fling") and policy.maps.n_actions == 2 * 2 * 2 * 32 * 32
    # one table with random: each plays in environments of its own primitives
    table = eval.main(["--policy", f"random,{out['checkpoint']}", "--tasks", str(towel_task_file), "--episodes", "2",
                       "--max-steps", "2", "--visualise", "0", "--out", str(tmp_path / "pictures")])
    assert table["results"][out["checkpoint"]]["towel"]["episodes"] == 2 and len(table["results"]) == 2
    assert table["fling"] == asdict(FlingConfig())
    written = sorted(p.name for p in (tmp_path / "pictures").iterdir())
    assert [n for n in written if "probabilities" in n] == [
        "towel-task0-checkpoint-probabilities-fling.png", "towel-task0-checkpoint-probabilities-place.png",
        "towel-task0-random-probabilities.png"]
    envs = eval.evaluation_envs(policy, towel_task_file, 2, 2, max_steps=2)
    chosen = []
    records, _, _ = play_episodes(envs, policy.maps, lambda views, acting: (policy.act(views), {}), [0, 1],
                                  before_step=lambda world, acting, kinds: chosen.append(kinds[acting]))
    for r, kinds in zip(records, chosen):  # every environment ran the primitive its index names
        names = np.array(policy.maps.primitives)
        assert list(r["primitive"][r["acting"]]) == list(names[kinds])
        assert list(names[policy.maps.split(r["index"][r["acting"]])[0].numpy()]) == list(names[kinds])
    envs.close()


@pytest.mark.slow
def test_two_ranks_train_data_parallel(tmp_path, towel_task_file):
    done = train_process("pretrain", "--name", "ddp", "--total-steps", "4", runs=tmp_path, tasks=towel_task_file,
                         torchrun=True)
    assert json.loads(done.stdout.strip().splitlines()[-1])["steps"] >= 8  # both ranks' steps
    assert (tmp_path / "ddp" / "resume-rank0.pt").exists() and (tmp_path / "ddp" / "resume-rank1.pt").exists()
    r0 = load_checkpoint(tmp_path / "ddp" / "resume-rank0.pt")
    r1 = load_checkpoint(tmp_path / "ddp" / "resume-rank1.pt")
    assert r0["grad_updates"] == r1["grad_updates"] > 0
    for key, value in r0["actor"].items():  # averaged gradients keep the ranks' weights identical
        torch.testing.assert_close(value, r1["actor"][key])


def test_experiment_curves_are_the_mean_over_seeds(tmp_path):
    """policy.experiments averages the seeds' TensorBoard curves at the first seed's steps; a run
    that logged steps again after a resume is read as its last branch."""
    from torch.utils.tensorboard import SummaryWriter
    from policy.experiments import mean_curves
    from policy.figures import read_scalars
    runs = []
    for seed, (steps, values) in enumerate((([4, 8, 12], [0.1, 0.3, 0.5]), ([5, 10, 15], [0.2, 0.4, 0.6]))):
        writer = SummaryWriter(str(tmp_path / f"s{seed}"))
        for x, y in zip(steps, values):
            writer.add_scalar("charts/coverage_best", y, x)
        writer.close()
        runs.append(tmp_path / f"s{seed}")
    curves = mean_curves(runs, "charts/coverage_best")
    assert curves["steps"] == [4, 8, 12] and len(curves["per_seed"]) == 2
    # the second seed at steps 4, 8, 12: 0.2 (held before its first point), 0.32, 0.48
    np.testing.assert_allclose(curves["mean"], [(0.1 + 0.2) / 2, (0.3 + 0.32) / 2, (0.5 + 0.48) / 2], rtol=1e-6)
    np.testing.assert_allclose(curves["min"], [0.1, 0.3, 0.48], rtol=1e-6)
    np.testing.assert_allclose(curves["max"], [0.2, 0.32, 0.5], rtol=1e-6)
    assert mean_curves(runs, "losses/entropy") is None
    # a run resumed from step 20 (without purge_step) logged 30 and 40 again: the new points count
    for steps, values in (([10, 20, 30, 40], [1.0, 2.0, 3.0, 4.0]), ([30, 40, 50], [30.0, 40.0, 50.0])):
        writer = SummaryWriter(str(tmp_path / "resumed"))
        for x, y in zip(steps, values):
            writer.add_scalar("charts/coverage_best", y, x)
        writer.close()
    steps, values = read_scalars(tmp_path / "resumed", ["charts/coverage_best"])["charts/coverage_best"]
    assert steps.tolist() == [10, 20, 30, 40, 50] and values.tolist() == [1.0, 2.0, 30.0, 40.0, 50.0]


def test_an_experiment_is_one_command_and_resumes(pretrained, towel_task_file, tmp_path, capsys):
    """python -m policy.experiments scaling: a stage 2 run per variant, then the figure and its
    JSON; the same command again keeps the finished runs and only redraws."""
    from policy import experiments
    runs, _ = pretrained
    argv = ["scaling", "--seeds", "0", "--total-steps", "2", "--init", str(runs / "pre" / "checkpoint.pt"),
            "--runs-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "scaling.png"), "--variants", "without",
            "--", *TINY, "--tasks", str(towel_task_file)]
    result = experiments.main(argv)
    ckpt = load_checkpoint(tmp_path / "runs" / "scaling" / "without-s0" / "checkpoint.pt")
    assert ckpt["step"] >= 2 and ckpt["config"]["reward_scaling"] is False
    assert ckpt["config"]["init"] == str(runs / "pre" / "checkpoint.pt")
    assert not (tmp_path / "runs" / "scaling" / "with-reward-scaling-s0").exists()  # not asked for
    assert set(result["curves"]) == {"without"} and result["curves"]["without"]["losses/value_loss"]["mean"]
    assert (tmp_path / "scaling.png").stat().st_size > 0
    assert json.loads((tmp_path / "scaling.json").read_text())["total_steps"] == 2
    capsys.readouterr()
    experiments.main(argv)
    assert capsys.readouterr().out.count("done, kept") == 1
    with pytest.raises(SystemExit, match="was trained with other settings"):  # not mixed into the figure
        experiments.main([*argv, "--ent-coef", "0.01"])
    with pytest.raises(SystemExit, match="scaling's variants are with reward scaling, without"):
        experiments.main([*argv[:-len(TINY) - 3], "--variants", "with"])
    with pytest.raises(SystemExit, match="no such stage 1 checkpoint"):
        experiments.main(["scratch", "--init", str(tmp_path / "missing.pt")])
    with pytest.raises(SystemExit, match="distinct seeds"):
        experiments.main(["scratch", "--seeds", "1,1"])
