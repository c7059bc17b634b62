"""Cloth unfolding as a Gymnasium environment: one pick-and-place (or fling) per step, reward from coverage.

    import gymnasium as gym, taichi_cloth
    env = gym.make("ClothUnfold-v0", category="shirt")   # assets/tasks/shirt-test.npz
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    envs = gym.make_vec("ClothUnfold-v0", num_envs=4, vectorization_mode="vector_entry_point")

Observation: a Dict of `rgb` (H, W, 3) uint8, `depth` (H, W, 1) float32 metres above the table and
`mask` (H, W, 1) uint8 (1 on cloth), from the top-down camera over the square workspace.
`observation_dtype="uint8"` makes every key an image in [0, 255], as Stable-Baselines3's CNN
policies expect: depth in millimetres (clipped at 255 mm), mask 255 on cloth.
Action: a Box of 4 floats, pick (x, y) and place (x, y) on the table, in metres
(`action_scale="metres"`, default) or in [-1, 1] mapped linearly onto the workspace
(`action_scale="unit"`, normalised as most RL libraries expect); `info["action_metres"]` has it in
metres either way. A step grasps the top layer at the pick point, lifts, carries, lowers, releases
and lets the cloth settle (`primitive.py`, settings in `pick_place=PickPlaceConfig(...)`).

`primitives` chooses what a step does: ("place",) (default, as above), ("fling",) or both. With
("fling",) the Box of 4 floats is the two grasp points (x, y) of the dual-arm fling (settings in
`fling=FlingConfig(...)`): both grippers grasp, lift, pull the cloth taut, swing it forward and back
while lowering, and let go. With two primitives the action space is a `OneOf` of their Boxes: an
action is (k, four floats), k indexing `primitives` (`info["primitive"]` names the one run).

Reward (the paper's, from coverage c = projected area / flat area): on a step that raised the
coverage, +20 * (c_t - c_{t-1}), or +5 instead when c_t > 0.9; otherwise -1. The variants differ
in when success ends the episode:
    "threshold"  (default) ends on an improving step that reaches c > 0.95
    "over"       never ends on coverage: keeps going past 0.95 until the step limit
    "immediate"  ends on the first step that leaves c > 0.95, improving or not
The episode is truncated after `max_steps` steps and terminated when part of the cloth leaves
the view or no cloth is visible to pick; `info["end_reason"]` says which.

`ClothUnfoldVectorEnv` runs B environments in one simulator (B pick-and-places simulated
together, one cloth per core on the CPU). Each sub-environment gives exactly the results of a
single environment seeded the same way. It resets an ended sub-environment on the next step
(Gymnasium's NEXT_STEP autoreset: that step's action is ignored and its reward is 0).
"""
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import taichi as ti
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .files import write_video
from .garments import CATEGORIES
from .primitive import FlingConfig, PickPlaceConfig, fling, pick_and_place
from .render import WORKSPACE, Camera, Renderer, flat_area
from .sim import ClothSim, SimConfig, init_taichi
from .tasks import TaskSet, default_task_file, load_tasks

REWARDS = ("threshold", "over", "immediate")
PRIMITIVES = ("place", "fling")
SUCCESS_COVERAGE = 0.95   # coverage that counts as unfolded
BONUS_COVERAGE = 0.9      # above this an improving step earns BONUS_REWARD instead of the gain
BONUS_REWARD = 5.0
GAIN_REWARD = 20.0        # reward per unit of coverage gained
FAIL_REWARD = -1.0        # a step that did not raise the coverage
CAMERA_HEIGHT = 2.0       # m above the table (as in the reference); depth is clipped to it
ACTION_SCALES = ("metres", "unit")
OBSERVATION_DTYPES = ("float32", "uint8")
DEPTH_UNIT_UINT8 = 0.001  # m per level of the uint8 depth image (255 levels: up to 0.255 m)
CATEGORY_COLOURS = {"shirt": (0.85, 0.35, 0.25), "pants": (0.25, 0.45, 0.85),
                    "jumpsuit": (0.3, 0.7, 0.4), "skirt": (0.8, 0.6, 0.2),
                    "dress": (0.7, 0.35, 0.75), "towel": (0.9, 0.9, 0.85)}


def coverage_reward(previous: np.ndarray, coverage: np.ndarray, variant: str = "threshold"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(reward, improved, success) per environment for one step from `previous` to `coverage`."""
    if variant not in REWARDS:
        raise ValueError(f"reward must be one of {REWARDS}, got {variant!r}")
    improved = coverage > previous
    reward = np.where(improved, np.where(coverage > BONUS_COVERAGE, BONUS_REWARD,
                                         GAIN_REWARD * (coverage - previous)), FAIL_REWARD)
    above = coverage > SUCCESS_COVERAGE
    success = {"threshold": improved & above, "over": np.zeros_like(above),
               "immediate": above}[variant]
    return reward.astype(np.float64), improved, success


def _ensure_taichi(arch: str) -> None:
    """Initialise Taichi unless the program has done so (a second ti.init would wipe its fields)."""
    if ti.lang.impl.get_runtime().prog is None:
        init_taichi(arch, offline_cache=True)


class _Episodes:
    """B cloth-unfolding episodes over one simulator: the machinery both environments share."""

    def __init__(self, batch: int, category: str | None, tasks, resolution: int, max_steps: int,
                 reward: str, sim_config: SimConfig | None, pick_place: PickPlaceConfig,
                 arch: str, render_resolution: int, action_scale: str, observation_dtype: str,
                 primitives: tuple[str, ...] = ("place",), fling_config: FlingConfig = FlingConfig()):
        if category is not None and category not in CATEGORIES:
            raise ValueError(f"unknown category {category!r}; choose one of {CATEGORIES}")
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if action_scale not in ACTION_SCALES:
            raise ValueError(f"action_scale must be one of {ACTION_SCALES}, got {action_scale!r}")
        if observation_dtype not in OBSERVATION_DTYPES:
            raise ValueError(f"observation_dtype must be one of {OBSERVATION_DTYPES}, got {observation_dtype!r}")
        self.primitives = check_primitives(primitives)
        if isinstance(tasks, TaskSet):
            if category is not None and tasks.garment.category != category:
                raise ValueError(f"the task set holds {tasks.garment.category} tasks, but category "
                                 f"{category!r} was asked for")
            self.tasks = tasks
        else:
            path = default_task_file(category or "shirt") if tasks is None else Path(tasks)
            self.tasks = load_tasks(path, category)
        _ensure_taichi(arch)
        garment = self.tasks.garment
        self.garment, self.batch = garment, batch
        self.max_steps, self.reward_variant = int(max_steps), reward
        self.pick_place = pick_place
        self.sim_config = self.tasks.sim_config if sim_config is None else sim_config
        pick_place.check_fits(self.sim_config)  # at construction, not at the first step
        if "fling" in self.primitives:
            fling_config.check_fits(self.sim_config)
        self.fling_config = fling_config
        self.workspace = float(self.tasks.meta.get("workspace", WORKSPACE))
        self.sim = ClothSim(garment, batch, self.sim_config)
        colour = CATEGORY_COLOURS.get(garment.category, CATEGORY_COLOURS["shirt"])
        self.renderer = Renderer(garment.faces, garment.n_particles, batch, resolution,
                                 self.workspace, colour=colour, layer=garment.layer)
        self.camera = self.renderer.camera
        self.render_resolution, self._colour = render_resolution, colour
        self._frame_renderer = None  # made on the first render()
        self.flat_area = flat_area(garment.rest_positions, garment.faces, self.workspace)
        self.action_scale, self.observation_dtype = action_scale, observation_dtype
        half = self.workspace / 2
        self.metres_per_unit = half if action_scale == "unit" else 1.0  # action x this = metres
        bound = 1.0 if action_scale == "unit" else half
        self.action_bound = float(np.float32(bound))  # what the float32 Box admits
        boxes = tuple(spaces.Box(-bound, bound, shape=(4,), dtype=np.float32) for _ in self.primitives)
        self.single_action_space = boxes[0] if len(boxes) == 1 else spaces.OneOf(boxes)
        R = resolution
        if observation_dtype == "uint8":
            depth, mask = spaces.Box(0, 255, (R, R, 1), np.uint8), spaces.Box(0, 255, (R, R, 1), np.uint8)
        else:
            depth, mask = spaces.Box(0.0, CAMERA_HEIGHT, (R, R, 1), np.float32), spaces.Box(0, 1, (R, R, 1), np.uint8)
        self.single_observation_space = spaces.Dict({"rgb": spaces.Box(0, 255, (R, R, 3), np.uint8),
                                                     "depth": depth, "mask": mask})
        B = batch
        self.task_index = np.full(B, -1, dtype=np.int64)
        self.steps = np.zeros(B, dtype=np.int64)
        self.coverage = np.zeros(B)
        self.initial_coverage = np.zeros(B)
        self.ended = np.ones(B, dtype=bool)  # no episode yet: every environment waits for a reset
        self.end_reason = np.full(B, None, dtype=object)
        self.last_action = np.full((B, 4), np.nan)
        self.last_primitive = np.full(B, None, dtype=object)
        self._images = None

    # ------------------------------------------------------------------ input checks
    def check_actions(self, actions, envs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions in the action space's form and units -> (primitive index (B,), points (B, 4) in
        metres); a bad row is a clear error. With several primitives `actions` holds one
        (k, four floats) per environment."""
        unit = "in [-1, 1]" if self.action_scale == "unit" else "in metres"
        meaning = {"place": "pick x, pick y, place x, place y", "fling": "x, y of the first and of the second grasp"}
        kinds = np.zeros(self.batch, dtype=np.int64)
        if len(self.primitives) > 1:
            kinds, actions = self.split_one_of(actions, envs)
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.batch, 4):
            what = " or ".join(f"{name}: {meaning[name]}" for name in self.primitives)
            raise ValueError(f"action must have shape {(4,) if self.batch == 1 else (self.batch, 4)}"
                             f" ({what} {unit}), got {np.shape(actions)}")
        for b in np.flatnonzero(envs):
            where = "" if self.batch == 1 else f"environment {b}: "
            if not np.isfinite(a[b]).all():
                raise ValueError(f"{where}action {a[b].tolist()} contains NaN or inf")
            if (np.abs(a[b]) > self.action_bound).any():
                units = (" (action_scale 'unit': +-1 are the workspace's edges)" if self.action_scale == "unit"
                         else " m")
                raise ValueError(f"{where}action {a[b].tolist()} leaves the workspace: its points' "
                                 f"x and y must lie in [-{self.action_bound:.4g}, "
                                 f"{self.action_bound:.4g}]{units}")
        return kinds, a * self.metres_per_unit

    def split_one_of(self, actions, envs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One (k, four floats) per environment (a OneOf action; for a vector environment a tuple of
        B of them) -> the indices k (B,) and the rows (B, 4); rows of environments not in `envs`
        are not read."""
        n = len(self.primitives)
        form = (f"(k, four floats) with k in [0, {n}) indexing primitives {self.primitives}"
                + ("" if self.batch == 1 else f", one per environment ({self.batch})"))
        rows = [actions] if self.batch == 1 else actions
        if not isinstance(rows, (tuple, list)) or len(rows) != self.batch:
            raise ValueError(f"action must be {form}, got {actions!r}")
        kinds, points = np.zeros(self.batch, dtype=np.int64), np.zeros((self.batch, 4))
        for b in np.flatnonzero(envs):
            row = rows[b]
            if not isinstance(row, (tuple, list)) or len(row) != 2 or np.size(row[1]) != 4:
                raise ValueError(f"action must be {form}, got {row!r}")
            k = row[0]
            if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or not 0 <= k < n:
                raise ValueError(f"action's primitive index must be an integer in [0, {n}) "
                                 f"(primitives {self.primitives}), got {k!r}")
            kinds[b], points[b] = int(k), np.asarray(row[1], dtype=np.float64).reshape(4)
        return kinds, points

    def check_task_index(self, index) -> int:
        if isinstance(index, (bool, np.bool_)) or int(index) != index or not 0 <= index < len(self.tasks):
            raise ValueError(f"task_index must be an integer in [0, {len(self.tasks)}), got {index!r}")
        return int(index)

    # ------------------------------------------------------------------ episodes
    def close(self) -> None:
        """Free the simulator's and renderers' Taichi fields."""
        for part in (self.sim, self.renderer, self._frame_renderer):
            if part is not None:
                part.close()

    def check_open(self) -> None:
        self.sim.fields.check_open("the environment")

    def reset(self, envs: np.ndarray, task_index: np.ndarray) -> None:
        """Start new episodes in `envs` from the given tasks."""
        self.check_open()
        positions = self.sim.positions()
        positions[envs] = self.tasks.positions[task_index[envs]]
        self.sim.reset(positions, envs=envs)
        self.task_index[envs] = task_index[envs]
        self.steps[envs] = 0
        self.ended[envs] = False
        self.end_reason[envs] = None
        self.last_action[envs] = np.nan
        self.last_primitive[envs] = None
        self._observe()
        self.coverage[envs] = self._coverage_now[envs]
        self.initial_coverage[envs] = self.coverage[envs]

    def act(self, kinds: np.ndarray, actions: np.ndarray, envs: np.ndarray) -> dict:
        """One action in each of `envs` (checked: primitive indices (B,), points (B, 4) in metres):
        the cloths of each primitive run together; returns per-env results."""
        self.check_open()
        previous = self.coverage.copy()
        result = {"grasped": np.zeros(self.batch, dtype=bool), "frames": np.zeros(self.batch, dtype=np.int64),
                  "settled": np.zeros(self.batch, dtype=bool)}
        for k, name in enumerate(self.primitives):
            these = envs & (kinds == k)
            if not these.any():
                continue
            if name == "place":
                done = pick_and_place(self.sim, actions[:, :2], actions[:, 2:], self.pick_place, these)
            else:
                done = fling(self.sim, actions[:, :2], actions[:, 2:], self.fling_config, these)
            for key in result:
                result[key] = np.where(these, done[key], result[key])
        self.last_action[envs] = actions[envs]
        self.last_primitive[envs] = np.array(self.primitives, dtype=object)[kinds[envs]]
        self.steps[envs] += 1
        self._observe()
        coverage = np.where(envs, self._coverage_now, previous)
        reward, improved, success = coverage_reward(previous, coverage, self.reward_variant)
        x = self.sim.positions()
        out_of_view = (np.abs(x[..., :2]) > self.workspace / 2).any(axis=(1, 2))
        nothing_visible = ~self._images["mask"].any(axis=(1, 2))
        terminated = envs & (success | out_of_view | nothing_visible)
        truncated = envs & ~terminated & (self.steps >= self.max_steps)
        reason = np.full(self.batch, None, dtype=object)
        reason[truncated] = "max_steps"
        reason[envs & nothing_visible] = "no_cloth_visible"
        reason[envs & out_of_view] = "out_of_view"
        reason[envs & success] = "success"
        self.coverage = coverage
        self.ended |= terminated | truncated
        self.end_reason[envs] = reason[envs]
        return {"reward": np.where(envs, reward, 0.0), "terminated": terminated,
                "truncated": truncated, "improved": envs & improved, "gain": coverage - previous,
                "grasped": result["grasped"] & envs, "frames": result["frames"],
                "settled": result["settled"]}

    def _observe(self) -> None:
        self._images = self.renderer.render(self.sim.x)
        np.minimum(self._images["depth"], CAMERA_HEIGHT, out=self._images["depth"])
        self._coverage_now = self.renderer.coverage(self.sim.x, self.flat_area)

    def observations(self) -> dict:
        """(B, H, W, C) images of the observation space's dtype (copies)."""
        rgb, depth, mask = self._images["rgb"], self._images["depth"][..., None], self._images["mask"][..., None]
        if self.observation_dtype == "uint8":
            depth = np.round(np.minimum(depth / DEPTH_UNIT_UINT8, 255.0)).astype(np.uint8)
            mask = mask * np.uint8(255)
        return {"rgb": rgb.copy(), "depth": depth.copy(), "mask": mask.copy()}

    def observation(self, b: int) -> dict:
        return {k: v[b] for k, v in self.observations().items()}

    def info(self, b: int, result: dict | None = None) -> dict:
        stepped = result is not None
        return {"coverage": float(self.coverage[b]),
                "initial_coverage": float(self.initial_coverage[b]),
                "delta_coverage": float(self.coverage[b] - self.initial_coverage[b]),
                "coverage_gain": float(result["gain"][b]) if stepped else 0.0,
                "improved": bool(result["improved"][b]) if stepped else False,
                "grasped": bool(result["grasped"][b]) if stepped else False,
                "frames": int(result["frames"][b]) if stepped else 0,
                "action_metres": self.last_action[b].copy(),
                "primitive": self.last_primitive[b],
                "step": int(self.steps[b]), "task_index": int(self.task_index[b]),
                "end_reason": self.end_reason[b]}

    # ------------------------------------------------------------------ pictures
    def frames(self, actions: np.ndarray | None = None, kinds: np.ndarray | None = None) -> np.ndarray:
        """(B, S, S, 3) RGB frames at render_resolution with a pick (dot) and place (arrow) drawn:
        `actions` (B, 4), default the last ones, as the primitives `kinds` (B,) index (default the
        last step's); a row with a NaN draws nothing."""
        self.check_open()
        actions = self.last_action if actions is None else np.asarray(actions, dtype=np.float64)
        names = None if kinds is None else np.array(self.primitives, dtype=object)[np.asarray(kinds)]
        if self._frame_renderer is None:
            self._frame_renderer = Renderer(self.garment.faces, self.garment.n_particles, self.batch,
                                            self.render_resolution, self.workspace,
                                            colour=self._colour, layer=self.garment.layer)
        rgb = self._frame_renderer.render(self.sim.x)["rgb"].copy()
        camera = self._frame_renderer.camera
        for b in range(self.batch):
            if np.isfinite(actions[b]).all():
                name = names[b] if names is not None else self.last_primitive[b] or self.primitives[0]
                draw_action(rgb[b], camera, actions[b], name)
        return rgb


def draw_action(image: np.ndarray, camera: Camera, action: np.ndarray, primitive: str = "place") -> None:
    """Draw an action in world coordinates onto an RGB image, in place: a pick (dot) and place
    (arrow), or a fling's two grasps (dots joined by a line)."""
    scale = image.shape[0] / 128
    (r0, c0), (r1, c1) = (camera.world_to_pixel(action[0], action[1]),
                          camera.world_to_pixel(action[2], action[3]))
    first = (int(round(float(c0))), int(round(float(r0))))
    second = (int(round(float(c1))), int(round(float(r1))))
    thickness = max(1, int(round(scale)))
    radius = max(2, int(round(2 * scale)))
    if primitive == "fling":
        cv2.line(image, first, second, (255, 255, 255), thickness, cv2.LINE_AA)
        for point in (first, second):
            cv2.circle(image, point, radius, (40, 220, 255), -1, cv2.LINE_AA)
        return
    cv2.arrowedLine(image, first, second, (255, 255, 255), thickness, cv2.LINE_AA, tipLength=0.2)
    cv2.circle(image, first, radius, (40, 220, 255), -1, cv2.LINE_AA)


def check_primitives(primitives) -> tuple[str, ...]:
    """A non-empty tuple of distinct names from PRIMITIVES (a single name is taken as a tuple of one)."""
    names = (primitives,) if isinstance(primitives, str) else tuple(primitives)
    if not names or len(set(names)) != len(names) or any(n not in PRIMITIVES for n in names):
        raise ValueError(f"primitives must be distinct names from {PRIMITIVES}, e.g. ('place',) or "
                         f"('place', 'fling'), got {primitives!r}")
    return names


class _PublicViews:
    """What users and tests may read: the garment, the workspace, the camera, the tasks, the sim."""
    _episodes: _Episodes

    def _setup(self, batch: int, render_mode, category, tasks, resolution, max_steps, reward,
               sim_config, pick_place, render_resolution, arch, action_scale, observation_dtype,
               primitives=("place",), fling_config=None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        pick_place = primitive_config(pick_place, PickPlaceConfig, "pick_place")
        fling_config = primitive_config(fling_config, FlingConfig, "fling")
        self._episodes = _Episodes(batch, category, tasks, resolution, max_steps, reward, sim_config,
                                   pick_place, arch, render_resolution, action_scale, observation_dtype,
                                   check_primitives(primitives), fling_config)
        self.render_mode = render_mode
        self._started = False

    @property
    def garment(self):
        """The garment: `faces`, the flat `rest_positions`, `layer`, `category`."""
        return self._episodes.garment

    @property
    def pick_place(self) -> PickPlaceConfig:
        """The pick-and-place settings every step runs with (training checkpoints record them)."""
        return self._episodes.pick_place

    @property
    def fling(self) -> FlingConfig:
        """The fling's settings (used where `primitives` holds "fling")."""
        return self._episodes.fling_config

    @property
    def primitives(self) -> tuple[str, ...]:
        """What a step can do, in the order of a OneOf action's index: ("place",), ("fling",) or both."""
        return self._episodes.primitives

    @property
    def action_scale(self) -> str:
        """"metres" (actions are table coordinates in m) or "unit" ([-1, 1] spans the workspace)."""
        return self._episodes.action_scale

    @property
    def observation_dtype(self) -> str:
        """"float32" (depth in m, mask 0/1) or "uint8" (depth in mm, mask 0/255)."""
        return self._episodes.observation_dtype

    @property
    def workspace(self) -> float:
        """Side of the square workspace the camera sees, metres (centred at the origin)."""
        return self._episodes.workspace

    @property
    def camera(self) -> Camera:
        """The observation camera: `world_to_pixel`, `pixel_to_world`, `contains`."""
        return self._episodes.camera

    @property
    def tasks(self) -> TaskSet:
        return self._episodes.tasks

    @property
    def sim(self) -> ClothSim:
        return self._episodes.sim

    def frames(self, actions=None, kinds=None) -> np.ndarray:
        """(B, S, S, 3) RGB pictures of the current state at `render_resolution`, whatever the
        render mode, with `actions` (B, 4) drawn as pick (dot) and place (arrow), or for a fling as
        its two grasps (dots joined by a line), as the primitives `kinds` (B,) index into
        `primitives` (default: the last step's); default the last actions; a row with a NaN draws nothing."""
        B = self._episodes.batch
        if actions is not None and np.shape(actions) != (B, 4):
            raise ValueError(f"actions must have shape ({B}, 4), got {np.shape(actions)}")
        if kinds is not None and (np.shape(kinds) != (B,) or not all(
                isinstance(k, (int, np.integer)) and 0 <= k < len(self.primitives) for k in np.asarray(kinds).tolist())):
            raise ValueError(f"kinds must be {B} integers in [0, {len(self.primitives)}) indexing primitives "
                             f"{self.primitives}, got {kinds!r}")
        return self._episodes.frames(actions, kinds)

    def close(self, **kwargs) -> None:
        """Free the Taichi fields of the simulator and renderers (Taichi keeps them until `ti.reset`
        otherwise, and one process may hold about 500 simulators and renderers). Calling reset,
        step or frames afterwards is an error; a second close does nothing."""
        self._episodes.close()
        self.closed = True


def primitive_config(config, kind: type, name: str):
    """`config` as a `kind` (PickPlaceConfig or FlingConfig): None gives the defaults, a dict (from a
    config file or a checkpoint's record) its fields."""
    if config is None:
        return kind()
    if isinstance(config, dict):
        return kind(**config)
    if not isinstance(config, kind):
        raise TypeError(f"{name} must be a {kind.__name__} (taichi_cloth.primitive) or a dict of its "
                        f"fields, got {type(config).__name__}")
    return config


class ClothUnfoldEnv(_PublicViews, gym.Env):
    """Unfold one crumpled garment on a table by pick-and-place (see the module docstring).

    Args:
        category: garment category; picks the shipped test set when `tasks` is None.
        tasks: a task file (see `taichi_cloth.tasks`) or a TaskSet; default
            assets/tasks/<category>-test.npz.
        resolution: side of the observation images, pixels.
        max_steps: steps before the episode is truncated.
        reward: "threshold" (default), "over" or "immediate" (see the module docstring).
        sim_config: simulator settings; default those the tasks were made with.
        pick_place: the primitive's heights, speeds, slanted descent, settling cap and pause
            before the release (a PickPlaceConfig or a dict of its fields; default PickPlaceConfig()).
        primitives: ("place",) (default), ("fling",) or ("place", "fling"): what a step does.
        fling: the fling's heights, widths and speeds (a FlingConfig or a dict of its fields).
        render_mode: None or "rgb_array" (frames of `render_resolution` pixels with the action).
        arch: Taichi backend, used only if the program has not called ti.init itself.
        action_scale: "metres" (default: the Box is the workspace, +-workspace/2 m) or "unit"
            (the Box is [-1, 1]^4, mapped linearly onto the workspace).
        observation_dtype: "float32" (default: depth in metres, mask 0/1) or "uint8" (depth in
            millimetres clipped at 255, mask 0/255: every key an image, as SB3's CNNs expect).
    """
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, category: str | None = "shirt", tasks=None, resolution: int = 128,
                 max_steps: int = 10, reward: str = "threshold", sim_config: SimConfig | None = None,
                 pick_place: PickPlaceConfig | dict | None = None, render_mode: str | None = None,
                 render_resolution: int = 256, arch: str = "cpu", action_scale: str = "metres",
                 observation_dtype: str = "float32", primitives: tuple[str, ...] = ("place",),
                 fling: FlingConfig | dict | None = None):
        self._setup(1, render_mode, category, tasks, resolution, max_steps, reward, sim_config,
                    pick_place, render_resolution, arch, action_scale, observation_dtype, primitives, fling)
        self.observation_space = self._episodes.single_observation_space
        self.action_space = self._episodes.single_action_space

    def positions(self) -> np.ndarray:
        """(N, 3) particle positions, metres."""
        return self._episodes.sim.positions()[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        index = options.pop("task_index", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; the only option is task_index")
        if index is None:
            index = int(self.np_random.integers(len(self._episodes.tasks)))
        index = self._episodes.check_task_index(index)
        self._episodes.reset(np.ones(1, dtype=bool), np.array([index]))
        self._started = True
        return self._episodes.observation(0), self._episodes.info(0)

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._episodes.ended[0]:
            raise RuntimeError(f"the episode has ended ({self._episodes.end_reason[0]}); call reset()")
        envs = np.ones(1, dtype=bool)
        if len(self._episodes.primitives) == 1:
            action = np.asarray(action, dtype=np.float64)[None]
        kinds, a = self._episodes.check_actions(action, envs)
        result = self._episodes.act(kinds, a, envs)
        return (self._episodes.observation(0), float(result["reward"][0]),
                bool(result["terminated"][0]), bool(result["truncated"][0]),
                self._episodes.info(0, result))

    def render(self):
        if self.render_mode == "rgb_array":
            return self._episodes.frames()[0]
        return None


class ClothUnfoldVectorEnv(_PublicViews, VectorEnv):
    """`num_envs` ClothUnfold environments in one simulator; arguments as ClothUnfoldEnv.

    Sub-environment b reset with seed s + b behaves exactly like ClothUnfoldEnv reset with that
    seed. `reset(options={"task_index": [...], "reset_mask": [...]})` takes one task per environment
    and resets only the masked ones. `autoreset_mode`: NEXT_STEP (default, Gymnasium's) resets an
    ended sub-environment on the next step; DISABLED leaves it ended (its actions are ignored, its
    reward is 0 and its flags False) until `reset` with a `reset_mask` brings it back, so a batch of
    episodes can run to their ends side by side.
    """
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 2, category: str | None = "shirt", tasks=None,
                 resolution: int = 128, max_steps: int = 10, reward: str = "threshold",
                 sim_config: SimConfig | None = None, pick_place: PickPlaceConfig | dict | None = None,
                 render_mode: str | None = None, render_resolution: int = 256, arch: str = "cpu",
                 action_scale: str = "metres", observation_dtype: str = "float32",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 primitives: tuple[str, ...] = ("place",), fling: FlingConfig | dict | None = None):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        modes = (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)
        if AutoresetMode(autoreset_mode) not in modes:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in modes]}, got {autoreset_mode!r}")
        self.metadata = {**self.metadata, "autoreset_mode": AutoresetMode(autoreset_mode)}
        self._setup(int(num_envs), render_mode, category, tasks, resolution, max_steps, reward,
                    sim_config, pick_place, render_resolution, arch, action_scale, observation_dtype,
                    primitives, fling)
        self.num_envs = int(num_envs)
        self.single_observation_space = self._episodes.single_observation_space
        self.single_action_space = self._episodes.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]

    def positions(self) -> np.ndarray:
        """(B, N, 3) particle positions, metres."""
        return self._episodes.sim.positions()

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        B = self.num_envs
        options = dict(options or {})
        index = options.pop("task_index", None)
        mask = np.asarray(options.pop("reset_mask", np.ones(B, dtype=bool)))
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; use task_index or reset_mask")
        if mask.dtype != bool or mask.shape != (B,):
            raise ValueError(f"reset_mask must be a bool array of shape ({B},), got {mask.dtype} {mask.shape}")
        if index is not None:
            if np.ndim(index) not in (0, 1) or np.size(index) not in (1, B):
                raise ValueError(f"task_index must be an integer or {B} integers, got {index!r}")
            tasks = np.array([self._episodes.check_task_index(i)
                              for i in np.broadcast_to(np.asarray(index), (B,))])
        if seed is not None:
            seeds = [seed + b for b in range(B)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != B:
                raise ValueError(f"seed must be an int or a list of {B} seeds, got {seed!r}")
            self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        if index is None:
            tasks = self._draw_tasks(mask)
        self._episodes.reset(mask, tasks)
        self._started = True
        return self._episodes.observations(), self._infos(None, mask)

    def end_episodes(self, mask, reason: str) -> None:
        """End the running episodes where `mask` (B,) is set, from outside (e.g. when the policy has
        no valid action left): they take no further steps and keep `reason` as their end reason; with
        NEXT_STEP autoreset they reset on the next step, with "Disabled" they wait for reset()."""
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != (self.num_envs,):
            raise ValueError(f"mask must be a bool array of shape ({self.num_envs},), got {mask.dtype} {mask.shape}")
        if not isinstance(reason, str) or not reason:
            raise ValueError(f"reason must be a non-empty string, got {reason!r}")
        running = mask & ~self._episodes.ended
        self._episodes.ended[running] = True
        self._episodes.end_reason[running] = reason

    def _draw_tasks(self, envs: np.ndarray) -> np.ndarray:
        n = len(self._episodes.tasks)
        return np.array([int(self._rngs[b].integers(n)) if envs[b] else 0 for b in range(self.num_envs)])

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        autoreset = self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        resetting = self._episodes.ended & autoreset
        acting = ~self._episodes.ended
        kinds, a = self._episodes.check_actions(actions, acting)
        if resetting.any():
            self._episodes.reset(resetting, self._draw_tasks(resetting))
        result = self._episodes.act(kinds, np.where(acting[:, None], a, 0.0), acting)
        return (self._episodes.observations(), result["reward"], result["terminated"],
                result["truncated"], self._infos(result, acting | resetting, ~acting))

    def _infos(self, result: dict | None, present: np.ndarray, not_acting: np.ndarray | None = None) -> dict:
        """Gymnasium's vector info layout: one array per key plus a `_key` mask of where it is set."""
        rows = [self._episodes.info(b, None if result is None or (not_acting is not None and not_acting[b])
                                    else result) for b in range(self.num_envs)]
        infos = {}
        for key in rows[0]:
            values = [r[key] for r in rows]
            dtype = object if key == "end_reason" else np.asarray(values).dtype
            infos[key] = np.array(values, dtype=dtype)
            infos["_" + key] = present.copy()
        return infos

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(self._episodes.frames())
        return None


class EpisodeRecorder:
    """Collects frames and writes them as an MP4 or GIF with OpenCV.

        recorder = EpisodeRecorder(env)          # env made with render_mode="rgb_array"
        obs, info = env.reset(seed=0); recorder.capture()
        ... env.step(action); recorder.capture()
        recorder.save("episode.mp4")             # or .gif
    """

    def __init__(self, env, fps: float = 2.0):
        if getattr(env, "render_mode", None) != "rgb_array":
            raise ValueError("EpisodeRecorder needs an environment made with render_mode='rgb_array'")
        self.env, self.fps, self.frames = env, float(fps), []

    def capture(self) -> None:
        self.frames.append(np.asarray(self.env.render()))

    def save(self, path: str | Path) -> Path:
        if not self.frames:
            raise ValueError("no frames captured: call capture() after reset() and after each step()")
        return write_video(self.frames, path, self.fps)


def record_episode(env, policy, path: str | Path, seed: int | None = None, options: dict | None = None,
                   fps: float = 2.0) -> dict:
    """Run one episode of `policy(obs, info) -> action` and save it to `path` (.mp4 or .gif);
    returns the last info."""
    recorder = EpisodeRecorder(env, fps)
    obs, info = env.reset(seed=seed, options=options)
    recorder.capture()
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        recorder.capture()
        done = terminated or truncated
    recorder.save(path)
    return info
