"""The episode loop of training and evaluation: B environments of one vector env each play one
episode of a given task to its end, choosing actions on the spatial action maps.

    records, last, initial = play_episodes(envs, maps, choose, task_index)

`envs` is a ClothUnfoldVectorEnv made with autoreset_mode="Disabled", so an ended environment
stays ended until the next call. An environment whose observation has no valid action (no cloth
pixel far enough inside the image) ends there, with the end reason "no_valid_pick".
"""
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from policy.maps import observation_tensors

NO_VALID_PICK = "no_valid_pick"


def play_episodes(envs, maps, choose, task_index, reset_mask=None, device="cpu",
                  before_step=None) -> tuple[list[dict], tuple, np.ndarray]:
    """Every environment where `reset_mask` is set (default all) plays task `task_index[b]` to its
    end; the others sit idle. An environment left without a valid action is ended in the vector
    env too (`end_episodes`), so it takes no further steps.

    `choose(views, acting)` returns flat action indices (B,) (only the acting entries are used)
    and a dict of extras for the step's record. `before_step(world, acting, kinds)` is called with
    the decoded actions (metres, NaN where not acting) and their primitives (indices into
    `maps.primitives`) just before they are executed. With several primitives the environments
    (made with the same `primitives`) take each action as (k, four floats).

    Returns one record per step (arrays over the B environments; `acting` says which took the
    step; `primitive` names what each ran), the last observation as (images, mask, views), and the initial coverages (B,).
    """
    B = envs.num_envs
    if envs.metadata.get("autoreset_mode") != AutoresetMode.DISABLED:
        raise ValueError("play_episodes needs a ClothUnfoldVectorEnv made with autoreset_mode=\"Disabled\"")
    acting = np.ones(B, dtype=bool) if reset_mask is None else np.asarray(reset_mask, dtype=bool).copy()
    options = {"task_index": np.asarray(task_index)}
    if reset_mask is not None:
        options["reset_mask"] = acting.copy()
    obs, infos = envs.reset(options=options)
    initial = np.asarray(infos["coverage"], dtype=np.float64).copy()
    positions = envs.positions()  # nothing moves between steps: one read per step serves both ends
    records = []
    while True:
        images, mask = observation_tensors(obs, device)
        views = maps.views(images, mask)
        stuck = acting & ~views.flat_valid.any(dim=1).cpu().numpy()
        if stuck.any():
            envs.end_episodes(stuck, NO_VALID_PICK)
            if records:
                last = records[-1]
                last["terminated"] = last["terminated"] | (stuck & last["acting"])
                last["end_reason"] = np.where(stuck & last["acting"], NO_VALID_PICK, last["end_reason"])
        acting &= ~stuck
        if not acting.any():
            break
        index, extra = choose(views, acting)
        index = torch.as_tensor(index).cpu()
        world, kinds = np.full((B, 4), np.nan), np.zeros(B, dtype=np.int64)
        kinds[acting], world[acting] = maps.decode_actions(index[torch.as_tensor(acting)], views.select(acting))
        if before_step is not None:
            before_step(world, acting.copy(), kinds)
        before, coverage_before = positions, infos["coverage"].copy()
        action = np.nan_to_num(world)  # ended rows are ignored
        if len(maps.primitives) > 1:
            action = tuple((int(k), a.astype(np.float32)) for k, a in zip(kinds, action))
        obs, reward, terminated, truncated, infos = envs.step(action)
        positions = envs.positions()
        records.append({"images": images, "mask": mask, "index": index, "world": world,
                        "primitive": np.asarray(infos["primitive"], dtype=object),  # what each env ran
                        "acting": acting.copy(), "reward": reward, "terminated": terminated & acting,
                        "truncated": truncated & acting, "coverage_before": coverage_before,
                        "coverage": infos["coverage"], "initial_coverage": infos["initial_coverage"],
                        "improved": infos["improved"], "end_reason": np.asarray(infos["end_reason"], dtype=object),
                        "before": before, "after": positions, **extra})
        acting &= ~(terminated | truncated)
    return records, (images, mask, views), initial
