"""The ClothPPO policy: observation-aligned action maps, the UNet, masked sampling, training.

Importing `policy` registers ClothUnfoldSpatial-v0 (ClothUnfold-v0 with one discrete action per
pixel of every rotated and scaled view, and the valid-action mask in the observation).
"""
import gymnasium

import taichi_cloth  # noqa: F401  (registers ClothUnfold-v0)

if "ClothUnfoldSpatial-v0" not in gymnasium.registry:
    gymnasium.register(id="ClothUnfoldSpatial-v0", entry_point="policy.maps:make_spatial_env")
