"""The two primitives, each for B cloths at once: pick-and-place (one gripper grasps, lifts,
carries, lowers, holds, releases; the cloth settles) and the dual-arm fling (two grippers grasp,
lift, pull the cloth out between them, swing it forward and back while lowering, release).

The grippers are kinematic: approaching and retreating cost no simulation, so the simulated part
starts with the grasp. Each cloth follows its own schedule and stops stepping once it has
settled, so a cloth's result does not depend on the rest of the batch.
"""
from dataclasses import dataclass

import numpy as np

from .cli import param
from .sim import ClothSim, SimConfig


def check_length(label: str, value) -> None:
    if isinstance(value, bool) or not (np.isfinite(value) and value >= 0):
        raise ValueError(f"{label} must be a finite length >= 0 m, got {value!r}")


def check_frames(label: str, value) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) and value >= 0):
        raise ValueError(f"{label} must be an integer >= 0, got {value!r}")


@dataclass(frozen=True)
class PickPlaceConfig:
    """Heights and speeds of the primitive (the gripper eases in and out of every segment).

    The gripper comes down on a slant over the last `lay_distance` of the move, so the cloth
    hanging below it is laid down behind the place point. Lowered straight down, the hanging cloth
    buckles into a fold under the gripper, which tips the grasped point a few centimetres past the
    place point once it opens (`bench/sim.py` place_* rows: default shirt a median 4.8 cm off with
    `lay_distance=0`, 1.7 cm with 0.2 m). The reference lowers straight down and opens 8 cm above
    the pile. `hold_frames` keeps the gripper still before it opens, while the pile settles."""
    lift_height: float = param(0.25, "m above the table while carrying")
    place_height: float = param(0.04, "m above the table where the gripper opens, >= the cloth thickness")
    lift_speed: float = param(0.5, "m/s, mean vertical speed (a slanted leg: the slower of its two parts)")
    move_speed: float = param(0.3, "m/s, mean horizontal speed")
    lay_distance: float = param(0.2, "m of the move over which the gripper descends (0: straight down)")
    max_settle_frames: int = param(90, "frames of settling at most after the release")
    gripper: int = param(0, "which gripper of the simulator does the work")
    hold_frames: int = param(0, "frames the gripper stays still before it opens, while the pile settles")

    def __post_init__(self):
        if not (0 <= self.place_height < self.lift_height):
            raise ValueError(f"need 0 <= place_height < lift_height, got {self.place_height} and "
                             f"{self.lift_height}")
        if not (self.lift_speed > 0 and self.move_speed > 0):
            raise ValueError(f"speeds must be > 0, got lift {self.lift_speed}, move {self.move_speed}")
        check_length("lay_distance", self.lay_distance)
        if self.max_settle_frames < 0:
            raise ValueError(f"max_settle_frames must be >= 0, got {self.max_settle_frames}")
        check_frames("hold_frames", self.hold_frames)

    def check_fits(self, sim_config: SimConfig) -> None:
        """The gripper holds particles up to one thickness below itself: opening lower than that
        would have pushed them under the table."""
        if self.place_height < sim_config.thickness:
            raise ValueError(f"place_height {self.place_height} m is below the cloth thickness "
                             f"{sim_config.thickness} m: the gripper would push the particles it holds "
                             "(up to a thickness below it) under the table; raise place_height")


def smoothstep(t: np.ndarray) -> np.ndarray:
    """Ease in and out: zero velocity at both ends of a segment."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def segment(a: np.ndarray, b: np.ndarray, seconds: float, frame_dt: float, eased: bool = True) -> np.ndarray:
    """Per-frame points (T, 3) from `a` (excluded) to `b` (included), eased (or, not `eased`, at a
    constant speed), over `seconds` rounded up to whole frames (at least one)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(1, int(np.ceil(seconds / frame_dt)))
    s = np.arange(1, n + 1) / n
    return a + (smoothstep(s) if eased else s)[:, None] * (b - a)


def gripper_path(start: np.ndarray, place_xy: np.ndarray, config: PickPlaceConfig,
                 frame_dt: float) -> np.ndarray:
    """Waypoints per frame (T, 3) from the grasp point: up, across, down on a slant over the last
    `lay_distance` of the move (all of it if the move is shorter), then still. Each leg takes as
    long as the slower of its vertical part at `lift_speed` and its horizontal part at `move_speed`."""
    def leg(a, b):
        seconds = max(abs(b[2] - a[2]) / config.lift_speed, np.linalg.norm(b[:2] - a[:2]) / config.move_speed)
        return segment(a, b, seconds, frame_dt)

    place_xy = np.asarray(place_xy, dtype=np.float64)
    lift_top = np.array([start[0], start[1], max(config.lift_height, start[2])])
    move = place_xy - lift_top[:2]
    length = np.linalg.norm(move)
    lay = min(config.lay_distance, length)
    descent_top = np.append(place_xy - lay / length * move if lay > 0 else place_xy, lift_top[2])
    lowered = np.array([place_xy[0], place_xy[1], config.place_height])
    legs = [leg(start, lift_top)]
    if lay < length:  # a leg of no length would still take a frame
        legs.append(leg(lift_top, descent_top))
    legs += [leg(descent_top, lowered), np.repeat(lowered[None], config.hold_frames, axis=0)]
    return np.concatenate(legs)


def table_points(batch: int, **named) -> list[np.ndarray]:
    """Each of the named arrays as float64, checked to be (batch, 2) finite table points."""
    out = []
    for name, points in named.items():
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (batch, 2):
            raise ValueError(f"{name} must have shape ({batch}, 2), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError(f"{name} contain NaN or inf")
        out.append(points)
    return out


def pick_and_place(sim: ClothSim, picks: np.ndarray, places: np.ndarray,
                   config: PickPlaceConfig = PickPlaceConfig(), envs: np.ndarray | None = None) -> dict:
    """Run one pick-and-place in every cloth of `sim`: picks and places are (B, 2) table points, m.

    Returns {"grasped": (B,) bool, "frames": (B,) frames simulated, "settled": (B,) bool, True
    where the cloth came to rest within `max_settle_frames` of the release}. A pick that reaches
    no cloth leaves that cloth untouched and unstepped (grasped=False, 0 frames, settled=False).
    """
    B = sim.batch
    picks, places = table_points(B, picks=picks, places=places)
    config.check_fits(sim.config)
    envs = sim.env_mask(envs)
    g = config.gripper
    grasped = sim.grasp(g, picks, envs) > 0
    start = sim.gripper_positions()[:, g]
    paths = [gripper_path(start[b], places[b], config, sim.config.frame_dt) if grasped[b] else
             np.zeros((0, 3)) for b in range(B)]
    path_frames = np.array([len(p) for p in paths])

    frames = np.zeros(B, dtype=np.int64)
    settled = np.zeros(B, dtype=bool)
    active = grasped.copy()
    targets = sim.gripper_positions()[:, g].copy()
    f = 0
    while active.any():
        carrying = active & (f < path_frames)
        for b in np.flatnonzero(carrying):
            targets[b] = paths[b][f]
        sim.move_gripper(g, targets)
        sim.step(active=active)
        frames += active
        f += 1
        release = active & (f == path_frames)
        if release.any():
            sim.release(g, release)
        settling = active & (f > path_frames)
        slow = sim.settled()
        settled |= settling & slow
        active &= ~(settling & (slow | (f - path_frames >= config.max_settle_frames)))
    return {"grasped": grasped, "frames": frames, "settled": settled}


@dataclass(frozen=True)
class FlingConfig:
    """The dual-arm fling of Cloth Funnels (`pick_and_fling_primitive`, for garments), its speeds
    turned from metres per 0.01 s step into m/s. Two grippers grasp, lift the cloth and carry it to
    a pose `back_distance` behind the workspace centre (-y), `width` apart along x; the cloth hangs
    still; the grippers swing forward (+y) by the hanging cloth's height, back while lowering, and
    open, so that the cloth lands spread over the centre (docs/environment.md, "The fling").

    Where the reference senses, this uses the simulator's state: the width is `taut_fraction` of
    the rest-surface distance between the grasped points (the reference pulls apart 2 cm at a time
    until the cloth's middle stops moving), and the fling height keeps the hanging cloth's lowest
    point `clearance` above the table (the reference nudges its 0.7 m by 3 cm once)."""
    lift_height: float = param(0.7, "m, height of the grippers while the cloth hangs before the fling")
    lift_speed: float = param(0.9, "m/s, mean speed of the lift")
    move_speed: float = param(0.6, "m/s, mean speed to the pose before the fling")
    back_distance: float = param(0.3, "m behind the workspace centre (-y) where the cloth hangs before the fling")
    taut_fraction: float = param(0.9, "the grippers pull apart to this fraction of the rest-surface distance "
                                      "between the grasped points")
    max_width: float = param(0.5, "m, the widest the grippers pull apart")
    max_hang_frames: int = param(60, "frames the cloth hangs at most, waiting to come to rest, before the fling")
    clearance: float = param(0.1, "m between the table and the hanging cloth's lowest point during the fling")
    min_fling_height: float = param(0.3, "m, the lowest the fling height is set to")
    max_fling_height: float = param(1.0, "m, the highest the fling height is set to")
    fling_speed: float = param(0.8, "m/s, constant speed of the swing forward")
    lower_speed: float = param(1.0, "m/s, constant speed of the swing back and down")
    drag_speed: float = param(0.5, "m/s, constant speed of the last pull back before the release")
    release_height: float = param(0.06, "m above the table where the grippers open, >= the cloth thickness")
    max_settle_frames: int = param(90, "frames of settling at most after the release")

    def __post_init__(self):
        for name in ("lift_speed", "move_speed", "fling_speed", "lower_speed", "drag_speed", "max_width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (np.isfinite(value) and value > 0):
                raise ValueError(f"FlingConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("back_distance", "clearance"):
            check_length(f"FlingConfig.{name}", getattr(self, name))
        if not 0 < self.taut_fraction <= 1:
            raise ValueError(f"FlingConfig.taut_fraction must be in (0, 1], got {self.taut_fraction!r}")
        if not (0 <= self.release_height < self.min_fling_height <= self.lift_height <= self.max_fling_height
                and np.isfinite(self.max_fling_height)):
            raise ValueError("FlingConfig needs 0 <= release_height < min_fling_height <= lift_height <= "
                             f"max_fling_height (finite), got {self.release_height}, {self.min_fling_height}, "
                             f"{self.lift_height}, {self.max_fling_height}")
        for name in ("max_hang_frames", "max_settle_frames"):
            check_frames(f"FlingConfig.{name}", getattr(self, name))

    def check_fits(self, sim_config: SimConfig) -> None:
        if sim_config.max_grippers < 2:
            raise ValueError(f"the fling needs two grippers, the simulator has {sim_config.max_grippers}: "
                             "raise SimConfig.max_grippers")
        if self.release_height < sim_config.thickness:
            raise ValueError(f"release_height {self.release_height} m is below the cloth thickness "
                             f"{sim_config.thickness} m: the grippers would push the particles they hold "
                             "under the table; raise release_height")


def parallel_leg(starts: np.ndarray, ends: np.ndarray, speed: float, frame_dt: float,
                 eased: bool = True) -> np.ndarray:
    """Per-frame points (T, 2, 3) of two grippers moving from `starts` to `ends` (2, 3) together,
    in the time the farther of them takes at `speed`."""
    seconds = np.linalg.norm(ends - starts, axis=1).max() / speed
    return np.stack([segment(a, b, seconds, frame_dt, eased) for a, b in zip(starts, ends)], axis=1)


def fling_setup_path(grasps: np.ndarray, width: float, config: FlingConfig, frame_dt: float) -> np.ndarray:
    """(T, 2, 3) from the grasp points (2, 3), gripper 0 first: straight up to `lift_height`, then
    to the pose before the fling, gripper 0 at +x, `width` apart, `back_distance` behind the centre."""
    lifted = grasps.copy()
    lifted[:, 2] = config.lift_height
    pose = np.array([[width / 2, -config.back_distance, config.lift_height],
                     [-width / 2, -config.back_distance, config.lift_height]])
    return np.concatenate([parallel_leg(grasps, lifted, config.lift_speed, frame_dt),
                           parallel_leg(lifted, pose, config.move_speed, frame_dt)])


def fling_swing_path(pose: np.ndarray, lowest: float, highest: float, config: FlingConfig,
                     frame_dt: float) -> np.ndarray:
    """(T, 2, 3) of the fling from the pose (2, 3), for a hanging cloth whose particles span
    heights [lowest, highest]: raised or lowered so the lowest point clears the table by
    `clearance`, back to -a, forward to +a (a: half the cloth's hanging height), back and down to
    -0.9 a at `release_height`, then back to -a at `drag_speed`, all at constant speeds (Cloth
    Funnels' `fling_primitive`)."""
    height = float(np.clip(pose[0, 2] + config.clearance - lowest, config.min_fling_height,
                           config.max_fling_height))
    a = (highest - lowest) / 2

    def at(y, z):
        return np.column_stack([pose[:, 0], [y, y], [z, z]])

    legs = [(at(-a, height), config.fling_speed), (at(a, height), config.fling_speed),
            (at(-0.9 * a, config.release_height), config.lower_speed),
            (at(-a, config.release_height), config.drag_speed)]
    path, here = [], pose
    for there, speed in legs:
        path.append(parallel_leg(here, there, speed, frame_dt, eased=False))
        here = there
    return np.concatenate(path)


def fling(sim: ClothSim, picks_a: np.ndarray, picks_b: np.ndarray, config: FlingConfig = FlingConfig(),
          envs: np.ndarray | None = None) -> dict:
    """Run one fling in every cloth of `sim` with grippers 0 and 1: picks_a and picks_b are (B, 2)
    table points, m; gripper 0 takes the one with the larger x and goes to the +x side.

    Returns {"grasped": (B,) bool, both points reached cloth; "frames": (B,) frames simulated;
    "settled": (B,) bool, at rest within `max_settle_frames` of the release; "width": (B,) m the
    grippers pulled apart to (NaN where not grasped)}. A cloth where either pick reaches no cloth
    is left untouched and unstepped (grasped=False, 0 frames).
    """
    B = sim.batch
    picks_a, picks_b = table_points(B, picks_a=picks_a, picks_b=picks_b)
    config.check_fits(sim.config)
    envs = sim.env_mask(envs)
    a_right = (picks_a[:, 0] > picks_b[:, 0]) | ((picks_a[:, 0] == picks_b[:, 0]) & (picks_a[:, 1] >= picks_b[:, 1]))
    right, left = np.where(a_right[:, None], picks_a, picks_b), np.where(a_right[:, None], picks_b, picks_a)

    first = sim.grasp(0, right, envs) > 0
    surface = sim.grippers.anchor_dist.to_numpy()  # rest-surface distance to gripper 0's particles
    grasped = first & (sim.grasp(1, left, first) > 0)
    if (first & ~grasped).any():
        sim.release(0, first & ~grasped)  # the second point missed: the cloth is left as it was
    held = sim.grippers.grip.to_numpy() == 1
    width = np.full(B, np.nan)
    for b in np.flatnonzero(grasped):
        width[b] = min(config.max_width, config.taut_fraction * float(surface[b, held[b]].min()))

    frame_dt = sim.config.frame_dt
    start = sim.gripper_positions()[:, :2].astype(np.float64)
    paths = [fling_setup_path(start[b], width[b], config, frame_dt) if grasped[b] else None for b in range(B)]
    path_frames = np.array([0 if p is None else len(p) for p in paths])
    phase = np.where(grasped, SETUP, DONE)
    cursor = np.zeros(B, dtype=np.int64)     # the next frame of the cloth's path
    waited = np.zeros(B, dtype=np.int64)     # frames hung or settled in the present phase
    frames = np.zeros(B, dtype=np.int64)
    settled = np.zeros(B, dtype=bool)
    targets = start.copy()
    while (phase != DONE).any():
        moving = (phase == SETUP) | (phase == SWING)
        for b in np.flatnonzero(moving):
            targets[b] = paths[b][cursor[b]]
        cursor += moving
        active = phase != DONE
        sim.move_gripper(0, targets[:, 0])
        sim.move_gripper(1, targets[:, 1])
        sim.step(active=active)
        frames += active
        slow = sim.settled()
        at_end = moving & (cursor == path_frames)
        hanging, settling = phase == HANG, phase == SETTLE
        waited += hanging | settling
        swing = hanging & (slow | (waited >= config.max_hang_frames))
        if swing.any():
            x = sim.positions()
            for b in np.flatnonzero(swing):
                paths[b] = fling_swing_path(targets[b], x[b, :, 2].min(), x[b, :, 2].max(), config, frame_dt)
                path_frames[b] = len(paths[b])
        release = at_end & (phase == SWING)
        if release.any():
            sim.release(0, release)
            sim.release(1, release)
        settled |= settling & slow
        done = settling & (slow | (waited >= config.max_settle_frames))
        cursor[swing] = 0
        waited[swing | release | (at_end & (phase == SETUP))] = 0
        phase = np.select([at_end & (phase == SETUP), swing, release, done],
                          [HANG, SWING, SETTLE, DONE], phase)
    return {"grasped": grasped, "frames": frames, "settled": settled, "width": width}


SETUP, HANG, SWING, SETTLE, DONE = range(5)  # the phases of a fling, per cloth
