"""Batching of the per-seed epoch: fixed blocks of lanes, the fitting seeds gathered, devices, one jit.

Every per-seed function runs through the same compiled block of :data:`LANES` vmapped seeds
(:func:`blocked`), EM only for the seeds that fit (:func:`compacted`), and the seed axis may be
split over devices (``jax.shard_map``): a seed's numbers never depend on the batch, the chunk size
or the device count (docs/model-choices.md, "Determinism"). :func:`make_batched_epoch` jits the
epoch of :mod:`acslwl_jax.engine.epoch` once per static configuration.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine import epoch as epoch_lib
from acslwl_jax.engine.epoch import Static
from acslwl_jax.types import Array


def seed_keys(root_seed: int, start: int, stop: int) -> Array:
    """PRNG keys of seeds [start, stop): ``fold_in(PRNGKey(root_seed), i)``. key[n]."""
    return _seed_keys(jax.random.PRNGKey(root_seed), jnp.uint32(start), stop - start)


@functools.partial(jax.jit, static_argnums=2)
def _seed_keys(root, start, n: int) -> Array:
    """:func:`seed_keys` compiled once per chunk size (op by op it compiles several small functions)."""
    return jax.vmap(lambda i: jax.random.fold_in(root, i))(start + jnp.arange(n, dtype=jnp.uint32))


LANES = 32  # seeds per vectorised block; fixed, so a seed's numbers never depend on the batch


def blocked(fn: Callable) -> Callable:
    """Apply a per-seed ``fn`` to ``n`` seeds as ``lax.map`` over blocks of :data:`LANES` vmapped seeds.

    Every seed then runs through the same compiled block whatever ``n`` is, at lane
    ``global_index % LANES`` (chunks start at multiples of LANES), so results are bit-identical for
    any chunk size or device count: XLA's vectorised and scalar code paths (e.g. for ``log``) may
    round differently, and a plain ``vmap`` over ``n`` would let ``n`` choose between them.
    Blocks are also cache-friendlier than one wide vmap. A single block (``n == LANES``) runs as the
    first of two, so that it too runs inside the loop. Inputs with leading axis ``n``
    (a multiple of LANES) are mapped; other arguments are broadcast.
    """

    def run(mapped, *shared):
        def block(args):
            return jax.vmap(lambda m: fn(*m, *shared))(args)

        n = jax.tree.leaves(mapped)[0].shape[0]
        if n % LANES:
            raise ValueError(f"the seed axis ({n}) must be a multiple of LANES={LANES}")
        split = jax.tree.map(lambda a: a.reshape((n // LANES, LANES) + a.shape[1:]), mapped)
        if n == LANES:
            # XLA drops a loop of one trip and fuses its body with what follows, which rounds some
            # float means differently (ulps): one block runs as the first of two (a copy of it, dropped).
            split = jax.tree.map(lambda a: jnp.concatenate([a, a]), split)
            out = jax.tree.map(lambda a: a[:1], jax.lax.map(block, split))
        else:
            out = jax.lax.map(block, split)
        return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)

    return run


def block_order(flags: Array, priority: Array | None = None) -> Array:
    """The order in which :func:`compacted` gathers seeds: int32[n], a permutation of ``arange(n)``.

    The flagged seeds (bool[n]) come first, in seed order, or with ``priority`` (int[n]) by
    descending priority and, among equal priorities, in seed order; the other seeds follow in seed
    order.
    """
    if priority is None:
        return jnp.argsort(~flags, stable=True).astype(jnp.int32)
    key = jnp.where(flags, -priority.astype(jnp.int32), jnp.iinfo(jnp.int32).max)
    return jnp.argsort(key, stable=True).astype(jnp.int32)


def compacted(fn: Callable, flags: Array, mapped, *shared, default, priority: Array | None = None):
    """``fn`` for the flagged seeds only, in blocks of :data:`LANES`: the rows of ``default`` elsewhere.

    The flagged seeds (bool[n]) are gathered, in seed order or (``priority``, int[n]) by descending
    priority and then seed order, into ``ceil(sum(flags) / LANES)``
    vmapped blocks (a ``lax.fori_loop`` with that many trips), and each block's rows are written
    back into ``default`` (a pytree of arrays with leading axis n), which is also the loop's state:
    ``fn(current, *mapped, *shared)`` receives a seed's row of it as ``current`` (not yet written,
    so still the default), so the caller can read e.g. the current model from there and the loop
    updates one buffer in place instead of holding a copy. A seed's numbers do not depend on which
    seeds share its block (every lane of a block takes XLA's same vectorised path, and under the
    AVX pin elementwise rounding does not depend on the lane), so the result equals
    ``where(flags, vmap(fn)(default, mapped), default)`` bit for bit, at the cost of the flagged
    seeds only (e.g. EM after most seeds stopped). ``mapped`` leaves have leading axis n;
    ``shared`` are broadcast. The order changes no number, only which seeds share a block: a vmapped
    while loop (EM) runs a block until its slowest seed stops, so blocks of seeds that need similar
    numbers of iterations (``priority``: the last fit's) waste fewer.

    Returns:
      a pytree like ``default``.
    """
    n = flags.shape[0]
    order = block_order(flags, priority)
    n_blocks = (jnp.sum(flags).astype(jnp.int32) + LANES - 1) // LANES
    order = jnp.concatenate([order, order[:LANES]])  # room for a whole last block (never written)
    valid_sorted = jnp.arange(n + LANES) < jnp.sum(flags)  # the flagged positions of ``order``

    def body(b, out):
        ids = jax.lax.dynamic_slice_in_dim(order, b * LANES, LANES)
        valid = jax.lax.dynamic_slice_in_dim(valid_sorted, b * LANES, LANES)
        args = jax.tree.map(lambda a: a[ids], mapped)
        current = jax.tree.map(lambda o: o[ids], out)
        res = jax.vmap(lambda c, m: fn(c, *m, *shared))(current, args)

        def put(o, c, r):
            v = valid.reshape((LANES,) + (1,) * (r.ndim - 1))
            return o.at[ids].set(jnp.where(v, r, c))

        return jax.tree.map(put, out, current, res)

    return jax.lax.fori_loop(0, n_blocks, body, default)


def make_batched_epoch(static: Static, mesh: jax.sharding.Mesh | None = None, *,
                       prior_per_seed: bool = False, with_trace: bool = True, fresh: bool = False) -> Callable:
    """Jitted epoch over seeds: ``(carry[n], key[n], epoch, params, prior) -> (carry, summary, trace)``.

    Memoised on its (hashable) arguments (:func:`cached_batched_epoch`), so repeated
    :func:`run_phase2` calls in one process (the Python API in a notebook, a benchmark's
    repetitions) reuse one jitted function and its compiled executables instead of tracing and
    compiling the epoch again (~15 s on 2 cores); ``fresh=True`` builds a new one (to time a compile).

    Per seed it computes :func:`epoch_step`: the rollout, detection and summaries run for every
    seed (:func:`blocked`), EM and the new policy only for the seeds that fit this epoch
    (:func:`compacted`), so stopped seeds cost a rollout. ``prior`` is one DDN shared by all seeds,
    or (``prior_per_seed``) a stack with leading axis n. ``with_trace=False`` returns ``None`` for
    the trace (the chunks without traced seeds: no per-step arrays leave the epoch).

    ``n`` must be a multiple of :data:`LANES` (see :func:`blocked`). With a 1-D ``mesh`` (axis
    ``"seeds"``) the seed axis is split over its devices with ``jax.shard_map``: each device runs
    its own blocks, so ``n`` must be a multiple of ``LANES * mesh.size`` and every seed gives the
    same bits as on one device.
    """
    if fresh:
        return _build_batched_epoch(static, mesh, prior_per_seed, with_trace)
    return cached_batched_epoch(static, mesh, prior_per_seed, with_trace)


def _build_batched_epoch(static: Static, mesh: jax.sharding.Mesh | None, prior_per_seed: bool,
                         with_trace: bool) -> Callable:
    """A new jitted epoch (:func:`make_batched_epoch`)."""
    # EM's prior reaches the rollout only with em.refit_every > 0 (the refits within an epoch).
    refits = epoch_lib.n_segments(static) > 1
    observe_mapped = blocked(lambda carry, key, prior, epoch, params: epoch_lib.observe_epoch(
        carry, key, epoch, params, static, full=with_trace, prior=prior))
    observe_shared = blocked(lambda carry, key, epoch, params, prior: epoch_lib.observe_epoch(
        carry, key, epoch, params, static, full=with_trace, prior=prior if refits else None))

    def fit_one(current, carry, pending, data, prior, params, epoch):
        # The seed's current model, tables and counts come from the loop state (see compacted).
        carry = carry._replace(model=current.model, agent=current.agent, counts=current.counts,
                               em_visits=current.em_visits)
        return epoch_lib.fit_epoch(carry, pending, data, prior, params, static, epoch)

    def fn(carry, keys, epoch, params, prior):
        if prior_per_seed and refits:
            trace, stats, pending = observe_mapped((carry, keys, prior), epoch, params)
        else:
            trace, stats, pending = observe_shared((carry, keys), epoch, params, prior if refits else None)
        # The EM buffer is updated in place (the carry is donated), not copied through the blocks.
        data = jax.vmap(lambda buf, new: epoch_lib.epoch_data(buf, new, epoch, static))(carry.data, pending.new)
        default = jax.vmap(epoch_lib.no_fit)(carry)
        rest = carry._replace(model=None, agent=None, counts=None, em_visits=None, data=None)
        if prior_per_seed:
            fit = compacted(fit_one, pending.run_em, (rest, pending, data, prior), params, epoch, default=default,
                            priority=carry.em_iterations)
        else:
            fit = compacted(lambda cur, c, p, d, q, prm, e: fit_one(cur, c, p, d, q, prm, e), pending.run_em,
                            (rest, pending, data), prior, params, epoch, default=default,
                            priority=carry.em_iterations)
        finish = functools.partial(epoch_lib.finish_epoch, epoch=epoch, params=params, static=static)
        new_carry, summary = jax.vmap(finish)(carry, pending, data, fit, stats)
        return new_carry, summary, (trace if with_trace else None)

    if mesh is not None:
        from jax.sharding import PartitionSpec as P

        fn = jax.shard_map(fn, mesh=mesh,
                           in_specs=(P("seeds"), P("seeds"), P(), P(), P("seeds") if prior_per_seed else P()),
                           out_specs=P("seeds"), check_vma=False)
    # The carry (a DDN, its policy and the EM data per seed) is donated: the next carry reuses its
    # buffers, so a chunk holds one carry, not two (the caller never reads a carry it passed in).
    return jax.jit(fn, donate_argnums=0)


cached_batched_epoch = functools.lru_cache(maxsize=16)(_build_batched_epoch)
"""The memoised :func:`_build_batched_epoch`: one jitted epoch per (static, mesh, prior_per_seed, with_trace)."""


def seed_mesh() -> jax.sharding.Mesh:
    """A 1-D mesh named ``"seeds"`` over all devices (all hosts' after ``jax.distributed``)."""
    return jax.sharding.Mesh(np.array(jax.devices()), ("seeds",))


def padded_size(n: int, multiple: int = LANES) -> int:
    """Smallest multiple of ``multiple`` that is >= n."""
    return -(-n // multiple) * multiple
