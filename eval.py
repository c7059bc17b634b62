"""Evaluate a policy with the paper's protocol: hard test tasks, 10 steps, masked argmax.

    python eval.py --policy runs/pretrained-cpu/checkpoint.pt --categories shirt --episodes 50
    python eval.py --policy random --categories shirt,pants,jumpsuit,skirt,dress --json out.json

For every category the tasks are the first `--episodes` of assets/tasks/<category>-test.npz (or of
the files given by --tasks), all policies see the same ones. Reported per category: mean final
coverage / mean delta coverage (final - initial) / percent positive (share of actions that raised
the coverage), the mean best coverage over each episode, and a 95% confidence interval of the mean
final coverage.
"""
import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

CATEGORY_ORDER = ("shirt", "pants", "jumpsuit", "skirt", "dress")
CHECKPOINTS = Path(__file__).resolve().parent / "assets" / "checkpoints"
NAMED = ("random", "pretrained", "ppo-scratch", "clothppo")  # the shipped cpu-preset policies


class CheckpointPolicy:
    """Masked argmax over the checkpoint's value (stage 1) or logit (stage 2) maps."""

    def __init__(self, path: str, device: str = "cpu"):
        from policy.maps import ActionMapConfig, ActionMaps
        from policy.unet import UNet, UNetConfig
        from train import load_checkpoint
        ckpt = load_checkpoint(path)
        self.name, self.config = str(path), ckpt["config"]
        self.resolution = int(ckpt["config"]["resolution"])
        maps = ckpt["maps"]
        self.maps = ActionMaps(ActionMapConfig(maps["rotations"], tuple(maps["scales"]), maps["place_pixels"],
                                               maps["margin"], maps["adaptive"]), self.resolution)
        self.unet = UNet(UNetConfig(**ckpt["unet"])).to(device).eval()
        self.unet.load_state_dict(ckpt["actor"])
        self.device = device

    def act(self, views) -> torch.Tensor:
        from policy.sampling import MaskedCategorical
        with torch.no_grad():
            scores = self.unet(views.images.flatten(0, 2).to(self.device)).reshape(len(views.images), -1)
        return MaskedCategorical(scores.cpu(), views.flat_valid.cpu()).argmax()


class RandomPolicy:
    """Uniform over the valid actions of a preset's action maps (seeded)."""

    def __init__(self, seed: int = 0, preset: str = "cpu"):
        from train import PRESETS, action_maps
        self.name, self.resolution = "random", PRESETS[preset]["resolution"]
        self.maps = action_maps(PRESETS[preset])
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, views) -> torch.Tensor:
        from policy.sampling import uniform_valid
        return uniform_valid(views.flat_valid.cpu()).sample(self.generator)


def load_policy(spec: str, seed: int = 0):
    """`random`, a shipped policy's name (assets/checkpoints/<name>.pt) or a checkpoint path."""
    if spec == "random":
        return RandomPolicy(seed)
    if spec in NAMED:
        spec = str(CHECKPOINTS / f"{spec}.pt")
    if not Path(spec).is_file():
        raise SystemExit(f"unknown policy {spec!r}: give a checkpoint path or one of {list(NAMED)}")
    return CheckpointPolicy(spec)


def evaluate(policy, tasks_path: str, episodes: int, num_envs: int, max_steps: int = 10, progress=None) -> dict:
    """Run `episodes` test tasks (the first ones of the file) and return per-episode metrics."""
    from policy.maps import observation_tensors
    from taichi_cloth.env import ClothUnfoldVectorEnv
    envs = ClothUnfoldVectorEnv(min(num_envs, episodes), category=None, tasks=tasks_path,
                                resolution=policy.resolution, max_steps=max_steps, autoreset_mode="Disabled")
    if episodes > len(envs.tasks):
        raise SystemExit(f"{tasks_path} holds {len(envs.tasks)} tasks, fewer than --episodes {episodes}")
    B = envs.num_envs
    initial, final, best, improved, actions = [], [], [], 0, 0
    for start in range(0, episodes, B):
        n = min(B, episodes - start)
        mask = np.arange(B) < n
        task = np.where(mask, start + np.arange(B), 0)
        obs, info = envs.reset(options={"task_index": task, "reset_mask": mask})
        alive, cover = mask.copy(), info["coverage"].copy()
        top = cover.copy()
        while alive.any():
            views = policy.maps.views(*observation_tensors(obs))
            alive &= views.flat_valid.any(dim=1).numpy()  # no valid pick left: the episode ends
            if not alive.any():
                break
            index = torch.zeros(B, dtype=torch.long)
            keep = torch.as_tensor(alive)
            index[keep] = policy.act(views.select(keep))
            world = np.zeros((B, 4))
            world[alive] = policy.maps.decode(index[keep], views.select(keep))
            obs, reward, terminated, truncated, info = envs.step(world)
            improved += int(info["improved"][alive].sum())
            actions += int(alive.sum())
            cover = np.where(alive, info["coverage"], cover)
            top = np.maximum(top, cover)
            alive &= ~(terminated | truncated)
        initial += list(info["initial_coverage"][:n])
        final += list(cover[:n])
        best += list(top[:n])
        if progress is not None:
            progress.update(n)
    return {"initial": np.array(initial), "final": np.array(final), "best": np.array(best),
            "improved": improved, "actions": actions}


def summarise(result: dict) -> dict:
    final = result["final"]
    half_width = 1.96 * final.std(ddof=1) / math.sqrt(len(final)) if len(final) > 1 else float("nan")
    return {"episodes": len(final), "initial_coverage": float(result["initial"].mean()),
            "final_coverage": float(final.mean()), "final_coverage_ci95": float(half_width),
            "delta_coverage": float((final - result["initial"]).mean()),
            "percent_positive": 100.0 * result["improved"] / max(result["actions"], 1),
            "best_coverage": float(result["best"].mean()),
            "per_episode": {k: [round(float(v), 5) for v in result[k]] for k in ("initial", "final", "best")}}


def markdown(policy: str, rows: dict) -> str:
    head = "| policy | " + " | ".join(rows) + " |\n|---|" + "---|" * len(rows) + "\n"
    cells = [f"{100 * r['final_coverage']:.1f} / {100 * r['delta_coverage']:.1f} / {r['percent_positive']:.1f}"
             for r in rows.values()]
    best = [f"{100 * r['best_coverage']:.1f} (±{100 * r['final_coverage_ci95']:.1f})" for r in rows.values()]
    return (head + f"| {policy} | " + " | ".join(cells) + " |\n"
            + "| best coverage (95% CI of final) | " + " | ".join(best) + " |\n")


def main(argv=None) -> None:
    from tqdm import tqdm
    from taichi_cloth.sim import init_taichi
    from taichi_cloth.tasks import default_task_file
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help=f"a checkpoint path, or one of {', '.join(NAMED)}")
    parser.add_argument("--categories", default=",".join(CATEGORY_ORDER), help="comma separated")
    parser.add_argument("--episodes", type=int, default=50, help="test tasks per category")
    parser.add_argument("--tasks", default=None, help="a folder of <category>-test.npz files (default assets/tasks)")
    parser.add_argument("--num-envs", type=int, default=4, help="environments simulated together")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    categories = [c for c in args.categories.split(",") if c]
    unknown = [c for c in categories if c not in CATEGORY_ORDER]
    if unknown:
        raise SystemExit(f"unknown categories {unknown}; choose from {list(CATEGORY_ORDER)}")
    init_taichi("cpu", offline_cache=True)
    policy = load_policy(args.policy, args.seed)
    rows, started = {}, time.perf_counter()
    with tqdm(total=args.episodes * len(categories), unit="episode", desc=f"eval {policy.name}") as bar:
        for category in categories:
            path = Path(args.tasks) / f"{category}-test.npz" if args.tasks else default_task_file(category)
            rows[category] = summarise(evaluate(policy, str(path), args.episodes, args.num_envs, progress=bar))
    table = markdown(args.policy, rows)
    print("final / delta coverage / percent positive (%)\n" + table)
    out = {"policy": args.policy, "episodes": args.episodes, "wall_s": round(time.perf_counter() - started, 1),
           "categories": rows}
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
