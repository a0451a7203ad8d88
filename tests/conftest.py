"""Test-session set-up: a persistent compilation cache so repeated jits cost little."""

import os
import pathlib

import jax

import acslwl_jax  # noqa: F401  (pins the XLA CPU ISA before the backend starts)

_CACHE = pathlib.Path(os.environ.get("ACSLWL_TEST_CACHE", pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
