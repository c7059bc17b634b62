"""Pictures of episodes, action probabilities and training curves, drawn with OpenCV alone.

    python -m policy.figures --runs "Cloth Funnels-P (stage 1)=runs/pretrained-cpu" \\
        "PPO from scratch=runs/ppo-scratch-cpu" "ClothPPO (stage 2)=runs/clothppo-cpu@3000" \\
        --out assets/training_curves.png

`eval.py --visualise` draws the episode strips and probability maps; the command above draws
TensorBoard scalars of training runs, one panel per key, one line per run (`@N` shifts a run
along the step axis, e.g. a stage 2 run by the stage 1 steps it started from).
"""
import argparse
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from taichi_cloth.env import draw_action
from taichi_cloth.render import Camera

FRAME_SIZE = 192    # pixels of a picture in an episode strip
HEAT_DECADES = 4    # heat maps show p from max(p) (bright) down to max(p) / 10**HEAT_DECADES
WHITE, DARK = (255, 255, 255), (32, 32, 32)
LINE_COLOURS = [(230, 120, 40), (60, 130, 220), (60, 170, 80), (200, 60, 160), (120, 120, 120)]


def text(image: np.ndarray, words: str, origin: tuple, scale: float = 0.45, colour=WHITE) -> None:
    cv2.putText(image, words, (int(origin[0]), int(origin[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1,
                cv2.LINE_AA)


def title_band(width: int, words: str) -> np.ndarray:
    band = np.full((24, width, 3), DARK, dtype=np.uint8)
    text(band, words, (6, 17), 0.5)
    return band


def log_heat(p: np.ndarray) -> np.ndarray:
    """Probabilities -> [0, 1]: 1 at max(p), 0 at HEAT_DECADES decades below it and lower."""
    top = max(float(p.max()), 1e-30)
    return np.clip((np.log10(np.maximum(p, 1e-30) / top) + HEAT_DECADES) / HEAT_DECADES, 0, 1)


def heat_overlay(grey: np.ndarray, heat: np.ndarray, shown: np.ndarray) -> np.ndarray:
    """A grey picture (H, W) in [0, 1] under an inferno heat map where `shown`."""
    base = np.repeat((40 + 160 * grey)[..., None], 3, axis=2)
    colour = cv2.applyColorMap((255 * heat).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    shown = (shown & (heat > 0))[..., None]
    return np.where(shown, 0.25 * base + 0.75 * colour, 0.5 * base).astype(np.uint8)


# ---------------------------------------------------------------------------------- episodes

def cloth_box(frames: list[np.ndarray], margin: float = 0.08) -> tuple[int, int, int]:
    """The square (top, left, side) that holds every non-background pixel of all `frames`."""
    on = np.any([f.max(axis=2) > 0 for f in frames], axis=0)
    rows, cols = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
    size = on.shape[0]
    if len(rows) == 0:
        return 0, 0, size
    side = int(min(size, max(rows[-1] - rows[0], cols[-1] - cols[0]) * (1 + 2 * margin) + 1))
    top, left = (int(np.clip(c - side // 2, 0, size - side))
                 for c in ((rows[0] + rows[-1]) // 2, (cols[0] + cols[-1]) // 2))
    return top, left, side


def episode_panels(steps: list[dict], box: tuple[int, int, int], size: int = FRAME_SIZE) -> list[np.ndarray]:
    """Each step's frame cropped to `box`, resized to `size`, its coverage in the corner."""
    top, left, side = box
    panels = []
    for k, step in enumerate(steps):
        crop = np.ascontiguousarray(step["frame"][top:top + side, left:left + side])
        panel = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)
        text(panel, f"{'end' if k == len(steps) - 1 else f't={k}'}  {100 * step['coverage']:.1f}%", (6, 18),
             0.45 * size / FRAME_SIZE)
        panels.append(panel)
    return panels


def episode_strip(steps: list[dict], title: str, box: tuple[int, int, int]) -> np.ndarray:
    """One row of pictures: the state before every step with its pick (dot) and place (arrow),
    then the final state, all cropped to `box`; coverage in the corner; a title band above.
    steps: [{"frame", "coverage"}, ...] with the final state last."""
    row = np.concatenate(episode_panels(steps, box), axis=1)
    return np.concatenate([title_band(row.shape[1], title), row], axis=0)


def stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255)
                           for r in rows], axis=0)


def probability_figure(maps, image: torch.Tensor, views, probs: torch.Tensor, chosen: int | None,
                       world: np.ndarray, title: str) -> np.ndarray:
    """One observation's action probabilities. Left: the policy's input with the chosen action;
    middle: the probability of picking at each image pixel (every view pixel's mass moved to the
    image pixel it picks); right: the R x S maps themselves (columns: rotations, rows: scales),
    each over its view, the chosen action's view outlined. The heat maps are log10 p.

    image (4, H, W): the observation (RGB-D); views: its Views; probs (R, S, H, W); chosen: the
    flat index of the action taken (None: an action of another primitive was); world: that action
    in metres."""
    R, S, H, W = probs.shape
    p = probs.cpu().numpy()
    r_chosen, s_chosen = (-1, -1) if chosen is None else (int(v) for v in maps.unravel(torch.tensor([chosen]))[:2])
    zoom = max(1, math.ceil(96 / H))
    images, valid = views.images[0].cpu().numpy(), views.valid[0].cpu().numpy()
    heat = log_heat(p)
    grid_rows = []
    for s in range(S):
        tiles = []
        for r in range(R):
            tile = heat_overlay(images[r, s, :3].mean(axis=0), heat[r, s], valid[r, s])
            tile = cv2.resize(tile, (W * zoom, H * zoom), interpolation=cv2.INTER_NEAREST)
            if (r, s) == (r_chosen, s_chosen):
                cv2.rectangle(tile, (0, 0), (W * zoom - 1, H * zoom - 1), (80, 255, 80), 2)
            text(tile, f"{math.degrees(float(maps.angles()[r])):.0f} deg x{maps.config.scales[s]:g}", (3, 12), 0.35)
            tiles.append(tile)
        grid_rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(grid_rows, axis=0)
    side = grid.shape[0]

    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    image_rows, image_cols = maps.view_to_image(views.theta[0].cpu()[:, :, None, None], rows, cols)
    pick = np.zeros((H, W))
    np.add.at(pick, (image_rows.round().long().clamp(0, H - 1).numpy().ravel(),
                     image_cols.round().long().clamp(0, W - 1).numpy().ravel()), p.ravel())
    rgb = image[:3].permute(1, 2, 0).cpu().numpy()
    marginal = heat_overlay(rgb.mean(axis=2), log_heat(pick), pick > 0)
    marginal = cv2.resize(marginal, (side, side), interpolation=cv2.INTER_NEAREST)
    observation = cv2.resize((255 * rgb).astype(np.uint8), (side, side), interpolation=cv2.INTER_NEAREST)
    if chosen is not None:
        draw_action(observation, Camera(side, maps.camera.workspace), world, maps.primitive)
    text(observation, "input, chosen action" if chosen is not None else "input", (4, 14), 0.4)
    text(marginal, f"{'pick' if maps.primitive == 'place' else 'fling centre'} probability, all views", (4, 14), 0.4)
    gap = np.full((side, 8, 3), 255, np.uint8)
    body = np.concatenate([observation, gap, marginal, gap, grid], axis=1)
    top = math.log10(max(float(p.max()), 1e-30))
    return np.concatenate([title_band(body.shape[1], f"{title}; log10 p from {top:.1f} (bright) down "
                                                     f"{HEAT_DECADES} decades"), body], axis=0)


# ---------------------------------------------------------------------------------- training curves

def read_scalars(run_dir: str | Path, keys: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """key -> (steps, values) from a run's TensorBoard event files (missing keys are left out), in
    the order they were written; where a resumed or restarted run logged a step again, the points
    of the abandoned run from that step on are dropped, so the steps increase."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or not list(run_dir.glob("events.out.tfevents.*")):
        raise FileNotFoundError(f"no TensorBoard event files in {run_dir}: give a run folder of train.py")
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    out = {}
    for key in keys:
        if key in events.Tags()["scalars"]:
            kept = []
            for e in sorted(events.Scalars(key), key=lambda e: e.wall_time):
                while kept and kept[-1].step >= e.step:
                    kept.pop()
                kept.append(e)
            out[key] = (np.array([e.step for e in kept], dtype=float), np.array([e.value for e in kept]))
    return out


def smooth(values: np.ndarray, weight: float) -> np.ndarray:
    """TensorBoard's exponential moving average, debiased."""
    out, last, norm = np.empty(len(values)), 0.0, 0.0
    for i, v in enumerate(values):
        last, norm = weight * last + (1 - weight) * v, weight * norm + (1 - weight)
        out[i] = last / norm
    return out


def line_plot(title: str, series: list[tuple], size=(520, 320), weight: float = 0.8) -> np.ndarray:
    """One panel: every (label, x, y) as a faint raw line and a smoothed line, axes with ticks; a
    (label, x, y, low, high) also shades its band from low to high (say, the spread of seeds)."""
    w, h = size
    image = np.full((h, w, 3), 255, dtype=np.uint8)
    left, right, top, bottom = 58, 12, 28, 36
    text(image, title, (left, 18), 0.5, (0, 0, 0))
    xs = np.concatenate([s[1] for s in series]) if series else np.array([0.0, 1.0])
    ys = np.concatenate([np.concatenate(s[2:]) for s in series]) if series else np.array([0.0, 1.0])
    x0, x1 = 0.0, float(xs.max()) or 1.0
    y0, y1 = float(np.percentile(ys, 1)), float(np.percentile(ys, 99))
    y0, y1 = (y0 - 0.05 * (y1 - y0 or 1), y1 + 0.05 * (y1 - y0 or 1))

    def to_pixel(x, y):
        px = left + (np.asarray(x) - x0) / (x1 - x0) * (w - left - right)
        py = h - bottom - (np.clip(y, y0, y1) - y0) / (y1 - y0) * (h - top - bottom)
        return np.stack([px, py], axis=-1).round().astype(np.int32)

    for frac in np.linspace(0, 1, 5):
        value = y0 + frac * (y1 - y0)
        (_, py), = to_pixel([x0], [value])
        cv2.line(image, (left, int(py)), (w - right, int(py)), (230, 230, 230), 1)
        text(image, f"{value:.3g}", (4, py + 4), 0.38, (0, 0, 0))
        xv = x0 + frac * (x1 - x0)
        (px, _), = to_pixel([xv], [y0])
        text(image, f"{xv:.0f}", (px - (28 if frac == 1 else 14), h - bottom + 16), 0.38, (0, 0, 0))
    text(image, "environment steps", (w // 2 - 60, h - 4), 0.4, (0, 0, 0))
    cv2.rectangle(image, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for k, (name, x, y, *band) in enumerate(series):
        colour = LINE_COLOURS[k % len(LINE_COLOURS)]
        faint = tuple(int(255 - 0.3 * (255 - c)) for c in colour)
        if band:
            shade = image.copy()
            cv2.fillPoly(shade, [np.concatenate([to_pixel(x, band[0]), to_pixel(x, band[1])[::-1]])], colour)
            image[:] = (0.85 * image + 0.15 * shade).astype(np.uint8)
        cv2.polylines(image, [to_pixel(x, y)], False, faint, 1, cv2.LINE_AA)
        cv2.polylines(image, [to_pixel(x, smooth(y, weight))], False, colour, 2, cv2.LINE_AA)
        text(image, name, (left + 8, top + 16 + 16 * k), 0.42, colour)
    return image


def training_curves(runs: dict[str, tuple[Path, float]], keys: list[str], columns: int = 2) -> np.ndarray:
    """A grid of panels, one per key, one line per run that logged it."""
    data = {name: (read_scalars(path, keys), offset) for name, (path, offset) in runs.items()}
    for name, (scalars, _) in data.items():
        missing = [k for k in keys if k not in scalars]
        if missing:
            print(f"{name}: no scalars {missing} in {runs[name][0]}")
    panels = []
    for key in keys:
        series = [(name, x + offset, y) for name, (scalars, offset) in data.items() if key in scalars
                  for x, y in [scalars[key]]]
        panels.append(line_plot(key, series))
    blank = np.full_like(panels[0], 255)
    panels += [blank] * (-len(panels) % columns)
    return np.concatenate([np.concatenate(panels[i:i + columns], axis=1)
                           for i in range(0, len(panels), columns)], axis=0)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", required=True, help="LABEL=RUN_DIR[@STEP_OFFSET] ...")
    parser.add_argument("--keys", default="charts/coverage_final,charts/percent_positive,"
                                          "charts/episodic_return,losses/value_loss",
                        help="comma separated TensorBoard scalar keys, one panel each")
    parser.add_argument("--out", default="outputs/training_curves.png", help="the PNG to write")
    args = parser.parse_args(argv)
    runs = {}
    for spec in args.runs:
        name, sep, rest = spec.partition("=")
        path, _, offset = rest.partition("@")
        if not sep or not name or not path:
            raise SystemExit(f"--runs takes LABEL=RUN_DIR[@STEP_OFFSET], got {spec!r}")
        if name in runs:
            raise SystemExit(f"--runs: the label {name!r} is given twice")
        try:
            runs[name] = (Path(path), float(offset or 0))
        except ValueError:
            raise SystemExit(f"--runs {spec!r}: the step offset after @ must be a number")
    keys = [k for k in args.keys.split(",") if k]
    if not keys:
        raise SystemExit("--keys needs at least one TensorBoard scalar key, e.g. charts/coverage_final")
    try:
        figure = training_curves(runs, keys)
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from e
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(args.out, cv2.cvtColor(figure, cv2.COLOR_RGB2BGR)):
        raise SystemExit(f"OpenCV could not write {args.out}: use a .png path in a writable folder")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
