"""Phase 2 for a batch of seeds: epochs of MEU interaction, detection, XM structure and EM (SPEC §6).

One seed's epoch is a pure function (:func:`epoch_step`); the batch is ``jax.vmap`` over seeds
and jitted once. The host loops over seed chunks (bounded memory) and epochs (progress), so the
per-seed results do not depend on the chunk size: every seed's randomness comes from
``fold_in(PRNGKey(experiment.seed), global_seed_index)``, then ``fold_in(., epoch)``.

Per seed and epoch e:

1. roll out one epoch with the current model (``rollout.rollout``);
2. latent events and the related variables of the epoch (``detection``);
3. the first epoch whose latent events relate at least one variable switches the hidden variable on
   with the XM structure (parents = children = related variables; §5.1.4); the structure is then
   kept (the paper's step "repeat (a) and (b), skipping (b.i)");
4. while the HV is on, EM re-estimates its CPTs from the prior on the epoch's (or all epochs')
   transitions; a seed stops when the largest CPT change between epochs is below
   ``experiment.epoch_tol`` (its later epochs are still simulated in lock-step but marked inactive
   and change nothing).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine import rollout, world
from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import detection, em
from acslwl_jax.types import Array
from acslwl_jax.vocab import SA_STRAIGHT


@dataclasses.dataclass(frozen=True)
class Static:
    """Everything that sets a shape or selects code: fixed before tracing."""

    t_max: int
    max_epochs: int
    test: str
    min_rejections: int
    em_method: str
    em_init: str
    em_max_iters: int
    em_update_hv0: bool
    em_data: str
    em_steps: int
    em_learning_rate: float
    env_kind: str = "detour"  # detour | model_world (observations sampled from a known DDN)

    @property
    def n_data(self) -> int:
        return self.t_max * (self.max_epochs if self.em_data == "cumulative" else 1)


class PhaseParams(NamedTuple):
    """Numeric parameters of phase 2 (a pytree)."""

    rollout: rollout.RolloutParams
    em: em.EMParams
    epoch_tol: Array
    world: world.WorldParams  # the model world (built for every kind, so the pytree is the same)


class SeedCarry(NamedTuple):
    """What one seed carries from epoch to epoch."""

    model: ddn_lib.DDN  # the current DDN
    prior: ddn_lib.DDN  # the initial DDN (EM's prior and fallback)
    hv_on: Array  # bool: the hidden variable has been added
    detect_epoch: Array  # int32: epoch whose detection added the HV (-1: none yet)
    related: Array  # bool[4]: the HV's parents = children (XM)
    stopped: Array  # bool: CPTs converged between epochs; later epochs change nothing
    data: em.Transitions  # EM data buffer (n_data transitions)


class EpochSummary(NamedTuple):
    """One row per (seed, epoch); every field a scalar or a short vector per seed."""

    epoch_active: Array  # bool: the seed was still learning at the start of this epoch
    hv_active: Array  # bool: the epoch was played with the HV in the model
    steps: Array  # int32: executed steps
    reached: Array  # bool: target reached
    bumps: Array  # int32: BarrierImpact activations
    right_share: Array  # float: share of executed steps with Step Aside to the right (SA > 5)
    aside_share: Array  # float: share of executed steps with any Step Aside (SA != 5)
    mean_forward: Array  # float: mean SF category
    n_latent: Array  # int32: latent events
    first_latent_step: Array  # int32: step of the first latent event (-1: none)
    detected: Array  # bool: at least one latent event
    related: Array  # bool[4]: variables related at this epoch's latent events
    reject_at_latent: Array  # int32[4]: per-step rejections at latent events
    pooled_z: Array  # float[4]: pooled statistic over the latent events
    n_reject: Array  # int32[4]: per-step rejections at all executed steps
    mean_cs: Array  # float[4]: mean C_S over executed steps
    mean_abs_cu: Array  # float: mean |C_U| over executed steps
    mean_cu: Array  # float: mean C_U over executed steps
    hv_added: Array  # bool: the HV was switched on at the end of this epoch
    em_ran: Array  # bool: EM ran at the end of this epoch
    em_iterations: Array  # int32
    em_loglik: Array  # float: final weighted complete-data log-likelihood
    em_marginal_loglik: Array  # float: weighted marginal log-likelihood (HV summed out)
    cpt_change: Array  # float: largest CPT change made at the end of this epoch
    stopped: Array  # bool: the seed stopped learning at the end of this epoch (or before)


def empty_transitions(n: int) -> em.Transitions:
    """An all-invalid EM data buffer of n transitions."""
    return em.Transitions(
        x=jnp.zeros((n, 4), jnp.int32), x_next=jnp.zeros((n, 4), jnp.int32),
        action=jnp.zeros((n, 2), jnp.int32), ip_hv=jnp.zeros((n,), float),
        utility=jnp.zeros((n,), float), valid=jnp.zeros((n,), bool), first=jnp.zeros((n,), bool),
    )


def trace_transitions(trace: rollout.Trace) -> em.Transitions:
    """The EM data of one epoch's trace (T transitions, first one flagged)."""
    first = jnp.zeros(trace.active.shape, bool).at[0].set(True)
    return em.Transitions(trace.x, trace.x_next, trace.action, trace.ip_hv, trace.utility,
                          trace.active, first)


def init_carry(prior: ddn_lib.DDN, static: Static) -> SeedCarry:
    """The carry of one seed before its first epoch."""
    return SeedCarry(prior, prior, jnp.array(False), jnp.array(-1, jnp.int32), jnp.zeros(4, bool),
                     jnp.array(False), empty_transitions(static.n_data))


def _masked_mean(values, mask):
    n = jnp.maximum(jnp.sum(mask), 1)
    return jnp.sum(jnp.where(mask, values, 0.0), axis=0) / n


def summarise(trace: rollout.Trace, related: Array) -> dict:
    """Epoch statistics of one trace (the behavioural and surprise columns of a row)."""
    act = trace.active
    n = jnp.maximum(jnp.sum(act), 1)
    sa = trace.action[:, 1]
    events = trace.latent
    idx = jnp.arange(act.shape[0])
    return dict(
        steps=jnp.sum(act).astype(jnp.int32), reached=jnp.any(trace.reached),
        bumps=jnp.sum(trace.bumped & act).astype(jnp.int32),
        right_share=jnp.sum((sa > SA_STRAIGHT) & act) / n,
        aside_share=jnp.sum((sa != SA_STRAIGHT) & act) / n,
        mean_forward=jnp.sum(jnp.where(act, trace.action[:, 0], 0)) / n,
        n_latent=jnp.sum(events).astype(jnp.int32),
        first_latent_step=jnp.min(jnp.where(events, idx, act.shape[0])).astype(jnp.int32),
        detected=jnp.any(events), related=related,
        reject_at_latent=detection.rejection_counts(trace.reject, events),
        pooled_z=detection.pooled_statistics(trace.s, events),
        n_reject=jnp.sum(trace.reject & act[:, None], axis=0).astype(jnp.int32),
        mean_cs=_masked_mean(trace.c_s, act[:, None]),
        mean_abs_cu=_masked_mean(jnp.abs(trace.c_u), act),
        mean_cu=_masked_mean(trace.c_u, act),
    )


def epoch_step(carry: SeedCarry, key: Array, epoch: Array, params: PhaseParams, static: Static):
    """One epoch of one seed: rollout, detection, structure, EM.

    Args:
      carry: the seed's :class:`SeedCarry`.
      key: the seed's PRNG key; this epoch uses ``fold_in(key, epoch)``.
      epoch: int32 scalar epoch index.
      params: numeric parameters; static: the static configuration.

    Returns:
      ``(carry, summary, trace)``: the next carry, an :class:`EpochSummary` and the epoch's trace.
    """
    key_epoch = jax.random.fold_in(key, epoch)
    key_roll, key_em = jax.random.split(key_epoch)
    if static.env_kind == "model_world":
        trace = world.world_rollout(key_roll, carry.model, params.world, params.rollout, static.t_max)
    else:
        trace = rollout.rollout(key_roll, carry.model, params.rollout, static.t_max)
    related = detection.related_variables(trace.reject, trace.s, trace.latent, params.rollout.alpha,
                                          test=static.test, min_rejections=static.min_rejections,
                                          pooled_critical=params.rollout.pooled_critical)
    stats = summarise(trace, related)
    learning = ~carry.stopped

    # Structure (§5.1.4): the first epoch whose latent events relate a variable adds the HV.
    add = learning & ~carry.hv_on & jnp.any(related)
    hv_on = carry.hv_on | add
    mask = jnp.where(add, related, carry.related)

    # EM data: this epoch, or every epoch so far.
    new = trace_transitions(trace)
    if static.em_data == "cumulative":
        start = epoch * static.t_max
        data = jax.tree.map(lambda buf, d: jax.lax.dynamic_update_slice_in_dim(buf, d, start, 0),
                            carry.data, new)
    else:
        data = new

    fitted, result = em.fit(key_em, carry.prior, data, mask, mask, params.em, method=static.em_method,
                            init=static.em_init, max_iters=static.em_max_iters,
                            update_hv0=static.em_update_hv0, steps=static.em_steps,
                            learning_rate=static.em_learning_rate, track_objective=False)
    run_em = learning & hv_on
    model = jax.tree.map(lambda a, b: jnp.where(run_em, a, b), fitted, carry.model)
    change = jnp.where(run_em, em.max_parameter_change(model, carry.model), 0.0)
    # A seed stops when EM changed its CPTs by less than epoch_tol after the HV was already on.
    stopped = carry.stopped | (learning & carry.hv_on & (change < params.epoch_tol))

    summary = EpochSummary(
        epoch_active=learning, hv_active=carry.hv_on, hv_added=add, em_ran=run_em,
        em_iterations=jnp.where(run_em, result.iterations, 0).astype(jnp.int32),
        em_loglik=jnp.where(run_em, result.final_loglik, 0.0),
        em_marginal_loglik=jnp.where(run_em, result.marginal_loglik, 0.0),
        cpt_change=change, stopped=stopped, **stats,
    )
    new_carry = SeedCarry(model, carry.prior, hv_on,
                          jnp.where(add, epoch, carry.detect_epoch).astype(jnp.int32), mask, stopped,
                          data if static.em_data == "cumulative" else carry.data)
    return new_carry, summary, trace


def seed_keys(root_seed: int, start: int, stop: int) -> Array:
    """PRNG keys of seeds [start, stop): ``fold_in(PRNGKey(root_seed), i)``. key[n]."""
    root = jax.random.PRNGKey(root_seed)
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(start, stop, dtype=jnp.uint32))


LANES = 32  # seeds per vectorised block; fixed, so a seed's numbers never depend on the batch


def blocked(fn: Callable) -> Callable:
    """Apply a per-seed ``fn`` to ``n`` seeds as ``lax.map`` over blocks of :data:`LANES` vmapped seeds.

    Every seed then runs through the same compiled block whatever ``n`` is, at lane
    ``global_index % LANES`` (chunks start at multiples of LANES), so results are bit-identical for
    any chunk size or device count: XLA's vectorised and scalar code paths (e.g. for ``log``) may
    round differently, and a plain ``vmap`` over ``n`` would let ``n`` choose between them.
    Blocks are also cache-friendlier than one wide vmap. Inputs with leading axis ``n``
    (a multiple of LANES) are mapped; other arguments are broadcast.
    """

    def run(mapped, *shared):
        def block(args):
            return jax.vmap(lambda m: fn(*m, *shared))(args)

        n = jax.tree.leaves(mapped)[0].shape[0]
        if n % LANES:
            raise ValueError(f"the seed axis ({n}) must be a multiple of LANES={LANES}")
        split = jax.tree.map(lambda a: a.reshape((n // LANES, LANES) + a.shape[1:]), mapped)
        out = jax.lax.map(block, split)
        return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)

    return run


def make_batched_epoch(static: Static, mesh: jax.sharding.Mesh | None = None) -> Callable:
    """Jitted epoch over seeds: (carry[n], key[n], epoch, params) -> (carry, summary, trace).

    ``n`` must be a multiple of :data:`LANES` (see :func:`blocked`). With a 1-D ``mesh`` (axis
    ``"seeds"``) the seed axis is split over its devices with ``jax.shard_map``: each device runs
    its own blocks, so ``n`` must be a multiple of ``LANES * mesh.size`` and every seed gives the
    same bits as on one device.
    """
    step = blocked(lambda carry, key, epoch, params: epoch_step(carry, key, epoch, params, static))

    def fn(carry, keys, epoch, params):
        return step((carry, keys), epoch, params)

    if mesh is not None:
        from jax.sharding import PartitionSpec as P

        fn = jax.shard_map(fn, mesh=mesh, in_specs=(P("seeds"), P("seeds"), P(), P()),
                           out_specs=P("seeds"), check_vma=False)
    # The carry (two DDNs per seed, 140 KB) is donated: the next carry reuses its buffers, so a chunk
    # holds one carry, not two (the caller never reads a carry it passed in).
    return jax.jit(fn, donate_argnums=0)


def seed_mesh() -> jax.sharding.Mesh:
    """A 1-D mesh named ``"seeds"`` over all devices (all hosts' after ``jax.distributed``)."""
    return jax.sharding.Mesh(np.array(jax.devices()), ("seeds",))


def padded_size(n: int, multiple: int = LANES) -> int:
    """Smallest multiple of ``multiple`` that is >= n."""
    return -(-n // multiple) * multiple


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
    final: SeedCarry  # the final carry per seed, [n_seeds, ...] (data and prior are None)
    traces: rollout.Trace  # [n_traced, max_epochs, t_max, ...] of the first trace_seeds seeds
    timings: Phase2Timings | None  # None in the per-chunk results given to a sink
    seed_start: int = 0  # global index of row 0 (``experiment.seed_start``)


def run_phase2(static: Static, params: PhaseParams, batch: BatchSpec, prior: ddn_lib.DDN | None = None,
               priors_per_seed: ddn_lib.DDN | None = None, progress: Callable | None = None,
               sink: Callable | None = None) -> BatchResult:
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

    Returns:
      a :class:`BatchResult` of numpy arrays; with ``sink``, only its ``timings`` (the other
      fields are None).
    """
    if (prior is None) == (priors_per_seed is None):
        raise ValueError("run_phase2 needs exactly one of prior and priors_per_seed (the initial DDN "
                         "is chosen by acslwl_jax.api)")
    n_seeds = batch.n_seeds
    mesh = seed_mesh() if batch.shard and jax.device_count() > 1 else None
    n_dev = 1 if mesh is None else mesh.size
    chunk = padded_size(batch.chunk_size or (n_seeds + batch.seed_start % LANES),
                        LANES * n_dev)
    n_traced = min(batch.trace_seeds, n_seeds)
    batched = make_batched_epoch(static, mesh)
    if mesh is not None:
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        params = jax.device_put(params, NamedSharding(mesh, P()))
        put = lambda tree: jax.device_put(tree, NamedSharding(mesh, P("seeds")))  # noqa: E731
    else:
        put = lambda tree: tree  # noqa: E731

    # Global seed indices: the run holds [start, start + n_seeds). Blocks of LANES seeds must start
    # at multiples of LANES (a seed's lane is its global index % LANES, see ``blocked``), so the
    # chunks start at ``base`` = start rounded down and the ``pre`` < LANES seeds before ``start``
    # are simulated and dropped: a shard's rows are bit-identical to the same seeds of one run.
    start = batch.seed_start
    base = start - start % LANES
    pre = start - base
    total = pre + n_seeds  # local indices [0, total) = global [base, start + n_seeds)

    summaries, finals, traces = [], [], []
    compile_s, t0 = None, time.perf_counter()
    n_chunks = -(-total // chunk)
    total_units = n_chunks * static.max_epochs
    for c in range(n_chunks):
        # The last chunk is padded to the chunk size (seeds past the run are simulated and dropped),
        # so every chunk reuses the one compiled function. Rows kept: local [a, b) of the chunk.
        lo, hi = c * chunk, min((c + 1) * chunk, total)
        a, b = max(pre - lo, 0), hi - lo
        keys = seed_keys(batch.seed, base + lo, base + lo + chunk)
        if priors_per_seed is not None:
            idx = np.clip(np.arange(lo, lo + chunk) - pre, 0, n_seeds - 1)
            chunk_prior = jax.tree.map(lambda a, idx=idx: a[idx], priors_per_seed)
            carry = jax.vmap(init_carry, in_axes=(0, None))(chunk_prior, static)
        else:
            carry = jax.vmap(lambda _: init_carry(prior, static))(jnp.arange(chunk))
        # The carry is donated to the jitted epoch, so no two of its leaves may share a buffer; the
        # initial model is the prior itself: give it its own buffers.
        carry = carry._replace(model=jax.tree.map(lambda m, q: jnp.copy(m) if m is q else m,
                                                  carry.model, carry.prior))
        keys, carry = put(keys), put(carry)
        per_epoch, trace_epochs = [], []
        # Traced seeds: the run's first n_traced, local [pre, pre + n_traced).
        ta, tb = a, min(pre + n_traced, hi) - lo
        for e in range(static.max_epochs):
            t_call = time.perf_counter()
            carry, summary, trace = batched(carry, keys, jnp.asarray(e, jnp.int32), params)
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
        # The final carry without the data buffer and the prior (the initial model, 70 KB a seed).
        chunk_final = jax.device_get(jax.tree.map(lambda x, a=a, b=b: x[a:b],
                                                  carry._replace(data=None, prior=None)))
        chunk_trace = jax.tree.map(lambda *x: np.stack(x, axis=1), *trace_epochs) if trace_epochs else None
        del carry, per_epoch, trace_epochs, trace, summary
        if sink is not None:
            sink(BatchResult(chunk_summary, chunk_final, chunk_trace, None, base + lo + a))
            # On CPU the host arrays are views of the device buffers: drop them before the next
            # chunk allocates its carry.
            del chunk_summary, chunk_final, chunk_trace
            continue
        summaries.append(chunk_summary)
        finals.append(chunk_final)
        if chunk_trace is not None:
            traces.append(chunk_trace)
    wall = time.perf_counter() - t0
    if sink is None:
        summary = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *summaries)
        final = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *finals)
        trace = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *traces) if traces else None
    else:
        summary = final = trace = None
    timings = Phase2Timings(wall_s=wall, first_call_s=compile_s or 0.0, n_chunks=n_chunks, chunk_size=chunk,
                            simulated_seed_steps=n_chunks * chunk * static.max_epochs * static.t_max)
    return BatchResult(summary, final, trace, timings, start)
