"""train.py: GAE, the PPO loss, stage 1 learning on a fixed batch, both stages end to end (in
subprocesses, on a tiny towel), exact resume, safe checkpoint loading and data-parallel ranks."""
import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

import train
from taichi_cloth.primitive import PickPlaceConfig
from policy.maps import ActionMapConfig, ActionMaps
from policy.unet import UNet, UNetConfig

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
    advantages, returns = train.compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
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
    loss = train.ppo_loss(new, old, adv, torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0]),
                          torch.tensor([0.3, 0.1]), clip=0.2, vf_coef=0.5, ent_coef=0.01)
    # sample 1: max(-1 * 2.0, -1 * 1.2) = -1.2; sample 2: max(2 * 0.5, 2 * 0.8) = 1.6
    assert float(loss["policy"]) == pytest.approx((-1.2 + 1.6) / 2)
    assert float(loss["value"]) == pytest.approx(0.5 * (1 + 4) / 2)
    assert float(loss["entropy"]) == pytest.approx(0.2)
    assert float(loss["total"]) == pytest.approx(0.2 - 0.01 * 0.2 + 0.5 * 1.25)
    assert float(loss["clipfrac"]) == 1.0
    kl = ((2.0 - 1) - np.log(2.0) + (0.5 - 1) - np.log(0.5)) / 2
    assert float(loss["approx_kl"]) == pytest.approx(kl, rel=1e-5)


def test_pretraining_overfits_a_fixed_batch():
    torch.manual_seed(0)
    maps = ActionMaps(ActionMapConfig(rotations=4, scales=(1.0, 2.0), place_pixels=3, margin=2), 32)
    unet = UNet(UNetConfig(width=8, depth=2))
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


@pytest.fixture(scope="module")
def towel_tasks(tmp_path_factory):
    from taichi_cloth.garments import make_garment
    from taichi_cloth.tasks import generate_tasks
    path = tmp_path_factory.mktemp("tasks") / "towel.npz"
    generate_tasks(make_garment("towel", seed=0, spacing=0.05), n=4, seed=0, batch=2).save(path)
    return path


def train_process(*args, runs, tasks, torchrun=False, timeout=300) -> subprocess.CompletedProcess:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"] if torchrun else [sys.executable]
    cmd = launcher + [str(ROOT / "train.py"), *args, *TINY, "--tasks", str(tasks), "--runs-dir", str(runs)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def run_train(*args, **kwargs) -> dict:
    """Train with the tiny settings; the run's closing JSON line."""
    return json.loads(train_process(*args, **kwargs).stdout.strip().splitlines()[-1])


def scalar_tags(run_dir: Path) -> set:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(run_dir))
    events.Reload()
    return set(events.Tags()["scalars"]) | set(events.Tags()["images"])


def test_both_stages_run_end_to_end(tmp_path, towel_tasks):
    out = run_train("pretrain", "--name", "pre", "--total-steps", "8", runs=tmp_path, tasks=towel_tasks)
    assert out["steps"] >= 8 and out["rounds"] >= 2
    ckpt = train.load_checkpoint(tmp_path / "pre" / "checkpoint.pt")
    assert ckpt["stage"] == "pretrain" and ckpt["config"]["width"] == 4 and ckpt["step"] == out["steps"]
    assert ckpt["pick_place"] == asdict(PickPlaceConfig())  # the primitive it was trained with
    assert train.Args().lay_distance == PickPlaceConfig().lay_distance
    tags = scalar_tags(tmp_path / "pre")
    assert {"charts/coverage_final", "charts/coverage_delta", "charts/percent_positive", "charts/SPS",
            "charts/episodic_return", "losses/value_loss", "observation/action"} <= tags
    run_train("ppo", "--name", "ft", "--init", str(tmp_path / "pre" / "checkpoint.pt"), "--total-steps", "8",
              runs=tmp_path, tasks=towel_tasks)
    ft = train.load_checkpoint(tmp_path / "ft" / "checkpoint.pt")
    assert ft["critic"] is not None and ft["stage"] == "ppo"
    assert not torch.equal(ft["actor"]["head.weight"], ckpt["actor"]["head.weight"])  # it learned
    assert {"losses/policy_loss", "losses/approx_kl", "losses/clipfrac", "losses/explained_variance",
            "losses/entropy", "observation/action_probability"} <= scalar_tags(tmp_path / "ft")
    # fine-tuning a checkpoint on another primitive than it was trained with is allowed, with a note
    other = train_process("ppo", "--name", "ft-straight", "--init", str(tmp_path / "pre" / "checkpoint.pt"),
                          "--lay-distance", "0", "--total-steps", "2", runs=tmp_path, tasks=towel_tasks)
    assert "other pick-and-place settings (lay_distance 0.2 -> 0.0)" in other.stderr
    run_train("ppo", "--name", "scratch", "--init", "none", "--total-steps", "4", runs=tmp_path, tasks=towel_tasks)
    before = (tmp_path / "pre" / "checkpoint.pt").read_bytes()
    again = subprocess.run([sys.executable, str(ROOT / "train.py"), "pretrain", "--name", "pre", *TINY,
                            "--tasks", str(towel_tasks), "--runs-dir", str(tmp_path)],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode != 0 and "already holds a checkpoint" in again.stderr
    assert (tmp_path / "pre" / "checkpoint.pt").read_bytes() == before  # never overwritten
    # a checkpoint of another architecture is refused with the fix in the message
    with pytest.raises(subprocess.CalledProcessError):
        subprocess.run([sys.executable, str(ROOT / "train.py"), "ppo", "--init", str(tmp_path / "pre" / "checkpoint.pt"),
                        *TINY[:-2], "--width", "8", "--tasks", str(towel_tasks), "--runs-dir", str(tmp_path),
                        "--name", "bad"], check=True, capture_output=True, cwd=ROOT, timeout=300)


def test_resume_matches_an_uninterrupted_run(tmp_path, towel_tasks):
    run_train("pretrain", "--name", "whole", "--total-steps", "8", runs=tmp_path, tasks=towel_tasks)
    run_train("pretrain", "--name", "split", "--total-steps", "4", runs=tmp_path, tasks=towel_tasks)
    run_train("pretrain", "--name", "split", "--total-steps", "8", "--resume", runs=tmp_path, tasks=towel_tasks)
    whole = train.load_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    split = train.load_checkpoint(tmp_path / "split" / "checkpoint.pt")
    assert whole["step"] == split["step"] and whole["rounds"] == split["rounds"]
    for key, value in whole["actor"].items():
        assert torch.equal(value, split["actor"][key]), key
    # a resume file played with another primitive (say, from older code) is refused, and left as it was
    resume = tmp_path / "split" / "resume-rank0.pt"
    state = torch.load(resume, weights_only=True)
    state["pick_place"]["lay_distance"] = 0.0
    torch.save(state, resume)
    before = resume.read_bytes()
    again = subprocess.run([sys.executable, str(ROOT / "train.py"), "pretrain", "--name", "split", "--total-steps",
                            "12", "--resume", *TINY, "--tasks", str(towel_tasks), "--runs-dir", str(tmp_path)],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode != 0 and "lay_distance 0.0 -> 0.2" in again.stderr
    assert resume.read_bytes() == before
    del state["pick_place"]  # a file from before the record was played lowering straight down
    torch.save(state, resume)
    again = subprocess.run(again.args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode != 0 and "lay_distance 0.0 -> 0.2" in again.stderr


def test_checkpoints_never_run_code(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("this would run on load",))
    path = tmp_path / "evil.pt"
    torch.save({"format": train.CHECKPOINT_FORMAT, "version": train.CHECKPOINT_VERSION, "x": Payload()}, path)
    with pytest.raises(ValueError, match="cannot be read safely"):
        train.load_checkpoint(path)
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="cannot be read safely"):
        train.load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="python train.py pretrain"):
        train.load_checkpoint(tmp_path / "missing.pt")
    args = train.parse_args(["ppo", "--preset", "cpu"])
    other = {"config": {**vars(train.parse_args(["pretrain", "--preset", "paper"]))}, "preset": "paper"}
    with pytest.raises(ValueError, match="--preset paper"):
        train.check_architecture(other, args, "x.pt")


def test_presets_and_arguments():
    cpu = train.parse_args(["pretrain"])
    assert (cpu.resolution, cpu.rotations, cpu.scales, cpu.learning_rate) == (64, 8, "1,2,3", 1e-3)
    paper = train.parse_args(["ppo", "--preset", "paper", "--width", "16"])
    assert (paper.resolution, paper.rotations, paper.width, paper.learning_rate) == (128, 16, 16, 1e-4)
    assert paper.total_steps == 10_000 and paper.name == "ppo-paper-s0"
    with pytest.raises(SystemExit):
        train.parse_args(["pretrain", "--preset", "laptop"])
    assert train.parse_args(["pretrain", "--lay-distance", "0"]).lay_distance == 0.0


def test_two_ranks_train_data_parallel(tmp_path, towel_tasks):
    out = run_train("pretrain", "--name", "ddp", "--total-steps", "4", runs=tmp_path, tasks=towel_tasks, torchrun=True)
    assert out["steps"] >= 8  # both ranks' steps
    assert (tmp_path / "ddp" / "resume-rank0.pt").exists() and (tmp_path / "ddp" / "resume-rank1.pt").exists()
    r0 = train.load_checkpoint(tmp_path / "ddp" / "resume-rank0.pt")
    r1 = train.load_checkpoint(tmp_path / "ddp" / "resume-rank1.pt")
    assert r0["grad_updates"] == r1["grad_updates"] > 0
    for key, value in r0["actor"].items():  # averaged gradients keep the ranks' weights identical
        torch.testing.assert_close(value, r1["actor"][key])
