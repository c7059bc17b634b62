"""Policy checkpoints and training resume files: written atomically, read without running code.

A checkpoint is a dict of tensors and plain values: the format and its version, the run's config
(train.py's Args), the preset, the step, the actor's (and critic's) weights, the UNet and action-map
settings, and the pick-and-place settings it was trained with. Version 2 always records the
pick-and-place; version 1 files written before that record were played lowering straight down.
"""
from dataclasses import asdict
from pathlib import Path

import torch

from taichi_cloth.files import atomic_write
from taichi_cloth.primitive import PickPlaceConfig

from .presets import architecture

FORMAT = "taichi-cloth-policy"
VERSION = 2
READABLE_VERSIONS = (1, 2)


def header() -> dict:
    return {"format": FORMAT, "version": VERSION}


def save_checkpoint(state: dict, path: str | Path) -> Path:
    """torch.save through a temporary file: a crash never leaves a broken or half checkpoint."""
    return atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint or resume file with weights_only=True (tensors and plain values, never
    code), check its format and version, and bring a version 1 file up to version 2."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found; train one with: python train.py pretrain")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError for objects, RuntimeError for corrupt files
        raise ValueError(f"checkpoint {path} cannot be read safely: it is corrupt, or it holds "
                         f"objects other than tensors and plain values ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200]})") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a taichi-cloth policy checkpoint")
    if state.get("version") not in READABLE_VERSIONS:
        raise ValueError(f"checkpoint {path} has version {state.get('version')}, this code reads "
                         f"versions {list(READABLE_VERSIONS)}: use the taichi-cloth that wrote it")
    if state["version"] == 1 and not state.get("pick_place"):
        state["pick_place"] = asdict(PickPlaceConfig(lay_distance=0.0))  # the primitive of then
    missing = [k for k in ("config", "preset", "actor", "pick_place") if not state.get(k)]
    if missing:
        raise ValueError(f"checkpoint {path} lacks {missing}: it is damaged or edited; train it again")
    return state


def pick_place_changes(played: dict, now: dict) -> str:
    """'lay_distance 0.0 -> 0.2, ...' where the settings `played` differ from `now` ('' if none)."""
    return ", ".join(f"{k} {played.get(k)} -> {v}" for k, v in now.items() if played.get(k) != v)


PRIMITIVE_RECORDS = {"place": ("pick_place", "pick-and-place"), "fling": ("fling", "fling")}  # key, name


def primitive_changes(played: dict, now: dict, primitives) -> dict[str, str]:
    """For each of `primitives` whose settings recorded in `played` (a checkpoint's "pick_place"
    and "fling" entries; a missing one counts as empty) differ from `now` (the same keys): its name
    -> 'field a -> b, ...'."""
    out = {}
    for primitive in primitives:
        key, name = PRIMITIVE_RECORDS[primitive]
        changed = pick_place_changes(played.get(key) or {}, now[key])
        if changed:
            out[name] = changed
    return out


def check_architecture(state: dict, config: dict, path) -> None:
    """The checkpoint's network and action space must be those of `config` (a run's values)."""
    theirs, ours = architecture(state["config"]), architecture(config)
    keys = ["primitives"] if theirs["primitives"] != ours["primitives"] else list({**theirs, **ours})
    mismatched = {k: (theirs.get(k), ours.get(k)) for k in keys if theirs.get(k) != ours.get(k)}
    if mismatched:
        detail = ", ".join(f"{k}: checkpoint {a!r}, run {b!r}" for k, (a, b) in mismatched.items())
        fix = (f"--primitives {theirs['primitives']}" if "primitives" in mismatched else
               f"--fling-pixels {theirs['fling_pixels']:g}" if list(mismatched) == ["fling_pixels"] else
               f"--preset {state['preset']}")
        raise ValueError(f"checkpoint {path} was trained with preset {state['preset']!r} and does not fit "
                         f"this run ({detail}); use {fix} or a matching checkpoint")


def cpu_state(module: torch.nn.Module) -> dict:
    """A module's weights as CPU tensors (what a checkpoint stores)."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
