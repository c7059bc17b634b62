"""The paper's three training figures, one command each: the stage 2 runs a figure needs (cpu
preset, on shirts, with train.py), then a PNG of their curves drawn with policy/figures.py.

    python -m policy.experiments scratch --seeds 0,1,2    # ClothPPO against PPO from scratch: best coverage
    python -m policy.experiments reward --seeds 0,1,2     # the threshold, over and immediate rewards
    python -m policy.experiments scaling --seeds 0,1,2    # the critic loss with and without reward scaling
    python -m policy.experiments reward --total-steps 300 --seeds 0   # a shorter budget (the figure says so)
    python -m policy.experiments scaling -- --num-envs 2  # flags after -- go to every train.py run
    python -m policy.experiments reward --variants over   # one variant (say, on another machine)

Each variant is one train.py stage 2 run per seed, in runs/<experiment>/<variant>-s<seed>, from the
shipped stage 1 checkpoint (`--init`) unless it is PPO from scratch. A run that has reached the
budget is kept and a killed one resumed, so a stopped command picks up where it was; a run started
with other settings is refused. The figure
has one panel per key and one line per variant: the mean over the seeds at the first seed's logged
steps (each seed interpolated there), raw (faint) and smoothed with weight 0.2 (bold), as the paper
draws them, shaded from the lowest seed to the highest; the JSON beside it holds every curve, per
seed too.
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from policy import figures
from policy.checkpoint import load_checkpoint
from policy.presets import PRESETS
from taichi_cloth.files import atomic_write, write_image

ROOT = Path(__file__).resolve().parent.parent
SMOOTHING = 0.2  # the paper's curves: raw and smoothed with this weight
EXPERIMENTS = {
    "scratch": {"title": "ClothPPO against PPO from scratch",
                "keys": ["charts/coverage_best", "charts/coverage_final"],
                "variants": {"ClothPPO": [], "PPO from scratch": ["--init", "none"]}},
    "reward": {"title": "reward ablation",
               "keys": ["charts/episodic_return", "losses/entropy", "charts/coverage_best"],
               "variants": {name: ["--reward", name] for name in ("threshold", "over", "immediate")}},
    "scaling": {"title": "reward scaling",
                "keys": ["losses/value_loss", "charts/coverage_best"],
                "variants": {"with reward scaling": [], "without": ["--no-reward-scaling"]}},
}


def run_name(experiment: str, variant: str, seed: int) -> str:
    return f"{experiment}/{variant.replace(' ', '-')}-s{seed}"


RECORD = "experiment.json"  # in each run's folder: the settings it was started with


def settings(experiment: str, variant: str, seed: int, args, extra: list[str]) -> dict:
    """What a run is started with, as its folder records it (RECORD)."""
    return {"seed": seed, "init": str(args.init), "train_flags": [*extra, *EXPERIMENTS[experiment]["variants"][variant]]}


def run_state(run_dir: Path, wanted: dict, total_steps: int) -> str:
    """"done" (it has reached the budget), "resume" (a killed run) or "new"; a run started with other
    settings (another --init, other train.py flags, a larger budget) is refused, not mixed into the figure."""
    if not (run_dir / "checkpoint.pt").is_file():
        return "new"
    recorded = json.loads((run_dir / RECORD).read_text()) if (run_dir / RECORD).is_file() else None
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    if recorded != wanted or ckpt["config"]["total_steps"] > total_steps:
        raise SystemExit(f"{run_dir} was trained with other settings ({recorded}, {ckpt['config']['total_steps']} "
                         f"steps) than this command's ({wanted}, {total_steps} steps): remove it, or pass "
                         "another --runs-dir")
    return "done" if ckpt["step"] >= total_steps else "resume"


def train_command(experiment: str, variant: str, seed: int, args, extra: list[str]) -> list[str] | None:
    """The train.py command of one run, None if it has reached the budget (a killed one resumes)."""
    name = run_name(experiment, variant, seed)
    run_dir, wanted = Path(args.runs_dir) / name, settings(experiment, variant, seed, args, extra)
    state = run_state(run_dir, wanted, args.total_steps)
    if state == "done":
        return None
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(run_dir / RECORD, lambda f: f.write(json.dumps(wanted)), mode="w")
    return [sys.executable, str(ROOT / "train.py"), "ppo", "--preset", "cpu", "--seed", str(seed), "--name", name,
            "--runs-dir", str(args.runs_dir), "--total-steps", str(args.total_steps), "--init", str(args.init),
            *wanted["train_flags"], *(["--resume"] if state == "resume" else [])]


def mean_curves(runs: list[Path], key: str) -> dict | None:
    """The seeds' curves of `key` and their mean at the first seed's steps (None if none logged it)."""
    curves = [figures.read_scalars(run, [key]).get(key) for run in runs]
    curves = [c for c in curves if c is not None and len(c[0])]
    if not curves:
        return None
    steps = curves[0][0]
    at = np.array([np.interp(steps, x, y) for x, y in curves])
    return {"steps": steps.tolist(), "mean": at.mean(axis=0).tolist(), "min": at.min(axis=0).tolist(),
            "max": at.max(axis=0).tolist(),
            "per_seed": [{"steps": x.tolist(), "values": y.tolist()} for x, y in curves]}


def draw(experiment: str, curves: dict, subtitle: str) -> np.ndarray:
    """One panel per key, one line per variant (its mean over the seeds)."""
    panels = []
    for key in EXPERIMENTS[experiment]["keys"]:
        series = [(variant, *(np.array(c[key][k]) for k in ("steps", "mean", "min", "max")))
                  for variant, c in curves.items() if c.get(key)]
        panels.append(figures.line_plot(key, series, weight=SMOOTHING))
    body = np.concatenate(panels, axis=1)
    return np.concatenate([figures.title_band(body.shape[1], subtitle), body], axis=0)


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", choices=sorted(EXPERIMENTS), help="which figure")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds, comma separated")
    parser.add_argument("--variants", default=None, help="only these of the experiment's variants, comma separated "
                                                          "(default all; the figure draws the runs found of the others)")
    parser.add_argument("--total-steps", type=int, default=PRESETS["cpu"]["total_steps"]["ppo"],
                        help="environment steps of every run (default: the cpu preset's stage 2)")
    parser.add_argument("--init", default=str(ROOT / "assets" / "checkpoints" / "pretrained.pt"),
                        help="the stage 1 checkpoint ClothPPO's runs start from")
    parser.add_argument("--runs-dir", default="runs", help="where the runs are written")
    parser.add_argument("--out", default=None, help="the PNG (default outputs/<experiment>.png; its JSON beside it)")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds takes integers like 0,1,2, got {args.seeds!r}")
    if not seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"--seeds needs distinct seeds, got {args.seeds!r}")
    if args.total_steps < 1:
        raise SystemExit(f"--total-steps must be a positive integer, got {args.total_steps}")
    if not Path(args.init).is_file():
        raise SystemExit(f"--init {args.init}: no such stage 1 checkpoint; train one with: python train.py pretrain")
    spec = EXPERIMENTS[args.experiment]
    chosen = list(spec["variants"]) if args.variants is None else [v for v in args.variants.split(",") if v]
    unknown = [v for v in chosen if v not in spec["variants"]]
    if unknown or not chosen:
        raise SystemExit(f"--variants {args.variants!r}: {args.experiment}'s variants are {', '.join(spec['variants'])}")
    for variant in chosen:
        for seed in seeds:
            command = train_command(args.experiment, variant, seed, args, extra)
            if command is None:
                print(f"{run_name(args.experiment, variant, seed)}: done, kept", flush=True)
                continue
            print(" ".join(command[1:]), flush=True)
            if subprocess.run(command).returncode != 0:
                raise SystemExit(f"the run {run_name(args.experiment, variant, seed)} failed (its output is above); "
                                 "run the command again to resume it")
    def run_dir(variant, seed):
        return Path(args.runs_dir) / run_name(args.experiment, variant, seed)

    # the variants not run now are drawn where every seed's run is done with this command's settings
    found = [v for v in spec["variants"] if v in chosen or all(
        run_state(run_dir(v, s), settings(args.experiment, v, s, args, extra), args.total_steps) == "done"
        for s in seeds)]
    curves = {variant: {key: mean_curves([run_dir(variant, s) for s in seeds], key) for key in spec["keys"]}
              for variant in found}
    budget = PRESETS["cpu"]["total_steps"]["ppo"]
    subtitle = (f"{spec['title']}: mean of seeds {','.join(map(str, seeds))}, {args.total_steps} steps each"
                + ("" if args.total_steps == budget else f" (the cpu preset: {budget})")
                + f"; raw and smoothed {SMOOTHING}")
    out = Path(args.out or f"outputs/{args.experiment}.png")
    write_image(draw(args.experiment, curves, subtitle), out)
    result = {"experiment": args.experiment, "seeds": seeds, "total_steps": args.total_steps, "init": args.init,
              "train_flags": extra, "curves": curves}
    atomic_write(out.with_suffix(".json"), lambda f: f.write(json.dumps(result)), mode="w")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return result


if __name__ == "__main__":
    main()
