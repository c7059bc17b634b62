"""Spatial action maps, the UNet and the two-stage training (see the README's roadmap)."""
