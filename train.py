"""ClothPPO training: stage 1 self-supervised value pre-training, stage 2 PPO fine-tuning, on shirts.

    python train.py pretrain --preset cpu --name pretrained-cpu
    python train.py ppo --preset cpu --init runs/pretrained-cpu/checkpoint.pt --name clothppo-cpu
    python train.py ppo --preset cpu --init none --name ppo-scratch-cpu          # PPO from scratch
    python train.py pretrain --preset cpu --name pretrained-cpu --resume          # continue a killed run
    python train.py pretrain --primitives fling --label coverage --name flingbot-cpu      # FlingBot
    python train.py pretrain --primitives place,fling --name clothfunnels-cpu             # Cloth Funnels
    python train.py ppo --init runs/pretrained-cpu/checkpoint.pt --reward immediate --name immediate
    torchrun --nproc_per_node 2 train.py pretrain --preset cpu --name ddp         # data parallel
    tensorboard --logdir runs

Both stages play rounds: every environment of the vector env starts a task of the training set and
plays it to its end (success, 10 steps, or the cloth lost), then the next round starts. A round is
the unit of logging, checkpointing and (stage 2) of rollouts, so a checkpoint never cuts an episode
and `--resume` continues exactly where the killed run was.

Stage 1 (Cloth Funnels): epsilon-greedy on the value maps, exploration 0.5 ** (steps / half-life),
a replay buffer of recent steps with one-step labels (see policy/labels.py), smooth-L1 between the
value at the executed pixel and the label. Its greedy policy is the paper's Cloth Funnels-P;
with `--primitives fling --label coverage` (flings only, labelled by their coverage gain) it is
FlingBot, and with `--primitives place,fling` (the UNet scores each primitive's maps with a head of
its own; the greedy action is the best of both) Cloth Funnels.
Stage 2 (ClothPPO): the actor is the pre-trained UNet, its values the logits (times logit_scale);
the critic is a second copy with tanh over all maps and one linear layer. Clipped surrogate, GAE,
rewards divided by a running standard deviation of the discounted return, truncation bootstrapped.
"""
import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from policy.agent import Agent
from policy.checkpoint import (check_architecture, cpu_state, header, load_checkpoint, primitive_changes,
                               save_checkpoint)
from policy.episodes import play_episodes
from policy.labels import LABELS, step_label
from policy.ppo import RunningStd, compute_gae, ppo_loss
from policy.presets import PRESETS, action_maps, check_preset, primitives_of
from policy.sampling import MaskedCategorical, uniform_valid
from policy.unet import UNetConfig
from taichi_cloth.cli import add_flags, param
from taichi_cloth.env import REWARDS, ClothUnfoldVectorEnv, check_primitives, draw_action
from taichi_cloth.primitive import PickPlaceConfig
from taichi_cloth.render import flat_area
from taichi_cloth.sim import init_taichi

# ---------------------------------------------------------------------------------- arguments

CPU = PRESETS["cpu"]  # the defaults below are the cpu preset's


@dataclass
class Args:
    stage: str = param("pretrain", "pretrain (stage 1) or ppo (stage 2)")
    preset: str = param("cpu", "cpu (64 px, 8 x 3 views, small UNet) or paper (128 px, 16 x 5, ~4 M parameters)")
    name: str | None = param(None, "run name: logs and checkpoints go to runs/<name> (default <stage>-<preset>-s<seed>)")
    seed: int = param(0, "seed of tasks, exploration, sampling and weights")
    tasks: str = param("assets/tasks/shirt-train.npz", "training task file")
    num_envs: int = param(CPU["num_envs"], "environments in the vector env (one simulator)")
    total_steps: int | None = param(None, "environment steps (pick-and-places) of this rank (default: the preset's)")
    device: str = param("auto", "torch device: cpu, cuda or auto")
    arch: str = param("cpu", "Taichi backend of the simulator: cpu, cuda or auto")
    threads: int | None = param(None, "torch CPU threads (default: torch's)")
    resume: bool = param(False, "continue runs/<name> from its last checkpoint")
    runs_dir: str = param("runs", "where runs are written")
    # observation and action maps
    resolution: int = param(CPU["resolution"], "observation side, pixels")
    rotations: int = param(CPU["rotations"], "rotated views")
    scales: str = param(CPU["scales"], "zoom-out factors of the views, comma separated")
    place_pixels: float = param(CPU["place_pixels"], "place distance, view pixels along the view's +x")
    fling_pixels: float = param(CPU["fling_pixels"], "a fling's grasps, view pixels either side of its pixel along +x")
    margin: int = param(CPU["margin"], "pick and place stay this many pixels inside the image")
    width: int = param(CPU["width"], "UNet channels at full resolution")
    depth: int = param(CPU["depth"], "UNet down-samplings")
    max_steps: int = param(10, "steps per episode")
    primitives: str = param("place", "what an action can do: place (pick-and-place), fling (dual-arm) or place,fling")
    reward: str = param("threshold", "episode reward: threshold, over or immediate (the paper's ablation; taichi_cloth/env.py)")
    lay_distance: float = param(PickPlaceConfig().lay_distance, "the pick-and-place's slanted descent, m (0: straight down)")
    learning_rate: float | None = param(None, "Adam learning rate (default 1e-3 in stage 1, 1e-4 in stage 2)")
    # stage 1
    label: str = param("canonical", "stage 1 label: canonical (alignment) or coverage (gain)")
    batch_size: int = param(32, "stage 1 minibatch (executed views)")
    replay_size: int = param(CPU["replay_size"], "stage 1 replay buffer: most recent steps")
    warmup_steps: int = param(CPU["warmup_steps"], "stage 1 random steps before learning")
    grad_steps: int = param(CPU["grad_steps"], "stage 1 gradient steps per grad_every new steps")
    grad_every: int = param(CPU["grad_every"], "stage 1 new environment steps per grad_steps")
    explore_half_life: float = param(CPU["explore_half_life"], "stage 1 exploration 0.5 ** (steps / this)")
    # stage 2
    init: str | None = param(None, "stage 2 start: a stage 1 checkpoint (default: none, PPO from scratch)")
    logit_scale: float = param(CPU["logit_scale"], "stage 2 logits = this x the UNet's values")
    gamma: float = param(0.99, "discount")
    gae_lambda: float = param(0.95, "GAE lambda")
    clip: float = param(0.2, "PPO clip range")
    vf_coef: float = param(0.5, "value loss coefficient")
    ent_coef: float = param(1e-4, "entropy bonus coefficient")
    epochs: int = param(CPU["epochs"], "PPO epochs per rollout")
    minibatch_size: int = param(CPU["minibatch_size"], "PPO minibatch (observations, each with all its views)")
    rounds_per_update: int = param(2, "stage 2 rounds (B episodes each) per rollout")
    reward_scaling: bool = param(True, "divide rewards by the running std of the return")
    # monitoring
    image_every: int = param(10, "rounds between TensorBoard images")
    checkpoint_every: int = param(5, "rounds between checkpoints (and at the end)")


def parse_args(argv=None) -> Args:
    """The flags given, over the preset's values, over Args' defaults; then the unset ones."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", choices=["pretrain", "ppo"], help=Args.__dataclass_fields__["stage"].metadata["help"])
    add_flags(parser, Args, skip=("stage",), only_given=True)
    given = vars(parser.parse_args(argv))
    try:
        preset = check_preset(given.get("preset", Args.preset))
    except ValueError as e:
        raise SystemExit(str(e)) from e
    args = Args(**{**{k: v for k, v in preset.items() if k != "total_steps"}, **given})
    for name, choices in (("reward", REWARDS), ("label", LABELS)):
        if getattr(args, name) not in choices:
            raise SystemExit(f"--{name} must be one of {', '.join(choices)}, got {getattr(args, name)!r}")
    try:
        check_primitives(primitives_of(asdict(args)))
    except ValueError as e:
        raise SystemExit(f"--primitives: {e}") from e
    try:
        action_maps(asdict(args))
    except ValueError as e:  # rotations, scales, place and fling pixels, margin
        raise SystemExit(f"the action maps' flags: {e}") from e
    if args.init == "none":  # the command line's word for "from scratch"
        args.init = None
    if args.total_steps is None:
        args.total_steps = preset["total_steps"][args.stage]
    if args.learning_rate is None:
        args.learning_rate = 1e-3 if args.stage == "pretrain" else 1e-4
    if args.name is None:
        args.name = f"{args.stage}-{args.preset}-s{args.seed}"
    return args


# ---------------------------------------------------------------------------------- the run

class Run:
    """Everything one rank of one training run holds; `play_round()` plays one round of episodes."""

    def __init__(self, args: Args):
        self.args = args
        self.distributed = "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1
        self.rank, self.world = 0, 1
        device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        if self.distributed:
            dist.init_process_group("nccl" if device == "cuda" else "gloo")
            self.rank, self.world = dist.get_rank(), dist.get_world_size()
            if device == "cuda":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        self.device = torch.device(device)
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        seed = args.seed + 1000 * self.rank
        torch.manual_seed(args.seed)  # the same initial weights on every rank
        self.rng = np.random.default_rng(seed)             # tasks and exploration
        self.sampler = torch.Generator().manual_seed(seed)  # stage 2 action sampling

        init_taichi(args.arch, seed=seed, offline_cache=True)
        self.envs = ClothUnfoldVectorEnv(args.num_envs, category=None, tasks=args.tasks,
                                         resolution=args.resolution, max_steps=args.max_steps,
                                         reward=args.reward, primitives=primitives_of(asdict(args)),
                                         pick_place=PickPlaceConfig(lay_distance=args.lay_distance),
                                         autoreset_mode="Disabled")
        garment = self.envs.garment
        self.rest = garment.rest_positions.astype(np.float64)
        self.rest[:, :2] -= self.rest[:, :2].mean(axis=0)
        self.flat_area = flat_area(garment.rest_positions, garment.faces)
        self.maps = action_maps(asdict(args), self.envs.workspace)
        self.unet_config = UNetConfig(width=args.width, depth=args.depth, heads=len(self.maps.primitives))
        self.agent = Agent(self.unet_config, self.maps.n_actions, args.logit_scale,
                           critic=args.stage == "ppo").to(self.device)
        self.run_dir = Path(args.runs_dir) / args.name
        if args.resume and not (self.run_dir / f"resume-rank{self.rank}.pt").is_file():
            raise SystemExit(f"nothing to resume: {self.run_dir} holds no resume-rank{self.rank}.pt")
        if not args.resume and (self.run_dir / "checkpoint.pt").exists():
            raise SystemExit(f"{self.run_dir} already holds a checkpoint: add --resume to continue that "
                             "run, or choose another --name (nothing was overwritten)")
        self.step, self.global_step, self.rounds, self.grad_updates = 0, 0, 0, 0
        self.replay = None
        self.reward_std = RunningStd(args.num_envs, args.gamma)
        if args.stage == "ppo" and args.init is not None and not args.resume:
            ckpt = load_checkpoint(args.init)
            check_architecture(ckpt, asdict(args), args.init)
            changed = self.primitive_changes(ckpt)
            if changed and self.rank == 0:
                print(f"note: {args.init} was trained with other settings ({changed}); "
                      "fine-tuning it on this run's", file=sys.stderr)
            self.agent.actor.load_state_dict(ckpt["actor"])
            self.agent.critic.unet.load_state_dict(ckpt["actor"])  # the critic starts from a copy too
        self.optimizer = torch.optim.Adam(self.agent.parameters(), lr=args.learning_rate)
        self.writer = None
        if args.resume:
            self.load_resume()
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            # a resumed run's writer drops what the killed run logged after its last checkpoint
            self.writer = SummaryWriter(str(self.run_dir), purge_step=self.global_step if args.resume else None)
            if not args.resume:
                table = "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
                self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    # ------------------------------------------------------------------ shared pieces
    def primitive_settings(self) -> dict:
        """What checkpoints record of the primitives: the pick-and-place's settings, and the fling's."""
        return {"pick_place": asdict(self.envs.pick_place), "fling": asdict(self.envs.fling)}

    def primitive_changes(self, state: dict) -> str:
        """Where the settings `state` recorded for this run's primitives differ from this run's
        ('' if none), e.g. 'pick-and-place: lay_distance 0.2 -> 0.0'."""
        changes = primitive_changes(state, self.primitive_settings(), self.maps.primitives)
        return "; ".join(f"{name}: {changed}" for name, changed in changes.items())

    def allreduce_gradients(self) -> None:
        if not self.distributed:
            return
        for p in self.agent.parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= self.world

    def play_round(self, choose) -> list[dict]:
        """Every environment plays one episode of a random training task (policy.episodes);
        each step's record gains its rewards divided by the running return scale (an episode that
        ran out of valid actions ends its return there too)."""
        tasks = self.rng.integers(len(self.envs.tasks), size=self.args.num_envs)
        records, self.last_obs, _ = play_episodes(self.envs, self.maps, choose, tasks, device=self.device)
        for r in records:
            r["scaled_reward"] = self.reward_std.scale(r["reward"], r["acting"], r["terminated"] | r["truncated"])
        return records

    def count_steps(self, records: list[dict]) -> int:
        """Add a round's steps to this rank's and the global step count (all ranks agree on it)."""
        steps = int(sum(r["acting"].sum() for r in records))
        total = torch.tensor([steps], dtype=torch.float64)
        if self.distributed:
            dist.all_reduce(total)
        self.step += steps
        self.global_step += int(total.item())
        return steps

    def done(self) -> bool:
        return self.global_step >= self.args.total_steps * self.world

    # ------------------------------------------------------------------ TensorBoard
    def log_round(self, records: list[dict], extra_scalars: dict, sps: float, x: int) -> None:
        """Log one round at x = the global step count at its end."""
        acting = np.stack([r["acting"] for r in records])
        self.rounds += 1
        if self.writer is None:
            return
        coverage = np.stack([r["coverage"] for r in records])
        last = acting.shape[0] - 1 - np.argmax(acting[::-1], axis=0)  # each env's last step
        final = coverage[last, np.arange(acting.shape[1])]
        initial = records[0]["initial_coverage"]
        best = np.maximum(initial, np.where(acting, coverage, -np.inf).max(axis=0))
        improved = np.stack([r["improved"] for r in records])[acting]
        returns = (np.stack([r["reward"] for r in records]) * acting).sum(axis=0)
        w = self.writer
        w.add_scalar("charts/episodic_return", float(returns.mean()), x)
        w.add_scalar("charts/episodic_length", float(acting.sum(axis=0).mean()), x)
        w.add_scalar("charts/coverage_final", float(final.mean()), x)
        w.add_scalar("charts/coverage_delta", float((final - initial).mean()), x)
        w.add_scalar("charts/coverage_best", float(best.mean()), x)
        w.add_scalar("charts/percent_positive", float(100 * improved.mean()), x)
        if len(self.maps.primitives) > 1:  # how often the policy chose to fling
            ran = np.stack([r["primitive"] for r in records])[acting]
            w.add_scalar("charts/fling_share", float(np.mean(ran == "fling")), x)
        w.add_scalar("charts/SPS", sps, x)
        for key, value in extra_scalars.items():
            w.add_scalar(key, value, x)
        if self.rounds % self.args.image_every == 1 or self.args.image_every == 1:
            self.log_images(records[0], x)

    def log_images(self, record: dict, x: int) -> None:
        """The first environment's observation with the chosen action, and its probability maps."""
        if not record["acting"][0]:
            return
        images, mask = record["images"][:1], record["mask"][:1]
        views = self.maps.views(images, mask)
        with torch.no_grad():
            probs = self.agent.distribution(views).probs[0]
        kinds, world = self.maps.decode_actions(record["index"][:1], views)
        rgb = (images[0, :3].permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8).copy()
        draw_action(rgb, self.maps.camera, world[0], self.maps.primitives[kinds[0]])
        self.writer.add_image("observation/action", rgb, x, dataformats="HWC")
        tiles = probs / probs.max().clamp(min=1e-12)  # each primitive's R x S maps, one block of rows each
        S, H, W = len(self.maps.config.scales), self.maps.resolution, self.maps.resolution
        tiles = tiles.reshape(-1, S, H, W)
        grid = torch.cat([torch.cat(list(tiles[r]), dim=1) for r in range(tiles.shape[0])], dim=0)
        self.writer.add_image("observation/action_probability", grid[None].cpu(), x)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> dict:
        """The policy: what eval.py and stage 2's --init read."""
        return {**header(), "stage": self.args.stage, "preset": self.args.preset, "config": asdict(self.args),
                "step": self.global_step, "rounds": self.rounds, "actor": cpu_state(self.agent.actor),
                "critic": cpu_state(self.agent.critic) if self.agent.critic is not None else None,
                "unet": asdict(self.unet_config), "maps": asdict(self.maps.config), **self.primitive_settings()}

    def save(self) -> None:
        """runs/<name>/checkpoint.pt (the policy, small) and resume-rank<r>.pt (everything else)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            save_checkpoint(self.checkpoint(), self.run_dir / "checkpoint.pt")
        state = {**header(), "config": asdict(self.args), **self.primitive_settings(),
                 "preset": self.args.preset, "step": self.step, "global_step": self.global_step,
                 "rounds": self.rounds, "grad_updates": self.grad_updates,
                 "actor": cpu_state(self.agent.actor),
                 "critic": cpu_state(self.agent.critic) if self.agent.critic is not None else None,
                 "optimizer": self.optimizer.state_dict(),
                 "rng": json.dumps(self.rng.bit_generator.state), "sampler": self.sampler.get_state(),
                 "torch_rng": torch.get_rng_state(), "reward_std": self.reward_std.state(),
                 "replay": self.replay.state() if self.replay is not None else None}
        save_checkpoint(state, self.run_dir / f"resume-rank{self.rank}.pt")

    def load_resume(self) -> None:
        path = self.run_dir / f"resume-rank{self.rank}.pt"
        state = load_checkpoint(path)
        check_architecture(state, asdict(self.args), path)
        if state["config"]["stage"] != self.args.stage:
            raise ValueError(f"{path} is a {state['config']['stage']} run, not {self.args.stage}")
        played = {k: state["config"].get(k, v) for k, v in (("reward", "threshold"), ("label", "canonical"))}
        changed = [f"{k} {v} -> {getattr(self.args, k)}" for k, v in played.items() if v != getattr(self.args, k)]
        settings = self.primitive_changes(state)
        if settings:
            changed.insert(0, settings)
        if changed:
            raise ValueError(f"{path} was played with other settings ({'; '.join(changed)}): resume with the code "
                             "and flags that started the run, or start a new run with --name")
        self.agent.actor.load_state_dict(state["actor"])
        if self.agent.critic is not None:
            self.agent.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.global_step = state["step"], state["global_step"]
        self.rounds, self.grad_updates = state["rounds"], state["grad_updates"]
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.sampler.set_state(state["sampler"])
        torch.set_rng_state(state["torch_rng"])
        self.reward_std.load(state["reward_std"])
        if state["replay"] is not None:
            self.replay = Replay.from_state(state["replay"])


# ---------------------------------------------------------------------------------- stage 1

class Replay:
    """The most recent steps: observation (uint8 RGB, half depth, mask), action index, label."""

    def __init__(self, capacity: int, resolution: int):
        n = resolution
        self.rgb = torch.zeros(capacity, 3, n, n, dtype=torch.uint8)
        self.depth = torch.zeros(capacity, n, n, dtype=torch.float16)
        self.mask = torch.zeros(capacity, n, n, dtype=torch.bool)
        self.index = torch.zeros(capacity, dtype=torch.long)
        self.label = torch.zeros(capacity)
        self.size, self.next = 0, 0

    def add(self, images: torch.Tensor, mask: torch.Tensor, index: torch.Tensor, label: torch.Tensor) -> None:
        for k in range(len(index)):
            i = self.next
            self.rgb[i] = (images[k, :3] * 255).round().to(torch.uint8).cpu()
            self.depth[i] = images[k, 3].half().cpu()
            self.mask[i], self.index[i], self.label[i] = mask[k].cpu(), index[k], label[k]
            self.next = (self.next + 1) % len(self.index)
            self.size = min(self.size + 1, len(self.index))

    def sample(self, n: int, rng: np.random.Generator, device) -> tuple:
        k = torch.as_tensor(rng.integers(self.size, size=n))
        images = torch.cat([self.rgb[k].float() / 255.0, self.depth[k, None].float()], dim=1)
        return images.to(device), self.mask[k].to(device), self.index[k].to(device), self.label[k].to(device)

    def state(self) -> dict:
        return {"rgb": self.rgb, "depth": self.depth, "mask": self.mask, "index": self.index,
                "label": self.label, "size": self.size, "next": self.next}

    @classmethod
    def from_state(cls, state: dict) -> "Replay":
        replay = cls.__new__(cls)
        for key, value in state.items():
            setattr(replay, key, value)
        return replay


def pretrain_loss(unet: nn.Module, maps, images, mask, index, label) -> torch.Tensor:
    """Smooth-L1 between the value at each executed pixel (its primitive's head) and its label;
    only the executed views are built."""
    views, head, row, col = maps.executed_views(images, mask, index)
    out = unet(views)
    out = out[:, None] if out.ndim == 3 else out
    values = out[torch.arange(len(index)), head, row, col]
    return F.smooth_l1_loss(values, label)


def pretrain(run: Run, progress) -> None:
    """Stage 1: epsilon-greedy rounds into the replay buffer, smooth-L1 steps on its labels."""
    args = run.args
    if run.replay is None:
        run.replay = Replay(args.replay_size, args.resolution)

    def exploration() -> float:
        return 1.0 if run.global_step < args.warmup_steps else 0.5 ** (run.global_step / args.explore_half_life)

    def choose(views, alive):
        valid = views.flat_valid.clone()
        valid[~torch.as_tensor(alive)] = True  # placeholders for ended environments, never used
        explore = torch.as_tensor(run.rng.random(len(alive)) < exploration())
        index = uniform_valid(valid.cpu()).sample(torch.Generator().manual_seed(int(run.rng.integers(2 ** 62))))
        if not explore.all():
            with torch.no_grad():
                greedy = MaskedCategorical(run.agent.scores(views), valid).argmax().cpu()
            index = torch.where(explore, index, greedy)
        return index, {}

    while not run.done():
        started, epsilon = time.perf_counter(), exploration()
        records = run.play_round(choose)
        for rec in records:
            acting = np.flatnonzero(rec["acting"])
            labels = torch.tensor([step_label(args.label, rec["before"][b], rec["after"][b], run.rest,
                                              run.flat_area, rec["coverage_before"][b], rec["coverage"][b])
                                   for b in acting], dtype=torch.float32)
            a = torch.as_tensor(acting)
            run.replay.add(rec["images"][a], rec["mask"][a], rec["index"][a], labels)
        steps = run.count_steps(records)
        # grad_steps gradient steps per grad_every environment steps of all ranks, after warm-up;
        # every rank takes the same number, so their all-reduces pair up
        phases = 0 if run.global_step < args.warmup_steps else \
            (run.global_step - args.warmup_steps) // args.grad_every + 1
        losses = []
        while run.grad_updates < phases * args.grad_steps:
            loss = pretrain_loss(run.agent.actor, run.maps, *run.replay.sample(args.batch_size, run.rng, run.device))
            run.optimizer.zero_grad()
            loss.backward()
            run.allreduce_gradients()
            run.optimizer.step()
            run.grad_updates += 1
            losses.append(float(loss.detach()))
        scalars = {"charts/epsilon": epsilon}
        if losses:
            scalars["losses/value_loss"] = float(np.mean(losses))
        sps = steps * run.world / max(time.perf_counter() - started, 1e-9)
        run.log_round(records, scalars, sps, run.global_step)
        progress.update(steps)
        if run.rounds % args.checkpoint_every == 0 or run.done():
            run.save()


# ---------------------------------------------------------------------------------- stage 2

def ppo(run: Run, progress) -> None:
    """Stage 2: rollouts of `rounds_per_update` rounds, then PPO epochs over them."""
    args = run.args

    def choose(views, alive):
        valid = views.flat_valid.clone()
        valid[~torch.as_tensor(alive)] = True  # placeholders for ended environments, never used
        with torch.no_grad():
            index, logprob, _, value = run.agent.get_action_and_value(views, generator=run.sampler, valid=valid)
        return index.cpu(), {"logprob": logprob.cpu(), "value": value.cpu()}

    while not run.done():
        started = time.perf_counter()
        rollout, rounds = [], []
        for _ in range(args.rounds_per_update):
            records = run.play_round(choose)
            rollout += episode_samples(run, records)
            rounds.append((records, run.count_steps(records), run.global_step))
            if run.done():
                break
        scalars = ppo_update(run, rollout)
        sps = sum(steps for _, steps, _ in rounds) * run.world / max(time.perf_counter() - started, 1e-9)
        for records, steps, x in rounds:
            run.log_round(records, scalars, sps, x)
            progress.update(steps)
        if run.rounds % args.checkpoint_every < len(rounds) or run.done():
            run.save()


def episode_samples(run: Run, records: list[dict]) -> list[dict]:
    """Per-step samples with advantages and returns, one episode per environment."""
    args = run.args
    B = len(records[0]["acting"])
    with torch.no_grad():
        last_value = run.agent.get_value(run.last_obs[2]).cpu()
    samples = []
    for b in range(B):
        steps = [k for k, r in enumerate(records) if r["acting"][b]]
        if not steps:
            continue
        key = "scaled_reward" if args.reward_scaling else "reward"
        rewards = np.array([records[k][key][b] for k in steps])
        ended = np.array([records[k]["terminated"][b] or records[k]["truncated"][b] for k in steps])
        values = torch.stack([records[k]["value"][b] for k in steps])
        # the value after step k is the value computed for the next observation of this env
        next_values = torch.stack([records[k + 1]["value"][b] if k + 1 < len(records) else last_value[b]
                                   for k in steps])
        terminated = torch.tensor([float(records[k]["terminated"][b]) for k in steps])
        episode_end = torch.tensor(ended, dtype=torch.float32)
        episode_end[-1] = 1.0
        advantages, returns = compute_gae(torch.tensor(rewards, dtype=torch.float32), values, next_values,
                                          terminated, episode_end, args.gamma, args.gae_lambda)
        for i, k in enumerate(steps):
            rec = records[k]
            samples.append({"images": rec["images"][b], "mask": rec["mask"][b], "index": rec["index"][b],
                            "logprob": rec["logprob"][b], "advantage": advantages[i], "return": returns[i]})
    return samples


def ppo_update(run: Run, rollout: list[dict]) -> dict:
    """PPO epochs over a rollout's samples; the losses' means for TensorBoard."""
    args = run.args
    if not rollout:
        return {}
    images = torch.stack([s["images"] for s in rollout])
    mask = torch.stack([s["mask"] for s in rollout])
    index = torch.stack([s["index"] for s in rollout]).to(run.device)
    old_logprob = torch.stack([s["logprob"] for s in rollout]).to(run.device)
    advantages = torch.stack([s["advantage"] for s in rollout]).to(run.device)
    returns = torch.stack([s["return"] for s in rollout]).to(run.device)
    n = torch.tensor([len(rollout)])
    if run.distributed:  # every rank takes the same number of steps, so their all-reduces pair up
        dist.all_reduce(n, op=dist.ReduceOp.MIN)
    history = []
    for _ in range(args.epochs):
        order = torch.as_tensor(run.rng.permutation(len(rollout)))[:int(n)]
        for start in range(0, int(n), args.minibatch_size):
            k = order[start:start + args.minibatch_size]
            views = run.maps.views(images[k], mask[k])
            _, logprob, entropy, value = run.agent.get_action_and_value(views, index[k])
            loss = ppo_loss(logprob, old_logprob[k], advantages[k], value, returns[k], entropy,
                            args.clip, args.vf_coef, args.ent_coef)
            run.optimizer.zero_grad()
            loss["total"].backward()
            run.allreduce_gradients()
            run.optimizer.step()
            run.grad_updates += 1
            history.append({key: float(v.detach()) for key, v in loss.items()})
    with torch.no_grad():
        predicted = torch.cat([run.agent.critic(run.maps.views(images[i:i + 16], mask[i:i + 16]))
                               for i in range(0, len(rollout), 16)])
        explained = 1 - torch.var(returns - predicted) / torch.var(returns).clamp(min=1e-8)
    mean = {key: float(np.mean([h[key] for h in history])) for key in history[0]}
    return {"losses/value_loss": mean["value"], "losses/policy_loss": mean["policy"],
            "losses/entropy": mean["entropy"], "losses/approx_kl": mean["approx_kl"],
            "losses/clipfrac": mean["clipfrac"], "losses/explained_variance": float(explained),
            "charts/learning_rate": args.learning_rate}


# ---------------------------------------------------------------------------------- main

def main(argv=None) -> dict:
    """Train one stage; returns (and prints on rank 0) the run's summary."""
    args = parse_args(argv)
    run = Run(args)
    progress = tqdm(total=args.total_steps * run.world, unit="step",
                    initial=min(run.global_step, args.total_steps * run.world),
                    desc=f"{args.stage} {args.name}", disable=run.rank != 0, dynamic_ncols=True)
    (pretrain if args.stage == "pretrain" else ppo)(run, progress)
    progress.close()
    summary = {"run": str(run.run_dir), "stage": args.stage, "steps": run.global_step,
               "rounds": run.rounds, "checkpoint": str(run.run_dir / "checkpoint.pt")}
    if run.writer is not None:
        run.writer.close()
        print(json.dumps(summary))
    if run.distributed:
        dist.destroy_process_group()
    return summary


if __name__ == "__main__":
    main()
