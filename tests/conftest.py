"""Shared fixtures: Taichi is initialised once per test session, on the CPU."""
import pytest
import taichi as ti


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, random_seed=0, offline_cache=True, log_level=ti.WARN)
    yield
