"""The observation-aligned action space: R rotations x S scales of the top-down image, one
pick-and-place (or fling) per pixel of every view.

View (r, s) of an observation is the image turned by the angle phi_r = 2 pi r / R and zoomed out
by scale_s (times the adaptive factor, which zooms in on a small crumpled cloth). Pixel (row, col)
of that view is an action: pick at the world point under it, place `place_pixels` view pixels
further along the view's +x axis, that is a world distance of place_pixels * pixel size * scale in
the world direction phi_r (counter-clockwise from +x). One function, `view_to_image`, maps view
pixels to image pixels: the views are warped with it (through `affine_grid`) and actions are
decoded with it, so the two cannot disagree.

For the fling (`ActionMaps(..., primitive="fling")`, FlingBot's and Cloth Funnels' maps) pixel
(row, col) of view (r, s) is the fling's centre: its two grasps lie `fling_pixels` view pixels
either side of it along the view's x axis, and the R rotations span a half turn (a fling is the
same turned by 180 degrees). A fling pixel is valid where both grasps are on cloth and inside the
image.

Several primitives (Cloth Funnels: pick-and-place and fling) are the maps of each, one after the
other (`PrimitiveMaps`): an index names the primitive and its pixel.

    maps = ActionMaps(ActionMapConfig(), resolution=128)
    views = maps.views(obs)                # (B, R, S, C, H, W) images, (B, R, S, H, W) valid mask
    world = maps.decode(index, views)      # (B, 4) pick x, y, place x, y in metres
    maps = make_maps(ActionMapConfig(), 128, primitives=("place", "fling"))
    kinds, world = maps.decode_actions(index, maps.views(obs))   # (B,) primitive index, (B, 4) metres
"""
import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from taichi_cloth.env import DEPTH_UNIT_UINT8, PRIMITIVES, ClothUnfoldEnv
from taichi_cloth.render import WORKSPACE, Camera


@dataclass(frozen=True)
class ActionMapConfig:
    """Rotations, scales and validity rules of the spatial action space."""
    rotations: int = 16                   # views turned 360 / rotations degrees apart
    scales: tuple = (1.0, 1.5, 2.0, 2.5, 3.0)  # zoom-out factors (> 1 sees more of the table)
    place_pixels: float = 10.0            # place = pick + this many view pixels along view +x
    margin: int = 16                      # pick and place keep this many image pixels from the edge
    adaptive: bool = True                 # scales x min(1, 1.5 * cloth extent / image size)
    fling_pixels: float = 16.0            # a fling's grasps = its pixel -+ this many view pixels along view +x

    def __post_init__(self):
        if int(self.rotations) != self.rotations or self.rotations < 1:
            raise ValueError(f"rotations must be a positive integer, got {self.rotations!r}")
        if not self.scales or min(self.scales) <= 0:
            raise ValueError(f"scales must be positive numbers, got {self.scales!r}")
        if not self.place_pixels > 0 or self.margin < 0:
            raise ValueError(f"need place_pixels > 0 and margin >= 0, got {self.place_pixels}, {self.margin}")
        if not self.fling_pixels > 0:
            raise ValueError(f"need fling_pixels > 0, got {self.fling_pixels}")
        object.__setattr__(self, "scales", tuple(float(s) for s in self.scales))


@dataclass
class Views:
    """The R x S views of a batch of observations and what is needed to decode their pixels."""
    images: torch.Tensor      # (B, R, S, C, H, W) float
    valid: torch.Tensor       # (B, R, S, H, W) bool: the pixel is a valid action
    theta: torch.Tensor       # (B, R, S, 2, 3) view -> image affine maps, normalised coordinates

    @property
    def flat_valid(self) -> torch.Tensor:
        return self.valid.flatten(1)

    def select(self, keep) -> "Views":
        """The views of the observations where `keep` (B,) is true."""
        k = torch.as_tensor(keep, device=self.valid.device)
        return Views(self.images[k], self.valid[k], self.theta[k])

    def to(self, device) -> "Views":
        return Views(self.images.to(device), self.valid.to(device), self.theta.to(device))


class ActionMaps:
    """Builds the views of observations (on any device) and decodes flat action indices, of the
    pick-and-place or of the fling (`primitive`)."""

    def __init__(self, config: ActionMapConfig = ActionMapConfig(), resolution: int = 128,
                 workspace: float = WORKSPACE, primitive: str = "place"):
        if primitive not in PRIMITIVES:
            raise ValueError(f"primitive must be one of {PRIMITIVES}, got {primitive!r}")
        self.config, self.resolution, self.primitive = config, int(resolution), primitive
        if 2 * config.margin >= self.resolution:
            raise ValueError(f"margin {config.margin} leaves no pixel of a {resolution}-pixel image")
        self.camera = Camera(self.resolution, workspace)
        self.shape = (config.rotations, len(config.scales), self.resolution, self.resolution)
        self.n_actions = int(np.prod(self.shape))

    # ------------------------------------------------------------------ geometry
    def angles(self) -> torch.Tensor:
        """(R,) world angle of each rotation's view x axis (the place direction, or the line from a
        fling's first grasp to its second), radians counter-clockwise: a full turn, a half for the fling."""
        turn = 2 * math.pi if self.primitive == "place" else math.pi
        return torch.arange(self.config.rotations, dtype=torch.float64) * (turn / self.config.rotations)

    def offsets(self) -> tuple[float, float]:
        """View pixels along view +x from an action's pixel to its two points: pick and place, or
        the fling's two grasps."""
        if self.primitive == "place":
            return 0.0, self.config.place_pixels
        return -self.config.fling_pixels, self.config.fling_pixels

    def adaptive_factor(self, mask: torch.Tensor) -> torch.Tensor:
        """(B,) min(1, 1.5 * cloth extent / image size): a small cloth is seen bigger."""
        B, H, W = mask.shape
        if not self.config.adaptive:
            return torch.ones(B, dtype=torch.float64, device=mask.device)
        rows, cols = mask.any(dim=2), mask.any(dim=1)
        index = torch.arange(H, device=mask.device)
        def span(on):
            first = torch.where(on, index, H).min(dim=1).values
            last = torch.where(on, index, -1).max(dim=1).values
            return (last - first + 1).clamp(min=1)
        extent = torch.maximum(span(rows), span(cols)).to(torch.float64)
        return torch.clamp(1.5 * extent / H, max=1.0)

    def view_matrices(self, factor: torch.Tensor) -> torch.Tensor:
        """theta (B, R, S, 2, 3): normalised view coords -> image coords, the view of rotation r and
        scale s zoomed out by factor * scales[s] (the length of theta's columns).

        In image coordinates x grows with the column (world +x) and y with the row (world -y), so a
        world direction (cos phi, sin phi) is (cos phi, -sin phi): the view's x axis goes there.
        """
        phi = self.angles().to(factor.device)
        scales = torch.tensor(self.config.scales, dtype=torch.float64, device=factor.device)
        scale = factor[:, None, None] * scales[None, None, :] * torch.ones_like(phi)[None, :, None]
        c, s = torch.cos(phi)[None, :, None], torch.sin(phi)[None, :, None]
        theta = torch.zeros(*scale.shape, 2, 3, dtype=torch.float64, device=factor.device)
        theta[..., 0, 0], theta[..., 0, 1] = scale * c, scale * s
        theta[..., 1, 0], theta[..., 1, 1] = -scale * s, scale * c
        return theta

    def view_to_image(self, theta: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Continuous image (row, col) of view pixels (row, col); theta (..., 2, 3) broadcasts."""
        n = self.resolution
        x = (2 * cols.to(torch.float64) + 1) / n - 1
        y = (2 * rows.to(torch.float64) + 1) / n - 1
        ix = theta[..., 0, 0] * x + theta[..., 0, 1] * y + theta[..., 0, 2]
        iy = theta[..., 1, 0] * x + theta[..., 1, 1] * y + theta[..., 1, 2]
        return ((iy + 1) * n - 1) / 2, ((ix + 1) * n - 1) / 2

    # ------------------------------------------------------------------ views
    def views(self, images: torch.Tensor, mask: torch.Tensor) -> Views:
        """images (B, C, H, W) float, mask (B, H, W) of the cloth -> the R x S views and validity."""
        self._check(images, mask)
        mask = mask.bool()
        theta = self.view_matrices(self.adaptive_factor(mask))
        B, R, S = theta.shape[:3]
        H, W = images.shape[2:]
        flat = theta.reshape(B * R * S, 2, 3)
        grid = self._grid(flat, images)
        view_images = self._sample(images, grid, R * S, "bilinear")
        on_cloth = torch.ones(B * R * S, H, W, dtype=torch.bool, device=images.device)
        for offset in self.on_cloth_offsets():  # nearest: a view pixel is on cloth or not
            at = grid if offset == 0 else self._grid(self._shifted(flat, offset), images)
            on_cloth &= self._sample(mask[:, None].to(images.dtype), at, R * S, "nearest")[:, 0] > 0.5
        return Views(view_images.reshape(B, R, S, -1, H, W), on_cloth.reshape(B, R, S, H, W) & self._inside(theta),
                     theta)

    def views_at(self, images: torch.Tensor, mask: torch.Tensor, rotation: torch.Tensor,
                 scale_index: torch.Tensor) -> torch.Tensor:
        """Only view (rotation[b], scale_index[b]) of each observation: (B, C, H, W). The same
        matrices as `views`, for training on the executed action's view alone."""
        self._check(images, mask)
        theta = self.view_matrices(self.adaptive_factor(mask.bool()))
        b = torch.arange(len(images), device=images.device)
        return self._sample(images, self._grid(theta[b, rotation.long(), scale_index.long()], images), 1, "bilinear")

    # ------------------------------------------------------------------ the shared interface of maps
    @property
    def primitives(self) -> tuple[str, ...]:
        return (self.primitive,)

    def decode_actions(self, index: torch.Tensor, views: "Views") -> tuple[np.ndarray, np.ndarray]:
        """(B,) primitive indices (all 0) and the (B, 4) actions of `decode`."""
        world = self.decode(index, views)
        return np.zeros(len(world), dtype=np.int64), world

    def executed_views(self, images: torch.Tensor, mask: torch.Tensor, index: torch.Tensor) -> tuple:
        """For training on executed actions alone: their views (N, C, H, W), the value head that
        scores them (N,) (0: one primitive), and their pixels' rows and columns (N,)."""
        r, s, row, col = self.unravel(index)
        return self.views_at(images, mask, r, s), torch.zeros_like(row), row, col

    def on_cloth_offsets(self) -> tuple[float, ...]:
        """The points of `offsets` that must lie on cloth: the pick, or both of a fling's grasps."""
        return self.offsets()[:1] if self.primitive == "place" else self.offsets()

    def _check(self, images: torch.Tensor, mask: torch.Tensor) -> None:
        B, C, H, W = images.shape
        if (H, W) != (self.resolution, self.resolution) or mask.shape != (B, H, W):
            raise ValueError(f"expected images (B, C, {self.resolution}, {self.resolution}) and mask "
                             f"(B, {self.resolution}, {self.resolution}), got {tuple(images.shape)} "
                             f"and {tuple(mask.shape)}")

    def _shifted(self, theta: torch.Tensor, pixels: float) -> torch.Tensor:
        """The view maps moved `pixels` view pixels along view +x: pixel (row, col) of the result
        is pixel (row, col + pixels) of the original."""
        shifted = theta.clone()
        shifted[..., 2] = theta[..., 2] + theta[..., 0] * (2 * pixels / self.resolution)
        return shifted

    @staticmethod
    def _grid(theta: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """The sampling grid of the views theta (V, 2, 3) of images (B, C, H, W), V = B * views each."""
        B, C, H, W = images.shape
        return F.affine_grid(theta.to(images.dtype), (len(theta), C, H, W), align_corners=False)

    @staticmethod
    def _sample(x: torch.Tensor, grid: torch.Tensor, per_image: int, mode: str) -> torch.Tensor:
        """`per_image` views of each image of x (B, C, H, W) through grid: (B * per_image, C, H, W)."""
        B = x.shape[0]
        x = x[:, None].expand(B, per_image, *x.shape[1:]).reshape(B * per_image, *x.shape[1:])
        return F.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)

    def _inside(self, theta: torch.Tensor) -> torch.Tensor:
        """(B, R, S, H, W): both points of the action land `margin` pixels inside the image."""
        n, m = self.resolution, self.config.margin
        rows = torch.arange(n, device=theta.device)[:, None].expand(n, n)
        cols = torch.arange(n, device=theta.device)[None, :].expand(n, n)
        t = theta[:, :, :, None, None]
        ok = torch.ones(theta.shape[:3] + (n, n), dtype=torch.bool, device=theta.device)
        for offset in self.offsets():
            r, c = self.view_to_image(t, rows, cols + offset)
            # within [m - 0.5, n - 0.5 - m]: at least m whole pixels from each edge
            ok &= (r >= m - 0.5) & (r <= n - 0.5 - m) & (c >= m - 0.5) & (c <= n - 0.5 - m)
        return ok

    # ------------------------------------------------------------------ actions
    def unravel(self, index: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Flat indices (B,) -> (rotation, scale, row, col), each (B,)."""
        index = torch.as_tensor(index).long()
        if ((index < 0) | (index >= self.n_actions)).any():
            raise ValueError(f"action index out of range [0, {self.n_actions}): {index.tolist()}")
        R, S, H, W = self.shape
        return index // (S * H * W), index // (H * W) % S, index // W % H, index % W

    def decode(self, index: torch.Tensor, views: Views) -> np.ndarray:
        """Flat action indices (B,) of `views` -> (B, 4) world pick x, y and place x, y (or the
        fling's two grasps), metres.

        An index that is not a valid action of its observation raises ValueError."""
        index = torch.as_tensor(index, device=views.valid.device).long().reshape(-1)
        if index.shape[0] != views.valid.shape[0]:
            raise ValueError(f"need one index per observation ({views.valid.shape[0]}), got {index.shape[0]}")
        r, s, row, col = self.unravel(index)
        b = torch.arange(len(index), device=index.device)
        bad = ~views.valid[b, r, s, row, col]
        if bad.any():
            k = int(torch.nonzero(bad)[0])
            raise ValueError(f"action index {int(index[k])} of observation {k} is not a valid action "
                             "(off the cloth or too near the edge); sample from the valid mask")
        theta = views.theta[b, r, s]
        out = np.empty((len(index), 4))
        for k, offset in enumerate(self.offsets()):
            image_row, image_col = self.view_to_image(theta, row, col + offset)
            x, y = self.camera.pixel_to_world(image_row.cpu().numpy(), image_col.cpu().numpy())
            out[:, 2 * k], out[:, 2 * k + 1] = x, y
        return out


@dataclass
class MultiViews:
    """The views of each primitive of a PrimitiveMaps, in its order."""
    per_primitive: list[Views]

    @property
    def flat_valid(self) -> torch.Tensor:
        return torch.cat([v.flat_valid for v in self.per_primitive], dim=1)

    def select(self, keep) -> "MultiViews":
        return MultiViews([v.select(keep) for v in self.per_primitive])

    def to(self, device) -> "MultiViews":
        return MultiViews([v.to(device) for v in self.per_primitive])


class PrimitiveMaps:
    """The action maps of several primitives, one after the other: index i < A_0 is pixel i of the
    first primitive's maps, the next A_1 those of the second, and so on. Every primitive has the
    views of its own ActionMaps; a network scores primitive k's views with its output head k."""

    def __init__(self, config: ActionMapConfig = ActionMapConfig(), resolution: int = 128,
                 workspace: float = WORKSPACE, primitives: tuple[str, ...] = ("place", "fling")):
        if len(primitives) < 2 or len(set(primitives)) != len(primitives):
            raise ValueError(f"PrimitiveMaps takes two or more distinct primitives of {PRIMITIVES} "
                             f"(ActionMaps takes one), got {primitives!r}")
        self.maps = [ActionMaps(config, resolution, workspace, name) for name in primitives]
        self.config, self.resolution, self.camera = config, int(resolution), self.maps[0].camera
        self.primitives = tuple(primitives)
        self.n_actions = sum(m.n_actions for m in self.maps)
        self.starts = np.cumsum([0] + [m.n_actions for m in self.maps])

    def views(self, images: torch.Tensor, mask: torch.Tensor) -> MultiViews:
        return MultiViews([m.views(images, mask) for m in self.maps])

    def split(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat indices (B,) -> (primitive k, index within k's maps), each (B,)."""
        index = torch.as_tensor(index).long().reshape(-1)
        if ((index < 0) | (index >= self.n_actions)).any():
            raise ValueError(f"action index out of range [0, {self.n_actions}): {index.tolist()}")
        starts = torch.as_tensor(self.starts[1:-1], device=index.device)
        k = torch.bucketize(index, starts, right=True)
        return k, index - torch.as_tensor(self.starts, device=index.device)[k]

    def decode_actions(self, index: torch.Tensor, views: MultiViews) -> tuple[np.ndarray, np.ndarray]:
        """(B,) primitive indices and the (B, 4) actions in metres (pick, place; or the two grasps).
        An index that is not a valid action of its observation raises ValueError."""
        k, within = self.split(index)
        if len(k) != views.flat_valid.shape[0]:
            raise ValueError(f"need one index per observation ({views.flat_valid.shape[0]}), got {len(k)}")
        world = np.empty((len(k), 4))
        for p, maps in enumerate(self.maps):
            these = (k == p).cpu()
            if these.any():
                world[these.numpy()] = maps.decode(within[these], views.per_primitive[p].select(these))
        return k.cpu().numpy(), world

    def executed_views(self, images: torch.Tensor, mask: torch.Tensor, index: torch.Tensor) -> tuple:
        """As ActionMaps.executed_views; the head is the action's primitive."""
        k, within = self.split(index)
        n, C = images.shape[0], images.shape[1]
        out = torch.empty(n, C, self.resolution, self.resolution, dtype=images.dtype, device=images.device)
        row, col = torch.empty_like(within), torch.empty_like(within)
        for p, maps in enumerate(self.maps):
            these = k == p
            if these.any():
                r, s, row[these], col[these] = maps.unravel(within[these])
                out[these] = maps.views_at(images[these], mask[these], r, s)
        return out, k, row, col


def make_maps(config: ActionMapConfig, resolution: int, workspace: float = WORKSPACE,
              primitives: tuple[str, ...] = ("place",)):
    """ActionMaps for one primitive, PrimitiveMaps for several."""
    if len(primitives) == 1:
        return ActionMaps(config, resolution, workspace, primitives[0])
    return PrimitiveMaps(config, resolution, workspace, tuple(primitives))


def observation_tensors(obs: dict, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Gym observations (a dict of rgb (H, W, 3), depth and mask (H, W, 1), batched or not) ->
    images (B, 4, H, W) and mask (B, H, W): RGB in [0, 1] and depth in metres (a uint8 depth
    image, observation_dtype="uint8", is in millimetres)."""
    rgb = torch.as_tensor(np.asarray(obs["rgb"]), device=device)
    depth = torch.as_tensor(np.asarray(obs["depth"]), device=device)
    mask = torch.as_tensor(np.asarray(obs["mask"]), device=device)
    if rgb.ndim == 3:
        rgb, depth, mask = rgb[None], depth[None], mask[None]
    metres = DEPTH_UNIT_UINT8 if depth.dtype == torch.uint8 else 1.0
    images = torch.cat([rgb.permute(0, 3, 1, 2).float() / 255.0, depth.permute(0, 3, 1, 2).float() * metres], dim=1)
    return images, mask[..., 0].bool()


def make_spatial_env(maps: ActionMapConfig = ActionMapConfig(), **kwargs) -> "SpatialActions":
    """ClothUnfoldSpatial-v0: ClothUnfold-v0 (with `kwargs`) behind the spatial action space."""
    return SpatialActions(ClothUnfoldEnv(**kwargs), maps)


class SpatialActions(gym.Wrapper):
    """ClothUnfold-v0 with one Discrete action per view pixel of each of its primitives (the
    pick-and-place maps, then the fling's, in the order of `env.primitives`: R*S*H*W actions each)
    and the valid mask in the observation (`action_mask`, int8), for masked-action RL libraries
    (sb3-contrib's MaskablePPO takes `obs["action_mask"]`). Registered as ClothUnfoldSpatial-v0 on
    import of `taichi_cloth`; `info["action_metres"]` is the action an index stood for, and
    `info["primitive"]` its primitive."""

    def __init__(self, env: gym.Env, config: ActionMapConfig = ActionMapConfig()):
        if env.unwrapped.action_scale != "metres":
            raise ValueError("the spatial env's actions are pixel indices, decoded to metres: make the wrapped "
                             "env with action_scale='metres' (the default)")
        super().__init__(env)
        resolution = env.observation_space["rgb"].shape[0]
        self.primitives = env.unwrapped.primitives
        self.all_maps = make_maps(config, resolution, env.unwrapped.workspace, self.primitives)
        self.maps_of = {m.primitive: m for m in getattr(self.all_maps, "maps", [self.all_maps])}
        self.maps = self.maps_of[self.primitives[0]]
        self.per_primitive = self.maps.n_actions
        n = self.all_maps.n_actions
        self.action_space = gym.spaces.Discrete(n)
        self.observation_space = gym.spaces.Dict({
            **env.observation_space.spaces,
            "action_mask": gym.spaces.MultiBinary(n)})
        self._views = None

    def _observe(self, obs: dict) -> dict:
        images, mask = observation_tensors(obs)
        self._views = self.all_maps.views(images, mask)
        return {**obs, "action_mask": self.action_masks().astype(np.int8)}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._observe(obs), info

    def action_masks(self) -> np.ndarray:
        """(A,) bool: the valid actions of the current observation (its `action_mask`), where
        sb3-contrib's MaskablePPO looks for them."""
        if self._views is None:
            raise RuntimeError("call reset() before action_masks()")
        return self._views.flat_valid[0].numpy()

    def step(self, action):
        if self._views is None:
            raise RuntimeError("call reset() before step()")
        n = self.action_space.n
        if isinstance(action, (bool, np.bool_)) or not (self.action_space.contains(action) or (
                isinstance(action, (int, np.integer)) and 0 <= action < n)):
            raise ValueError(f"action must be an integer in [0, {n}), got {action!r}")
        kinds, world = self.all_maps.decode_actions(torch.tensor([int(action)]), self._views)
        k, world = int(kinds[0]), world[0].astype(np.float32)
        obs, reward, terminated, truncated, info = self.env.step(world if len(self.primitives) == 1 else (k, world))
        obs = self._observe(obs)
        if not (terminated or truncated) and not obs["action_mask"].any():
            terminated, info["end_reason"] = True, "no_valid_pick"
        return obs, reward, terminated, truncated, info
