"""Training presets: the action space, the network and the budgets of a run.

`cpu` trains on 2 CPU cores (stage 1 took 20 min and stage 2 18 min, each run alone; README's
Results); `paper` is the paper's setting (128 px, 16 x 5 views, a UNet of ~4 M parameters) for a
GPU. `train.Args` takes its defaults from the cpu preset.
"""
from taichi_cloth.render import WORKSPACE

from .maps import ActionMapConfig, make_maps

PRESETS = {
    "cpu": {"resolution": 64, "rotations": 8, "scales": "1,2,3", "place_pixels": 5.0, "fling_pixels": 8.0, "margin": 8,
            "width": 8, "depth": 3, "replay_size": 2048, "warmup_steps": 256, "grad_steps": 8,
            "grad_every": 32, "explore_half_life": 800.0, "num_envs": 4, "epochs": 2, "minibatch_size": 8,
            "logit_scale": 10.0,
            "total_steps": {"pretrain": 3000, "ppo": 1000}},
    "paper": {"resolution": 128, "rotations": 16, "scales": "1,1.5,2,2.5,3", "place_pixels": 10.0,
              "fling_pixels": 16.0, "margin": 16, "width": 24, "depth": 4, "replay_size": 4096, "warmup_steps": 2048,
              "grad_steps": 8, "grad_every": 128, "explore_half_life": 5000.0, "num_envs": 8,
              "epochs": 5, "minibatch_size": 32, "logit_scale": 1.0,
              "total_steps": {"pretrain": 100_000, "ppo": 10_000}},
}
# what defines the network and its inputs: a checkpoint is only usable with the same values
ARCHITECTURE = ("resolution", "rotations", "scales", "place_pixels", "margin", "width", "depth")


def primitives_of(config: dict) -> tuple[str, ...]:
    """A run's primitives, e.g. ("place",) or ("place", "fling") (files from before the fling: place)."""
    return tuple(str(config.get("primitives", "place")).split(","))


def architecture(config: dict) -> dict:
    """The values of a run's config that a checkpoint must share to be used: ARCHITECTURE, the
    primitives and, with a fling among them, its grasp spacing."""
    values = {k: config[k] for k in ARCHITECTURE}
    values["primitives"] = ",".join(primitives_of(config))
    if "fling" in primitives_of(config):
        values["fling_pixels"] = config["fling_pixels"]
    return values


def check_preset(name: str) -> dict:
    """The preset's values; an unknown name is a clear error."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def action_maps(values: dict, workspace: float = WORKSPACE):
    """The action maps of a run's (or a preset's) resolution, rotations, scales, place_pixels,
    fling_pixels, margin and primitives (default pick-and-place): ActionMaps for one primitive,
    PrimitiveMaps for several."""
    scales = tuple(float(s) for s in str(values["scales"]).split(","))
    config = ActionMapConfig(values["rotations"], scales, values["place_pixels"], values["margin"],
                             fling_pixels=values.get("fling_pixels", ActionMapConfig.fling_pixels))
    return make_maps(config, values["resolution"], workspace, primitives_of(values))
