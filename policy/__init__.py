"""The ClothPPO policy: observation-aligned action maps, the UNet, masked sampling, the agent, PPO
maths, checkpoints and presets; `train.py` and `eval.py` are the scripts that use them.

ClothUnfoldSpatial-v0 (ClothUnfold-v0 with one discrete action per pixel of every rotated and scaled
view, and the valid-action mask in the observation) is registered by `import taichi_cloth`.
"""
import taichi_cloth  # noqa: F401  (registers the environments)
