"""taichi-cloth: garments, XPBD cloth simulation, rendering, the pick-and-place and fling
primitives and the ClothUnfold-v0 and ClothUnfoldSpatial-v0 Gymnasium environments (both
registered on import), in Taichi.

Nothing here calls `ti.init`: entry points do (`taichi_cloth.sim.init_taichi`); an environment
initialises Taichi on the CPU if the program has not done so itself.
"""
import gymnasium

from .garments import CATEGORIES, Garment, load_obj, make_garment, make_square, save_obj
from .primitive import FlingConfig, PickPlaceConfig, fling, pick_and_place
from .sim import ClothSim, ClothSimError, SimConfig, init_taichi
from .tasks import TaskSet, generate_tasks, load_tasks

if "ClothUnfold-v0" not in gymnasium.registry:
    gymnasium.register(id="ClothUnfold-v0", entry_point="taichi_cloth.env:ClothUnfoldEnv",
                       vector_entry_point="taichi_cloth.env:ClothUnfoldVectorEnv")
if "ClothUnfoldSpatial-v0" not in gymnasium.registry:  # a string entry point: torch loads on make only
    gymnasium.register(id="ClothUnfoldSpatial-v0", entry_point="policy.maps:make_spatial_env")

__all__ = ["CATEGORIES", "Garment", "load_obj", "make_garment", "make_square", "save_obj",
           "FlingConfig", "PickPlaceConfig", "fling", "pick_and_place", "ClothSim", "ClothSimError", "SimConfig",
           "init_taichi",
           "TaskSet", "generate_tasks", "load_tasks"]
