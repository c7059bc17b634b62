"""Policy network speed: forward and forward + backward time per observation, both presets.

    python bench/network.py --json
    python bench/network.py --json --device cuda

One observation is all R x S views of one image (cpu preset: 8 x 3 views of 64 x 64, paper preset:
16 x 5 views of 128 x 128), through the UNet of the preset. `forward_ms_per_obs` includes building
the views (affine_grid / grid_sample); `forward_backward_ms_per_obs` is the actor's share of a PPO
minibatch step (scores of all views, masked log-probability of one action, backward).
"""
import argparse
import json
import time

import torch

from policy.agent import action_scores
from policy.presets import PRESETS, action_maps
from policy.sampling import MaskedCategorical
from policy.unet import UNet, UNetConfig, n_parameters


def best_of(n: int, fn) -> float:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return min(times)


def bench(preset: str, batch: int, device: str) -> dict:
    p = PRESETS[preset]
    maps = action_maps(p)
    unet = UNet(UNetConfig(width=p["width"], depth=p["depth"])).to(device)
    n = p["resolution"]
    images = torch.rand(batch, 4, n, n, device=device)
    mask = torch.zeros(batch, n, n, dtype=torch.bool, device=device)
    mask[:, n // 4: 3 * n // 4, n // 4: 3 * n // 4] = True

    def forward():
        with torch.no_grad():
            views = maps.views(images, mask)
            unet(views.images.flatten(0, 2))

    def forward_backward():
        views = maps.views(images, mask)
        dist = MaskedCategorical(action_scores(unet, views), views.flat_valid)
        dist.log_prob(dist.argmax()).sum().backward()

    forward()
    forward_backward()
    return {"preset": preset, "device": device, "batch": batch, "views_per_obs": maps.shape[0] * maps.shape[1],
            "resolution": n, "parameters": n_parameters(unet),
            "forward_ms_per_obs": round(1000 * best_of(3, forward) / batch, 2),
            "forward_backward_ms_per_obs": round(1000 * best_of(3, forward_backward) / batch, 2),
            "threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args()
    for preset, batch in (("cpu", 4), ("paper", 1)):
        row = bench(preset, batch, args.device)
        print(json.dumps(row) if args.json else row)


if __name__ == "__main__":
    main()
