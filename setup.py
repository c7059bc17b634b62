from setuptools import setup

setup(
    name="taichi-cloth",
    version="0.1.0",
    description="ClothPPO re-implemented on Taichi: cloth unfolding by pick-and-place, on CPU or GPU",
    packages=["taichi_cloth", "policy"],
    python_requires=">=3.10",
    install_requires=[
        "taichi>=1.7",
        "numpy",
        "torch>=2.1",
        "opencv-python-headless",
        "tensorboard",
        "gymnasium>=1.0",
        "tqdm",
    ],
    extras_require={"test": ["pytest", "stable-baselines3>=2.4", "sb3-contrib>=2.4"]},
)
