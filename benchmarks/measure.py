"""The measurements of ``throughput.py``: the engine's step, EM, pipeline compile and step profile,
and the same work in the NumPy reference and pgmpy (fields: benchmarks/README.md, "JSON fields")."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from common import (
    FULL_MASK,
    batch,
    benchmark_model,
    carries_policy,
    compiled_bytes,
    device_peak_bytes,
    fit_kwargs,
    layouts,
    peak_rss_mb,
    per_seed,
    rollout_fn,
    timed,
)

from acslwl_jax import params as acslwl_params
from acslwl_jax.config import load_config
from acslwl_jax.engine import batching, epoch, experiment, rollout
from acslwl_jax.model import ddn, em, env, spaces
from acslwl_jax.reference import numpy_reference as ref

# ------------------------------------------------------------------------------------------
# The engine
# ------------------------------------------------------------------------------------------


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


def bench_em(data: em.Transitions, reps: int, layout_names=("vmap",)) -> list[dict]:
    """em.fit_hard batched over per-seed data sets (full mask, one prior per seed), per layout:
    ``vmap`` = jit(vmap(em.fit_hard)), ``blocked`` = batching.blocked; with the settings of
    run_phase2's epoch loop (no per-iteration MAP objective, when the engine has the option)."""
    n = int(data.x.shape[0])
    kwargs = fit_kwargs(False)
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
# The NumPy reference and pgmpy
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
    if n_literal > 0:  # the literal pure-Python loop
        t0 = time.perf_counter()
        for i in range(n_literal):
            ref.fit_hard(prior0, host.x[i], host.x_next[i], host.action[i],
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
