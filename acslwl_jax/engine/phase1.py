"""Phase 1 on the host: causal discovery for a batch of seeds, chunk by chunk (SPEC §6.1).

The per-seed work is :func:`acslwl_jax.model.discovery.discover_batch` (jitted, one compiled shape);
this module loops over seed chunks (``experiment.chunk_size``) and stacks the NumPy results. The
last chunk is padded to the chunk size, so every chunk reuses the compiled function; a seed's
result depends only on its key, never on the chunk size.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import discovery


class Phase1Batch(NamedTuple):
    """What phase 1 learns for a batch of seeds."""

    priors: ddn_lib.DDN  # leading seed axis n_seeds: the learned initial DDNs for phase 2
    raw: discovery.SeedDiscovery  # per-seed arrays (NumPy, leading seed axis)


def run_chunks(static: discovery.Static, hyper: discovery.Hyper, batch: BatchSpec,
               progress: Callable | None = None) -> discovery.SeedDiscovery:
    """:func:`~acslwl_jax.model.discovery.discover_batch` for ``batch.n_seeds`` seeds, chunk by chunk.

    Args:
      static: phase-1 shapes, estimator and barrier-free world (:func:`acslwl_jax.params.phase1_static`).
      hyper: numeric phase-1 parameters (:func:`acslwl_jax.params.phase1_hyper`).
      batch: seeds, root seed, first seed and chunk size (:func:`acslwl_jax.params.batch`).
      progress: optional ``progress(done_seeds, n_seeds, text)`` called after every chunk.

    Returns:
      :class:`~acslwl_jax.model.discovery.SeedDiscovery` of NumPy arrays with leading axis n_seeds.
    """
    n = int(batch.n_seeds)
    chunk = min(int(batch.chunk_size) or n, n)
    parts = []
    for lo in range(0, n, chunk):
        hi = min(lo + chunk, n)
        # Global seed indices (batch.seed_start): a seed range learns what one run learns.
        g = batch.seed_start + lo
        keys = discovery.phase1_keys(batch.seed, g, g + chunk)  # pad the last chunk: one compiled shape
        res = jax.device_get(discovery.discover_batch(keys, hyper, static))
        parts.append(jax.tree.map(lambda a, m=hi - lo: np.asarray(a)[:m], res))
        if progress is not None:
            progress(hi, n, f"seeds {g}-{batch.seed_start + hi - 1}")
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def run_phase1(static: discovery.Static, hyper: discovery.Hyper, batch: BatchSpec,
               progress: Callable | None = None) -> Phase1Batch:
    """Phase 1 for ``batch.n_seeds`` seeds (SPEC §6.1; paper §5 phase 1): :func:`run_chunks`, then the
    learned CPTs as DDNs (:func:`~acslwl_jax.model.discovery.to_ddn`).

    Returns:
      :class:`Phase1Batch`: ``priors`` (DDN, cpts float[n_seeds, |X|, |X|, 5, 11, 2]) and ``raw``.
      ``progress`` as in :func:`run_chunks`.
    """
    raw = run_chunks(static, hyper, batch, progress)
    return Phase1Batch(priors=discovery.to_ddn(raw.cpts), raw=raw)
