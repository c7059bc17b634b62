"""The GPU figures in one short run: the CUDA backend's physics next to the CPU's
per_stage solver on the same scene, then batched pick-and-place throughput of the default shirt.

    python bench/gpu.py --json                                   # on a machine with CUDA
    python bench/gpu.py --json --arch cpu --batches 1,2          # the same code on the CPU (a dry run)
    python bench/gpu.py --json --arch gpu --category towel --spacing 0.05 --batches ""   # any GPU backend

Rows:
- `physics`: two garments (`--category`, default the shirt) in the per_stage solver (one launch
  per stage, the GPU's), dropped from 0.3 m for 60 frames, then one pick-and-place each; the
  largest and the median distance between this arch's particles and those of the same run on the
  CPU's per_stage solver (a subprocess), after the drop and after the action, and the frames each
  took. Backends round floats differently, so the two may agree after the drop and drift apart
  during the action (a contact resolved a little differently can flip a fold). The row also
  reports whether the positions are finite and the lowest height (the table is z = 0).
- `throughput`: B shirts in one simulator (the arch's default solver), each a pick-and-place of
  its own (picks and places up to 5 cm apart), best of two after a warm-up that compiles:
  `actions_per_s` = B / wall time of the batch (the target on a GPU: 100 actions/s or more
  with B = 256).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import taichi as ti

from taichi_cloth.garments import CATEGORIES, DEFAULT_SPACING, make_garment
from taichi_cloth.primitive import pick_and_place
from taichi_cloth.sim import ClothSim, init_taichi

PICK, PLACE = np.array([0.2, 0.05]), np.array([-0.1, 0.05])  # bench/sim.py's shirt action


def dropped(garment, height=0.3):
    """The rest pose `height` m up: bench/sim.py's drop start."""
    x = garment.rest_positions.copy()
    x[:, 2] += height
    return x


def physics_run(garment) -> dict:
    """Drop two garments, then one pick-and-place each; positions after each stage."""
    sim = ClothSim(garment, batch=2, solver="per_stage")
    sim.reset(dropped(garment))
    sim.step(60)
    dropped_x = sim.positions()
    # each cloth's particle nearest to bench/sim.py's pick point (a coarse cloth may have none within
    # the grasp radius of the point itself)
    picks = np.stack([x[np.argmin(np.linalg.norm(x[:, :2] - PICK, axis=1)), :2] for x in dropped_x])
    result = pick_and_place(sim, picks.astype(np.float64), np.stack([PLACE, PLACE + [0.0, 0.05]]))
    return {"dropped": dropped_x, "placed": sim.positions(), "frames": result["frames"].astype(np.int64)}


def physics_row(arch: str, args) -> dict:
    garment = make_garment(args.category, spacing=args.spacing)
    here = physics_run(garment)
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "cpu.npz")
        subprocess.run([sys.executable, __file__, "--arch", "cpu", "--category", args.category,
                        "--spacing", str(garment.spacing), "--reference", path],
                       check=True, stdout=subprocess.DEVNULL)  # keep Taichi's banner out of the JSON
        with np.load(path, allow_pickle=False) as saved:
            cpu = dict(saved)
    dropped_apart = np.linalg.norm(here["dropped"] - cpu["dropped"], axis=-1)
    placed_apart = np.linalg.norm(here["placed"] - cpu["placed"], axis=-1)
    return {"scene": "physics", "arch": arch, "category": args.category, "spacing": garment.spacing,
            "particles": garment.n_particles,
            "finite": bool(np.isfinite(here["placed"]).all()),
            "lowest_z": round(float(here["placed"][..., 2].min()), 5),
            "max_deviation_m_after_drop": float(dropped_apart.max()),
            "max_deviation_m_after_action": float(placed_apart.max()),
            "median_deviation_m_after_action": float(np.median(placed_apart)),
            "frames": here["frames"].tolist(), "frames_cpu": cpu["frames"].tolist()}


def throughput_row(arch: str, batch: int) -> dict:
    garment = make_garment("shirt")
    sim = ClothSim(garment, batch=batch)
    rng = np.random.default_rng(0)
    picks = PICK + rng.uniform(-0.05, 0.05, (batch, 2))
    places = PLACE + rng.uniform(-0.05, 0.05, (batch, 2))
    pick_and_place(sim, picks, places)  # compile
    walls, frames = [], None
    for _ in range(2):
        sim.reset()
        start = time.perf_counter()
        frames = pick_and_place(sim, picks, places)["frames"]
        walls.append(time.perf_counter() - start)
    wall = min(walls)
    return {"scene": "throughput", "arch": arch, "solver": sim.solver, "envs": batch,
            "particles": garment.n_particles, "pick_place_wall_s": round(wall, 3),
            "actions_per_s": round(batch / wall, 2), "frames_max": int(frames.max())}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", default="cuda", choices=["cpu", "cuda", "gpu"],
                        help="cuda (an error without CUDA); gpu: Taichi's choice of CUDA, Vulkan or Metal, "
                             "else the CPU; cpu: a dry run")
    parser.add_argument("--batches", default="1,16,64,256", help="shirts per simulator, comma separated")
    parser.add_argument("--category", default="shirt", choices=CATEGORIES, help="garment of the physics row")
    parser.add_argument("--spacing", type=float, default=DEFAULT_SPACING, help="its particle spacing, m")
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    parser.add_argument("--reference", default=None, help=argparse.SUPPRESS)  # internal: the CPU run
    args = parser.parse_args()
    init_taichi(args.arch, offline_cache=True)
    arch = ti.lang.impl.current_cfg().arch.name
    if args.reference:
        np.savez(args.reference, **physics_run(make_garment(args.category, spacing=args.spacing)))
        return
    rows = [physics_row(arch, args)]
    rows += [throughput_row(arch, int(b)) for b in args.batches.split(",") if b]
    for row in rows:
        print(json.dumps(row) if args.json else row, flush=True)


if __name__ == "__main__":
    main()
