"""JAX's Threefry-2x32 hash lowered as straight-line code on CPU too (issue 21).

Every random number of the engine comes from ``jax.random``: each step's ``fold_in`` and
``split`` of a key and its ``normal`` draws of the sensor and actuator noise. All of them
evaluate the Threefry-2x32 hash (Salmon et al. 2011, "Parallel random numbers: as easy as 1, 2,
3"; 20 rounds in five groups of four, the key schedule injected after each group), JAX's
primitive ``threefry2x32_p``. JAX lowers that primitive as straight-line code on every platform
except the CPU. On the CPU it lowers the five groups as a rolled ``while`` loop of five trips.
XLA:CPU runs a ``while`` loop's trips one by one from its runtime, so every hash in the rollout's
step costs five trips of a tiny kernel plus their condition checks.

Importing this module registers, for the CPU only, a lowering of the same primitive with the five
groups written out: :func:`threefry2x32`. It is the same sequence of uint32 additions, rotations
and exclusive ors, in the same order, so it gives the same bits (``tests/test_threefry.py``
compares it with JAX's own lowering and with the published known-answer vectors). Only the
compiled code changes: the rollout runs faster, and the compile takes a little longer
(docs/performance.md). ``acslwl_jax.model`` imports this module, so every JAX computation of the
package, and any other JAX code in the same process, uses it once ``acslwl_jax.model`` (or
anything that imports it) is imported.

``ACSLWL_THREEFRY=rolled`` in the environment before the import keeps JAX's own lowering (the
same numbers); ``unrolled`` (the default) registers this one, and any other value warns, naming the
two, and registers it. :data:`UNROLLED` says which lowering is registered.

Only public JAX names are used: ``jax.extend.random.threefry2x32_p`` and
``jax.interpreters.mlir.register_lowering`` / ``lower_fun``.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
from jax.extend.random import threefry2x32_p
from jax.interpreters import mlir

from acslwl_jax.types import Array

#: The rotation distances of Threefry-2x32's rounds: groups 1, 3, 5 use the first row, 2 and 4 the second.
ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
#: The key schedule's parity constant (Threefish's C240 for 32-bit words).
PARITY = 0x1BD11BDA


def _rotate_left(v: Array, distance: int) -> Array:
    return (v << np.uint32(distance)) | (v >> np.uint32(32 - distance))


def threefry2x32(key1: Array, key2: Array, x1: Array, x2: Array) -> tuple[Array, Array]:
    """The Threefry-2x32 hash of the counters ``(x1, x2)`` under the key ``(key1, key2)``, 20 rounds.

    With the key schedule ``k = (key1, key2, key1 ^ key2 ^ 0x1BD11BDA)``::

        x1 += k[0];  x2 += k[1]
        for group g = 1..5:
            four rounds  x1 += x2;  x2 = rotl(x2, r);  x2 ^= x1   (r from ROTATIONS[(g - 1) % 2])
            x1 += k[g % 3];  x2 += k[(g + 1) % 3] + g

    All words are uint32 (additions wrap). Shapes: key1, key2 uint32 scalars or broadcastable to
    the counters; x1, x2 uint32 of one shape. Returns the two hashed words, shaped like x1.
    """
    k = (key1, key2, key1 ^ key2 ^ np.uint32(PARITY))
    x1, x2 = x1 + k[0], x2 + k[1]
    for g in range(1, 6):
        for r in ROTATIONS[(g - 1) % 2]:
            x1 = x1 + x2
            x2 = _rotate_left(x2, r) ^ x1
        x1, x2 = x1 + k[g % 3], x2 + k[(g + 1) % 3] + np.uint32(g)
    return x1, x2


def _hash(key1, key2, x1, x2):
    return list(threefry2x32(key1, key2, x1, x2))


LOWERINGS = ("unrolled", "rolled")  # the values of ACSLWL_THREEFRY


def _register() -> bool:
    choice = os.environ.get("ACSLWL_THREEFRY", "unrolled")
    if choice not in LOWERINGS:
        warnings.warn(f"ACSLWL_THREEFRY={choice!r} is not one of {LOWERINGS}; using 'unrolled'", stacklevel=2)
    if choice == "rolled":
        return False
    mlir.register_lowering(threefry2x32_p, mlir.lower_fun(_hash, multiple_results=True), platform="cpu")
    return True


#: True when :func:`threefry2x32` is the CPU lowering of ``threefry2x32_p`` (``ACSLWL_THREEFRY`` unset
#: or not ``rolled``).
UNROLLED: bool = _register()
