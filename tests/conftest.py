"""Test-session set-up: a persistent compilation cache so repeated jits cost little, and each
worker's compiled executables released before they exhaust the kernel's memory maps."""

import os
import pathlib

import jax
import pytest

import acslwl_jax  # noqa: F401  (pins the XLA CPU ISA before the backend starts)
from acslwl_jax.engine import compiled

_CACHE = pathlib.Path(os.environ.get("ACSLWL_TEST_CACHE", pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(autouse=True)
def _release_compiled_near_map_limit():
    """A pytest-xdist worker compiles hundreds of configurations; past ``vm.max_map_count`` memory
    maps XLA crashes the worker (engine/compiled.py). Not every test goes through ``acslwl_jax.run``,
    which checks the same, so the check runs before every test."""
    compiled.release_if_near_map_limit()
