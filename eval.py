"""Evaluate policies with the paper's protocol: hard test tasks, at most 10 steps, masked argmax.

    python eval.py                                     # the shipped ClothPPO on the five shipped test sets
    python eval.py --policy random,pretrained,ppo-scratch,clothppo --json results.json --markdown results.md
    python eval.py --policy runs/clothppo-cpu/checkpoint.pt --categories shirt --episodes 20
    python eval.py --policy random,runs/flingbot-cpu/checkpoint.pt,clothppo --categories shirt  # a fling policy too
    python eval.py --policy pretrained,clothppo --categories shirt --visualise 3 --mp4   # outputs/eval/
    python eval.py --tasks my-pants.npz                # a task file of your own (python -m taichi_cloth.tasks)

Every policy sees the same tasks: the first `--episodes` of assets/tasks/<category>-test.npz (or of
the files --tasks names). Reported per category, as in the paper's Table 1: mean final coverage /
mean delta coverage (final - initial) / percent positive (share of actions that raised the
coverage); then the mean best coverage over each episode and a 95% confidence interval of the mean
final coverage. `--visualise` draws, for the tasks it names, a strip of the episode of every
policy (pick dot, place arrow, coverage) and its first step's action probabilities; `--mp4` adds
videos. The pick-and-place settings are those the first checkpoint was trained with (checkpoints
record them; the shipped ones were trained with the defaults, the slant), else the code's
defaults; --lay-distance overrides them (0: straight down). For one action space (--preset, or
the first checkpoint's) the numbers do not depend on --num-envs, --categories, --episodes or
--visualise: the random policy draws every task's episode from its own stream, seeded by (seed, task).
"""
import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from policy import figures
from policy.agent import action_scores
from policy.checkpoint import load_checkpoint, primitive_changes
from policy.episodes import NO_VALID_PICK, play_episodes
from policy.maps import ActionMapConfig, ActionMaps, MultiViews, make_maps
from policy.presets import PRESETS, action_maps, primitives_of
from policy.sampling import MaskedCategorical, uniform_valid
from policy.unet import UNet, UNetConfig
from taichi_cloth.cli import add_flags, param
from taichi_cloth.env import ClothUnfoldVectorEnv
from taichi_cloth.files import atomic_write, write_image, write_video
from taichi_cloth.garments import CATEGORIES
from taichi_cloth.primitive import FlingConfig, PickPlaceConfig
from taichi_cloth.sim import init_taichi
from taichi_cloth.tasks import DEFAULT_DIR, default_task_file, generate_command, load_tasks

CATEGORY_ORDER = ("shirt", "pants", "jumpsuit", "skirt", "dress")
CHECKPOINTS = Path(__file__).resolve().parent / "assets" / "checkpoints"
NAMED = ("random", "pretrained", "ppo-scratch", "clothppo")  # the shipped cpu-preset policies
NOT_SHIPPED = {  # the paper's rows without a shipped checkpoint yet, and the stage 1 flags that train each
    "flingbot": "--primitives fling --label coverage", "clothfunnels": "--primitives place,fling"}
LABELS = {"random": "random (masked uniform)", "flingbot": "FlingBot", "clothfunnels": "Cloth Funnels",
          "pretrained": "Cloth Funnels-P (stage 1, greedy)",
          "ppo-scratch": "PPO from scratch", "clothppo": "ClothPPO"}
RENDER_SIZE = 512  # episode pictures are rendered at this size, then cropped to the cloth


def describe_space(policy) -> str:
    c = policy.maps.config
    fling = f", fling {c.fling_pixels:g} px" if "fling" in policy.maps.primitives else ""
    return (f"{policy.resolution} px, {c.rotations} rotations x scales {','.join(f'{s:g}' for s in c.scales)}, "
            f"place {c.place_pixels:g} px{fling}, margin {c.margin}{'' if c.adaptive else ', fixed zoom'}")


class CheckpointPolicy:
    """Masked argmax over the checkpoint's value (stage 1) or logit (stage 2) maps."""

    def __init__(self, path: str | Path, device: str = "cpu"):
        ckpt = load_checkpoint(path)
        if "unet" not in ckpt or "maps" not in ckpt:
            raise ValueError(f"{path} is a training resume file, not a policy: evaluate the "
                             f"checkpoint.pt beside it")
        self.preset = ckpt["preset"]
        self.resolution = int(ckpt["config"]["resolution"])
        self.maps = make_maps(ActionMapConfig(**{**ckpt["maps"], "scales": tuple(ckpt["maps"]["scales"])}),
                              self.resolution, primitives=primitives_of(ckpt["config"]))
        self.unet = UNet(UNetConfig(**ckpt["unet"])).to(device).eval()
        try:
            self.unet.load_state_dict(ckpt["actor"])
        except RuntimeError as e:
            raise ValueError(f"checkpoint {path}: its weights do not fit the architecture it records "
                             f"({str(e).splitlines()[0]}); the file is damaged or edited, train it again") from e
        self.logit_scale = float(ckpt["config"].get("logit_scale", 1.0))
        self.pick_place = ckpt["pick_place"]  # the primitive's settings it was trained with
        self.fling = ckpt.get("fling")  # (files from before the fling have none)
        self.distribution = f"softmax({self.logit_scale:g} x score)"
        self.device = device

    def begin(self) -> None:
        """A new evaluation starts (nothing to reset: the policy is deterministic)."""

    def scores(self, views) -> torch.Tensor:
        with torch.no_grad():
            return action_scores(self.unet, views.to(self.device)).cpu()

    def act(self, views, tasks=None) -> torch.Tensor:
        return MaskedCategorical(self.scores(views), views.flat_valid.cpu()).argmax()

    def probabilities(self, views) -> torch.Tensor:
        """(B, R, S, H, W): the stage 2 sampling distribution, softmax(logit_scale x score) over valid
        actions; (B, P, R, S, H, W) over the maps of P primitives (MultiViews)."""
        probs = MaskedCategorical(self.logit_scale * self.scores(views), views.flat_valid.cpu()).probs
        if isinstance(views, MultiViews):
            return probs.reshape(len(probs), len(views.per_primitive), *views.per_primitive[0].valid.shape[1:])
        return probs.reshape(views.valid.shape)


class RandomPolicy:
    """Uniform over the valid actions of given action maps. Each task's episode draws from its own
    stream, seeded by (seed, task), so its actions do not depend on what else is evaluated."""
    distribution = "uniform over the valid actions"

    def __init__(self, maps, resolution: int, seed: int = 0, preset: str = "cpu"):
        self.maps, self.resolution, self.seed, self.preset = maps, int(resolution), int(seed), preset
        self.streams = {}

    @classmethod
    def of_preset(cls, preset: str = "cpu", seed: int = 0) -> "RandomPolicy":
        return cls(action_maps(PRESETS[preset]), PRESETS[preset]["resolution"], seed, preset)

    def begin(self) -> None:
        """A new evaluation starts: every task's stream starts again."""
        self.streams = {}

    def stream(self, task: int) -> torch.Generator:
        if task not in self.streams:
            state = np.random.SeedSequence([self.seed, int(task)]).generate_state(1)[0]
            self.streams[task] = torch.Generator().manual_seed(int(state))
        return self.streams[task]

    def act(self, views, tasks) -> torch.Tensor:
        valid = views.flat_valid.cpu()
        return torch.cat([uniform_valid(valid[k:k + 1]).sample(self.stream(int(t))) for k, t in enumerate(tasks)])

    def probabilities(self, views) -> torch.Tensor:
        valid = views.valid.cpu().float()
        return valid / valid.flatten(1).sum(dim=1).clamp(min=1)[:, None, None, None, None]


def load_policy(spec: str, device: str = "cpu"):
    """A shipped policy's name (assets/checkpoints/<name>.pt) or a checkpoint path."""
    path = CHECKPOINTS / f"{spec}.pt" if spec in NAMED else Path(spec)
    if spec in NAMED and not path.is_file():
        raise SystemExit(f"the shipped checkpoint {path} is missing: restore it (git checkout -- {path}) "
                         f"or train it with the commands in README.md")
    if spec in NOT_SHIPPED and not path.is_file():
        raise SystemExit(f"no {LABELS[spec]} checkpoint is shipped yet: train one with python train.py pretrain "
                         f"{NOT_SHIPPED[spec]} --name {spec}-cpu and pass --policy runs/{spec}-cpu/checkpoint.pt")
    if not path.is_file():
        raise SystemExit(f"unknown policy {spec!r}: give a checkpoint path or one of {list(NAMED)}")
    try:
        return CheckpointPolicy(path, device)
    except ValueError as e:
        raise SystemExit(str(e)) from e


def load_policies(specs: list[str], seed: int = 0, preset: str | None = None, device: str = "cpu") -> list:
    """The policies of one table, which share one action space: the preset's if given, else the
    first checkpoint's (else the cpu preset's). `random` samples that action space."""
    if preset is not None and preset not in PRESETS:
        raise SystemExit(f"unknown preset {preset!r}; choose from {list(PRESETS)}")
    loaded = {s: load_policy(s, device) for s in specs if s != "random"}
    if preset is not None or not loaded:
        reference, source = RandomPolicy.of_preset(preset or "cpu", seed), f"the {preset or 'cpu'!r} preset"
    else:
        first, policy = next(iter(loaded.items()))
        place = ActionMaps(policy.maps.config, policy.resolution, policy.maps.camera.workspace)  # random picks and places
        reference, source = RandomPolicy(place, policy.resolution, seed, policy.preset), f"checkpoint {first}"

    def space(p):  # the views and the pick-and-place maps; a fling's spacing is its policy's own
        return p.resolution, {k: v for k, v in asdict(p.maps.config).items() if k != "fling_pixels"}

    for spec, policy in loaded.items():
        if space(policy) != space(reference):
            fits = [name for name in PRESETS if space(RandomPolicy.of_preset(name)) == space(policy)]
            fix = (f"or with --preset {fits[0]} and policies of that preset" if fits else
                   "or with checkpoints of the same action space")
            raise SystemExit(
                f"checkpoint {spec} (preset {policy.preset!r}: {describe_space(policy)}) has another action "
                f"space than {source} ({describe_space(reference)}); one table compares policies on one "
                f"action space: evaluate it on its own, {fix}")
    return [reference if s == "random" else loaded[s] for s in specs]


def table_fling(policies: dict) -> FlingConfig:
    """The fling settings of one table: those the first fling checkpoint was trained with, else the code's."""
    first = next((p for p in policies.values() if "fling" in p.maps.primitives and getattr(p, "fling", None)), None)
    return FlingConfig() if first is None else FlingConfig(**first.fling)


def table_pick_place(policies: dict, lay_distance: float | None = None):
    """The pick-and-place settings of one table: those the first checkpoint was trained with, else
    (random alone) the code's defaults; `lay_distance` overrides that setting."""
    first = next((p for s, p in policies.items() if s != "random"), None)
    recorded = None if first is None else first.pick_place
    try:
        config = PickPlaceConfig(**recorded) if recorded else PickPlaceConfig()
        return config if lay_distance is None else replace(config, lay_distance=lay_distance)
    except (TypeError, ValueError) as e:
        raise SystemExit(f"pick-and-place settings {recorded} with lay_distance {lay_distance}: {e}") from e


def task_files(tasks: str | None, categories: list[str] | None, episodes: int) -> dict[str, Path]:
    """category -> test task file, each checked and holding at least `episodes` tasks. `tasks` is
    a folder of <category>-test.npz files (default assets/tasks/) or one task file, whose own
    category is used."""

    def check(path: Path, category: str | None):
        try:
            task_set = load_tasks(path, category)
        except (ValueError, FileNotFoundError) as e:
            raise SystemExit(str(e)) from e
        if len(task_set) < episodes:
            bigger = path.with_name(f"{path.stem}-{episodes}.npz")
            raise SystemExit(
                f"{path} holds {len(task_set)} tasks, fewer than --episodes {episodes}: pass --episodes "
                f"{len(task_set)}, or make a larger set with: {task_set.command(episodes, bigger)} "
                f"and pass --tasks {bigger}")
        return task_set

    if tasks is not None and Path(tasks).is_file():
        if categories and len(categories) > 1:
            raise SystemExit(f"--tasks {tasks} is one task file (one category): pass one category or a folder")
        return {check(Path(tasks), categories[0] if categories else None).garment.category: Path(tasks)}
    if tasks is not None and not Path(tasks).is_dir():
        raise SystemExit(f"--tasks {tasks}: no such task file or folder")
    files = {}
    for c in categories or list(CATEGORY_ORDER):
        files[c] = Path(tasks) / f"{c}-test.npz" if tasks else default_task_file(c)
        if not files[c].is_file():
            shipped = files[c].parent.resolve() == DEFAULT_DIR.resolve() and c in CATEGORY_ORDER
            restore = f"restore the shipped file (git checkout -- {files[c]}) or " if shipped else ""
            raise SystemExit(f"no {c} test tasks: {files[c]} not found; {restore}make them with: "
                             f"{generate_command(c, 'test', str(files[c]))}, or pick categories with --categories")
        check(files[c], c)  # another category's file under this name is a clear error
    return files


def evaluation_envs(policy, tasks_path, episodes: int, num_envs: int, max_steps: int = 10,
                    pick_place=None, fling=None) -> ClothUnfoldVectorEnv:
    """The environments `evaluate` plays `policy` in: its primitives, the given settings. Policies
    of the same resolution and primitives can share them: every episode starts from its task with
    its own random stream, so the results are those of fresh environments, and the simulator's
    kernels are compiled once instead of once per policy."""
    return ClothUnfoldVectorEnv(min(num_envs, episodes), category=None, tasks=tasks_path,
                                resolution=policy.resolution, max_steps=max_steps, autoreset_mode="Disabled",
                                render_resolution=RENDER_SIZE, pick_place=pick_place,
                                primitives=policy.maps.primitives, fling=fling)


def evaluate(policy, tasks_path, episodes: int, num_envs: int, max_steps: int = 10, progress=None,
             pictures: dict | None = None, pick_place=None, envs: ClothUnfoldVectorEnv | None = None,
             fling=None) -> dict:
    """Run the first `episodes` tasks of a file and return per-episode metrics. `pictures`, if
    given, maps task indices to empty lists; each receives one dict per step of that task's episode
    ({"frame", "world", "coverage", "index", "images", "mask"}: the state before the step, the
    action, and the policy's input), then {"frame", "coverage"} of the final state. `pick_place`,
    `fling`: the primitives' settings (a PickPlaceConfig, a FlingConfig; default the code's).
    `envs`: environments from `evaluation_envs` with the same arguments, left open for the next
    policy (default: made here and closed at the end)."""
    own = envs is None
    if own:
        envs = evaluation_envs(policy, tasks_path, episodes, num_envs, max_steps, pick_place, fling)
    elif envs.single_observation_space["rgb"].shape[0] != policy.resolution:
        raise ValueError(f"the environments render {envs.single_observation_space['rgb'].shape[0]}-pixel "
                         f"observations, the policy takes {policy.resolution}: make them with "
                         "evaluation_envs for this policy")
    elif envs.primitives != policy.maps.primitives:
        raise ValueError(f"the environments run {envs.primitives}, the policy acts with {policy.maps.primitives}: "
                         "make them with evaluation_envs for this policy")
    B, pictures = envs.num_envs, {} if pictures is None else pictures
    policy.begin()
    out = {k: [] for k in ("task", "initial", "final", "best", "steps", "end_reason")}
    improved = actions = 0
    for start in range(0, episodes, B):
        n = min(B, episodes - start)
        task = np.where(np.arange(B) < n, start + np.arange(B), 0)

        def choose(views, acting):
            index = torch.zeros(B, dtype=torch.long)
            keep = torch.as_tensor(acting)
            index[keep] = policy.act(views.select(keep), task[acting])
            return index, {}

        drawn = {b: pictures[int(task[b])] for b in range(n) if int(task[b]) in pictures}

        def draw(world, acting, kinds):
            """Before each step: the state and action of every drawn episode still going."""
            frames = envs.frames(world, kinds)
            for b, steps in drawn.items():
                if acting[b]:
                    steps.append({"frame": frames[b], "world": world[b]})

        records, _, initial = play_episodes(envs, policy.maps, choose, task, reset_mask=np.arange(B) < n,
                                            before_step=draw if drawn else None)
        final, best, steps = initial.copy(), initial.copy(), np.zeros(B, dtype=int)
        reason = np.full(B, NO_VALID_PICK, dtype=object)  # stays so for an episode with no valid first pick
        for r in records:
            a = r["acting"]
            final = np.where(a, r["coverage"], final)
            best = np.where(a, np.maximum(best, r["coverage"]), best)
            steps += a
            reason = np.where(a & (r["terminated"] | r["truncated"]), r["end_reason"], reason)
            improved += int(r["improved"][a].sum())
            actions += int(a.sum())
        if drawn:  # an ended episode takes no more steps: this is the state it ended in
            frames = envs.frames(np.full((B, 4), np.nan))
        for b, pics in drawn.items():
            pics.append({"frame": frames[b]})
            for picture, r in zip(pics, [r for r in records if r["acting"][b]]):
                picture.update(coverage=float(r["coverage_before"][b]), index=int(r["index"][b]),
                               images=r["images"][b:b + 1], mask=r["mask"][b:b + 1])
            pics[-1]["coverage"] = float(final[b])
        for key, value in (("task", task), ("initial", initial), ("final", final), ("best", best),
                           ("steps", steps), ("end_reason", reason)):
            out[key] += list(value[:n])
        if progress is not None:
            progress.update(n)
    if own:
        envs.close()
    result = {k: np.array(v) for k, v in out.items() if k != "end_reason"}
    return {**result, "end_reason": [str(r) for r in out["end_reason"]], "improved": improved, "actions": actions}


def ci95(values: np.ndarray) -> float | None:
    """Half-width of the normal 95% confidence interval of the mean (None for one value)."""
    return float(1.96 * values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None


def summarise(result: dict) -> dict:
    final = result["final"]
    per_episode = {k: [round(float(v), 5) for v in result[k]] for k in ("initial", "final", "best")}
    for key in ("task", "steps", "end_reason"):
        if key in result:
            per_episode[key] = [v if isinstance(v, str) else int(v) for v in result[key]]
    return {"episodes": len(final), "initial_coverage": float(result["initial"].mean()),
            "final_coverage": float(final.mean()),
            "final_coverage_ci95": ci95(final),
            "delta_coverage": float((final - result["initial"]).mean()),
            "percent_positive": 100.0 * result["improved"] / max(result["actions"], 1),
            "best_coverage": float(result["best"].mean()), "per_episode": per_episode}


def label(spec: str) -> str:
    return LABELS.get(spec, spec)


def short_names(specs: list[str]) -> dict[str, str]:
    """File-name stems of the policies: the shipped names, else the checkpoint's file name, with
    its folder when two share one (every run writes checkpoint.pt)."""
    stems = {s: s if s in NAMED else Path(s).stem for s in specs}
    clash = {v for v in stems.values() if list(stems.values()).count(v) > 1}
    names = {s: f"{Path(s).parent.name}-{v}" if v in clash and Path(s).parent.name else v for s, v in stems.items()}
    return {s: n if list(names.values()).count(n) == 1 else f"{n}-{k}" for k, (s, n) in enumerate(names.items())}


def markdown(table: dict, episodes: int) -> str:
    """table: policy -> category -> summary. The paper's Table 1 layout, then best coverage and CI."""
    first = next(iter(table.values()))
    categories = list(first)
    head = "| policy | " + " | ".join(categories) + " |\n|---|" + "---|" * len(categories) + "\n"
    start = " | ".join(f"{100 * first[c]['initial_coverage']:.1f}" for c in categories)
    lines = [f"Final / delta coverage / percent positive, %; {episodes} hard test tasks per category.\n",
             head + f"| initial coverage | {start} |"]
    for spec, rows in table.items():
        lines.append(f"| {label(spec)} | " + " | ".join(
            f"{100 * r['final_coverage']:.1f} / {100 * r['delta_coverage']:.1f} / {r['percent_positive']:.1f}"
            for r in rows.values()) + " |")
    lines.append("\nMean best coverage over the episode, and the 95% confidence interval of the mean final "
                 "coverage, %.\n")
    lines.append(head.rstrip("\n"))
    for spec, rows in table.items():
        lines.append(f"| {label(spec)} | " + " | ".join(
            f"best {100 * r['best_coverage']:.1f}, final "
            + ("±n/a" if r["final_coverage_ci95"] is None else f"±{100 * r['final_coverage_ci95']:.1f}")
            for r in rows.values()) + " |")
    specs = list(table)
    if len(specs) > 1 and all("per_episode" in r for rows in table.values() for r in rows.values()):
        lines.append("\nPaired over the same tasks, each policy against the one above it: mean difference of the "
                     "final coverage, points (95% interval; tasks where it ended higher).\n")
        lines.append(head.replace("| policy |", "| pair |").rstrip("\n"))
        for above, below in zip(specs, specs[1:]):
            cells = []
            for c in categories:
                d = 100 * (np.array(table[below][c]["per_episode"]["final"])
                           - np.array(table[above][c]["per_episode"]["final"]))
                ci = "" if len(d) < 2 else f" ±{ci95(d):.1f}"
                cells.append(f"{d.mean():+.1f}{ci} ({int((d > 0).sum())}/{len(d)})")
            lines.append(f"| {label(below)} − {label(above)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def save_pictures(pictures: dict, category: str, out_dir: Path, policies: dict, mp4: bool) -> list[Path]:
    """pictures: policy spec -> task -> steps (see `evaluate`); policies: spec -> policy. Writes
    one strip per task (a row per policy), one probability figure per policy and task (its first
    step) and, with `mp4`, a video per policy and task; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names, written = short_names(list(pictures)), []
    for t in sorted({t for per_task in pictures.values() for t in per_task}):
        box = figures.cloth_box([s["frame"] for per_task in pictures.values() for s in per_task[t]])
        strips = [figures.episode_strip(per_task[t], f"{label(spec)}: {category} task {t}", box)
                  for spec, per_task in pictures.items()]
        written.append(write_image(figures.stack_rows(strips), out_dir / f"{category}-task{t}.png"))
        for spec, per_task in pictures.items():
            policy, steps = policies[spec], per_task[t]
            if len(steps) > 1:
                first = steps[0]
                views = policy.maps.views(first["images"], first["mask"])
                probs = policy.probabilities(views)[0]
                title = f"{label(spec)}, {category} task {t}, step 0: {policy.distribution}"
                if isinstance(views, MultiViews):  # a figure per primitive, the chosen action on its own
                    k, within = policy.maps.split(torch.tensor([first["index"]]))
                    for p, maps in enumerate(policy.maps.maps):
                        figure = figures.probability_figure(
                            maps, first["images"][0], views.per_primitive[p], probs[p],
                            int(within[0]) if int(k[0]) == p else None, first["world"], f"{title}, {maps.primitive}")
                        written.append(write_image(
                            figure, out_dir / f"{category}-task{t}-{names[spec]}-probabilities-{maps.primitive}.png"))
                else:
                    figure = figures.probability_figure(policy.maps, first["images"][0], views, probs, first["index"],
                                                        first["world"], title)
                    written.append(write_image(figure, out_dir / f"{category}-task{t}-{names[spec]}-probabilities.png"))
            if mp4:
                frames = figures.episode_panels(steps, box, 2 * figures.FRAME_SIZE)
                # the end state is shown twice as long as the steps
                written.append(write_video(frames + frames[-1:], out_dir / f"{category}-task{t}-{names[spec]}.mp4",
                                           fps=1.0))
    return written


# ---------------------------------------------------------------------------------- main

@dataclass
class Args:
    policy: str = param("clothppo", f"comma separated: checkpoint paths or {', '.join(NAMED)}")
    categories: str | None = param(None, f"comma separated (default the five: {','.join(CATEGORY_ORDER)}, or the --tasks file's)")
    episodes: int = param(50, "test tasks per category (the first ones)")
    tasks: str | None = param(None, "a task file, or a folder of <category>-test.npz (default assets/tasks)")
    num_envs: int = param(4, "environments simulated together")
    max_steps: int = param(10, "steps per episode (the paper: 10)")
    preset: str | None = param(None, "action space of the table and the random policy (default: the first checkpoint's)")
    seed: int = param(0, "seed of the random policy")
    lay_distance: float | None = param(None, "the primitive's slanted descent, m (default: what the first checkpoint was trained with)")
    arch: str = param("cpu", "Taichi backend of the simulator: cpu, cuda or auto")
    device: str = param("cpu", "torch device of the networks: cpu or cuda")
    json: str | None = param(None, "write the results, per episode too, to this file")
    markdown: str | None = param(None, "write the tables to this Markdown file")
    visualise: str = param("", "comma separated task indices to draw (episode strips, probability maps)")
    mp4: bool = param(False, "with --visualise: an MP4 of every drawn episode")
    out: str = param("outputs/eval", "folder of the pictures and videos")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(parser, Args)
    args = parser.parse_args(argv)
    if args.arch not in ("cpu", "cuda", "auto"):
        raise SystemExit(f"--arch must be cpu, cuda or auto, got {args.arch!r}")
    for name in ("episodes", "num_envs", "max_steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    try:
        args.draw = [int(t) for t in args.visualise.split(",") if t.strip()]
    except ValueError:
        raise SystemExit(f"--visualise takes task indices like 0,3,7, got {args.visualise!r}")
    if any(t < 0 or t >= args.episodes for t in args.draw):
        raise SystemExit(f"--visualise {args.visualise}: task indices must be among the {args.episodes} "
                         f"evaluated (0-{args.episodes - 1})")
    if args.mp4 and not args.draw:
        raise SystemExit("--mp4 records the episodes --visualise names: pass --visualise too, e.g. --visualise 0")
    args.categories = [c for c in (args.categories or "").split(",") if c] or None
    unknown = [c for c in args.categories or [] if c not in CATEGORIES]
    if unknown:
        raise SystemExit(f"unknown categories {unknown}; choose from {list(CATEGORIES)}")
    args.policies = [p for p in args.policy.split(",") if p]
    if not args.policies:
        raise SystemExit(f"--policy needs at least one policy, got {args.policy!r}")
    if len(set(args.policies)) != len(args.policies):
        raise SystemExit(f"--policy lists a policy twice: {args.policy!r}")
    try:
        torch.device(args.device)
    except RuntimeError as e:
        raise SystemExit(f"--device {args.device!r} is not a torch device ({e}); use cpu or cuda") from e
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    files = task_files(args.tasks, args.categories, args.episodes)
    init_taichi(args.arch, offline_cache=True)
    policies = dict(zip(args.policies, load_policies(args.policies, args.seed, args.preset, args.device)))
    pick_place, fling = table_pick_place(policies, args.lay_distance), table_fling(policies)
    primitive = asdict(pick_place)
    for spec, policy in policies.items():
        if spec == "random":
            continue
        played = {"pick_place": policy.pick_place, "fling": policy.fling}
        for name, changed in primitive_changes(played, {"pick_place": primitive, "fling": asdict(fling)},
                                               policy.maps.primitives).items():
            print(f"note: {spec} was trained with other {name} settings than this table's ({changed})",
                  file=sys.stderr)
    table, started = {}, time.perf_counter()
    with tqdm(total=args.episodes * len(files) * len(policies), unit="episode") as bar:
        for category, path in files.items():
            pictures, envs = {}, {}  # envs: one set per resolution and primitives, shared by the policies
            for spec, policy in policies.items():
                bar.set_description(f"{spec} on {category}")
                pictures[spec] = {t: [] for t in args.draw}
                kind = (policy.resolution, policy.maps.primitives)
                if kind not in envs:
                    envs[kind] = evaluation_envs(policy, path, args.episodes, args.num_envs, args.max_steps,
                                                 pick_place, fling)
                result = evaluate(policy, path, args.episodes, args.num_envs, args.max_steps, bar, pictures[spec],
                                  pick_place, envs[kind], fling)
                table.setdefault(spec, {})[category] = summarise(result)
            for shared in envs.values():
                shared.close()
            if args.draw:
                for p in save_pictures(pictures, category, Path(args.out), policies, args.mp4):
                    tqdm.write(f"wrote {p}")
    text = markdown(table, args.episodes)
    print(text)
    out = {"policies": args.policies, "episodes": args.episodes, "max_steps": args.max_steps, "seed": args.seed,
           "num_envs": args.num_envs, "tasks": {c: str(p) for c, p in files.items()}, "pick_place": primitive,
           "fling": asdict(fling),
           "wall_s": round(time.perf_counter() - started, 1), "results": table}
    for path, content in ((args.json, json.dumps(out, indent=1)), (args.markdown, text)):
        if path:  # written whole or not at all
            atomic_write(path, lambda f: f.write(content), mode="w")
    return out


if __name__ == "__main__":
    main()
