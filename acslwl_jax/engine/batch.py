"""How a batch of seeds is laid out on the host: how many, from which root seed, in which chunks.

Shared by phase 1 (:mod:`acslwl_jax.engine.phase1`) and phase 2 (:func:`acslwl_jax.engine.experiment.
run_phase2`); built from a configuration by :func:`acslwl_jax.params.batch`. None of these values
changes a seed's numbers: seed ``i`` (a global index) always uses ``fold_in(PRNGKey(seed), i)``.
"""

from __future__ import annotations

from typing import NamedTuple


class BatchSpec(NamedTuple):
    """The host loop of a batch (plain Python values, never traced).

    Attributes:
      n_seeds: number of seeds (``experiment.n_seeds``).
      seed: root PRNG seed (``experiment.seed``).
      seed_start: global index of the first seed: the batch is seeds ``[seed_start, seed_start +
        n_seeds)`` (``experiment.seed_start``; a seed range of a sharded study).
      chunk_size: seeds per jitted call, 0 = all at once (``experiment.chunk_size``).
      shard: split the seed axis over all local devices (``experiment.shard``).
      workers: host threads that run parts of a chunk at once (``experiment.workers`` resolved by
        :func:`acslwl_jax.params.batch`: 0 there means one per core; here at least 1).
      trace_seeds: full traces kept for the first ``trace_seeds`` seeds (``output.trace_seeds``).
    """

    n_seeds: int
    seed: int = 0
    seed_start: int = 0
    chunk_size: int = 0
    shard: bool = False
    trace_seeds: int = 0
    workers: int = 1
