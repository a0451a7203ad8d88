"""Throughput of the engine against the plain NumPy reference (see benchmarks/README.md).

One process, one run, four measurements (the JSON fields are documented in benchmarks/README.md):

1. **Phase-2 step**: seed-steps per second of ``jit(vmap(rollout.rollout))`` (one epoch of
   ``--t-max`` steps: MEU, act, observe, surprises) with the hidden variable active (P(HV=1|x) > 0,
   every variable a parent and a child, one model per seed as in phase 2), for each ``--sizes``;
   AOT compile time, median (and min) of ``--reps`` timed calls after a warm-up call
   (``block_until_ready``), peak RSS. The NumPy reference (``acslwl_jax/reference/numpy_reference.py``: a Python loop
   over seeds, steps and the 55 actions) runs ``--ref-seeds`` x ``--t-max`` steps of the same model.
2. **EM**: ``jit(vmap(em.fit_hard))`` on ``--em-seeds`` x ``--t-max`` transitions of paper-prior
   rollouts (full mask, tol 1e-6, max 100 iterations) against the NumPy Algorithm 1 loop on
   ``--em-ref-seeds`` of them, extrapolated per seed.
3. **Pipeline compile**: lowering and compiling ``batching.make_batched_epoch`` (rollout,
   detection, EM, summaries of one epoch; default config) and its first and second execution.
4. **Profile** of the step's parts (MEU, environment, surprises) at one size, each part alone in a
   ``lax.scan`` of ``--t-max`` steps over per-step inputs.

Measurements 1-4 of the engine are repeated in a subprocess with ``ACSLWL_DETERMINISTIC=0`` (XLA's
default CPU ISA instead of the AVX pin of ``acslwl_jax/__init__.py``; XLA flags are read when the
backend starts, hence a subprocess): the second row of every engine table.

Usage::

    python benchmarks/throughput.py --ablation          # the full run of docs/performance.md
    python benchmarks/throughput.py --smoke --out /tmp/t.json
    python benchmarks/throughput.py --sizes 4096,65536 --isa pinned   # e.g. on a GPU
"""

from __future__ import annotations

import os
import sys

# Before acslwl_jax pins the ISA: the flags that the unpinned subprocess must start from.
_ORIGINAL_XLA_FLAGS = os.environ.get("XLA_FLAGS")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import acslwl_jax  # noqa: E402,F401  (pins the CPU ISA unless ACSLWL_DETERMINISTIC=0)
from acslwl_jax import params as acslwl_params  # noqa: E402
from acslwl_jax.config import load_config  # noqa: E402
from acslwl_jax.engine import batching, epoch, experiment, rollout  # noqa: E402
from acslwl_jax.engine.worlds.detour import DETOUR  # noqa: E402
from acslwl_jax.model import ddn, em, env, spaces  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from acslwl_jax.reference import numpy_reference as ref  # noqa: E402

SCHEMA = "acslwl-throughput/1"
FULL_MASK = np.ones(4, bool)
TARGETS = {  # from the issue
    "step_seed_steps_per_s_4096": 2e6,
    "step_ratio_vs_numpy_4096": 300.0,
    "pipeline_compile_s": 10.0,
    "em_ratio_vs_numpy": 1000.0,
}

jax.config.update("jax_enable_compilation_cache", False)  # measure real compiles


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB.

    Linux: ``VmHWM`` of /proc/self/status (of this process image; ``ru_maxrss`` would carry over
    the parent's peak into the unpinned subprocess); elsewhere ``ru_maxrss``.
    """
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_peak_bytes():
    """Peak device memory in use (GPU backends report it; None on CPU)."""
    stats = jax.devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0))


def compiled_bytes(compiled) -> dict | None:
    """Argument, output and temporary buffer sizes of an AOT-compiled executable."""
    try:
        m = compiled.memory_analysis()
        return {"argument": int(m.argument_size_in_bytes), "output": int(m.output_size_in_bytes),
                "temp": int(m.temp_size_in_bytes)}
    except Exception:  # noqa: BLE001  (not every backend implements it)
        return None


def timed(fn, *args, reps: int) -> tuple[list[float], object]:
    """Wall times of ``reps`` calls (each until its outputs are ready) and the last output."""
    times, out = [], None
    for _ in range(reps):
        del out
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times, out


def _split_first(outputs):
    """(carry, rest) of a tuple of outputs."""
    return outputs[0], outputs[1:]


def benchmark_model(seed: int = 0) -> ddn.DDN:
    """The paper prior with an active hidden variable on every variable (full mask).

    P(HV=1 | x) uniform in [0.1, 0.9] over the 220 states; the h = 1 slices are an even mixture
    of the prior and a random column-stochastic table. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    prior = ddn.paper_prior()
    cpts = []
    for t in prior.cpts:
        t = np.asarray(t, np.float64)
        noise = rng.gamma(1.0, size=t.shape[:-1])
        noise /= noise.sum(axis=0, keepdims=True)
        cpts.append(np.stack([t[..., 0], 0.5 * t[..., 0] + 0.5 * noise], axis=-1))
    return ddn.DDN(cpts=tuple(jnp.asarray(c, jnp.float32) for c in cpts),
                   hv=jnp.asarray(rng.uniform(0.1, 0.9, size=ddn.HV_SHAPE), jnp.float32),
                   parents=jnp.ones(4, bool), children=jnp.ones(4, bool))


def per_seed(tree, n: int):
    """``n`` materialised copies along a new leading axis (one model per seed, as in phase 2)."""
    return jax.tree.map(lambda a: jnp.array(jnp.broadcast_to(a, (n,) + a.shape)), tree)


# ------------------------------------------------------------------------------------------
# Engine measurements
# ------------------------------------------------------------------------------------------


def carries_policy() -> bool:
    """The engine carries each seed's MEU table between fits (``ddn.Policy``, third round)."""
    return hasattr(ddn, "policy_of")


def rollout_fn(layout: str, params, t_max: int, carried: bool = False):
    """The batched step loop: ``vmap`` = jit(vmap(rollout)); ``blocked`` = the engine's layout
    (``batching.blocked``: lax.map over blocks of LANES vmapped seeds, as in run_phase2).
    ``carried``: the function takes a third argument, each seed's ``ddn.Policy``, computed once
    outside as ``run_phase2`` carries it from the last fit (otherwise the rollout builds it)."""
    def one(k, m, pol=None):
        return (rollout.rollout(k, DETOUR, params.env, m, params, t_max, pol) if carried
                else rollout.rollout(k, DETOUR, params.env, m, params, t_max))

    if layout == "vmap":
        return jax.jit(jax.vmap(one))
    run = batching.blocked(one)
    if carried:
        return jax.jit(lambda k, m, pol: run((k, m, pol)))
    return jax.jit(lambda k, m: run((k, m)))


def layouts() -> list[str]:
    """The layouts this engine has (``blocked`` since batching.blocked exists)."""
    return ["vmap"] + (["blocked"] if hasattr(batching, "blocked") else [])


def bench_step(sizes, t_max: int, reps: int, layout_names=None) -> list[dict]:
    """Seed-steps/s of the batched rollout per size and layout."""
    params = rollout.make_rollout_params(env.EnvParams())
    model = benchmark_model()
    rows = []
    lanes = getattr(experiment, "LANES", 1)
    carried = carries_policy()
    for n in sizes:
        keys = batching.seed_keys(0, 0, n)
        models = per_seed(model, n)
        # The engine's step reads the MEU table carried from the last fit: built outside the timing.
        args = (keys, models) + ((jax.jit(jax.vmap(lambda m: rollout.agent_of(m, params)))(models),)
                                 if carried else ())
        for layout in layout_names or layouts():
            if layout == "blocked" and n % lanes:
                continue
            fn = rollout_fn(layout, params, t_max, carried)
            t0 = time.perf_counter()
            lowered = fn.lower(*args)
            t1 = time.perf_counter()
            compiled = lowered.compile()
            t2 = time.perf_counter()
            warm, out = timed(compiled, *args, reps=1)
            times, out = timed(compiled, *args, reps=reps)
            med = float(np.median(times))
            rows.append({
                "n_seeds": n, "layout": layout, "t_max": t_max, "policy": "carried" if carried else "per_step",
                "lower_s": t1 - t0,
                "compile_s": t2 - t1, "warmup_s": warm[0], "times_s": times, "median_s": med,
                "min_s": min(times), "seed_steps_per_s": n * t_max / med,
                "best_seed_steps_per_s": n * t_max / min(times),
                "active_fraction": float(np.asarray(out.active).mean()),
                "bump_rate": float(np.asarray(out.bumped).mean()),
                "peak_rss_mb": peak_rss_mb(), "device_peak_bytes": device_peak_bytes(),
                "compiled_bytes": compiled_bytes(compiled),
            })
            print(f"  step n={n:6d} {layout:8s}: compile {t2 - t0:6.2f} s, median {med:8.4f} s, "
                  f"{n * t_max / med:12.0f} seed-steps/s", flush=True)
            del out, compiled, lowered
        del models, args
    return rows


def em_data(n: int, t_max: int) -> em.Transitions:
    """EM data of ``n`` seeds: one paper-prior epoch each (the data of phase 2's first EM)."""
    params = rollout.make_rollout_params(env.EnvParams())
    prior = ddn.paper_prior()
    run = jax.jit(jax.vmap(lambda k: epoch.trace_transitions(
        rollout.rollout(k, DETOUR, params.env, prior, params, t_max))))
    return jax.block_until_ready(run(batching.seed_keys(1, 0, n)))


def _fit_kwargs(track_objective: bool) -> dict:
    """``track_objective`` for em.fit_hard when the engine has it (run_phase2 turns it off)."""
    if "track_objective" in inspect.signature(em.fit_hard).parameters:
        return {"track_objective": track_objective}
    return {}


def bench_em(data: em.Transitions, reps: int, layout_names=("vmap",)) -> list[dict]:
    """em.fit_hard batched over per-seed data sets (full mask, one prior per seed), per layout:
    ``vmap`` = jit(vmap(em.fit_hard)), ``blocked`` = batching.blocked; with the settings of
    run_phase2's epoch loop (no per-iteration MAP objective, when the engine has the option)."""
    n = int(data.x.shape[0])
    kwargs = _fit_kwargs(False)
    prior = per_seed(ddn.paper_prior(), n)
    mask = jnp.asarray(FULL_MASK)
    params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6))
    keys = batching.seed_keys(2, 0, n)
    rows = []
    for layout in layout_names:
        if layout == "blocked" and n % getattr(experiment, "LANES", 1):
            continue
        fn = batch(layout, lambda k, p, d: em.fit_hard(k, p, d, mask, mask, params, max_iters=100,
                                                       **kwargs))
        t0 = time.perf_counter()
        compiled = fn.lower(keys, prior, data).compile()
        compile_s = time.perf_counter() - t0
        timed(compiled, keys, prior, data, reps=1)
        times, (_, res) = timed(compiled, keys, prior, data, reps=reps)
        med = float(np.median(times))
        it = np.asarray(res.iterations)
        print(f"  em   n={n:6d} {layout:8s}: compile {compile_s:6.2f} s, median {med:8.4f} s, "
              f"{med / n * 1e6:10.1f} us/seed, iterations max {it.max()}", flush=True)
        rows.append({"n_seeds": n, "layout": layout, "n_transitions": int(data.x.shape[1]),
                     "track_objective": kwargs.get("track_objective", True),
                     "compile_s": compile_s, "times_s": times, "median_s": med, "min_s": min(times),
                     "per_seed_s": med / n, "seeds_per_s": n / med,
                     "iterations_max": int(it.max()), "iterations_mean": float(it.mean()),
                     "peak_rss_mb": peak_rss_mb()})
    return rows


def bench_pipeline(n_seeds: int, smoke: bool) -> dict:
    """Lower + compile of batching.make_batched_epoch (default config), first/second execution."""
    n_seeds = batching.padded_size(n_seeds) if hasattr(experiment, "padded_size") else n_seeds
    over = {"experiment.n_seeds": n_seeds}
    if smoke:
        over.update({"experiment.t_max": 10, "experiment.max_epochs": 2})
    cfg = load_config(overrides=over)
    static, params = acslwl_params.phase2_static(cfg), acslwl_params.phase2_params(cfg)
    prior = ddn.paper_prior(cfg.agent.p)
    carry = jax.jit(jax.vmap(lambda _: epoch.init_carry(prior, static, params.rollout)))(jnp.arange(n_seeds))
    keys = batching.seed_keys(cfg.experiment.seed, 0, n_seeds)
    # A fresh jitted epoch (make_batched_epoch is memoised): this row measures the compile.
    batched = batching.make_batched_epoch(static, fresh=True)
    e0, e1 = jnp.asarray(0, jnp.int32), jnp.asarray(1, jnp.int32)
    t0 = time.perf_counter()
    lowered = batched.lower(carry, keys, e0, params, prior)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    carry, *_ = jax.block_until_ready(compiled(carry, keys, e0, params, prior))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(carry, keys, e1, params, prior))
    t4 = time.perf_counter()
    out = {"n_seeds": n_seeds, "t_max": static.t_max, "lower_s": t1 - t0, "compile_s": t2 - t1,
           "lower_compile_s": t2 - t0, "first_execute_s": t3 - t2, "first_call_s": t3 - t0,
           "second_call_s": t4 - t3, "peak_rss_mb": peak_rss_mb()}
    print(f"  pipeline n={n_seeds}: lower {t1 - t0:.2f} s + compile {t2 - t1:.2f} s, "
          f"first call {t3 - t0:.2f} s, second {t4 - t3:.2f} s", flush=True)
    return out


def batch(layout: str, fn):
    """A per-seed function over a leading seed axis: ``vmap`` or the engine's ``blocked``."""
    if layout == "vmap":
        return jax.jit(jax.vmap(fn))
    run = batching.blocked(fn)
    return jax.jit(lambda *args: run(args))


def bench_profile(n: int, t_max: int, reps: int, layout: str, step_rows=()) -> dict:
    """Time of the rollout's parts at one size, in the layout of the step loop.

    Each part is a per-seed ``lax.scan`` over ``t_max`` steps of inputs drawn per step (so that
    nothing is loop-invariant), batched like the rollout (one model per seed): ``tables``
    (ddn.step_tables, the EU terms written out, the transposed columns as a checksum: once per
    seed and epoch, shown per seed-step, i.e. divided by t_max), ``meu`` (EU from
    the tables + argmax, including the tables it reads), ``env`` (action_to_continuous,
    env.step, observe, discretise), ``surprises`` (rollout.step_surprises_from_tables, including
    the table columns it reads), within it ``p_u`` (per-h columns + factorised P_U), and
    ``rollout``: the whole step loop (from ``step_rows`` when it holds this size and layout).
    Without step tables in the engine, ``meu`` and ``surprises`` use the model directly.
    """
    from acslwl_jax.model import utility

    params = rollout.make_rollout_params(env.EnvParams())
    ep = params.env
    models = per_seed(benchmark_model(), n)
    rng = np.random.default_rng(0)
    xs = jnp.asarray(np.stack([rng.integers(0, c, (n, t_max)) for c in ddn.OBS_CARDS], -1),
                     jnp.int32)
    acts = jnp.asarray(np.stack([rng.integers(0, 5, (n, t_max)), rng.integers(0, 11, (n, t_max))],
                                -1), jnp.int32)
    meus = jnp.asarray(rng.normal(size=(n, t_max)), jnp.float32)
    keys = batching.seed_keys(0, 0, n)
    ts = jnp.arange(t_max)
    has_tables = hasattr(ddn, "step_tables")

    def tables_of(m):
        return ddn.step_tables(m) if has_tables else m

    def meu_one(t, x):
        if has_tables:
            return ddn.argmax_action(ddn.expected_utility_from_tables(t, x))
        return ddn.select_action(t, x)

    def surprise_one(t, x, a, mu):
        if has_tables:
            return rollout.step_surprises_from_tables(t, x, a, x, mu, params)
        return rollout.step_surprises(t, x, a, x, mu, params)

    def p_u_one(t, x, a):
        if has_tables and hasattr(utility, "utility_distribution_factorised"):
            cols, ph = ddn.predictive_by_hv_from_tables(t, x, a)
            p_u_h = utility.utility_distribution_factorised(*cols)
            return p_u_h[0] * (1.0 - ph) + p_u_h[1] * ph
        return utility.utility_distribution(ddn.predictive_joint(t, x, a))

    def env_seed(key, a_seq):
        def body(p, inp):
            a, t = inp
            state = env.EnvState(p, jnp.zeros((), jnp.int32), jnp.zeros((), bool),
                                 jnp.zeros((), jnp.int32))
            value = spaces.action_to_continuous(jax.random.fold_in(key, t), a)
            new, info = env.step(key, state, value, ep)
            return new.pos, (spaces.discretize_observation(env.observe(new, ep), ep), info.bumped)
        return jax.lax.scan(body, ep.start, (a_seq, ts))

    def meu_seed(m, x_seq):
        t = tables_of(m)
        return jax.lax.scan(lambda c, x: (c, meu_one(t, x)), 0, x_seq)[1]

    def surprise_seed(m, x_seq, a_seq, mu_seq):
        t = tables_of(m)
        return jax.lax.scan(lambda c, inp: (c, surprise_one(t, *inp)), 0, (x_seq, a_seq, mu_seq))[1]

    def p_u_seed(m, x_seq, a_seq):
        t = tables_of(m)
        return jax.lax.scan(lambda c, inp: (c, p_u_one(t, *inp)), 0, (x_seq, a_seq))[1]

    def tables_seed(m):
        # The EU terms are returned (2,200 floats per seed: their sums over x' cannot be folded
        # away), the transposed columns as a checksum (they are 17,500 floats per seed).
        t = tables_of(m)
        if not has_tables:
            return sum(jnp.sum(leaf) for leaf in jax.tree.leaves(t))
        return (t.depth, t.heading, t.bt0, t.tvf1,
                sum(jnp.sum(c) for c in t.columns) + jnp.sum(t.hv))

    parts = {"tables": (batch(layout, tables_seed), (models,)),
             "meu": (batch(layout, meu_seed), (models, xs)),
             "env": (batch(layout, env_seed), (keys, acts)),
             "surprises": (batch(layout, surprise_seed), (models, xs, acts, meus)),
             "p_u": (batch(layout, p_u_seed), (models, xs, acts))}
    row = next((r for r in step_rows if r["n_seeds"] == n and r["t_max"] == t_max
                and r.get("layout", "vmap") == layout), None)
    if row is None:
        parts["rollout"] = (rollout_fn(layout, params, t_max), (keys, models))
    out = {"n_seeds": n, "t_max": t_max, "layout": layout, "step_tables": has_tables, "parts": {}}
    for name, (fn, args) in parts.items():
        timed(fn, *args, reps=1)
        times, _ = timed(fn, *args, reps=reps)
        med = float(np.median(times))
        out["parts"][name] = {"median_s": med, "us_per_seed_step": med / (n * t_max) * 1e6}
        print(f"  profile {name:10s}: {med / (n * t_max) * 1e6:8.3f} us/seed-step", flush=True)
    if row is not None:
        out["parts"]["rollout"] = {"median_s": row["median_s"],
                                   "us_per_seed_step": row["median_s"] / (n * t_max) * 1e6}
    return out


# ------------------------------------------------------------------------------------------
# Ablation (opt-in: --ablation): what each part of the step and of EM costs
# ------------------------------------------------------------------------------------------


@contextlib.contextmanager
def patched(replacements):
    """Temporarily replace module attributes ``(module, name, value)`` (read at trace time)."""
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in replacements]
    try:
        for mod, name, value in replacements:
            setattr(mod, name, value)
        yield
    finally:
        for mod, name, value in saved:
            setattr(mod, name, value)


def tables_major_axis_sums(model: ddn.DDN) -> ddn.StepTables:
    """ddn.step_tables before commit 43776e0: the sums over x' as ``jnp.sum(w * T, axis=0)``, a
    reduction over the tables' major axis (XLA:CPU: a strided scalar loop). Same maths."""
    from acslwl_jax.model import utility

    c_d, c_ha, c_bt, c_tvf = model.cpts
    dt = c_d.dtype
    w_d = (utility.W_DEPTH * jnp.arange(c_d.shape[0], dtype=dt))[:, None, None, None, None]
    w_ha = (utility.W_HEADING * jnp.abs(jnp.arange(c_ha.shape[0], dtype=dt)
                                        - utility.HA_CENTRE))[:, None, None, None, None]
    return ddn.StepTables(
        depth=jnp.sum(w_d * c_d, axis=0), heading=jnp.sum(w_ha * c_ha, axis=0),
        bt0=c_bt[0], tvf1=c_tvf[1], columns=tuple(jnp.moveaxis(t, 0, -1) for t in model.cpts),
        hv=model.hv)


def log_prior_two_stage(model, prior, kappa, update_hv0=False):
    """em.log_prior before commit 43776e0: ``sum_{x'} T0 log T`` along the major axis first, then
    the sum over the rest (same maths)."""
    log_hv0, log_hv1, log_cpts = em._log_tables(model)
    dtype = log_hv1.dtype
    hv_term = jnp.sum(0.5 * (log_hv0 + log_hv1)) / em._replication(model.parents, dtype)
    child = jnp.zeros((), dtype)
    for c, lt in enumerate(log_cpts):
        per_h = jnp.sum(prior.cpts[c][..., 0][..., None] * lt, axis=0)
        h1, h0 = jnp.sum(per_h[..., 1]), jnp.sum(per_h[..., 0])
        term = h1 + jnp.where(update_hv0, h0, jnp.zeros_like(h0))
        child = child + jnp.where(model.children[c], term, jnp.zeros_like(term))
    return jnp.asarray(kappa, dtype) * (hv_term + child)


def _stand_ins():
    """Same-shape, nearly free replacements of the step's parts (for the ablation)."""
    from acslwl_jax.model import utility

    def tables(m):  # slices and reshapes of the CPTs: no reductions, no transposes
        c = m.cpts
        return ddn.StepTables(depth=c[0][0], heading=c[1][0], bt0=c[2][0], tvf1=c[3][1],
                              columns=tuple(t.reshape(t.shape[1:] + t.shape[:1]) for t in c),
                              hv=m.hv)

    def policy(t, w=None):
        return ddn.Policy(jnp.zeros((5, 11, 2, 2, 2), jnp.int32) + (t.hv > 0.5)[..., None].astype(jnp.int32),
                          t.hv)

    def surprises(t, x, action, x_next, meu, p):
        z = (x_next.astype(meu.dtype) + meu)[:4]
        return rollout.StepSurprises(utility=meu, c_u=meu, ip_hv=meu, c_s=z, s=z, p_value=z, reject=z > 0,
                                     latent=meu > 0, p_obs=z, p_u_obs=meu)

    def p_u(p_d, p_ha, p_bt, p_tvf):
        return jnp.concatenate([p_d, p_ha, p_bt, p_tvf, p_ha[..., :4]], -1)

    def step(key, state, action, p):
        f = jnp.zeros((), bool)
        new = state._replace(pos=jnp.clip(state.pos + action * jnp.array([1.0, -1.0]), 0, 10),
                             t=state.t + 1)
        return new, env.StepInfo(f, f, f, f, f, f, jnp.zeros(2, state.pos.dtype))

    return {"step_tables": [(ddn, "step_tables", tables)],
            "policy table": [(ddn, "policy_table", policy)],
            "surprises": [(rollout, "step_surprises_from_tables", surprises)],
            "P_U": [(utility, "utility_distribution_factorised", p_u)],
            "env.step": [(env, "step", step)]}


def _same(a, b) -> bool:
    """Two pytrees of arrays are bit-identical."""
    return all(np.array_equal(x, y)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _interleaved(compiled: dict, args, rounds: int) -> dict:
    """Min wall time of each compiled function over ``rounds`` interleaved rounds."""
    best = dict.fromkeys(compiled, math.inf)
    for _ in range(rounds):
        for name, fn in compiled.items():
            best[name] = min(best[name], timed(fn, *args, reps=1)[0][0])
    return best


def bench_ablation(n: int, t_max: int, rounds: int, data: em.Transitions, layout: str) -> dict:
    """The step loop and EM with one part replaced at a time (min of interleaved rounds).

    Step: ``engine``; ``previous: major-axis table sums`` (:func:`tables_major_axis_sums`, the
    step tables before commit 43776e0); ``previous: K spike boxes`` (BarrierImpact's slab test
    against every spike's box instead of their union, before commit 49ad3c2); ``stand-in: X``
    (part X replaced by a same-shape, nearly free function: its saving is an upper bound of what X
    costs, XLA then also drops what only X used); ``all stand-ins``.
    EM: ``engine`` (as run_phase2 calls it: without the per-iteration MAP objective when the
    engine has ``track_objective``); ``with objective trace`` (``track_objective=True``, the
    tests' setting) and ``previous: log_prior two-stage sums`` (:func:`log_prior_two_stage`,
    before commit 43776e0, with the objective trace); on an engine without the option:
    ``engine``, the previous log_prior and ``no objective trace`` (log_prior replaced by 0).
    """
    if not hasattr(ddn, "step_tables"):
        return None
    params = rollout.make_rollout_params(env.EnvParams())
    models = per_seed(benchmark_model(), n)
    keys = batching.seed_keys(0, 0, n)
    stand = _stand_ins()
    variants = {"engine": [], "previous: major-axis table sums":
                [(ddn, "step_tables", tables_major_axis_sums)],
                # BarrierImpact against the 28 spike boxes instead of their union (before 49ad3c2).
                "previous: K spike boxes": [(env, "fence_boxes", env.spike_boxes)]}
    variants.update({f"stand-in: {k}": v for k, v in stand.items()})
    variants["all stand-ins"] = [r for k in ("step_tables", "policy table", "surprises", "env.step")
                                 for r in stand[k]]
    compiled, outs = {}, {}
    for name, repl in variants.items():
        with patched(repl):
            compiled[name] = rollout_fn(layout, params, t_max).lower(keys, models).compile()
        outs[name] = jax.device_get(compiled[name](keys, models))
    best = _interleaved(compiled, (keys, models), rounds)
    base = best["engine"] / (n * t_max) * 1e6
    step = {"n_seeds": n, "t_max": t_max, "layout": layout, "rounds": rounds, "variants": {}}
    for name, t in best.items():
        us = t / (n * t_max) * 1e6
        row = {"us_per_seed_step": us, "seed_steps_per_s": n * t_max / t, "saves_us": base - us,
               "bit_identical": _same(outs[name], outs["engine"])}
        if name.startswith("previous"):
            row["same_actions"] = float(np.mean(np.all(outs[name].action == outs["engine"].action,
                                                       axis=-1)))
            row["max_abs_meu_diff"] = float(np.max(np.abs(outs[name].meu - outs["engine"].meu)))
        step["variants"][name] = row
        print(f"  ablation step {name:34s} {us:7.3f} us/seed-step, saves {base - us:6.3f}",
              flush=True)
    del outs, compiled

    n_em = int(data.x.shape[0])
    prior = per_seed(ddn.paper_prior(), n_em)
    mask = jnp.asarray(FULL_MASK)
    em_params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6))
    em_keys = batching.seed_keys(2, 0, n_em)
    if _fit_kwargs(False):
        em_variants = {"engine": ([], False), "with objective trace": ([], True),
                       "previous: log_prior two-stage sums":
                       ([(em, "log_prior", log_prior_two_stage)], True)}
    else:
        em_variants = {"engine": ([], True), "previous: log_prior two-stage sums":
                       ([(em, "log_prior", log_prior_two_stage)], True),
                       "no objective trace": ([(em, "log_prior", lambda *a, **k: jnp.zeros(()))],
                                              True)}
    compiled, outs = {}, {}
    for name, (repl, track) in em_variants.items():
        kwargs = _fit_kwargs(track)
        with patched(repl):
            fn = batch(layout, lambda k, p, d, kw=kwargs: em.fit_hard(
                k, p, d, mask, mask, em_params, max_iters=100, **kw))
            compiled[name] = fn.lower(em_keys, prior, data).compile()
        outs[name] = jax.device_get(compiled[name](em_keys, prior, data))
    best = _interleaved(compiled, (em_keys, prior, data), rounds)
    base = best["engine"] / n_em * 1e6
    em_out = {"n_seeds": n_em, "layout": layout, "rounds": rounds, "variants": {}}
    # Objectives are compared between variants that track the same objective.
    obj_ref = outs["with objective trace" if "with objective trace" in outs else "engine"][1]
    for name, t in best.items():
        us = t / n_em * 1e6
        model, res = outs[name]
        diff = None
        if em_variants[name][1] == em_variants.get("with objective trace", em_variants["engine"])[1]:
            diff = float(np.max(np.abs(res.objective - obj_ref.objective)
                                / np.maximum(np.abs(obj_ref.objective), 1e-30)))
        row = {"us_per_seed": us, "saves_us": base - us,
               "same_model": _same(model, outs["engine"][0]), "max_rel_objective_diff": diff}
        em_out["variants"][name] = row
        print(f"  ablation em   {name:34s} {us:9.1f} us/seed, saves {base - us:8.1f}", flush=True)
    return {"step": step, "em": em_out}


def engine_run(args, isa_label: str, run: dict | None = None, checkpoint=lambda: None
               ) -> tuple[dict, em.Transitions]:
    """Every engine measurement of this process (one ISA setting) into ``run``, and the EM data.

    Parts listed in ``args.skip`` are left out (their fields are then empty or null);
    ``checkpoint()`` is called after each part (the caller writes the partial JSON).
    """
    print(f"engine, {isa_label}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    run = {} if run is None else run
    run.update({"isa": isa_label, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                "deterministic": os.environ.get("ACSLWL_DETERMINISTIC", "1") != "0",
                "backend": jax.default_backend(), "device_kind": jax.devices()[0].device_kind,
                "step": [], "em": [], "pipeline": None, "profile": None,
                "peak_rss_mb": peak_rss_mb()})
    names = [name for name in args.layouts if name in layouts()]
    if "step" not in args.skip:
        run["step"] = bench_step(args.sizes, args.t_max, args.reps, names)
        checkpoint()
    data = em_data(args.em_seeds, args.t_max)
    if "em" not in args.skip:
        run["em"] = bench_em(data, args.reps, names)
        checkpoint()
    if "pipeline" not in args.skip:
        run["pipeline"] = bench_pipeline(args.pipeline_seeds, args.smoke)
        checkpoint()
    run["ablation"] = None
    if args.ablation:
        run["ablation"] = bench_ablation(args.profile_seeds, args.t_max, max(args.reps, 3), data,
                                         names[-1] if names else "vmap")
        checkpoint()
    if args.profile and "profile" not in args.skip:
        profile_layout = names[-1] if names else "vmap"  # the last layout asked for
        run["profile"] = bench_profile(args.profile_seeds, args.t_max, args.reps, profile_layout,
                                       run["step"])
    run["peak_rss_mb"] = peak_rss_mb()
    return run, data


def unpinned_run(args) -> dict:
    """The engine measurements again, in a subprocess with ACSLWL_DETERMINISTIC=0 and XLA_FLAGS
    without ``--xla_cpu_max_isa`` (XLA's default, i.e. the host's widest, ISA)."""
    child_env = dict(os.environ)
    child_env["ACSLWL_DETERMINISTIC"] = "0"
    # XLA's default ISA: drop any ISA cap (also one inherited from a parent that pinned it).
    flags = [f for f in (_ORIGINAL_XLA_FLAGS or "").split()
             if not f.startswith("--xla_cpu_max_isa")]
    child_env["XLA_FLAGS"] = " ".join(flags)
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "child.json"
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--child", "--out", str(out),
               "--sizes", ",".join(map(str, args.sizes)), "--reps", str(args.reps),
               "--layouts", ",".join(args.layouts),
               "--t-max", str(args.t_max), "--em-seeds", str(args.em_seeds),
               "--pipeline-seeds", str(args.pipeline_seeds),
               "--profile-seeds", str(args.profile_seeds)]
        cmd += ["--smoke"] if args.smoke else []
        cmd += [] if args.profile and not args.smoke else ["--no-profile"]
        cmd += ["--cache-dir", args.cache_dir] if args.cache_dir else []
        cmd += ["--skip", ",".join(args.skip)] if args.skip else []
        subprocess.run(cmd, env=child_env, check=True)
        return json.loads(out.read_text())


# ------------------------------------------------------------------------------------------
# NumPy reference measurements
# ------------------------------------------------------------------------------------------


def bench_reference_step(n_seeds: int, t_max: int) -> dict:
    """The reference's seed-steps/s on the benchmark model (executed steps only)."""
    model = ref.as_model(benchmark_model())
    t0 = time.perf_counter()
    seeds = ref.run_seeds(model, n_seeds, t_max, seed=0)
    wall = time.perf_counter() - t0
    steps = sum(len(s) for s in seeds)
    print(f"  NumPy step: {n_seeds} seeds, {steps} steps in {wall:.2f} s: "
          f"{steps / wall:.0f} seed-steps/s", flush=True)
    return {"n_seeds": n_seeds, "t_max": t_max, "executed_steps": steps, "wall_s": wall,
            "seed_steps_per_s": steps / wall}


def bench_reference_em(data: em.Transitions, n_ref: int, n_literal: int) -> dict:
    """The NumPy Algorithm 1 loop on the first ``n_ref`` seeds; per seed, extrapolated."""
    host = jax.tree.map(np.asarray, jax.tree.map(lambda a: a[:n_ref], data))
    prior0 = [np.asarray(t[..., 0], np.float64) for t in ddn.paper_prior().cpts]
    warm = jax.tree.map(lambda a: a[:2], host)  # first-call costs of NumPy out of the timing
    ref.em_fit_seeds(prior0, warm, FULL_MASK, FULL_MASK, kappa=1.0, tol=1e-6, max_iters=100)
    t0 = time.perf_counter()
    fits = ref.em_fit_seeds(prior0, host, FULL_MASK, FULL_MASK, kappa=1.0, tol=1e-6, max_iters=100)
    wall = time.perf_counter() - t0
    n_total = int(data.x.shape[0])
    out = {"n_seeds": n_ref, "wall_s": wall, "per_seed_s": wall / n_ref,
           "extrapolated_s": wall / n_ref * n_total, "extrapolated_n_seeds": n_total,
           "iterations_mean": float(np.mean([f["iterations"] for f in fits])), "literal": None}
    print(f"  NumPy EM: {n_ref} seeds in {wall:.2f} s: {wall / n_ref * 1e3:.2f} ms/seed",
          flush=True)
    if n_literal > 0:
        try:
            sys.path.insert(0, str(HERE.parent / "tests"))
            from acslwl_jax.reference import numpy_reference as em_reference  # the literal loop
        except ImportError:
            return out
        t0 = time.perf_counter()
        for i in range(n_literal):
            em_reference.fit_hard(prior0, host.x[i], host.x_next[i], host.action[i],
                                  host.ip_hv[i], host.utility[i], host.valid[i], host.first[i],
                                  FULL_MASK, FULL_MASK, 1.0, 1e-6, max_iters=100)
        lit = time.perf_counter() - t0
        out["literal"] = {"n_seeds": n_literal, "wall_s": lit, "per_seed_s": lit / n_literal}
        print(f"  literal EM (acslwl_jax.reference.numpy_reference.fit_hard): {lit / n_literal * 1e3:.1f} ms/seed",
              flush=True)
    return out


def bench_pgmpy(n_decisions: int) -> dict:
    """pgmpy's time per decision (benchmarks/pgmpy_decision.py) on the benchmark model, or why not."""
    if n_decisions <= 0:
        return {"skipped": "--pgmpy-decisions 0"}
    try:
        import pgmpy_decision
    except ImportError as err:  # pragma: no cover - pgmpy is in the [bench] extra
        return {"skipped": f"pgmpy not installed ({err}); pip install -e '.[bench]'"}
    try:
        import pgmpy  # noqa: F401
    except ImportError as err:
        return {"skipped": f"pgmpy not installed ({err}); pip install -e '.[bench]'"}
    out = pgmpy_decision.bench_decision(benchmark_model(), n_decisions)
    print(f"  pgmpy decision (MEU over 55 actions + C_U): {out['median_s'] * 1e3:.2f} ms "
          f"({out['decisions_per_s']:.0f}/s; EU within {out['max_abs_eu_diff_vs_engine']:.1e} of "
          "the engine)", flush=True)
    return out


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------


def summarise(result: dict) -> None:
    """Ratios against the reference and the targets (in place)."""
    ref_step = result["reference"]["step"]["seed_steps_per_s"]
    ref_em = result["reference"]["em"]["per_seed_s"]
    pg = result["reference"].get("pgmpy") or {}
    for run in result["runs"]:
        for row in run["step"]:
            row["ratio_vs_numpy"] = row["seed_steps_per_s"] / ref_step
            # A seed-step makes one decision and more (act, observe, four C_S tests, IP_HV).
            row["ratio_vs_pgmpy"] = (row["seed_steps_per_s"] / pg["decisions_per_s"]
                                     if "decisions_per_s" in pg else None)
        lit = result["reference"]["em"].get("literal")
        for row in run["em"]:
            row["ratio_vs_numpy"] = ref_em / row["per_seed_s"]
            row["ratio_vs_literal"] = lit["per_seed_s"] / row["per_seed_s"] if lit else None
    targets = {}
    for run in result["runs"]:
        at = {(r["n_seeds"], r.get("layout", "vmap")): r for r in run["step"]}
        # The layout of run_phase2 (blocked) when it was measured.
        layout = "blocked" if any(k[1] == "blocked" for k in at) else "vmap"
        row = at.get((4096, layout))
        em_at = {r["layout"]: r for r in run["em"]}
        em_row = em_at.get(layout, next(iter(em_at.values()), None))
        values = {
            "step_seed_steps_per_s_4096": row["seed_steps_per_s"] if row else None,
            "step_ratio_vs_numpy_4096": row["ratio_vs_numpy"] if row else None,
            "pipeline_compile_s": run["pipeline"]["lower_compile_s"] if run["pipeline"] else None,
            "em_ratio_vs_numpy": em_row["ratio_vs_numpy"] if em_row else None,
        }
        targets[run["isa"]] = {}
        for key, target in TARGETS.items():
            v = values[key]
            ok = None if v is None else (v < target if key == "pipeline_compile_s" else v >= target)
            targets[run["isa"]][key] = {"target": target, "value": v, "reached": ok}
        targets[run["isa"]]["step_layout"] = layout
        targets[run["isa"]]["step_ratio_vs_pgmpy_4096"] = row.get("ratio_vs_pgmpy") if row else None
    result["targets"] = targets


def _target_text(key: str, t: dict) -> str:
    value = "-" if t["value"] is None else f"{t['value']:.4g}"
    verdict = {True: "reached", False: "NOT reached", None: "not measured"}[t["reached"]]
    return f"{key} {value} (target {t['target']:g}: {verdict})"


def print_tables(result: dict) -> None:
    s = result["settings"]
    print()
    print(f"Phase-2 step (rollout of t_max={s['t_max']}, HV active, full mask, one model per "
          f"seed), {result['machine']['device']}")
    print(f"{'ISA':22s} {'layout':8s} {'n_seeds':>8s} {'compile s':>10s} {'median s':>10s} "
          f"{'seed-steps/s':>14s} {'x NumPy':>9s} {'peak RSS MiB':>13s}")
    for run in result["runs"]:
        for r in run["step"]:
            print(f"{run['isa']:22s} {r.get('layout', 'vmap'):8s} {r['n_seeds']:8d} "
                  f"{r['lower_s'] + r['compile_s']:10.2f} "
                  f"{r['median_s']:10.4f} {r['seed_steps_per_s']:14.0f} {r['ratio_vs_numpy']:9.1f} "
                  f"{r['peak_rss_mb']:13.0f}")
    st = result["reference"]["step"]
    print(f"{'NumPy reference':22s} {'loop':8s} {st['n_seeds']:8d} {'-':>10s} {st['wall_s']:10.2f} "
          f"{st['seed_steps_per_s']:14.0f} {1.0:9.1f}")
    pg = result["reference"].get("pgmpy") or {}
    if "decisions_per_s" in pg:
        print(f"{'pgmpy decision':22s} {'loop':8s} {pg['n_decisions']:8d} {'-':>10s} "
              f"{pg['median_s']:10.4f} {pg['decisions_per_s']:14.0f} "
              f"{pg['decisions_per_s'] / st['seed_steps_per_s']:9.2f}   (decisions/s: one VE query, "
              "MEU over 55 actions, C_U; benchmarks/pgmpy_decision.py)")
    else:
        print(f"pgmpy: {pg.get('skipped', 'not run')}")
    print()
    e = result["reference"]["em"]
    if result["runs"][0]["em"]:
        em0 = result["runs"][0]["em"][0]
        print(f"EM (hard, full mask): {em0['n_seeds']} seeds x {em0['n_transitions']} transitions")
        print(f"{'ISA':22s} {'layout':8s} {'compile s':>10s} {'median s':>10s} {'us/seed':>10s} "
              f"{'x NumPy':>9s} {'x literal':>10s} {'max iters':>10s}")
        for run in result["runs"]:
            for r in run["em"]:
                lit = "-" if r["ratio_vs_literal"] is None else f"{r['ratio_vs_literal']:.1f}"
                print(f"{run['isa']:22s} {r['layout']:8s} {r['compile_s']:10.2f} {r['median_s']:10.4f} "
                      f"{r['per_seed_s'] * 1e6:10.1f} {r['ratio_vs_numpy']:9.2f} {lit:>10s} "
                      f"{r['iterations_max']:10d}")
        print(f"{'NumPy Algorithm 1':22s} {'loop':8s} {'-':>10s} {e['extrapolated_s']:10.2f} "
              f"{e['per_seed_s'] * 1e6:10.1f} {1.0:9.2f} {'':>10s}  (on {e['n_seeds']} seeds, "
              "extrapolated)")
        if e.get("literal"):
            lit = e["literal"]
            print(f"{'literal Algorithm 1':22s} {'loop':8s} {'-':>10s} "
                  f"{lit['per_seed_s'] * em0['n_seeds']:10.2f} {lit['per_seed_s'] * 1e6:10.1f} "
                  f"{e['per_seed_s'] / lit['per_seed_s']:9.2f} {1.0:10.1f}  (numpy_reference.fit_hard, "
                  f"on {lit['n_seeds']} seed(s), extrapolated)")
        print()
    if any(r["pipeline"] for r in result["runs"]):
        print("Phase-2 pipeline (batching.make_batched_epoch, default config)")
    for run in (r for r in result["runs"] if r["pipeline"]):
        p = run["pipeline"]
        print(f"{run['isa']:22s} lower {p['lower_s']:.2f} s + compile {p['compile_s']:.2f} s = "
              f"{p['lower_compile_s']:.2f} s; first call {p['first_call_s']:.2f} s, "
              f"second call {p['second_call_s']:.2f} s ({p['n_seeds']} seeds)")
    for run in result["runs"]:
        if run.get("profile"):
            parts = run["profile"]["parts"]
            print(f"profile {run['isa']} (n={run['profile']['n_seeds']}), us/seed-step: "
                  + ", ".join(f"{k} {v['us_per_seed_step']:.3f}" for k, v in parts.items()))
    print()
    for isa, ts in result["targets"].items():
        print(f"targets, {isa} (step: {ts['step_layout']} layout): " + "; ".join(
            _target_text(k, v) for k, v in ts.items() if k not in ("step_layout", "step_ratio_vs_pgmpy_4096")))
        if ts.get("step_ratio_vs_pgmpy_4096") is not None:
            print(f"  engine seed-steps/s at 4,096 seeds / pgmpy decisions/s: "
                  f"{ts['step_ratio_vs_pgmpy_4096']:,.0f}x")
    m = result["machine"]
    print(f"peak RSS {result['peak_rss_mb']:.0f} MiB; load average {m['loadavg_start']} -> "
          f"{m['loadavg_end']}; wall {result['wall_s']:.0f} s")


def machine_info() -> dict:
    dev = jax.devices()[0]
    return {
        "python": platform.python_version(), "platform": platform.platform(),
        "processor": platform.processor(), "cpu_count": os.cpu_count(),
        "jax": jax.__version__, "numpy": np.__version__, "backend": jax.default_backend(),
        "device": f"{dev.platform}:{dev.device_kind} x{jax.device_count()}"
                  f"{f' ({os.cpu_count()} CPU cores)' if dev.platform == 'cpu' else ''}",
        "loadavg_start": [round(v, 2) for v in os.getloadavg()],
    }


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes, 1 repetition (for the tests)")
    p.add_argument("--sizes", default=None,
                   help="comma-separated n_seeds (default 256,1024,4096,16384)")
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default 5)")
    p.add_argument("--t-max", type=int, default=None, help="steps per epoch (default 100)")
    p.add_argument("--ref-seeds", type=int, default=None,
                   help="seeds of the NumPy step (default 8)")
    p.add_argument("--em-seeds", type=int, default=None, help="EM batch (default 4096)")
    p.add_argument("--em-ref-seeds", type=int, default=None,
                   help="seeds of the NumPy EM (default 128)")
    p.add_argument("--em-literal-seeds", type=int, default=None,
                   help="seeds of the literal pure-Python EM "
                        "(acslwl_jax.reference.numpy_reference.fit_hard; default 1)")
    p.add_argument("--pgmpy-decisions", type=int, default=None,
                   help="decisions timed with pgmpy (benchmarks/pgmpy_decision.py, the [bench] "
                        "extra; default 20, smoke 1; 0 = skip)")
    p.add_argument("--pipeline-seeds", type=int, default=None,
                   help="n_seeds of the pipeline (default 1024)")
    p.add_argument("--profile-seeds", type=int, default=None,
                   help="n_seeds of the profile of the step's parts (default 4096)")
    p.add_argument("--no-profile", dest="profile", action="store_false",
                   help="skip the profile (its JSON field is then null)")
    p.add_argument("--cache-dir", default=None,
                   help="use JAX's persistent compilation cache in this folder (compile times are "
                        "then not real compiles; for the smoke test)")
    p.add_argument("--isa", choices=("both", "pinned"), default="both",
                   help="both: also the ACSLWL_DETERMINISTIC=0 row (subprocess); pinned: only this "
                        "process (e.g. on a GPU, where the CPU ISA does not matter)")
    p.add_argument("--layouts", default=None,
                   help="step layouts: vmap (jit(vmap(rollout))) and/or blocked (the engine's "
                        "batching.blocked, as run_phase2); default both, smoke: blocked")
    p.add_argument("--ablation", action="store_true",
                   help="also time the step and EM with one part replaced at a time (stand-ins "
                        "and previous implementations) at --profile-seeds / --em-seeds (pinned row only)")
    p.add_argument("--skip", default="",
                   help="comma-separated parts to leave out: step, em, pipeline, profile "
                        "(their JSON fields are then [] or null)")
    p.add_argument("--out", default=str(HERE / "results" / "throughput.json"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    small = args.smoke
    defaults = dict(sizes="32" if small else "256,1024,4096,16384", reps=1 if small else 5,
                    t_max=10 if small else 100, ref_seeds=1 if small else 8,
                    em_seeds=32 if small else 4096, em_ref_seeds=2 if small else 128,
                    em_literal_seeds=1, pipeline_seeds=32 if small else 1024,
                    pgmpy_decisions=1 if small else 20,
                    profile_seeds=32 if small else 4096)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.sizes = [int(s) for s in str(args.sizes).split(",") if s]
    args.skip = [part for part in args.skip.split(",") if part]
    if args.layouts is None:
        args.layouts = layouts()[-1:] if small else layouts()
    else:
        args.layouts = [name for name in args.layouts.split(",") if name]
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.cache_dir:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    isa_label = ("default ISA (unpinned)" if os.environ.get("ACSLWL_DETERMINISTIC", "1") == "0"
                 else "AVX (pinned)") if jax.default_backend() == "cpu" else jax.default_backend()
    if args.child:
        run, _ = engine_run(args, isa_label)
        out.write_text(json.dumps(run, indent=1))
        return run
    t_start = time.perf_counter()
    result = {"schema": SCHEMA, "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
              "smoke": args.smoke, "machine": machine_info(),
              "settings": {"sizes": args.sizes, "reps": args.reps, "t_max": args.t_max,
                           "ref_seeds": args.ref_seeds, "em_seeds": args.em_seeds,
                           "em_ref_seeds": args.em_ref_seeds, "pipeline_seeds": args.pipeline_seeds,
                           "profile_seeds": args.profile_seeds if args.profile else None,
                           "layouts": args.layouts, "skip": args.skip,
                           "ablation": args.ablation,
                           "compilation_cache": args.cache_dir,
                           "model": "paper prior + active HV (P(HV=1|x) in [0.1, 0.9], full mask), "
                                    "one copy per seed", "dtype": "float32"}}
    result["runs"] = [{}]
    result["complete"] = False

    def checkpoint():  # the partial JSON, in case the run is cut short (e.g. by a timeout)
        result["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
        out.write_text(json.dumps(result, indent=1))

    run, data = engine_run(args, isa_label, result["runs"][0], checkpoint)
    checkpoint()
    print("NumPy reference", flush=True)
    result["reference"] = {
        "step": bench_reference_step(args.ref_seeds, args.t_max),
        "em": bench_reference_em(data, min(args.em_ref_seeds, args.em_seeds),
                                 args.em_literal_seeds),
    }
    result["reference"]["pgmpy"] = bench_pgmpy(args.pgmpy_decisions)
    checkpoint()
    if args.isa == "both" and jax.default_backend() == "cpu":
        result["runs"].append(unpinned_run(args))
    result["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    result["peak_rss_mb"] = max([peak_rss_mb()] + [r["peak_rss_mb"] for r in result["runs"]])
    result["wall_s"] = time.perf_counter() - t_start
    summarise(result)
    result["complete"] = True
    out.write_text(json.dumps(result, indent=1))
    print_tables(result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
