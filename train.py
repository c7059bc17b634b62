"""ClothPPO training: stage 1 self-supervised value pre-training, stage 2 PPO fine-tuning, on shirts.

    python train.py pretrain --preset cpu --name pretrained-cpu
    python train.py ppo --preset cpu --init runs/pretrained-cpu/checkpoint.pt --name clothppo-cpu
    python train.py ppo --preset cpu --init none --name ppo-scratch-cpu          # PPO from scratch
    python train.py pretrain --preset cpu --name pretrained-cpu --resume          # continue a killed run
    torchrun --nproc_per_node 2 train.py pretrain --preset cpu --name ddp         # data parallel
    tensorboard --logdir runs

Both stages play rounds: every environment of the vector env starts a task of the training set and
plays it to its end (success, 10 steps, or the cloth lost), then the next round starts. A round is
the unit of logging, checkpointing and (stage 2) of rollouts, so a checkpoint never cuts an episode
and `--resume` continues exactly where the killed run was.

Stage 1 (Cloth Funnels): epsilon-greedy on the value maps, exploration 0.5 ** (steps / half-life),
a replay buffer of recent steps with one-step labels (see policy/labels.py), smooth-L1 between the
value at the executed pixel and the label. Its greedy policy is the paper's Cloth Funnels-P.
Stage 2 (ClothPPO): the actor is the pre-trained UNet, its values the logits (times logit_scale);
the critic is a second copy with tanh over all maps and one linear layer. Clipped surrogate, GAE,
rewards divided by a running standard deviation of the discounted return, truncation bootstrapped.
"""
import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F

CHECKPOINT_FORMAT = "taichi-cloth-policy"
CHECKPOINT_VERSION = 1


@dataclass
class Args:
    stage: str = field(default="pretrain", metadata={"help": "pretrain (stage 1) or ppo (stage 2)"})
    preset: str = field(default="cpu", metadata={"help": "cpu (64 px, 8 x 3 views, small UNet) or paper (128 px, 16 x 5, ~4 M parameters)"})
    name: str = field(default="", metadata={"help": "run name: logs and checkpoints go to runs/<name> (default <stage>-<preset>-s<seed>)"})
    seed: int = field(default=0, metadata={"help": "seed of tasks, exploration, sampling and weights"})
    tasks: str = field(default="assets/tasks/shirt-train.npz", metadata={"help": "training task file"})
    num_envs: int = field(default=2, metadata={"help": "environments in the vector env (one simulator)"})
    total_steps: int = field(default=0, metadata={"help": "environment steps (pick-and-places) of this rank; 0 = the preset's"})
    device: str = field(default="auto", metadata={"help": "torch device: cpu, cuda or auto"})
    arch: str = field(default="cpu", metadata={"help": "Taichi backend of the simulator: cpu, cuda or auto"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0 = torch's default)"})
    resume: bool = field(default=False, metadata={"help": "continue runs/<name> from its last checkpoint"})
    runs_dir: str = field(default="runs", metadata={"help": "where runs are written"})
    # observation and action maps
    resolution: int = field(default=64, metadata={"help": "observation side, pixels"})
    rotations: int = field(default=8, metadata={"help": "rotated views"})
    scales: str = field(default="1,2,3", metadata={"help": "zoom-out factors of the views, comma separated"})
    place_pixels: float = field(default=5.0, metadata={"help": "place distance, view pixels along the view's +x"})
    margin: int = field(default=8, metadata={"help": "pick and place stay this many pixels inside the image"})
    width: int = field(default=8, metadata={"help": "UNet channels at full resolution"})
    depth: int = field(default=3, metadata={"help": "UNet down-samplings"})
    max_steps: int = field(default=10, metadata={"help": "steps per episode"})
    lay_distance: float = field(default=0.2, metadata={"help": "the pick-and-place's slanted descent, m (0: straight down)"})
    learning_rate: float = field(default=0.0, metadata={"help": "Adam learning rate (0 = 1e-3 in stage 1, 1e-4 in stage 2)"})
    # stage 1
    label: str = field(default="canonical", metadata={"help": "stage 1 label: canonical (alignment) or coverage (gain)"})
    batch_size: int = field(default=32, metadata={"help": "stage 1 minibatch (executed views)"})
    replay_size: int = field(default=4096, metadata={"help": "stage 1 replay buffer: most recent steps"})
    warmup_steps: int = field(default=2048, metadata={"help": "stage 1 random steps before learning"})
    grad_steps: int = field(default=8, metadata={"help": "stage 1 gradient steps per grad_every new steps"})
    grad_every: int = field(default=128, metadata={"help": "stage 1 new environment steps per grad_steps"})
    explore_half_life: float = field(default=5000.0, metadata={"help": "stage 1 exploration 0.5 ** (steps / this)"})
    # stage 2
    init: str = field(default="none", metadata={"help": "stage 2 start: a stage 1 checkpoint, or none (PPO from scratch)"})
    logit_scale: float = field(default=1.0, metadata={"help": "stage 2 logits = this x the UNet's values (cpu preset: 10, see README)"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip: float = field(default=0.2, metadata={"help": "PPO clip range"})
    vf_coef: float = field(default=0.5, metadata={"help": "value loss coefficient"})
    ent_coef: float = field(default=1e-4, metadata={"help": "entropy bonus coefficient"})
    epochs: int = field(default=5, metadata={"help": "PPO epochs per rollout"})
    minibatch_size: int = field(default=8, metadata={"help": "PPO minibatch (observations, each with all its views)"})
    rounds_per_update: int = field(default=2, metadata={"help": "stage 2 rounds (B episodes each) per rollout"})
    reward_scaling: bool = field(default=True, metadata={"help": "divide rewards by the running std of the return"})
    # monitoring
    image_every: int = field(default=10, metadata={"help": "rounds between TensorBoard images"})
    checkpoint_every: int = field(default=5, metadata={"help": "rounds between checkpoints (and at the end)"})


PRESETS = {
    "cpu": {"resolution": 64, "rotations": 8, "scales": "1,2,3", "place_pixels": 5.0, "margin": 8,
            "width": 8, "depth": 3, "replay_size": 2048, "warmup_steps": 256, "grad_steps": 8,
            "grad_every": 32, "explore_half_life": 800.0, "num_envs": 4, "epochs": 2, "minibatch_size": 8,
            "logit_scale": 10.0,
            "total_steps": {"pretrain": 3000, "ppo": 1000}},
    "paper": {"resolution": 128, "rotations": 16, "scales": "1,1.5,2,2.5,3", "place_pixels": 10.0,
              "margin": 16, "width": 24, "depth": 4, "replay_size": 4096, "warmup_steps": 2048,
              "grad_steps": 8, "grad_every": 128, "explore_half_life": 5000.0, "num_envs": 8,
              "epochs": 5, "minibatch_size": 32,
              "total_steps": {"pretrain": 100_000, "ppo": 10_000}},
}
# what defines the network and its inputs: a checkpoint is only usable with the same values
ARCHITECTURE = ("resolution", "rotations", "scales", "place_pixels", "margin", "width", "depth")


def action_maps(values, workspace: float = 1.44):
    """The ActionMaps of a run's (or a preset's) resolution, rotations, scales, place_pixels, margin."""
    from policy.maps import ActionMapConfig, ActionMaps
    v = values if isinstance(values, dict) else asdict(values)
    scales = tuple(float(s) for s in str(v["scales"]).split(","))
    return ActionMaps(ActionMapConfig(v["rotations"], scales, v["place_pixels"], v["margin"]),
                      v["resolution"], workspace)


def parse_args(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", choices=["pretrain", "ppo"], help=Args.__dataclass_fields__["stage"].metadata["help"])
    for f in fields(Args):
        if f.name == "stage":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type is bool or f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=f.metadata["help"])
        else:
            kind = {"int": int, "float": float, "str": str}.get(f.type if isinstance(f.type, str) else f.type.__name__, str)
            parser.add_argument(flag, type=kind, default=None, help=f.metadata["help"])
    given = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None}
    preset = given.get("preset", Args.preset)
    if preset not in PRESETS:
        raise SystemExit(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    values = {k: v for k, v in PRESETS[preset].items() if k != "total_steps"}
    values.update(given)
    args = Args(**values)
    if args.total_steps <= 0:
        args.total_steps = PRESETS[preset]["total_steps"][args.stage]
    if args.learning_rate <= 0:
        args.learning_rate = 1e-3 if args.stage == "pretrain" else 1e-4
    if not args.name:
        args.name = f"{args.stage}-{preset}-s{args.seed}"
    return args


# ---------------------------------------------------------------------------------- networks

class Critic(nn.Module):
    """A UNet over all R x S views, tanh, one linear layer: the value of the observation."""

    def __init__(self, unet: nn.Module, n_actions: int):
        super().__init__()
        self.unet, self.head = unet, nn.Linear(n_actions, 1)

    def forward(self, views: torch.Tensor) -> torch.Tensor:  # (B, R, S, C, H, W) -> (B,)
        return self.head(torch.tanh(action_scores(self.unet, views)))[:, 0]


def action_scores(unet: nn.Module, views: torch.Tensor) -> torch.Tensor:
    """Per-pixel scores of all views (B, R, S, C, H, W) -> (B, R*S*H*W)."""
    return unet(views.flatten(0, 2)).reshape(views.shape[0], -1)


# ---------------------------------------------------------------------------------- stage 2 maths

def compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam):
    """Advantages and returns of one environment's sequence of steps (1-D tensors).

    next_values[t] is the value of the observation after step t (used unless the step terminated:
    a truncated episode is bootstrapped); the recursion restarts after every episode end."""
    advantages = torch.zeros_like(rewards)
    running = 0.0
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminated[t]) - values[t]
        running = delta + gamma * lam * (1.0 - episode_end[t]) * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_loss(new_logprob, old_logprob, advantages, new_values, returns, entropy, clip, vf_coef, ent_coef):
    """CleanRL's clipped surrogate (no advantage normalisation, as the reference), plain MSE value loss."""
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    policy_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip, 1 + clip)).mean()
    value_loss = 0.5 * ((new_values - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    total = policy_loss - ent_coef * entropy_loss + vf_coef * value_loss
    return {"total": total, "policy": policy_loss, "value": value_loss, "entropy": entropy_loss,
            "approx_kl": approx_kl, "clipfrac": clipfrac}


class RunningStd:
    """Running variance of the discounted return per environment (the paper's reward scaling)."""

    def __init__(self, n_envs: int, gamma: float):
        self.gamma, self.returns = gamma, np.zeros(n_envs)
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def scale(self, rewards: np.ndarray, acting: np.ndarray, ended: np.ndarray) -> np.ndarray:
        self.returns = np.where(acting, self.returns * self.gamma + rewards, self.returns)
        x = self.returns[acting]
        if len(x):
            n, mean, var = len(x), x.mean(), x.var()
            delta, total = mean - self.mean, self.count + n
            self.mean += delta * n / total
            self.var = (self.var * self.count + var * n + delta ** 2 * self.count * n / total) / total
            self.count = total
        self.returns[ended] = 0.0
        return rewards / math.sqrt(self.var + 1e-8)

    def state(self) -> dict:
        return {"returns": torch.tensor(self.returns), "count": float(self.count), "mean": float(self.mean),
                "var": float(self.var)}

    def load(self, state: dict) -> None:
        self.returns = state["returns"].numpy().copy()
        self.count, self.mean, self.var = state["count"], state["mean"], state["var"]


# ---------------------------------------------------------------------------------- checkpoints

def save_atomic(obj: dict, path: Path) -> None:
    """Write to a temporary file, then rename: a crash never leaves a broken or half checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with weights_only=True: tensors and plain values only, never code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found; train one with: python train.py pretrain")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError for objects, RuntimeError for corrupt files
        raise ValueError(f"checkpoint {path} cannot be read safely: it is corrupt, or it holds "
                         f"objects other than tensors and plain values ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200]})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a taichi-cloth policy checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path} has version {ckpt.get('version')}, this code reads "
                         f"{CHECKPOINT_VERSION}")
    return ckpt


def played_pick_place(state: dict) -> dict:
    """The pick-and-place settings a checkpoint or resume file was played with. Files from before
    the record were played with the defaults of then: the gripper lowered straight down."""
    from taichi_cloth.primitive import PickPlaceConfig
    return state.get("pick_place") or asdict(PickPlaceConfig(lay_distance=0.0))


def pick_place_changes(played: dict, now: dict) -> str:
    """'lay_distance 0.0 -> 0.2, ...' where the settings `played` differ from `now` ('' if none)."""
    return ", ".join(f"{k} {played.get(k)} -> {v}" for k, v in now.items() if played.get(k) != v)


def check_architecture(ckpt: dict, args: Args, path) -> None:
    mismatched = {k: (ckpt["config"][k], getattr(args, k)) for k in ARCHITECTURE
                  if ckpt["config"][k] != getattr(args, k)}
    if mismatched:
        detail = ", ".join(f"{k}: checkpoint {a!r}, run {b!r}" for k, (a, b) in mismatched.items())
        raise ValueError(f"checkpoint {path} was trained with preset {ckpt['preset']!r} and does not fit "
                         f"this run ({detail}); use --preset {ckpt['preset']} or a matching checkpoint")


# ---------------------------------------------------------------------------------- the run

class Run:
    """Everything one rank of one training run holds; `play_round()` plays one round of episodes."""

    def __init__(self, args: Args):
        from policy.unet import UNet, UNetConfig
        from taichi_cloth.env import ClothUnfoldVectorEnv
        from taichi_cloth.render import flat_area
        from taichi_cloth.sim import init_taichi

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
        if args.threads:
            torch.set_num_threads(args.threads)
        seed = args.seed + 1000 * self.rank
        torch.manual_seed(args.seed)  # the same initial weights on every rank
        self.rng = np.random.default_rng(seed)             # tasks and exploration
        self.sampler = torch.Generator().manual_seed(seed)  # stage 2 action sampling

        init_taichi(args.arch, seed=seed, offline_cache=True)
        self.envs = ClothUnfoldVectorEnv(args.num_envs, category=None, tasks=args.tasks,
                                         resolution=args.resolution, max_steps=args.max_steps,
                                         lay_distance=args.lay_distance, autoreset_mode="Disabled")
        garment = self.envs.garment
        self.rest = garment.rest_positions.astype(np.float64)
        self.rest[:, :2] -= self.rest[:, :2].mean(axis=0)
        self.flat_area = flat_area(garment.rest_positions, garment.faces)
        self.maps = action_maps(args, self.envs.workspace)
        self.unet_config = UNetConfig(width=args.width, depth=args.depth)
        self.actor = UNet(self.unet_config).to(self.device)
        self.critic = Critic(UNet(self.unet_config), self.maps.n_actions).to(self.device) \
            if args.stage == "ppo" else None
        self.run_dir = Path(args.runs_dir) / args.name
        if args.resume and not (self.run_dir / f"resume-rank{self.rank}.pt").is_file():
            raise SystemExit(f"nothing to resume: {self.run_dir} holds no resume-rank{self.rank}.pt")
        if not args.resume and (self.run_dir / "checkpoint.pt").exists():
            raise SystemExit(f"{self.run_dir} already holds a checkpoint: add --resume to continue that "
                             "run, or choose another --name (nothing was overwritten)")
        self.step, self.global_step, self.rounds, self.grad_updates = 0, 0, 0, 0
        self.replay = None
        self.reward_std = RunningStd(args.num_envs, args.gamma)
        if args.stage == "ppo" and args.init != "none" and not args.resume:
            ckpt = load_checkpoint(args.init)
            check_architecture(ckpt, args, args.init)
            changed = pick_place_changes(played_pick_place(ckpt), asdict(self.envs.pick_place))
            if changed and self.rank == 0:
                print(f"note: {args.init} was trained with other pick-and-place settings ({changed}); "
                      "fine-tuning it on this run's", file=sys.stderr)
            self.actor.load_state_dict(ckpt["actor"])
            self.critic.unet.load_state_dict(ckpt["actor"])  # the critic starts from a copy too
        parameters = list(self.actor.parameters()) + (list(self.critic.parameters()) if self.critic else [])
        self.optimizer = torch.optim.Adam(parameters, lr=args.learning_rate)
        self.writer = None
        if args.resume:
            self.load_resume()
        if self.rank == 0:
            from torch.utils.tensorboard import SummaryWriter
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.writer = SummaryWriter(str(self.run_dir))
            if not args.resume:
                table = "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
                self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    # ------------------------------------------------------------------ shared pieces
    def allreduce_gradients(self, modules) -> None:
        if not self.distributed:
            return
        for module in modules:
            for p in module.parameters():
                if p.grad is not None:
                    dist.all_reduce(p.grad)
                    p.grad /= self.world

    def play_round(self, choose) -> list[dict]:
        """Every environment plays one episode of a random training task (policy.episodes);
        each step's record gains its rewards divided by the running return scale (an episode that
        ran out of valid actions ends its return there too)."""
        from policy.episodes import play_episodes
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
        improved = np.stack([r["improved"] for r in records])[acting]
        returns = (np.stack([r["reward"] for r in records]) * acting).sum(axis=0)
        w = self.writer
        w.add_scalar("charts/episodic_return", float(returns.mean()), x)
        w.add_scalar("charts/episodic_length", float(acting.sum(axis=0).mean()), x)
        w.add_scalar("charts/coverage_final", float(final.mean()), x)
        w.add_scalar("charts/coverage_delta", float((final - initial).mean()), x)
        w.add_scalar("charts/percent_positive", float(100 * improved.mean()), x)
        w.add_scalar("charts/SPS", sps, x)
        for key, value in extra_scalars.items():
            w.add_scalar(key, value, x)
        if self.rounds % self.args.image_every == 1 or self.args.image_every == 1:
            self.log_images(records[0], x)

    def log_images(self, record: dict, x: int) -> None:
        """The first environment's observation with the chosen action, and its score maps."""
        from policy.sampling import MaskedCategorical
        from taichi_cloth.env import draw_action
        if not record["acting"][0]:
            return
        images, mask = record["images"][:1], record["mask"][:1]
        views = self.maps.views(images, mask)
        with torch.no_grad():
            scores = action_scores(self.actor, views.images)
        index = record["index"][:1]
        world = self.maps.decode(index, views)[0]
        rgb = (images[0, :3].permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8).copy()
        draw_action(rgb, self.maps.camera, world)
        self.writer.add_image("observation/action", rgb, x, dataformats="HWC")
        probs = MaskedCategorical(scores * self.args.logit_scale, views.flat_valid).probs.reshape(self.maps.shape)
        tiles = probs / probs.max().clamp(min=1e-12)
        grid = torch.cat([torch.cat(list(tiles[r]), dim=1) for r in range(tiles.shape[0])], dim=0)
        self.writer.add_image("observation/action_probability", grid[None].cpu(), x)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "stage": self.args.stage,
                "preset": self.args.preset, "config": asdict(self.args), "step": self.global_step,
                "rounds": self.rounds, "actor": _cpu_state(self.actor),
                "critic": _cpu_state(self.critic) if self.critic is not None else None,
                "unet": asdict(self.unet_config), "maps": asdict(self.maps.config),
                "pick_place": asdict(self.envs.pick_place)}

    def save(self) -> None:
        """runs/<name>/checkpoint.pt (the policy, small) and resume-rank<r>.pt (everything else)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            save_atomic(self.checkpoint(), self.run_dir / "checkpoint.pt")
        state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": asdict(self.args),
                 "pick_place": asdict(self.envs.pick_place),
                 "preset": self.args.preset, "step": self.step, "global_step": self.global_step,
                 "rounds": self.rounds, "grad_updates": self.grad_updates, "actor": _cpu_state(self.actor),
                 "critic": _cpu_state(self.critic) if self.critic is not None else None,
                 "optimizer": self.optimizer.state_dict(),
                 "rng": json.dumps(self.rng.bit_generator.state), "sampler": self.sampler.get_state(),
                 "torch_rng": torch.get_rng_state(), "reward_std": self.reward_std.state(),
                 "replay": self.replay.state() if self.replay is not None else None}
        save_atomic(state, self.run_dir / f"resume-rank{self.rank}.pt")

    def load_resume(self) -> None:
        path = self.run_dir / f"resume-rank{self.rank}.pt"
        state = load_checkpoint(path)
        check_architecture(state, self.args, path)
        if state["config"]["stage"] != self.args.stage:
            raise ValueError(f"{path} is a {state['config']['stage']} run, not {self.args.stage}")
        changed = pick_place_changes(played_pick_place(state), asdict(self.envs.pick_place))
        if changed:
            raise ValueError(f"{path} was played with other pick-and-place settings ({changed}): resume with "
                             "the code that started the run, or start a new run with --name")
        self.actor.load_state_dict(state["actor"])
        if self.critic is not None:
            self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.global_step = state["step"], state["global_step"]
        self.rounds, self.grad_updates = state["rounds"], state["grad_updates"]
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.sampler.set_state(state["sampler"])
        torch.set_rng_state(state["torch_rng"])
        self.reward_std.load(state["reward_std"])
        if state["replay"] is not None:
            self.replay = Replay.from_state(state["replay"])


def _cpu_state(module: nn.Module) -> dict:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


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
    """Smooth-L1 between the value at each executed pixel and its label (only that view is built)."""
    r, s, row, col = maps.unravel(index)
    values = unet(maps.views_at(images, mask, r, s))[torch.arange(len(index)), row, col]
    return F.smooth_l1_loss(values, label)


def pretrain(run: Run, progress) -> None:
    from policy.labels import step_label
    from policy.sampling import MaskedCategorical, uniform_valid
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
                greedy = MaskedCategorical(action_scores(run.actor, views.images), valid).argmax().cpu()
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
            loss = pretrain_loss(run.actor, run.maps, *run.replay.sample(args.batch_size, run.rng, run.device))
            run.optimizer.zero_grad()
            loss.backward()
            run.allreduce_gradients([run.actor])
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
    from policy.sampling import MaskedCategorical
    args = run.args

    def choose(views, alive):
        valid = views.flat_valid.clone()
        valid[~torch.as_tensor(alive)] = True
        with torch.no_grad():
            dist_ = MaskedCategorical(args.logit_scale * action_scores(run.actor, views.images), valid)
            index = dist_.sample(run.sampler).cpu()
            value = run.critic(views.images).cpu()
        return index, {"logprob": dist_.log_prob(index.to(run.device)).cpu(), "value": value}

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
        last_value = run.critic(run.last_obs[2].images).cpu()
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
    from policy.sampling import MaskedCategorical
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
            dist_ = MaskedCategorical(args.logit_scale * action_scores(run.actor, views.images), views.flat_valid)
            loss = ppo_loss(dist_.log_prob(index[k]), old_logprob[k], advantages[k], run.critic(views.images),
                            returns[k], dist_.entropy(), args.clip, args.vf_coef, args.ent_coef)
            run.optimizer.zero_grad()
            loss["total"].backward()
            run.allreduce_gradients([run.actor, run.critic])
            run.optimizer.step()
            run.grad_updates += 1
            history.append({key: float(v.detach()) for key, v in loss.items()})
    with torch.no_grad():
        views = run.maps.views(images, mask)
        predicted = torch.cat([run.critic(views.images[i:i + 16]) for i in range(0, len(rollout), 16)])
        explained = 1 - torch.var(returns - predicted) / torch.var(returns).clamp(min=1e-8)
    mean = {key: float(np.mean([h[key] for h in history])) for key in history[0]}
    return {"losses/value_loss": mean["value"], "losses/policy_loss": mean["policy"],
            "losses/entropy": mean["entropy"], "losses/approx_kl": mean["approx_kl"],
            "losses/clipfrac": mean["clipfrac"], "losses/explained_variance": float(explained),
            "charts/learning_rate": args.learning_rate}


# ---------------------------------------------------------------------------------- main

def main(argv=None) -> None:
    from tqdm import tqdm
    args = parse_args(argv)
    run = Run(args)
    progress = tqdm(total=args.total_steps * run.world, unit="step",
                    initial=min(run.global_step, args.total_steps * run.world),
                    desc=f"{args.stage} {args.name}", disable=run.rank != 0, dynamic_ncols=True)
    (pretrain if args.stage == "pretrain" else ppo)(run, progress)
    progress.close()
    if run.writer is not None:
        run.writer.close()
        print(json.dumps({"run": str(run.run_dir), "stage": args.stage, "steps": run.global_step,
                          "rounds": run.rounds, "checkpoint": str(run.run_dir / "checkpoint.pt")}))
    if run.distributed:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
