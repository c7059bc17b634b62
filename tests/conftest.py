"""Shared fixtures: a fresh Taichi runtime on the CPU for each test, and small task files.

`@pytest.mark.slow` marks the tests that start subprocesses or train end to end; a quick run skips
them with `python -m pytest -q tests -m "not slow"`.

The tests compile with Taichi's IR optimisation passes off (`advanced_optimization=False`, also
for the scripts they start, through `TI_ADVANCED_OPTIMIZATION`): LLVM still optimises the machine
code, so the kernels run as fast, but they compile in under half the time (a coarse towel's
simulator built and through a pick-and-place in 7.6 s against 17.6 s; docs/benchmarks.md), and
compiling is most of what the tests do. The float bits differ from the default build's, so the
tests that pin bits users get (`@pytest.mark.users_build`) run on Taichi's defaults.
"""
import importlib.util
import os
from pathlib import Path

import pytest
import taichi as ti

from taichi_cloth.garments import make_garment
from taichi_cloth.tasks import generate_tasks


FAST_COMPILE = "TI_ADVANCED_OPTIMIZATION"
os.environ.setdefault(FAST_COMPILE, "0")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: starts subprocesses or trains end to end (deselect with -m 'not slow')")
    config.addinivalue_line("markers", "users_build: runs on Taichi's default compile options, the float bits users get")


def pytest_sessionstart(session):
    init_cpu()  # for the module and session fixtures, made before their first test's runtime


def init_cpu(users_build: bool = False):
    fast = os.environ.pop(FAST_COMPILE, None) if users_build else None
    try:
        ti.init(arch=ti.cpu, random_seed=0, offline_cache=True, log_level=ti.WARN)
    finally:
        if fast is not None:
            os.environ[FAST_COMPILE] = fast


@pytest.fixture(autouse=True)
def taichi_cpu(request):
    """A fresh Taichi runtime for each test. It frees every field (the tests do not close what they
    build, and a process may hold at most 512 field trees: docs/simulator.md), and it makes the
    tests fast: Taichi's offline cache knows a kernel by the ids of the fields it touches, which
    start again at each `ti.init`, so a simulator built as an earlier test built it reuses that
    test's compiled kernels instead of compiling its own (a few seconds each). So fixtures that
    hold Taichi fields are made per test."""
    init_cpu(users_build=request.node.get_closest_marker("users_build") is not None)
    yield


@pytest.fixture(scope="session")
def towel_task_file(tmp_path_factory):
    """Four tasks of a coarse towel (5 cm spacing, 0.5 s to simulate an action): the training and
    evaluation tests' task file."""
    path = tmp_path_factory.mktemp("tasks") / "towel.npz"
    generate_tasks(make_garment("towel", seed=0, spacing=0.05), n=4, seed=0, batch=2).save(path)
    return path


def bench_script(name: str):
    """A bench/ script loaded as a module (bench/ is not a package), e.g. bench_script("ceiling")."""
    path = Path(__file__).resolve().parent.parent / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
