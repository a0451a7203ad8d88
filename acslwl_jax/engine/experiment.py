"""Phase 2 on the host: seeds in chunks, epochs in order, results to memory or to a sink (SPEC §6).

:func:`run_phase2` loops over seed chunks (bounded memory) and epochs (progress), calling the
jitted epoch of :func:`acslwl_jax.engine.batching.make_batched_epoch`, so the per-seed results do
not depend on the chunk size. The no-fence control (``experiment.control = no_fence``, claim 0 of
SPEC §7) plays epoch 0 of the same seeds (same keys) with ``env.barrier = false``: the same
compiled epoch with other numeric parameters, so it costs one epoch and no compilation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine import rollout
from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.engine.batching import LANES, make_batched_epoch, padded_size, seed_keys, seed_mesh
from acslwl_jax.engine.epoch import EpochSummary, PhaseParams, SeedCarry, Static, init_carry, policy_of
from acslwl_jax.model import ddn as ddn_lib


def release_host_memory() -> None:
    """Give the heap memory freed by a finished chunk back to the OS (glibc ``malloc_trim``).

    A chunk's host views, CPT shards and XLA buffers are freed when it ends, but glibc keeps freed
    heap pages mapped, so without this the resident set creeps up chunk after chunk (measured: 1.1
    GB resident after a 16,384-seed run, 0.54 GB after the trim). A no-op where glibc is absent.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, musl): nothing to do
        pass


class Phase2Timings(NamedTuple):
    """Host timings of :func:`run_phase2` (seconds; plain Python numbers)."""

    wall_s: float  # the whole chunk and epoch loop
    first_call_s: float  # the first jitted call, compile included
    n_chunks: int
    chunk_size: int  # seeds per jitted call after padding to whole blocks (and devices)
    simulated_seed_steps: int  # n_chunks * chunk_size * max_epochs * t_max (padding lanes included)


class BatchResult(NamedTuple):
    """Host-side (numpy) results of a batch; leading axes (n_seeds, max_epochs)."""

    summary: EpochSummary  # each field [n_seeds, max_epochs, ...]
    final: SeedCarry  # the final carry per seed, [n_seeds, ...] (data, policy and counts are None)
    traces: rollout.Trace  # [n_traced, max_epochs, t_max, ...] of the first trace_seeds seeds
    timings: Phase2Timings | None  # None in the per-chunk results given to a sink
    seed_start: int = 0  # global index of row 0 (``experiment.seed_start``)
    control: EpochSummary | None = None  # experiment.control=no_fence: epoch 0 without the fence, [n_seeds, 1, ...]


def run_phase2(static: Static, params: PhaseParams, batch: BatchSpec, prior: ddn_lib.DDN | None = None,
               priors_per_seed: ddn_lib.DDN | None = None, progress: Callable | None = None,
               sink: Callable | None = None, control_params: PhaseParams | None = None) -> BatchResult:
    """Run phase 2 for seeds ``[seed_start, seed_start + n_seeds)`` (``batch``), in chunks, on the host loop.

    Seed ``i``'s key is ``fold_in(PRNGKey(batch.seed), i)`` with ``i`` the global index, so a
    run split into seed ranges (``experiment.seed_start``) gives the same per-seed rows as one run.

    Args:
      static: the static part (:func:`acslwl_jax.params.phase2_static`).
      params: the numeric parameters (:func:`acslwl_jax.params.phase2_params`; calibrated thresholds
        already applied, see :func:`acslwl_jax.api.calibrate`).
      batch: seeds, root seed, first seed, chunk size, sharding, traced seeds (:func:`acslwl_jax.params.batch`).
      prior: the initial DDN shared by all seeds (exactly one of ``prior`` and ``priors_per_seed``).
      priors_per_seed: per-seed initial DDNs (leading axis n_seeds), e.g. from phase 1.
      progress: optional callable ``progress(done_units, total_units, text)`` for a progress bar.
      sink: optional callable receiving each chunk's results as a :class:`BatchResult` of its seeds
        (``seed_start`` = the chunk's first global seed, ``timings`` None) in seed order; the chunks
        are then not kept (streaming: :class:`acslwl_jax.output.stream.StreamWriter`).
      control_params: optional parameters of the no-fence control (``experiment.control=no_fence``,
        :func:`acslwl_jax.params.control_params`): each chunk's seeds also play epoch 0 with them
        (same keys, same initial carry); the result's ``control`` holds those rows.

    Returns:
      a :class:`BatchResult` of numpy arrays; with ``sink``, only its ``timings`` (the other
      fields are None).
    """
    if (prior is None) == (priors_per_seed is None):
        raise ValueError("run_phase2 needs exactly one of prior and priors_per_seed (the initial DDN "
                         "is chosen by acslwl_jax.api)")
    n_seeds = batch.n_seeds
    mesh = seed_mesh() if batch.shard and jax.device_count() > 1 else None
    with_control = control_params is not None
    n_dev = 1 if mesh is None else mesh.size
    chunk = padded_size(batch.chunk_size or (n_seeds + batch.seed_start % LANES),
                        LANES * n_dev)
    n_traced = min(batch.trace_seeds, n_seeds)
    shared_prior = priors_per_seed is None
    # Chunks holding traced seeds return the epoch's trace; the others do not (no per-step arrays).
    batched = make_batched_epoch(static, mesh, prior_per_seed=not shared_prior, with_trace=False)
    batched_traced = (make_batched_epoch(static, mesh, prior_per_seed=not shared_prior, with_trace=True)
                      if n_traced else batched)
    if mesh is not None:
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        params = jax.device_put(params, NamedSharding(mesh, P()))
        if with_control:
            control_params = jax.device_put(control_params, NamedSharding(mesh, P()))
        put = lambda tree: jax.device_put(tree, NamedSharding(mesh, P("seeds")))  # noqa: E731
        put_shared = lambda tree: jax.device_put(tree, NamedSharding(mesh, P()))  # noqa: E731
    else:
        put = put_shared = lambda tree: tree  # noqa: E731
    w = params.rollout.utility
    if shared_prior:
        # One prior for all seeds (EM's prior is an argument of the epoch, not per-seed state) and
        # its policy, computed once.
        prior_policy = jax.jit(lambda q, prm: policy_of(q, prm, static))(prior, params)
        prior_arg = put_shared(prior)
        # Built inside jit: every leaf its own buffer (the carry is donated to the epoch).
        init_chunk = jax.jit(jax.vmap(lambda _: init_carry(prior, static, w, prior_policy)))
    else:
        init_chunk = jax.jit(jax.vmap(lambda q: init_carry(q, static, w, policy_of(q, params, static))))

    # Global seed indices: the run holds [start, start + n_seeds). Blocks of LANES seeds must start
    # at multiples of LANES (a seed's lane is its global index % LANES, see ``blocked``), so the
    # chunks start at ``base`` = start rounded down and the ``pre`` < LANES seeds before ``start``
    # are simulated and dropped: a shard's rows are bit-identical to the same seeds of one run.
    start = batch.seed_start
    base = start - start % LANES
    pre = start - base
    total = pre + n_seeds  # local indices [0, total) = global [base, start + n_seeds)

    summaries, finals, traces, controls = [], [], [], []
    compile_s, t0 = None, time.perf_counter()
    n_chunks = -(-total // chunk)
    total_units = n_chunks * static.max_epochs
    for c in range(n_chunks):
        # The last chunk is padded to the chunk size (seeds past the run are simulated and dropped),
        # so every chunk reuses the one compiled function. Rows kept: local [a, b) of the chunk.
        lo, hi = c * chunk, min((c + 1) * chunk, total)
        a, b = max(pre - lo, 0), hi - lo
        keys = seed_keys(batch.seed, base + lo, base + lo + chunk)
        if not shared_prior:
            idx = np.clip(np.arange(lo, lo + chunk) - pre, 0, n_seeds - 1)
            chunk_prior = put(jax.tree.map(lambda a, idx=idx: a[idx], priors_per_seed))
            prior_arg = chunk_prior
            new_carry = lambda q=chunk_prior: put(init_chunk(q))  # noqa: E731
        else:
            new_carry = lambda: put(init_chunk(jnp.arange(chunk)))  # noqa: E731
        keys = put(keys)
        # Traced seeds: the run's first n_traced, local [pre, pre + n_traced).
        ta, tb = a, min(pre + n_traced, hi) - lo
        epoch_fn = batched_traced if tb > ta else batched
        chunk_control = None
        if with_control:
            # Epoch 0 of the same seeds (same keys, same initial carry) without the fence, first: the
            # jitted epoch consumes (donates) its carry, so the control gets its own initial carry and
            # the chunk never holds two.
            t_call = time.perf_counter()
            _, ctrl, _ = epoch_fn(new_carry(), keys, jnp.asarray(0, jnp.int32), control_params, prior_arg)
            chunk_control = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b, None], ctrl))
            del ctrl, _
            if compile_s is None:
                compile_s = time.perf_counter() - t_call
        carry = new_carry()
        per_epoch, trace_epochs = [], []
        for e in range(static.max_epochs):
            t_call = time.perf_counter()
            carry, summary, trace = epoch_fn(carry, keys, jnp.asarray(e, jnp.int32), params, prior_arg)
            summary = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b], summary))
            if compile_s is None:
                compile_s = time.perf_counter() - t_call
            per_epoch.append(summary)
            if tb > ta:
                trace_epochs.append(jax.device_get(jax.tree.map(lambda x, a=ta, b=tb: x[a:b], trace)))
            if progress is not None:
                progress(c * static.max_epochs + e + 1, total_units,
                         f"seeds {base + lo + a}-{base + hi - 1} epoch {e + 1}/{static.max_epochs}")
        chunk_summary = jax.tree.map(lambda *x: np.stack(x, axis=1), *per_epoch)
        # The final carry without the data buffer, the policy and the posterior counts.
        chunk_final = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b],
                                                  carry._replace(data=None, policy=None, counts=None)))
        chunk_trace = jax.tree.map(lambda *x: np.stack(x, axis=1), *trace_epochs) if trace_epochs else None
        del carry, per_epoch, trace_epochs, trace, summary
        if not shared_prior:
            del chunk_prior, prior_arg
        if sink is not None:
            sink(BatchResult(chunk_summary, chunk_final, chunk_trace, None, base + lo + a, chunk_control))
            # On CPU the host arrays are views of the device buffers: drop them before the next
            # chunk allocates its carry.
            del chunk_summary, chunk_final, chunk_trace, chunk_control
            release_host_memory()
            continue
        summaries.append(chunk_summary)
        finals.append(chunk_final)
        if chunk_trace is not None:
            traces.append(chunk_trace)
        if chunk_control is not None:
            controls.append(chunk_control)
    wall = time.perf_counter() - t0
    if sink is None:
        summary = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *summaries)
        final = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *finals)
        trace = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *traces) if traces else None
    else:
        summary = final = trace = None
    timings = Phase2Timings(wall_s=wall, first_call_s=compile_s or 0.0, n_chunks=n_chunks, chunk_size=chunk,
                            simulated_seed_steps=n_chunks * chunk * static.max_epochs * static.t_max)
    control = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *controls) if controls else None
    return BatchResult(summary, final, trace, timings, start, control)
