"""The environments in the RL libraries users plug in first: Stable-Baselines3's PPO on
ClothUnfold-v0 and sb3-contrib's MaskablePPO on ClothUnfoldSpatial-v0, a few steps each, as
docs/rl_libraries.md shows them (both libraries are in the test extra)."""
import gymnasium as gym
import numpy as np
import pytest

import taichi_cloth  # noqa: F401  (registers both environments)
from policy.maps import ActionMapConfig

stable_baselines3 = pytest.importorskip("stable_baselines3", reason="pip install -e '.[test]' brings stable-baselines3")
RES = 40  # SB3's default CNN takes images of 36 x 36 pixels or more


def test_sb3_ppo_learns_on_cloth_unfold(towel_task_file):
    from stable_baselines3 import PPO
    env = gym.make("ClothUnfold-v0", category=None, tasks=str(towel_task_file), resolution=RES, max_steps=2,
                   action_scale="unit", observation_dtype="uint8")
    model = PPO("MultiInputPolicy", env, n_steps=4, batch_size=4, n_epochs=1, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=4)
    assert model.num_timesteps == 4
    assert any(not np.array_equal(a.numpy(), b.detach().numpy()) for a, b in zip(before, model.policy.parameters()))
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
    _, _, _, _, info = env.step(action)
    np.testing.assert_allclose(info["action_metres"], np.clip(action, -1, 1) * env.unwrapped.workspace / 2, rtol=1e-6)


def test_maskable_ppo_takes_only_valid_actions(towel_task_file):
    sb3_contrib = pytest.importorskip("sb3_contrib", reason="pip install -e '.[test]' brings sb3-contrib")
    maps = ActionMapConfig(rotations=2, scales=(1.0,), place_pixels=3, margin=4)
    env = gym.make("ClothUnfoldSpatial-v0", maps=maps, category=None, tasks=str(towel_task_file), resolution=RES,
                   max_steps=2, observation_dtype="uint8")
    model = sb3_contrib.MaskablePPO("MultiInputPolicy", env, n_steps=4, batch_size=4, n_epochs=1, seed=0,
                                    device="cpu")
    model.learn(total_timesteps=4)
    assert model.num_timesteps == 4
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs["action_mask"].astype(bool),
                                  env.get_wrapper_attr("action_masks")())
    for _ in range(2):
        action, _ = model.predict(obs, action_masks=obs["action_mask"].astype(bool))
        assert obs["action_mask"][int(action)] == 1  # masked sampling never picks an invalid pixel
        obs, _, terminated, truncated, info = env.step(int(action))
        assert info["grasped"] or np.isfinite(info["action_metres"]).all()
        if terminated or truncated:
            break
