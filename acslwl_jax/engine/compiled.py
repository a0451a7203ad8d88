"""The compiled executables a long-lived process holds, and releasing them before the kernel's map limit.

XLA:CPU loads the code of a compiled executable into the process as many small pieces of JIT
code, each with a read-execute, a read-only and a read-write memory mapping, and JAX keeps every
executable it compiled for the life of the process (``benchmarks/map_count.py``: a process holds
3,055 mappings after one ``+sweep=tiny`` run of 8 seeds, none more after the same run again, about
1,500 more after each run of other shapes). Linux refuses a process more than ``vm.max_map_count``
of them (65,530 by default); past it XLA dies (a segmentation fault or an abort) in its next
compile or load from the persistent compilation cache. A pytest-xdist worker of this project's
suite reached 64,151 mappings and crashed; an in-process Hydra multirun or Optuna search over
configurations of different shapes, or a notebook, reaches the limit after a few dozen of them.

:func:`release_if_near_map_limit` runs before each run compiles: when the process holds more than
``fraction`` of its limit it drops JAX's caches of traced and compiled functions
(``jax.clear_caches``), so their kernels are unmapped. A function used again is compiled again
(or loaded from the persistent cache) into the same executable: results do not change, only the
time of that first call. Where ``/proc`` is not there (not Linux) nothing is done. The module
reads the kernel's counters of this process, never a run's files (engine/ knows no files).
"""
from __future__ import annotations

import gc
import logging
import pathlib

_LOG = logging.getLogger(__name__)
_MAPS = pathlib.Path("/proc/self/maps")
_LIMIT = pathlib.Path("/proc/sys/vm/max_map_count")
#: The share of ``vm.max_map_count`` past which compiled executables are released. One default
#: run adds a few thousand maps, so half the default limit leaves room for several more.
DEFAULT_FRACTION = 0.5


def map_count() -> int | None:
    """Memory mappings this process holds (lines of ``/proc/self/maps``); None where unreadable."""
    try:
        with _MAPS.open("rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def map_limit() -> int | None:
    """The kernel's limit on a process's mappings (``vm.max_map_count``); None where unreadable."""
    try:
        return int(_LIMIT.read_text().strip())
    except (OSError, ValueError):
        return None


def release_compiled() -> None:
    """Drop every cached trace and executable of JAX (``jax.clear_caches``) and collect them now."""
    import jax

    jax.clear_caches()
    gc.collect()


def release_if_near_map_limit(fraction: float = DEFAULT_FRACTION) -> bool:
    """Release the compiled executables when the process holds more than ``fraction`` of its map limit.

    Args:
      fraction: in (0, 1]; the share of ``vm.max_map_count`` that triggers the release.

    Returns:
      True if executables were released (and a line was logged at INFO with the counts before and
      after), False if the process is below the threshold or its counts cannot be read.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    count, limit = map_count(), map_limit()
    if count is None or limit is None or count <= fraction * limit:
        return False
    release_compiled()
    _LOG.info("released JAX's compiled executables: this process held %d memory maps of the kernel's "
              "vm.max_map_count %d (%d after); the next call of each function compiles it again or loads "
              "it from the compilation cache", count, limit, map_count() or 0)
    return True
