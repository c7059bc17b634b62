"""taichi-cloth: garments, XPBD cloth simulation, rendering and the pick-and-place primitive in Taichi.

Nothing here calls `ti.init`: entry points do (`taichi_cloth.sim.init_taichi`).
"""
from .garments import CATEGORIES, Garment, load_obj, make_garment, make_square, save_obj
from .primitive import PickPlaceConfig, pick_and_place
from .sim import ClothSim, ClothSimError, SimConfig, init_taichi

__all__ = ["CATEGORIES", "Garment", "load_obj", "make_garment", "make_square", "save_obj",
           "PickPlaceConfig", "pick_and_place", "ClothSim", "ClothSimError", "SimConfig", "init_taichi"]
