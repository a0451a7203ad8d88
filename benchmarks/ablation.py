"""What each part of the phase-2 step and of EM costs: the engine recompiled with one part replaced.

The step loop (``rollout.rollout`` of ``--t-max`` steps at ``--seeds`` seeds, in ``--layout``,
building the agent's tables from each seed's model as after a fit) and the hard-EM fit (at
``--em-seeds`` seeds of one paper-prior epoch each) are compiled once per variant, with one engine
function replaced at trace time:

* ``stand-in: X`` replaces part X by a same-shape, nearly free function, so its saving bounds what
  X costs (XLA then also drops what only X needed): ``step_tables`` (the per-model EU terms and
  table columns), ``policy table`` (the MEU decision of the 220 states), ``surprise rows`` (the
  surprise of every outcome of every state, ``tables.state_row``), ``P_U`` (the factorised utility
  distribution inside those rows), ``env.step`` (the restrictors); ``all stand-ins`` replaces them
  all: what remains is the scan itself (the PRNG, observations, gathers, reductions).
* EM: ``engine`` (as ``run_phase2`` calls it, without the per-iteration MAP objective) against
  ``with objective trace`` (``track_objective=True``, the tests' setting).

Each variant's time is the minimum over ``--rounds`` interleaved rounds, which is robust to other
load on the machine; whether a variant's outputs equal the engine's bit for bit is recorded.
Fields: benchmarks/README.md ("ablation.py").

Usage::

    python benchmarks/ablation.py                         # 4,096 seeds, 5 rounds
    python benchmarks/ablation.py --smoke --out /tmp/a.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import (
    FULL_MASK,
    batch,
    benchmark_model,
    em_data,
    fit_kwargs,
    machine_info,
    peak_rss_mb,
    per_seed,
    rollout_fn,
    timed,
)

from acslwl_jax.engine import batching, rollout
from acslwl_jax.model import ddn, em, env, utility
from acslwl_jax.model import tables as tables_lib

HERE = pathlib.Path(__file__).resolve().parent
SCHEMA = "acslwl-ablation/1"
STEP_PARTS = ("step_tables", "policy table", "surprise rows", "P_U", "env.step")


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


def stand_ins() -> dict[str, list]:
    """Same-shape, nearly free replacements of the step's parts: ``{part: [(module, name, fn)]}``."""
    n_out, n_u = real_row_sizes()

    def tables(m, w=utility.PAPER_UTILITY):  # slices and reshapes of the CPTs: no reductions, no transposes
        c = m.cpts
        return ddn.StepTables(depth=c[0][0], heading=c[1][0], bt0=c[2][0], tvf1=c[3][1],
                              columns=tuple(t.reshape(t.shape[1:] + t.shape[:1]) for t in c), hv=m.hv)

    def policy(t, w=utility.PAPER_UTILITY):
        return ddn.Policy(jnp.zeros((5, 11, 2, 2, 2), jnp.int32) + (t.hv > 0.5)[..., None].astype(jnp.int32),
                          t.hv)

    def p_u(p_d, p_ha, p_bt, p_tvf, w=utility.PAPER_UTILITY):
        return jnp.concatenate([p_d, p_ha, p_bt, p_tvf, p_ha[..., :4]], -1)

    def state_row(t, x, action, p_floor, v_floor, w=utility.PAPER_UTILITY):
        z = (x.sum() + action.sum()).astype(t.hv.dtype) + t.hv.reshape(-1)[0]
        return jnp.full(n_out, z), jnp.full(n_out, z), jnp.full(n_u, z), jnp.full(n_u, z)

    def step(key, state, action, p):
        f = jnp.zeros((), bool)
        new = state._replace(pos=jnp.clip(state.pos + action * jnp.array([1.0, -1.0]), 0, 10), t=state.t + 1)
        return new, env.StepInfo(f, f, f, f, f, f, jnp.zeros(2, state.pos.dtype))

    return {"step_tables": [(ddn, "step_tables", tables)],
            "policy table": [(ddn, "policy_table", policy)],
            "surprise rows": [(tables_lib, "state_row", state_row)],
            "P_U": [(utility, "utility_distribution_factorised", p_u)],
            "env.step": [(env, "step", step)]}


def real_row_sizes() -> tuple[int, int]:
    """(outcomes, utility values) of one real surprise row (``tables.state_row``), by shape evaluation."""
    model = benchmark_model()
    out = jax.eval_shape(lambda m: tables_lib.state_row(ddn.step_tables(m), jnp.zeros(4, jnp.int32),
                                                        jnp.zeros(2, jnp.int32), 1e-12, 1e-12), model)
    return out[0].shape[0], out[2].shape[0]


def same(a, b) -> bool:
    """Two pytrees of arrays are bit-identical."""
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def interleaved(compiled: dict, args, rounds: int) -> dict:
    """Min wall time of each compiled function over ``rounds`` interleaved rounds."""
    best = dict.fromkeys(compiled, math.inf)
    for _ in range(rounds):
        for name, fn in compiled.items():
            best[name] = min(best[name], timed(fn, *args, reps=1)[0][0])
    return best


def step_variants(parts=STEP_PARTS) -> dict[str, list]:
    """``{variant: replacements}``: ``engine``, ``stand-in: X`` for X in ``parts``, ``all stand-ins``."""
    stand = stand_ins()
    return {"engine": [], **{f"stand-in: {k}": stand[k] for k in parts},
            "all stand-ins": [r for k in STEP_PARTS for r in stand[k]]}


def step_ablation(n: int, t_max: int, rounds: int, layout: str, parts=STEP_PARTS) -> dict:
    """The step loop with one part replaced at a time: ``{n_seeds, t_max, layout, rounds, variants}``."""
    params = rollout.make_rollout_params(env.EnvParams())
    models = per_seed(benchmark_model(), n)
    keys = batching.seed_keys(0, 0, n)
    variants = step_variants(parts)
    compiled, outs = {}, {}
    for name, repl in variants.items():
        with patched(repl):
            compiled[name] = rollout_fn(layout, params, t_max).lower(keys, models).compile()
        outs[name] = jax.device_get(compiled[name](keys, models))
    best = interleaved(compiled, (keys, models), rounds)
    base = best["engine"] / (n * t_max) * 1e6
    out = {"n_seeds": n, "t_max": t_max, "layout": layout, "rounds": rounds, "variants": {}}
    for name, t in best.items():
        us = t / (n * t_max) * 1e6
        out["variants"][name] = {"us_per_seed_step": us, "seed_steps_per_s": n * t_max / t, "saves_us": base - us,
                                 "bit_identical": same(outs[name], outs["engine"])}
        print(f"  step {name:26s} {us:7.3f} us/seed-step, saves {base - us:6.3f}", flush=True)
    return out


def em_ablation(data: em.Transitions, rounds: int, layout: str) -> dict:
    """The hard-EM fit with and without the per-iteration MAP objective: ``{n_seeds, layout, rounds, variants}``."""
    n = int(data.x.shape[0])
    prior = per_seed(ddn.paper_prior(), n)
    mask = jnp.asarray(FULL_MASK)
    em_params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6))
    keys = batching.seed_keys(2, 0, n)
    variants = {"engine": False, "with objective trace": True} if fit_kwargs(False) else {"engine": True}
    compiled, outs = {}, {}
    for name, track in variants.items():
        kwargs = fit_kwargs(track)
        fn = batch(layout, lambda k, p, d, kw=kwargs: em.fit_hard(k, p, d, mask, mask, em_params, max_iters=100, **kw))
        compiled[name] = fn.lower(keys, prior, data).compile()
        outs[name] = jax.device_get(compiled[name](keys, prior, data))
    best = interleaved(compiled, (keys, prior, data), rounds)
    base = best["engine"] / n * 1e6
    out = {"n_seeds": n, "layout": layout, "rounds": rounds, "variants": {}}
    for name, t in best.items():
        us = t / n * 1e6
        out["variants"][name] = {"us_per_seed": us, "saves_us": base - us,
                                 "same_model": same(outs[name][0], outs["engine"][0])}
        print(f"  em   {name:26s} {us:9.1f} us/seed, saves {base - us:8.1f}", flush=True)
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="32 seeds, 10 steps, one round (for the tests)")
    p.add_argument("--seeds", type=int, default=None, help="seeds of the step loop (default 4096)")
    p.add_argument("--t-max", type=int, default=None, help="steps per epoch (default 100)")
    p.add_argument("--em-seeds", type=int, default=None, help="seeds of the EM fit (default 4096)")
    p.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 5)")
    p.add_argument("--layout", choices=("vmap", "blocked"), default="blocked",
                   help="blocked: the engine's batching.blocked, as run_phase2 (default); vmap: jit(vmap(...))")
    p.add_argument("--parts", default=",".join(STEP_PARTS),
                   help=f"comma-separated step parts to replace one at a time (default all: {', '.join(STEP_PARTS)}); "
                        "'engine' and 'all stand-ins' always run")
    p.add_argument("--no-em", dest="em", action="store_false",
                   help="leave out the EM ablation (its field is then null)")
    p.add_argument("--cache-dir", default=None,
                   help="use JAX's persistent compilation cache in this folder (for the smoke test)")
    p.add_argument("--out", default=str(HERE / "results" / "ablation.json"))
    args = p.parse_args(argv)
    small = args.smoke
    for k, v in dict(seeds=32 if small else 4096, t_max=10 if small else 100, em_seeds=32 if small else 4096,
                     rounds=1 if small else 5).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.parts = [k for k in args.parts.split(",") if k]
    unknown = sorted(set(args.parts) - set(STEP_PARTS))
    if unknown:
        p.error(f"--parts: unknown part(s) {', '.join(unknown)}; allowed: {', '.join(STEP_PARTS)}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)  # measure real compiles
    if args.cache_dir:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    t0 = time.perf_counter()
    result = {"schema": SCHEMA, "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
              "smoke": args.smoke, "machine": machine_info(),
              "settings": {"n_seeds": args.seeds, "t_max": args.t_max, "em_seeds": args.em_seeds,
                           "rounds": args.rounds, "layout": args.layout, "parts": args.parts, "em": args.em,
                           "compilation_cache": args.cache_dir,
                           "xla_flags": os.environ.get("XLA_FLAGS", "")}}
    print(f"ablation: step at {args.seeds} seeds x {args.t_max} steps, EM at {args.em_seeds} seeds, "
          f"{args.layout}, {args.rounds} round(s)", flush=True)
    result["step"] = step_ablation(args.seeds, args.t_max, args.rounds, args.layout, args.parts)
    result["em"] = em_ablation(em_data(args.em_seeds, args.t_max), args.rounds, args.layout) if args.em else None
    result["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    result["peak_rss_mb"], result["wall_s"] = peak_rss_mb(), time.perf_counter() - t0
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
