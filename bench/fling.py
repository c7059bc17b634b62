"""The dual-arm fling on the shipped hard test tasks: what one fling does and what it costs.

    python bench/fling.py --json fling.json
    python bench/fling.py --categories shirt --tasks 8 --crossings 2
    python bench/fling.py --tasks 4 --picture assets/fling.png

Each task's pile is flung once with the default `FlingConfig`, grasped at the two ends of the pile
along its longest horizontal axis (a hand-written choice, not a policy). One JSON object per
category: coverage before and after, the frames simulated, the width pulled to, the wall time of
one fling of one cloth alone and of all `--tasks` side by side in one batched ClothSim (which must
give the same positions, bit for bit: `mismatches`), each after a first run that compiles.
`--crossings K`: on the first K tasks, also the particles that passed through a triangle of the
cloth (`mesh.layer_crossings`), every substep, in the fling and in a pick-and-place of the same
pile (from the first end 0.2 m further out along the axis), per substep. `--picture F`: a PNG of
each category's first PICTURE_TASKS tasks before (top) and after (bottom) the fling, the grasps
drawn on the piles.
"""
import argparse
import importlib.util
import json
import time
from pathlib import Path

import cv2
import numpy as np

from taichi_cloth.env import CATEGORY_COLOURS, draw_action
from taichi_cloth.files import atomic_write, write_image
from taichi_cloth.garments import CATEGORIES
from taichi_cloth.primitive import FlingConfig, PickPlaceConfig, fling, pick_and_place
from taichi_cloth.render import Renderer, flat_area
from taichi_cloth.sim import ClothSim, init_taichi
from taichi_cloth.tasks import default_task_file, load_tasks

PLACE_REACH = 0.2  # m, how far out the comparison pick-and-place carries the first end
PICTURE_TASKS, PICTURE_SIZE = 4, 160  # tasks per category in --picture, pixels per image


def pile_ends(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two ends of a pile (N, 3) along its longest horizontal axis."""
    centred = x[:, :2] - x[:, :2].mean(axis=0)
    along = centred @ np.linalg.svd(centred, full_matrices=False)[2][0]
    return x[along.argmax(), :2].astype(np.float64), x[along.argmin(), :2].astype(np.float64)


def crossings_per_substep(tasks, x: np.ndarray, primitive: str) -> dict:
    """Crossings in one fling (or the comparison pick-and-place) of pile x, counted every substep."""
    spec = importlib.util.spec_from_file_location("falls", Path(__file__).with_name("falls.py"))
    falls = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(falls)
    sim = falls.CountingSim(tasks.garment, 1, falls.frame_per_substep(tasks.sim_config))
    sim.reach = falls.REACH
    sim.reset(x)
    a, b = pile_ends(x)
    if primitive == "fling":  # the same caps in time as the default's, counted in substeps
        config = FlingConfig()
        n = tasks.sim_config.substeps
        fling(sim, a[None], b[None], FlingConfig(max_hang_frames=n * config.max_hang_frames,
                                                 max_settle_frames=n * config.max_settle_frames))
    else:
        place = a + PLACE_REACH * (a - b) / max(np.linalg.norm(a - b), 1e-9)
        config = PickPlaceConfig()
        pick_and_place(sim, a[None], place[None], PickPlaceConfig(
            max_settle_frames=tasks.sim_config.substeps * config.max_settle_frames))
    return {"crossings": sim.crossings, "substeps": sim.frames,
            "per_substep": round(sim.crossings / max(sim.frames, 1), 4)}


def picture_rows(tasks, before: np.ndarray, after: np.ndarray, picks_a, picks_b, cover_before, cover_after
                 ) -> np.ndarray:
    """Before (grasps drawn) over after, side by side for the first PICTURE_TASKS tasks."""
    g = tasks.garment
    k = min(PICTURE_TASKS, len(before))
    renderer = Renderer(g.faces, g.n_particles, k, PICTURE_SIZE, layer=g.layer,
                        colour=CATEGORY_COLOURS.get(g.category, CATEGORY_COLOURS["shirt"]))
    rows = []
    for x, covers, drawn in ((before, cover_before, True), (after, cover_after, False)):
        rgb = renderer.render(np.asarray(x[:k], dtype=np.float32))["rgb"].copy()
        for b in range(k):
            if drawn:
                draw_action(rgb[b], renderer.camera, np.concatenate([picks_a[b], picks_b[b]]), "fling")
            label = f"{g.category} {b}: {100 * covers[b]:.0f}%"
            cv2.putText(rgb[b], label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate(list(rgb), axis=1))
    renderer.close()
    return np.concatenate(rows, axis=0)


def measure(category: str, n: int, n_crossings: int, picture: bool = False) -> dict:
    tasks = load_tasks(default_task_file(category), category)
    n = min(n, len(tasks))
    g, x0 = tasks.garment, tasks.positions[:n]
    renderer = Renderer(g.faces, g.n_particles, n, 128)
    area = flat_area(g.rest_positions, g.faces)
    ends = [pile_ends(x) for x in x0]
    picks_a, picks_b = np.array([e[0] for e in ends]), np.array([e[1] for e in ends])

    alone = ClothSim(g, 1, tasks.sim_config)
    alone.reset(x0[0])
    fling(alone, picks_a[:1], picks_b[:1])  # compiles
    seconds, final = [], []
    for b in range(n):
        alone.reset(x0[b])
        start = time.perf_counter()
        fling(alone, picks_a[b:b + 1], picks_b[b:b + 1])
        seconds.append(time.perf_counter() - start)
        final.append(alone.positions()[0])

    sim = ClothSim(g, n, tasks.sim_config)
    sim.reset(x0)
    fling(sim, picks_a, picks_b)  # compiles
    sim.reset(x0)
    before = renderer.coverage(sim.x, area)
    start = time.perf_counter()
    result = fling(sim, picks_a, picks_b)
    batch_seconds = time.perf_counter() - start
    after = renderer.coverage(sim.x, area)
    mismatches = int(sum(not np.array_equal(sim.positions()[b], final[b]) for b in range(n)))
    row = {"category": category, "tasks": n, "particles": g.n_particles,
           "coverage_before": round(float(before.mean()), 4), "coverage_after": round(float(after.mean()), 4),
           "raised": int((after > before).sum()), "grasped": int(result["grasped"].sum()),
           "settled": int(result["settled"].sum()),
           "frames_mean": round(float(result["frames"].mean()), 1),
           "width_mean_m": round(float(np.nanmean(result["width"])), 3),
           "seconds_per_fling_alone": round(float(np.mean(seconds)), 3),
           "seconds_batch": round(batch_seconds, 3),
           "flings_per_second_batch": round(n / batch_seconds, 3), "mismatches": mismatches,
           "per_task": {"before": np.round(before, 4).tolist(), "after": np.round(after, 4).tolist(),
                        "frames": result["frames"].tolist()}}
    if picture:
        row["_picture"] = picture_rows(tasks, x0, sim.positions(), picks_a, picks_b, before, after)
    if n_crossings:
        row["crossings"] = [{"task": b, "fling": crossings_per_substep(tasks, x0[b], "fling"),
                             "place": crossings_per_substep(tasks, x0[b], "place")}
                            for b in range(min(n_crossings, n))]
    return row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--categories", "--category", default=",".join(CATEGORIES[:5]),
                        help="comma-separated categories (their shipped hard test sets)")
    parser.add_argument("--tasks", type=int, default=8, help="the first tasks of each set")
    parser.add_argument("--crossings", type=int, default=0, help="count crossings on the first K tasks (slow)")
    parser.add_argument("--json", default=None, help="also write the rows to this file (a JSON list)")
    parser.add_argument("--picture", default=None, help="write a PNG of the first tasks before and after")
    args = parser.parse_args(argv)
    categories = [c for c in args.categories.split(",") if c]
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown or args.tasks < 1 or args.crossings < 0:
        parser.error(f"need known categories ({CATEGORIES}), --tasks >= 1 and --crossings >= 0; "
                     f"got {unknown or ''} {args.tasks} {args.crossings}")
    init_taichi("cpu")
    rows, pictures = [], []
    for category in categories:
        rows.append(measure(category, args.tasks, args.crossings, picture=bool(args.picture)))
        if args.picture:
            pictures.append(rows[-1].pop("_picture"))
        print(json.dumps(rows[-1]), flush=True)
    if args.picture:
        width = max(p.shape[1] for p in pictures)
        write_image(np.concatenate([np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0))) for p in pictures]),
                    args.picture)
    if args.json:
        atomic_write(args.json, lambda f: f.write(json.dumps(rows, indent=1)), mode="w")


if __name__ == "__main__":
    main()
