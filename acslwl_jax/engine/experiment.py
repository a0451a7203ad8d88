"""Phase 2 on the host: seeds in chunks, epochs in order, results to memory or to a sink (SPEC §6).

:func:`run_phase2` loops over seed chunks (bounded memory) and epochs (progress), calling the
jitted epoch of :func:`acslwl_jax.engine.batching.make_batched_epoch`, so the per-seed results do
not depend on the chunk size. The no-fence control (``experiment.control = no_fence``, claim 0 of
SPEC §7) plays epoch 0 of the same seeds (same keys) with ``env.barrier = false``: the same
compiled epoch with other numeric parameters, so it costs one epoch and no compilation.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.engine import rollout
from acslwl_jax.engine.batch import BatchSpec
from acslwl_jax.engine.batching import LANES, make_batched_epoch, padded_size, seed_keys, seed_mesh
from acslwl_jax.engine.epoch import EpochSummary, PhaseParams, SeedCarry, Static, agent_of, init_carry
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
    first_call_s: float  # the first jitted call, compile included (0.0: this process had called it before)
    n_chunks: int
    chunk_size: int  # seeds per jitted call after padding to whole blocks (and devices)
    simulated_seed_steps: int  # n_chunks * chunk_size * max_epochs * t_max (padding lanes included)


class BatchResult(NamedTuple):
    """Host-side (numpy) results of a batch; leading axes (n_seeds, max_epochs)."""

    summary: EpochSummary  # each field [n_seeds, max_epochs, ...]
    final: SeedCarry  # the final carry per seed, [n_seeds, ...] (data, agent and counts are None)
    traces: rollout.Trace  # [n_traced, max_epochs, t_max, ...] of the first trace_seeds seeds
    timings: Phase2Timings | None  # None in the per-chunk results given to a sink
    seed_start: int = 0  # global index of row 0 (``experiment.seed_start``)
    control: EpochSummary | None = None  # experiment.control=no_fence: epoch 0 without the fence, [n_seeds, 1, ...]


class ChunkPlan(NamedTuple):
    """How :func:`run_phase2` lays the run's seeds out in chunks (plain Python values).

    Global seed indices: the run holds ``[start, start + n_seeds)``. Blocks of LANES seeds start at
    multiples of LANES (a seed's lane is its global index % LANES, see ``batching.blocked``), so the
    chunks start at ``base`` = start rounded down and the ``pre`` < LANES seeds before ``start`` are
    simulated and dropped: a shard's rows are bit-identical to the same seeds of one run. The last
    chunk is padded to the chunk size (seeds past the run are simulated and dropped), so every chunk
    reuses the one compiled function.

    A chunk is cut into ``parts`` equal runs of whole blocks (``experiment.workers``, at most one per
    block), played at once by host threads: each part is a call of the same compiled epoch, and a
    seed's numbers do not depend on the seeds that share its call (``batching.blocked``), so the parts
    change no number.
    """

    base: int  # global index of local seed 0
    pre: int  # seeds simulated before the run's first (local [0, pre))
    total: int  # local seeds [0, total) = global [base, start + n_seeds)
    chunk: int  # seeds per jitted call
    n_chunks: int
    n_traced: int  # the run's first n_traced seeds keep their traces
    parts: int = 1  # calls of the epoch per chunk, run at once by host threads (chunk // parts seeds each)

    @classmethod
    def of(cls, batch: BatchSpec, n_devices: int) -> ChunkPlan:
        start = batch.seed_start
        pre = start % LANES
        total = pre + batch.n_seeds
        wanted = batch.chunk_size or total
        # Parts of at least two blocks of seeds (on every device): a part is never padding alone, and
        # never one block, which batching.blocked runs as two.
        parts = max(1, min(int(batch.workers), -(-wanted // (LANES * n_devices)) // 2))
        chunk = padded_size(wanted, LANES * n_devices * parts)
        return cls(start - pre, pre, total, chunk, -(-total // chunk), min(batch.trace_seeds, batch.n_seeds),
                   parts)

    def rows(self, c: int) -> tuple[int, int, int, int, int]:
        """Chunk c: ``(lo, hi, a, b, tb)``: local seeds [lo, hi), its kept rows [a, b) and traced rows [a, tb)."""
        lo, hi = c * self.chunk, min((c + 1) * self.chunk, self.total)
        a = max(self.pre - lo, 0)
        return lo, hi, a, hi - lo, min(self.pre + self.n_traced, hi) - lo


@functools.partial(jax.jit, static_argnames=("static",))
def _prior_agent(prior, params: PhaseParams, static: Static):
    """The shared prior's tables (its policy: MEU or planned, :func:`~acslwl_jax.engine.epoch.agent_of`),
    built once for all seeds."""
    return agent_of(prior, params, static)


@functools.partial(jax.jit, static_argnames=("static", "n"))
def _shared_carries(prior, agent, params, static: Static, n: int) -> SeedCarry:
    """n initial carries of one shared prior, built inside jit (every leaf its own buffer: the carry is
    donated to the epoch)."""
    return jax.vmap(lambda _: init_carry(prior, static, params, agent))(jnp.arange(n))


@functools.partial(jax.jit, static_argnames=("static",))
def _seed_carries(priors, params: PhaseParams, static: Static) -> SeedCarry:
    """The initial carries of per-seed priors (leading axis n), each with its own tables."""
    return jax.vmap(lambda q: init_carry(q, static, params.rollout, agent_of(q, params, static)))(priors)


def _stack(parts: list, axis: int):
    """Leaves of ``parts`` (pytrees of NumPy arrays) stacked (axis 1: epochs) or concatenated (axis 0: chunks)."""
    if not parts:
        return None
    join = (lambda *a: np.stack(a, axis=1)) if axis == 1 else (lambda *a: np.concatenate(a, axis=0))
    return jax.tree.map(join, *parts)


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
    slots = ddn_lib.hv_card(prior if prior is not None else priors_per_seed)
    if static.max_hidden == 2 and slots != ddn_lib.TWO_HV_CARD:
        raise ValueError(f"em.max_hidden=2 needs a prior with the {ddn_lib.TWO_HV_CARD} slots of two binary HVs "
                         f"(ddn.with_hv_card(prior, {ddn_lib.TWO_HV_CARD}); acslwl_jax.api.initial_ddn does it), "
                         f"got {slots}")
    if static.max_hidden == 1 and slots == ddn_lib.TWO_HV_CARD:
        raise ValueError("a prior with the slots of two HVs needs em.max_hidden=2")
    mesh = seed_mesh() if batch.shard and jax.device_count() > 1 else None
    plan = ChunkPlan.of(batch, 1 if mesh is None else mesh.size)
    loop = _ChunkLoop(static, params, control_params, batch, plan, mesh, prior, priors_per_seed, progress)
    kept, t0 = [], time.perf_counter()
    try:
        for c in range(plan.n_chunks):
            result = loop.run(c)
            if sink is None:
                kept.append(result)
                continue
            sink(result)
            # On CPU the host arrays are views of the device buffers: drop them before the next chunk
            # allocates its carry, and give the freed heap back.
            del result
            release_host_memory()
    finally:
        loop.close()
    timings = Phase2Timings(wall_s=time.perf_counter() - t0, first_call_s=loop.compile_s or 0.0,
                            n_chunks=plan.n_chunks, chunk_size=plan.chunk,
                            simulated_seed_steps=plan.n_chunks * plan.chunk * static.max_epochs * static.t_max)
    if sink is not None:
        return BatchResult(None, None, None, timings, batch.seed_start, None)
    parts = lambda name: [getattr(r, name) for r in kept if getattr(r, name) is not None]  # noqa: E731
    return BatchResult(_stack(parts("summary"), 0), _stack(parts("final"), 0), _stack(parts("traces"), 0),
                       timings, batch.seed_start, _stack(parts("control"), 0))


_CALLED: set = set()  # (epoch function, key shape, parameter structure) called once in this process


class _ChunkLoop:
    """The epochs of one chunk of seeds at a time (:func:`run_phase2`): keys, initial carries, the jitted
    epoch (with or without traces), the control epoch, the rows kept.

    The chunk is played as ``plan.parts`` calls of the epoch per epoch, one per host thread (on CPU a
    jitted call runs on the calling thread's core, so parts are how a run uses every core); each part
    holds its own seeds' keys, priors and carry.
    """

    def __init__(self, static: Static, params: PhaseParams, control_params, batch: BatchSpec, plan: ChunkPlan,
                 mesh, prior, priors_per_seed, progress):
        self.static, self.batch, self.plan, self.progress, self.priors = static, batch, plan, progress, priors_per_seed
        per_seed = priors_per_seed is not None
        # Chunks holding traced seeds return the epoch's trace; the others do not (no per-step arrays).
        self.epoch_fns = {traced: make_batched_epoch(static, mesh, prior_per_seed=per_seed, with_trace=traced)
                          for traced in {False, plan.n_traced > 0}}
        if mesh is not None:
            from jax.sharding import NamedSharding
            from jax.sharding import PartitionSpec as P

            self.put = lambda tree: jax.device_put(tree, NamedSharding(mesh, P("seeds")))
            put_shared = lambda tree: jax.device_put(tree, NamedSharding(mesh, P()))  # noqa: E731
        else:
            self.put = put_shared = lambda tree: tree  # noqa: E731
        self.params = put_shared(params)
        self.control_params = None if control_params is None else put_shared(control_params)
        # One prior for all seeds (EM's prior is an argument of the epoch, not per-seed state) and its
        # tables, built once.
        self.prior = None if per_seed else put_shared(prior)
        self.prior_agent = None if per_seed else _prior_agent(prior, params, static)
        self.compile_s = None
        self.pool = ThreadPoolExecutor(plan.parts, thread_name_prefix="acslwl-part") if plan.parts > 1 else None

    def close(self) -> None:
        """Stop the part threads."""
        if self.pool is not None:
            self.pool.shutdown()

    def _epoch(self, fn, carries: list, keys: list, e: int, params, priors: list) -> list:
        """``fn`` (the jitted epoch) on every part: ``[(carry, summary, trace)]`` in part order, computed.

        The first call of ``fn`` in this process for a part size and parameter structure runs part 0
        alone (it compiles, or loads the compilation cache, once); every other call, in later runs
        too (a notebook's, a benchmark's repetitions), runs the parts at once on the thread pool."""

        def one(i):
            return jax.block_until_ready(fn(carries[i], keys[i], jnp.int32(e), params, priors[i]))

        signature = (fn, keys[0].shape, jax.tree.structure((params, priors[0])))
        if signature not in _CALLED:
            t_call = time.perf_counter()
            first = [one(0)]
            _CALLED.add(signature)
            if self.compile_s is None:
                self.compile_s = time.perf_counter() - t_call
            rest = range(1, len(carries))
        else:
            first, rest = [], range(len(carries))
        if self.pool is None:
            return first + [one(i) for i in rest]
        return first + list(self.pool.map(one, rest))

    def _initial(self, prior_parts: list) -> list:
        """Fresh initial carries of the chunk's parts (the epoch consumes the ones it is given)."""
        rp, n = self.params.rollout, self.plan.chunk // self.plan.parts
        if self.priors is None:
            return [self.put(_shared_carries(self.prior, self.prior_agent, rp, self.static, n))
                    for _ in prior_parts]
        return [self.put(_seed_carries(q, self.params, self.static)) for q in prior_parts]

    def _rows(self, trees: list, lo: int, hi: int):
        """Rows [lo, hi) of the chunk from its parts' pytrees (leading axis chunk // parts each), as NumPy."""
        m = self.plan.chunk // self.plan.parts
        # Sliced in NumPy (slicing the JAX arrays compiles a function per (lo, hi)), and copied: a
        # view would keep the whole device buffer alive (e.g. every seed's trace, for a few kept).
        pieces = [jax.tree.map(lambda x, i=i: np.array(np.asarray(x)[max(lo - i * m, 0):hi - i * m]), t)
                  for i, t in enumerate(trees) if lo < (i + 1) * m and hi > i * m]
        return pieces[0] if len(pieces) == 1 else jax.tree.map(lambda *a: np.concatenate(a, axis=0), *pieces)

    def run(self, c: int) -> BatchResult:
        """Every epoch of chunk c: the chunk's kept rows as a :class:`BatchResult` of NumPy arrays."""
        static, plan = self.static, self.plan
        lo, hi, a, b, tb = plan.rows(c)
        first = plan.base + lo
        m = plan.chunk // plan.parts
        bounds = [(first + i * m, first + (i + 1) * m) for i in range(plan.parts)]
        keys = [self.put(seed_keys(self.batch.seed, u, v)) for u, v in bounds]
        if self.priors is None:
            prior_parts = [self.prior] * plan.parts
        else:
            idx = np.clip(np.arange(lo, lo + plan.chunk) - plan.pre, 0, self.batch.n_seeds - 1)
            prior_parts = [self.put(jax.tree.map(lambda q, j=idx[i * m:(i + 1) * m]: q[j], self.priors))
                           for i in range(plan.parts)]
        epoch_fn = self.epoch_fns[tb > a]
        control = None
        if self.control_params is not None:
            # Epoch 0 of the same seeds (same keys, same initial carry) without the fence, first: the
            # jitted epoch consumes (donates) its carry, so the control gets its own initial carry and
            # the chunk never holds two.
            out = self._epoch(epoch_fn, self._initial(prior_parts), keys, 0, self.control_params, prior_parts)
            control = jax.tree.map(lambda x: x[:, None], self._rows([o[1] for o in out], a, b))
            del out
        carries = self._initial(prior_parts)
        rows, traces = [], []
        for e in range(static.max_epochs):
            out = self._epoch(epoch_fn, carries, keys, e, self.params, prior_parts)
            carries = [o[0] for o in out]
            rows.append(self._rows([o[1] for o in out], a, b))
            if tb > a:
                traces.append(self._rows([o[2] for o in out], a, tb))
            del out
            if self.progress is not None:
                self.progress(c * static.max_epochs + e + 1, plan.n_chunks * static.max_epochs,
                              f"seeds {first + a}-{plan.base + hi - 1} epoch {e + 1}/{static.max_epochs}")
        # The final carry without the data buffer, the tables and the posterior counts.
        final = self._rows([k._replace(data=None, agent=None, counts=None) for k in carries], a, b)
        return BatchResult(_stack(rows, 1), final, _stack(traces, 1), None, first + a, control)
