"""Environment speed: pick-and-place actions per second, single env and vector env.

    python bench/env.py --json                      # CPU: single env, vector env B = 1, 2, 4, 8
    python bench/env.py --json --arch cuda --envs 1,8,64,256

Tasks: the shipped hard shirt test set (assets/tasks/shirt-test.npz, 1988 particles), observations
128 x 128, self-collision on. Every action picks a random particle of the cloth and places it
0.1-0.3 m away, towards the middle of the table, so each one simulates a full pick-and-place.
`actions_per_s` counts the actions of all environments; `step_wall_s` is the mean wall time of
one (vector) step. The first step of each configuration (kernel compilation) is not timed.
"""
import argparse
import json
import os
import time

import numpy as np

from taichi_cloth.env import ClothUnfoldEnv, ClothUnfoldVectorEnv
from taichi_cloth.sim import init_taichi
from taichi_cloth.tasks import default_task_file


def random_action(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pick a random particle of one cloth (N, 3), place it 0.1-0.3 m away towards the middle."""
    pick = x[rng.integers(len(x)), :2]
    angle = rng.uniform(0, 2 * np.pi)
    place = pick + rng.uniform(0.1, 0.3) * np.array([np.cos(angle), np.sin(angle)])
    return np.concatenate([pick, np.clip(0.8 * place, -0.5, 0.5)]).astype(np.float32)


def bench_single(tasks: str, steps: int) -> dict:
    env = ClothUnfoldEnv(category="shirt", tasks=tasks, max_steps=steps + 1)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(random_action(env.positions(), rng))  # compiles the kernels
    env.reset(seed=1)
    start = time.perf_counter()
    grasped = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(random_action(env.positions(), rng))
        grasped += info["grasped"]
        if terminated or truncated:
            env.reset()
    wall = time.perf_counter() - start
    return {"env": "single", "num_envs": 1, "steps": steps, "grasped": int(grasped),
            "step_wall_s": round(wall / steps, 3), "actions_per_s": round(steps / wall, 3)}


def bench_vector(tasks: str, num_envs: int, steps: int) -> dict:
    envs = ClothUnfoldVectorEnv(num_envs=num_envs, category="shirt", tasks=tasks, max_steps=steps + 1)
    rng = np.random.default_rng(0)

    def actions():
        return np.stack([random_action(x, rng) for x in envs.positions()])

    envs.reset(seed=0)
    envs.step(actions())  # compiles the kernels
    envs.reset(seed=100)
    start = time.perf_counter()
    grasped = 0
    for _ in range(steps):
        _, _, _, _, infos = envs.step(actions())
        grasped += int(infos["grasped"].sum())
    wall = time.perf_counter() - start
    return {"env": "vector", "num_envs": num_envs, "steps": steps, "grasped": grasped,
            "step_wall_s": round(wall / steps, 3),
            "actions_per_s": round(num_envs * steps / wall, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", default="cpu", help="cpu, cuda, gpu or auto")
    parser.add_argument("--envs", default="1,2,4,8", help="vector env sizes, comma separated")
    parser.add_argument("--steps", type=int, default=6, help="timed steps per configuration")
    parser.add_argument("--tasks", default=str(default_task_file("shirt")), help="shirt task file")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args()
    init_taichi(args.arch, offline_cache=True)
    results = [bench_single(args.tasks, args.steps)]
    results += [bench_vector(args.tasks, int(b), args.steps) for b in args.envs.split(",")]
    for r in results:
        r.update(arch=args.arch, cpu_count=os.cpu_count())
        print(json.dumps(r) if args.json else
              f"{r['env']:6s} B={r['num_envs']:<4d} {r['actions_per_s']:7.2f} actions/s "
              f"({r['step_wall_s']:.2f} s per step)")


if __name__ == "__main__":
    main()
