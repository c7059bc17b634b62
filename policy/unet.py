"""A UNet that scores every pixel of every view: one value (stage 1) or logit (stage 2) per action.

Input: views (N, C, H, W), RGB in [0, 1] and depth in metres, plus two coordinate channels (x and y
in [-1, 1]) added here. Output: (N, H, W). GroupNorm rather than BatchNorm, so that a view's score
does not depend on the other views in the batch.
"""
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class UNetConfig:
    in_channels: int = 4   # RGB + depth (the two coordinate channels come on top)
    width: int = 32        # channels at full resolution, doubled at every level down
    depth: int = 4         # down-samplings; H and W must be divisible by 2 ** depth
    heads: int = 1         # output maps: one value per pixel for each primitive

    def __post_init__(self):
        if self.in_channels < 1 or self.width < 1 or self.depth < 1 or self.heads < 1:
            raise ValueError(f"UNetConfig needs positive in_channels, width, depth, heads, got {self}")


def _block(c_in: int, c_out: int) -> nn.Sequential:
    groups = 8 if c_out % 8 == 0 else 1
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True))


class UNet(nn.Module):
    def __init__(self, config: UNetConfig = UNetConfig()):
        super().__init__()
        self.config = config
        widths = [config.width * 2 ** i for i in range(config.depth + 1)]
        self.down = nn.ModuleList([_block(config.in_channels + 2, widths[0])] +
                                  [_block(widths[i], widths[i + 1]) for i in range(config.depth)])
        self.up = nn.ModuleList([nn.ConvTranspose2d(widths[i + 1], widths[i], 2, stride=2)
                                 for i in reversed(range(config.depth))])
        self.merge = nn.ModuleList([_block(2 * widths[i], widths[i]) for i in reversed(range(config.depth))])
        self.head = nn.Conv2d(widths[0], config.heads, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, H, W) scores, or (N, heads, H, W) with several heads."""
        N, C, H, W = x.shape
        step = 2 ** self.config.depth
        if C != self.config.in_channels or H % step or W % step:
            raise ValueError(f"UNet expects (N, {self.config.in_channels}, H, W) with H and W divisible "
                             f"by {step}, got {tuple(x.shape)}")
        ys = torch.linspace(-1, 1, H, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, W, device=x.device, dtype=x.dtype)
        coords = torch.stack(torch.meshgrid(xs, ys, indexing="xy"))  # (2, H, W): x, then y
        x = torch.cat([x, coords.expand(N, 2, H, W)], dim=1)
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for up, merge, skip in zip(self.up, self.merge, reversed(skips[:-1])):
            x = merge(torch.cat([up(x), skip], dim=1))
        out = self.head(x)
        return out[:, 0] if self.config.heads == 1 else out


def n_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
