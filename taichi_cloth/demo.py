"""Drop a garment, pick it up, carry it, place it and let it settle; write an image strip and an MP4.

    python -m taichi_cloth.demo --category shirt
    python -m taichi_cloth.demo --category towel --bend-compliance 0.05   # a stiffer towel
    python -m taichi_cloth.demo --category pants --no-self-collision      # see layers pass through
    python -m taichi_cloth.demo --gui                                     # live in Taichi's GGUI

Every physical parameter of `SimConfig` and every setting of the pick-and-place (`PickPlaceConfig`:
heights, speeds, the slanted descent, the pause before the release) is a flag (`--help` lists them),
so a student can change one and see what it does (`--lay-distance 0` lowers straight down). Outputs
go to `outputs/demo_<category>.{png,mp4}`.
"""
import argparse
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import taichi as ti

from .cli import add_flags, from_flags
from .files import write_image, write_video
from .garments import CATEGORIES, make_garment
from .primitive import PickPlaceConfig, gripper_path
from .render import WORKSPACE, Renderer, flat_area
from .sim import ClothSim, SimConfig, init_taichi


NOT_FLAGS = ("gripper",)  # PickPlaceConfig fields the demo fixes: it uses gripper 0
NO_WINDOW = ("--gui could not open a GGUI window ({}); it needs a display and a Vulkan driver (headless: "
             "`xvfb-run -a python -m taichi_cloth.demo --gui` with Mesa's lavapipe). Without --gui the demo "
             "writes a PNG strip and an MP4 instead.")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--category", default="shirt", choices=CATEGORIES)
    parser.add_argument("--seed", type=int, default=0, help="garment proportions")
    parser.add_argument("--spacing", type=float, default=0.015, help="particle spacing, m")
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--resolution", type=int, default=256, help="rendered image size, pixels")
    parser.add_argument("--out", default="outputs", help="folder for the PNG strip and the MP4")
    parser.add_argument("--gui", action="store_true", help="show the simulation live in GGUI")
    add_flags(parser, SimConfig)
    add_flags(parser, PickPlaceConfig, skip=NOT_FLAGS)
    args = parser.parse_args(argv)

    try:
        config = from_flags(args, SimConfig)
        pick_place = from_flags(args, PickPlaceConfig, skip=NOT_FLAGS)
    except ValueError as error:  # a flag out of range: say which, without a traceback
        parser.error(str(error))
    if args.gui:
        problem = window_problem()
        if problem:
            raise SystemExit(NO_WINDOW.format(problem))
    init_taichi(args.arch, offline_cache=True)
    garment = make_garment(args.category, seed=args.seed, spacing=args.spacing)
    sim = ClothSim(garment, batch=1, config=config)
    renderer = Renderer(garment.faces, garment.n_particles, batch=1, resolution=args.resolution,
                        layer=garment.layer)
    area = flat_area(garment.rest_positions, garment.faces)
    window = None
    if args.gui:
        try:
            window = LiveView(garment)
        except Exception as error:  # Taichi raises RuntimeError without Vulkan
            raise SystemExit(NO_WINDOW.format(error))
    frames, strip = [], []

    def show(label: str) -> None:
        image = renderer.render(sim.x)["rgb"][0].copy()
        coverage = renderer.coverage(sim.x, area)[0]
        cv2.putText(image, f"{label}  coverage {coverage:.2f}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (255, 255, 255), 1, cv2.LINE_AA)
        frames.append(image)
        if window is not None:
            window.draw(sim.positions()[0], sim.gripper_positions()[0, :1] if label == "carry" else None)

    start = time.perf_counter()
    # 1. drop, twisted, from 0.3 m and settle
    x = garment.rest_positions.copy()
    x[:, 2] += 0.3 + 0.4 * np.clip(x[:, 0], 0, None)  # one side higher: it lands folded
    sim.reset(x)
    for _ in range(90):
        sim.step()
        show("drop")
    strip.append(frames[-1])
    # 2. grasp 5 cm in from the rightmost point, lift, carry to the left, lower, hold, release
    positions = sim.positions()[0]
    pick = positions[np.argmax(positions[:, 0]), :2] - np.array([0.05, 0.0])
    place = np.array([-0.15, 0.05])
    if sim.grasp(0, pick[None])[0] == 0:
        raise SystemExit(f"the gripper found no cloth at {pick}; try another --seed")
    path = gripper_path(sim.gripper_positions()[0, 0], place, pick_place, config.frame_dt)
    for k, target in enumerate(path):
        sim.move_gripper(0, target[None])
        sim.step()
        show("carry")
        if k == len(path) // 2:
            strip.append(frames[-1])
    strip.append(frames[-1])
    sim.release(0)
    for _ in range(pick_place.max_settle_frames):
        sim.step()
        show("settle")
    strip.append(frames[-1])
    wall = time.perf_counter() - start

    os.makedirs(args.out, exist_ok=True)
    png = os.path.join(args.out, f"demo_{args.category}.png")
    mp4 = os.path.join(args.out, f"demo_{args.category}.mp4")
    write_image(np.concatenate(strip, axis=1), png)
    write_video(frames, mp4, fps=round(1 / config.frame_dt))
    print(f"{args.category}: {garment.n_particles} particles, {len(frames)} frames "
          f"({len(frames) * config.frame_dt:.1f} s simulated) in {wall:.1f} s wall; "
          f"final coverage {renderer.coverage(sim.x, area)[0]:.3f}\nwrote {png} and {mp4}")


def window_problem() -> str | None:
    """Why a GGUI window cannot open here, or None. Without a display Taichi's window library ends
    the process before Python sees an error, so a throw-away process opens one first."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display: DISPLAY and WAYLAND_DISPLAY are unset"
    probe = ("import taichi as ti; ti.init(arch=ti.cpu, log_level=ti.ERROR); "
             "ti.ui.Window('probe', (16, 16))")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    if run.returncode != 0:
        said = [line for line in (run.stdout + run.stderr).splitlines() if line and not line.startswith("[Taichi]")]
        return said[-1] if said else f"a test window failed (exit status {run.returncode})"
    return None


class LiveView:
    """A GGUI window showing the cloth mesh in 3-D over the table, and the gripper while it
    holds the cloth (needs a display, or Xvfb with a software Vulkan driver)."""

    def __init__(self, garment):
        self.window = ti.ui.Window("taichi-cloth", (800, 800), vsync=True)
        self.canvas, self.scene = self.window.get_canvas(), self.window.get_scene()
        self.canvas.set_background_color((0.12, 0.12, 0.14))
        self.camera = ti.ui.Camera()
        self.camera.position(0.0, -1.1, 0.8)
        self.camera.lookat(0.0, 0.0, 0.05)
        self.camera.up(0.0, 0.0, 1.0)
        self.vertices = ti.Vector.field(3, ti.f32, shape=garment.n_particles)
        self.indices = ti.field(ti.i32, shape=garment.faces.size)
        self.indices.from_numpy(garment.faces.reshape(-1).astype(np.int32))
        half = WORKSPACE / 2  # the table under the camera's workspace, just below z = 0
        self.table = ti.Vector.field(3, ti.f32, shape=4)
        self.table.from_numpy(np.array([[-half, -half, -1e-3], [half, -half, -1e-3], [half, half, -1e-3],
                                        [-half, half, -1e-3]], dtype=np.float32))
        self.table_indices = ti.field(ti.i32, shape=6)
        self.table_indices.from_numpy(np.array([0, 1, 2, 0, 2, 3], dtype=np.int32))
        self.gripper = ti.Vector.field(3, ti.f32, shape=1)

    def draw(self, positions: np.ndarray, gripper: np.ndarray | None = None) -> None:
        """positions (N, 3); gripper (1, 3) while it holds the cloth, else None."""
        self.vertices.from_numpy(positions.astype(np.float32))
        self.scene.set_camera(self.camera)
        self.scene.ambient_light((0.4, 0.4, 0.4))
        self.scene.point_light(pos=(0.5, -0.5, 2.0), color=(1, 1, 1))
        self.scene.mesh(self.table, indices=self.table_indices, color=(0.45, 0.45, 0.45), two_sided=True)
        self.scene.mesh(self.vertices, indices=self.indices, color=(0.85, 0.35, 0.25), two_sided=True)
        if gripper is not None:
            self.gripper.from_numpy(gripper.astype(np.float32))
            self.scene.particles(self.gripper, radius=0.015, color=(0.3, 0.8, 1.0))
        self.canvas.scene(self.scene)
        self.window.show()


if __name__ == "__main__":
    main()
