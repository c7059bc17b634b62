"""taichi-cloth: garments, XPBD cloth simulation, rendering, the pick-and-place primitive and the
ClothUnfold-v0 Gymnasium environment, in Taichi.

Nothing here calls `ti.init`: entry points do (`taichi_cloth.sim.init_taichi`); an environment
initialises Taichi on the CPU if the program has not done so itself.
"""
import gymnasium

from .garments import CATEGORIES, Garment, load_obj, make_garment, make_square, save_obj
from .primitive import PickPlaceConfig, pick_and_place
from .sim import ClothSim, ClothSimError, SimConfig, init_taichi
from .tasks import TaskSet, generate_tasks, load_tasks

if "ClothUnfold-v0" not in gymnasium.registry:
    gymnasium.register(id="ClothUnfold-v0", entry_point="taichi_cloth.env:ClothUnfoldEnv",
                       vector_entry_point="taichi_cloth.env:ClothUnfoldVectorEnv")

__all__ = ["CATEGORIES", "Garment", "load_obj", "make_garment", "make_square", "save_obj",
           "PickPlaceConfig", "pick_and_place", "ClothSim", "ClothSimError", "SimConfig", "init_taichi",
           "TaskSet", "generate_tasks", "load_tasks"]
