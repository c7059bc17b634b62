"""Falling cloth: the free-fall speed, and layers passing through each other.

    python bench/falls.py --json
    python bench/falls.py --json --spacings 0.02 --thickness 0.015 --no-free-fall

`free_fall` rows: a 0.2 m strip dropped flat from 1.5 m with damping 0; its speed as it reaches the
table over the free-fall speed sqrt(2 g h), with each speed clamp and with adaptive substeps.
`crossings` rows: two scenes of a 0.2 m strip (the garments' triangular lattice, at `--spacings`),
a strip folded over itself dropped from 1.5 m and a strip hanging from 1.0 m that falls onto
itself, simulated for a while; every substep (with adaptive substeps, every 1/600 s, which a fast
moment cuts into up to ADAPTIVE substeps), how many particles passed through a triangle of the
cloth (`mesh.layer_crossings`, should be 0), for today's defaults and for isometric or dihedral
bending with the relative clamp or with adaptive substeps.
"""
import argparse
import dataclasses
import json
import math
import time

import numpy as np

from taichi_cloth.garments import make_strip
from taichi_cloth.mesh import layer_crossings
from taichi_cloth.sim import GRAVITY, ClothSim, SimConfig, init_taichi

DROP = 1.5  # m
ADAPTIVE = 8  # SimConfig.adaptive_substeps of the adaptive rows: up to 80 substeps, 14 m/s
CONFIGS = {"defaults": SimConfig(),
           "dihedral_relative": SimConfig(bending="dihedral", speed_clamp="relative", damping=1.0),
           "isometric_relative": SimConfig(bending="isometric", speed_clamp="relative", damping=1.0),
           "isometric_adaptive": SimConfig(bending="isometric", adaptive_substeps=ADAPTIVE, damping=1.0)}
FREE_FALL = {"global": SimConfig(damping=0.0), "relative": SimConfig(damping=0.0, speed_clamp="relative"),
             "adaptive": SimConfig(damping=0.0, adaptive_substeps=ADAPTIVE)}


def folded(strip, radius: float = 0.012, height: float = DROP) -> np.ndarray:
    """The strip folded over itself across x = 0 (a half turn of `radius`), `height` up."""
    x = strip.rest_positions.astype(np.float64).copy()
    s = x[:, 0].copy()
    arc, over = (s > 0) & (s < np.pi * radius), s >= np.pi * radius
    x[arc, 0], x[arc, 2] = radius * np.sin(s[arc] / radius), radius * (1 - np.cos(s[arc] / radius))
    x[over, 0], x[over, 2] = -(s[over] - np.pi * radius), 2 * radius
    x[:, 2] += height
    return x


def hanging(strip, top: float = 1.0) -> np.ndarray:
    """The strip hung vertically (rippled), its top edge `top` up: it falls onto itself."""
    rest = strip.rest_positions.astype(np.float64)
    return np.column_stack([rest[:, 0], 0.02 * np.sin(rest[:, 1] * 40), top - (rest[:, 1] - rest[:, 1].min())])


def frame_per_substep(config: SimConfig) -> SimConfig:
    """The same physics with a frame for every substep, so that each one can be looked at."""
    return dataclasses.replace(config, frame_dt=config.dt, substeps=1)


def count_crossings(strip, start: np.ndarray, config: SimConfig, seconds: float) -> tuple[int, np.ndarray]:
    """Crossings over `seconds`, checked every substep, and the final positions."""
    config = frame_per_substep(config)
    sim = ClothSim(strip, 1, config)
    sim.reset(start)
    crossings, before = 0, sim.positions()[0]
    for _ in range(int(round(seconds / config.frame_dt))):
        sim.step()
        after = sim.positions()[0]
        crossings += layer_crossings(strip.faces, before, after)
        before = after
    return crossings, before


def impact_speed(config: SimConfig) -> float:
    """Largest speed of a flat strip dropped from DROP, up to the substep it touches the table."""
    strip = make_strip(0.2, 0.2, 0.02)
    config = frame_per_substep(config)
    sim = ClothSim(strip, 1, config)
    sim.reset(strip.rest_positions + np.float32([0, 0, DROP]))
    fastest = 0.0
    while sim.positions()[0][:, 2].min() > 0.0:
        fastest = max(fastest, float(np.linalg.norm(sim.velocities()[0], axis=1).max()))
        sim.step()
    return fastest


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spacings", default="0.02,0.015", help="particle spacings of the crossing scenes, m")
    parser.add_argument("--thickness", type=float, default=None, help="SimConfig.thickness, m (default: its default)")
    parser.add_argument("--free-fall", action=argparse.BooleanOptionalAction, default=True,
                        help="the free-fall rows")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    init_taichi("cpu", offline_cache=True)
    thickness = {} if args.thickness is None else {"thickness": args.thickness}
    rows = []
    for name, config in FREE_FALL.items() if args.free_fall else ():
        speed = impact_speed(config)
        rows.append({"scene": "free_fall", "physics": name, "speed_clamp": config.speed_clamp,
                     "adaptive_substeps": config.adaptive_substeps, "damping": 0.0, "drop_m": DROP,
                     "impact_speed_m_s": round(speed, 4),
                     "over_free_fall": round(speed / math.sqrt(2 * GRAVITY * DROP), 4)})
    for spacing in (float(s) for s in args.spacings.split(",")):
        strip = make_strip(0.2, 0.2, spacing)
        for scene, start, seconds in (("folded_drop", folded(strip), 1.0), ("hanging_falls", hanging(strip), 1.5)):
            for name, config in CONFIGS.items():
                for damping in sorted({config.damping, 0.0}, reverse=True):
                    t0 = time.perf_counter()
                    changed = dataclasses.replace(config, damping=damping, **thickness)
                    crossings, end = count_crossings(strip, start, changed, seconds)
                    rows.append({"scene": f"crossings_{scene}", "physics": name, "damping": damping,
                                 "thickness": changed.thickness,
                                 "spacing": spacing, "particles": strip.n_particles, "seconds": seconds,
                                 "crossings": crossings, "top_m": round(float(end[:, 2].max()), 4),
                                 "wall_s": round(time.perf_counter() - t0, 1)})
    for r in rows:
        print(json.dumps(r) if args.json else r, flush=True)


if __name__ == "__main__":
    main()
